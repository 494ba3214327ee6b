"""The packages' layering (README, "What is here"), checked on the import statements of every source file.

Bottom up: ``hrg_wire`` (dbc/hrg_wire: the contract and the wire code both sides need) imports nothing of
the project; ``hrg_node`` (node/hrg_node: what any node needs) builds on it; ``hrg_emulator`` and
``hrg_controller`` (the two sides) build on both and never import each other; ``hrg_rig`` (rig/hrg_rig:
harness, runner, tools) may import all of them, and nothing imports it.  ``can_localbus`` (the embedded
bus, a python-can plugin) imports nothing of the project; ``hrg_node`` uses it for the default bus.  Every top folder holds the package of its import name."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PACKAGES = {"hrg_wire": "dbc", "hrg_node": "node", "hrg_emulator": "emulator", "hrg_controller": "controller",
            "hrg_rig": "rig", "can_localbus": "localbus"}
ALLOWED = {
    "hrg_wire": set(),
    "hrg_node": {"hrg_wire", "can_localbus"},  # the embedded default bus's channel and polling rules
    "hrg_emulator": {"hrg_wire", "hrg_node"},
    "hrg_controller": {"hrg_wire", "hrg_node"},
    "hrg_rig": {"hrg_wire", "hrg_node", "hrg_emulator", "hrg_controller", "can_localbus"},
    "can_localbus": set(),
}


def imported(package: str) -> set[str]:
    """The project's top-level packages that the modules of ``package`` import (absolute imports, at any
    depth, lazy ones inside functions included), other than itself."""
    found = set()
    for path in (ROOT / PACKAGES[package] / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split(".")[0])
    return (found & set(PACKAGES)) - {package}


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_imports_follow_the_layers(package):
    assert imported(package) <= ALLOWED[package]


def test_every_folder_is_its_package():
    for package, folder in PACKAGES.items():
        assert (ROOT / folder / package / "__init__.py").is_file(), package
    for folder in ("dbc", "node", "emulator", "controller", "rig"):  # nothing but the package (and a README)
        assert {p.name for p in (ROOT / folder).iterdir()} - {"README.md", "hrg.dbc"} \
            == {next(k for k, v in PACKAGES.items() if v == folder)}, folder


def test_the_layer_test_can_fail(tmp_path, monkeypatch):
    """A controller module importing the emulator is caught (the check reads what it should)."""
    pkg = tmp_path / "controller" / "hrg_controller"
    pkg.mkdir(parents=True)
    (pkg / "x.py").write_text("def f():\n    from hrg_emulator.gyro import GyroEmulator\n")
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    assert imported("hrg_controller") == {"hrg_emulator"}
