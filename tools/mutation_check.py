"""Mutation check of the tests: each deliberate break of the code must make a test fail.

    .venv/bin/python tools/mutation_check.py             # the baseline, then every mutation
    .venv/bin/python tools/mutation_check.py --only "sigma offset removed"

Each mutation is applied to a fresh copy of the working tree (the files git tracks or does
not ignore) in a temporary folder; the test files that specify that behaviour then run
there (pytest -x). "killed" (a test failed) is the wanted outcome, "SURVIVED" means no test
noticed. The baseline runs the same files unmutated first: they must pass, or a kill means
nothing. The working tree itself is never changed. Not part of ``make test``: it runs the
slowest test files several times.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from hregnet_core.config import shared_folder

REPO = Path(__file__).resolve().parents[1]


class NotApplied(Exception):
    """The code no longer has what a mutation changes: update the mutation."""


def replace_once(path: str, pattern: str, new: str) -> Callable[[Path], None]:
    """Replace the one match of regular expression ``pattern`` in ``path`` by ``new``."""
    def apply(root: Path) -> None:
        file = root / path
        text, count = re.subn(pattern, new, file.read_text())
        if count != 1:
            raise NotApplied(f"{path}: {count} matches of {pattern!r}, expected 1")
        file.write_text(text)
    return apply


def append(path: str, code: str) -> Callable[[Path], None]:
    """Append ``code`` to module ``path``: it runs after the module's own definitions."""
    def apply(root: Path) -> None:
        file = root / path
        file.write_text(file.read_text() + "\n\n# --- mutation ---\n" + code)
    return apply


def delete(path: str) -> Callable[[Path], None]:
    def apply(root: Path) -> None:
        if not (root / path).is_file():
            raise NotApplied(f"{path}: no such file")
        (root / path).unlink()
    return apply


@dataclass(frozen=True)
class Mutation:
    """One deliberate break of the code and the tests that must notice it."""

    name: str
    apply: Callable[[Path], None]
    tests: tuple[str, ...]  # the test files (or tests) that specify the mutated behaviour


REFINED_PATH = ("test/core/test_refined_path.py",)
NODE_REFINED = "test/ros/test_node_refined.py"

MUTATIONS = (
    Mutation("identity registrar", append("hregnet_core/registrar.py", '''
def _returning_identity(register):
    def identity(self, *args, **kwargs):
        result = register(self, *args, **kwargs)
        result.transform = np.eye(4)
        return result
    return identity


Registrar.register = _returning_identity(Registrar.register)
'''), ("test/core/test_default_weights.py", "test/core/test_cli_register.py")),
    Mutation("sigma offset removed", replace_once(
        "hregnet_core/network.py",
        r"(sigmas = F\.softplus\(self\.head\(attentive_feature\)\)) \+ 0\.001", r"\1"),
        ("test/core/test_network_parity.py",)),
    Mutation("max_speed ignored", replace_once(
        "hregnet_core/odometry.py", r"speed_mps > self\.limits\.max_speed_mps", "False"),
        ("test/core/test_odometry.py",)),
    Mutation("voxel_size ignored", replace_once(
        "hregnet_core/registrar.py",
        r"self\.voxel_size = config\.voxel_size", "self.voxel_size = RegistrarConfig().voxel_size"),
        ("test/core/test_registrar.py",)),
    Mutation("/tf disabled", replace_once(
        "hregnet_ros/node/registration_node.py",
        r"self\.tf_pub\.publish\(TFMessage\(transforms=\[tf\]\)\)", "pass"),
        ("test/ros/test_node_tf.py",)),
    Mutation("shipped weights deleted", delete("hregnet_core/weights/hregnet_sim.safetensors"),
             ("test/core/test_default_weights.py",)),
    # the refined default path (FrameGapOdometry with GICP), each as a plausible bug would
    Mutation("constraints always agree", replace_once(
        "hregnet_core/odometry.py", r"def _agree\(self, a: np\.ndarray, b: np\.ndarray\) -> bool:",
        r"\g<0>\n        return True"), REFINED_PATH),
    Mutation("fused is consecutive alone", replace_once(
        "hregnet_core/odometry.py", r'return "fused", consecutive\.pose @ se3_exp\(step\)',
        'return "fused", consecutive.pose'), REFINED_PATH),
    Mutation("disagreeing gap never wins", replace_once(
        "hregnet_core/odometry.py",
        r"if consecutive is None or trial\.fitness > consecutive\.fitness \+ margin:",
        "if consecutive is None:"), REFINED_PATH),
    Mutation("fusion by consecutive info", replace_once(
        "hregnet_core/odometry.py", r"gap\.information @ delta", "consecutive.information @ delta"),
        REFINED_PATH),
    Mutation("refined path ungated", replace_once(
        "hregnet_core/odometry.py",
        r"reason = self\._implausibility\(motion, confidence, stamp_s - target\.stamp_s\)",
        'reason = ""'), REFINED_PATH),
    Mutation("prior keeps whole rotation", replace_once(
        "hregnet_core/odometry.py", r"rotation_vector\(motion\[:3, :3\]\) \* fraction",
        "rotation_vector(motion[:3, :3])"), REFINED_PATH),
    Mutation("GICP information unscaled", replace_once(
        "hregnet_core/refinement.py", r"information = information / residual_variance", "pass"),
        REFINED_PATH),
    Mutation("last GICP guess wins", replace_once(
        "hregnet_core/registrar.py", r"if best is None or refined\.fitness > best\.fitness:",
        "if True:"), REFINED_PATH),
    # the online front end's GICP with the network stopped
    Mutation("network never stopped", replace_once(
        "hregnet_core/network_worker.py", r"os\.kill\(self\._process\.pid, signum\)", "pass"),
        ("test/core/test_network_worker.py",)),
    Mutation("consecutive GICP beside the network", replace_once(
        "hregnet_core/online.py", r"with self\.network\.paused\(\):", "if True:"),
        ("test/core/test_online.py",)),
    # the node's messages on the refined path: the one test of each that must notice it
    Mutation("pose covariance floor only", replace_once(
        "hregnet_ros/node/messages.py", r"return step\.covariance \+ floor", "return floor"),
        (f"{NODE_REFINED}::test_pose_covariance_is_the_registration_s_inverse_information_in_"
         "odom_axes",)),
    Mutation("covariance in base axes", replace_once(
        "hregnet_ros/node/messages.py",
        r"rotate = np\.kron\(np\.eye\(2\), step\.pose\[:3, :3\]\)", "rotate = np.eye(6)"),
        (f"{NODE_REFINED}::test_pose_covariance_is_the_registration_s_inverse_information_in_"
         "odom_axes",)),
    Mutation("mount kept over reset", replace_once(
        "hregnet_ros/node/registration_node.py", r"if last_s is None:  # the first scan",
        'if last_s is None and not self.status.counts["resets"]:  # the first scan'),
        (f"{NODE_REFINED}::test_the_mount_is_looked_up_again_after_reset",)),
    Mutation("registered scan unmounted", replace_once(
        "hregnet_ros/node/registration_node.py",
        r"sensor_pose = step\.pose @ self\.odometry\.base_to_sensor", "sensor_pose = step.pose"),
        (f"{NODE_REFINED}::test_registered_scan_lands_in_odom_where_the_truth_says_under_an_"
         "offset_rotated_mount",)),
)


