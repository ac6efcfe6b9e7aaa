"""The layers of the installed package: what may import what (house style).

online (the estimator) imports numpy/scipy/filterpy and the standard library only;
transport and viz build on online and never on each other; sim (the ground-truth
simulator) builds on online only; none of them imports the application package.
"""

from __future__ import annotations

import ast
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
STDLIB = set(sys.stdlib_module_names) | {"__future__"}
#: folder -> the magsphere subpackages and third-party roots its modules may import
RULES = {
    "online": ({"magsphere.online"}, {"numpy", "scipy", "filterpy"}),
    "sim": ({"magsphere.online", "magsphere.sim"}, {"numpy", "scipy"}),
    "transport": ({"magsphere.online", "magsphere.transport", "magsphere.configs"},
                  {"numpy", "orjson", "zenoh", "can", "cantools", "rosbags", "xxhash"}),
    "viz": ({"magsphere.online", "magsphere.viz"},
            {"numpy", "scipy", "rerun", "rerun_cli", "matplotlib"}),
}


def _imports(path: pathlib.Path, package: str) -> set[str]:
    """Absolute names imported by a module of ``magsphere.<package>``."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: inside the same subpackage
                out.add(f"magsphere.{package}")
            elif node.module:
                out.add(node.module)
    return out


def _root(name: str) -> str:
    parts = name.split(".")
    return ".".join(parts[:2]) if parts[0] == "magsphere" else parts[0]


@pytest.mark.parametrize("package", sorted(RULES))
def test_each_layer_imports_only_what_it_may(package):
    own, third_party = RULES[package]
    bad = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        roots = {_root(n) for n in _imports(path, package)}
        extra = sorted(r for r in roots if r not in own | third_party | STDLIB)
        if extra:
            bad[str(path.relative_to(ROOT))] = extra
    assert not bad, f"imports across the layers: {bad}"


def test_the_rule_catches_a_crossing(tmp_path):
    """The check itself: a transport module importing viz is reported."""
    (tmp_path / "x.py").write_text("from magsphere.viz import report\nimport numpy\n")
    roots = {_root(n) for n in _imports(tmp_path / "x.py", "transport")}
    own, third_party = RULES["transport"]
    assert {r for r in roots if r not in own | third_party | STDLIB} == {"magsphere.viz"}
