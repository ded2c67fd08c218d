"""No user-supplied string reaches a shell: every process is started from an argument list."""
import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SHELL_CALLS = {("os", "system"), ("os", "popen"), ("subprocess", "getoutput"),
               ("subprocess", "getstatusoutput")}


def python_sources():
    for package in ("hregnet_core", "hregnet_ros"):
        yield from (REPO / package).rglob("*.py")


def test_no_process_is_started_through_a_shell():
    offenders = []
    for path in python_sources():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.Call):
                continue
            func = node.func
            if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) \
                    and (func.value.id, func.attr) in SHELL_CALLS:
                offenders.append(f"{path.name}:{node.lineno} {func.value.id}.{func.attr}")
            for kw in node.keywords:
                if kw.arg == "shell" and not (isinstance(kw.value, ast.Constant)
                                              and kw.value.value is False):
                    offenders.append(f"{path.name}:{node.lineno} shell=")
    assert not offenders, offenders
    assert sum(1 for _ in python_sources()) > 20  # the walk really read the packages