def copy_tree(dest: Path) -> None:
    """The working tree's files that git tracks or does not ignore, into ``dest``."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                            cwd=REPO, check=True, capture_output=True).stdout.decode()
    for name in filter(None, listed.split("\0")):
        source = REPO / name
        if source.is_file():  # tracked but deleted in the working tree: leave out
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, dest / name)


def test_env(root: Path) -> dict[str, str]:
    """The copy's code first on the path; nothing allowed to be missing; the shared folder."""
    env = dict(os.environ)
    env.pop("HREGNET_ALLOW_MISSING", None)
    env["PYTHONPATH"] = os.pathsep.join([str(root), *filter(None, [env.get("PYTHONPATH")])])
    env["HREGNET_SHARED"] = str(shared_folder())
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def run_tests(root: Path, tests: tuple[str, ...]) -> tuple[int, str]:
    """Exit code of pytest and the first failing test (or the last line of its output)."""
    env = test_env(root)
    where = subprocess.run(
        [sys.executable, "-c", "import hregnet_core; print(hregnet_core.__file__)"],
        cwd=root, env=env, capture_output=True, text=True).stdout.strip()
    if not where.startswith(str(root)):
        raise RuntimeError(f"the copy's tests would import hregnet_core from {where or '?'}")
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-x", "-q", "-rfE", "-p", "no:cacheprovider", *tests],
        cwd=root, env=env, capture_output=True, text=True)
    lines = result.stdout.strip().splitlines() or ["(no output)"]
    failed = [line for line in lines if line.startswith(("FAILED ", "ERROR "))]
    return result.returncode, (failed[0] if failed else lines[-1])[:160]


def check(mutation: Mutation | None, tests: tuple[str, ...]) -> bool:
    """Run ``tests`` on a fresh copy with ``mutation`` applied; whether the outcome is wanted."""
    name = mutation.name if mutation else "baseline (no mutation)"
    with tempfile.TemporaryDirectory(prefix="hregnet-mutation-") as tmp:
        root = Path(tmp) / "repo"
        copy_tree(root)
        try:
            if mutation:
                mutation.apply(root)
        except NotApplied as exc:
            print(f"{name:<28} NOT APPLIED  {exc}", flush=True)
            return False
        code, detail = run_tests(root, tests)
    if mutation is None:
        verdict, ok = ("pass", True) if code == 0 else (f"FAIL (pytest exit {code})", False)
    elif code == 1:  # tests ran and at least one failed
        verdict, ok = "killed", True
    elif code == 0:
        verdict, ok = "SURVIVED", False
    else:
        verdict, ok = f"ERROR (pytest exit {code})", False
    print(f"{name:<28} {verdict:<9} {detail}", flush=True)
    return ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", action="append", choices=[m.name for m in MUTATIONS],
                        help="run only this mutation (repeatable)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the unmutated run")
    args = parser.parse_args(argv)
    chosen = [m for m in MUTATIONS if not args.only or m.name in args.only]
    if not args.no_baseline:
        files = tuple(dict.fromkeys(t for m in chosen for t in m.tests))
        if not check(None, files):
            print("the tests fail without any mutation: fix that first")
            return 1
    results = [check(m, m.tests) for m in chosen]
    print(f"{sum(results)} of {len(results)} mutations killed")
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
