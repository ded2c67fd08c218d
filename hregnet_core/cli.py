"""``hregnet <subcommand>``: one entry point for every tool of the project.

Each subcommand is a module with ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``. Core commands are listed here; packages that build on the core (the
ROS tools) add theirs through the ``hregnet.commands`` entry-point group, so the core
never imports them.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from importlib.metadata import entry_points

from hregnet_core.errors import HRegNetError

CORE_COMMANDS = {
    "register": "hregnet_core.commands.register",
    "simulate": "hregnet_core.commands.simulate",
    "evaluate": "hregnet_core.commands.evaluate",
    "benchmark": "hregnet_core.commands.benchmark",
    "train": "hregnet_core.commands.train",
    "bench": "hregnet_core.commands.bench",
    "odometry": "hregnet_core.commands.odometry",
    "blend": "hregnet_core.commands.blend",
}


def _command_modules() -> dict[str, str]:
    modules = dict(CORE_COMMANDS)
    for ep in entry_points(group="hregnet.commands"):
        modules.setdefault(ep.name, ep.value)
    return modules


def build_parser() -> argparse.ArgumentParser:
    """The ``hregnet`` parser: a subparser per command module (an unavailable one says why)."""
    parser = argparse.ArgumentParser(
        prog="hregnet", description="HRegNet LiDAR registration and odometry tools.")
    sub = parser.add_subparsers(dest="command", metavar="<subcommand>", required=True)
    for name, module_name in _command_modules().items():
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:  # an optional tool whose dependencies are absent
            sub.add_parser(name, help=f"(unavailable: {exc})")
            continue
        cmd = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; a project error ends as one line on stderr and exit code 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "_run"):
        parser.error(f"'{args.command}' cannot run here: its dependencies are missing")
    try:
        return int(args._run(args) or 0)
    except HRegNetError as exc:
        print(f"hregnet {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hregnet {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
