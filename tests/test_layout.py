"""The packages' layering and the structure drawing (README, "What is here"), checked on the import
statements of every source file (scripts/structure.py reads them; lazy imports inside functions count).

Bottom up: ``hrg_wire`` (dbc/hrg_wire: the contract and the wire code both sides need) imports nothing of
the project; ``hrg_node`` (node/hrg_node: what any node needs) builds on it; ``hrg_emulator`` and
``hrg_controller`` (the two sides) build on both and never import each other; ``hrg_rig`` (rig/hrg_rig:
harness, runner, tools) may import all of them, and nothing imports it.  ``can_localbus`` (the embedded
bus, a python-can plugin) imports nothing of the project; ``hrg_node`` uses it for the default bus."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
_spec = importlib.util.spec_from_file_location("structure", ROOT / "scripts" / "structure.py")
structure = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(structure)

ALLOWED = {
    "hrg_wire": set(),
    "hrg_node": {"hrg_wire", "can_localbus"},  # the embedded default bus's channel and polling rules
    "hrg_emulator": {"hrg_wire", "hrg_node"},
    "hrg_controller": {"hrg_wire", "hrg_node"},
    "hrg_rig": {"hrg_wire", "hrg_node", "hrg_emulator", "hrg_controller", "can_localbus"},
    "can_localbus": set(),
}


def imported(package: str, root: Path = ROOT) -> set[str]:
    """The project's top-level packages that the modules of ``package`` import, other than itself."""
    top = lambda m: m.split(".")[0]  # noqa: E731
    return {top(b) for a, targets in structure.imports(root).items() if top(a) == package
            for b in targets} - {package}


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_follow_the_layers(package):
    assert imported(package) <= ALLOWED[package]


def test_every_folder_is_its_package():
    for package, folder in structure.PACKAGES.items():
        assert (ROOT / folder / package / "__init__.py").is_file(), package
    for folder in ("dbc", "node", "emulator", "controller", "rig"):  # nothing but the package and a README
        package = next(k for k, v in structure.PACKAGES.items() if v == folder)
        assert {p.name for p in (ROOT / folder).iterdir()} - {"README.md", "hrg.dbc"} == {package}, folder


def test_no_module_imports_in_a_circle_and_the_drawing_is_current():
    assert structure.circles() == []
    assert structure.package_circles() == []
    assert structure.readme_block() == structure.drawing()


def test_the_checks_can_fail(tmp_path):
    """A controller module importing the emulator, and two modules importing each other, are caught."""
    for package, folder in structure.PACKAGES.items():
        (tmp_path / folder / package).mkdir(parents=True)
        (tmp_path / folder / package / "__init__.py").write_text("")
    (tmp_path / "controller" / "hrg_controller" / "x.py").write_text(
        "def f():\n    from hrg_emulator.gyro import GyroEmulator\n")
    (tmp_path / "emulator" / "hrg_emulator" / "gyro.py").write_text("from . import plant\n")
    (tmp_path / "emulator" / "hrg_emulator" / "plant.py").write_text("from .gyro import GyroEmulator\n")
    assert imported("hrg_controller", tmp_path) == {"hrg_emulator"}
    assert structure.circles(tmp_path) == [["hrg_emulator.gyro", "hrg_emulator.plant"]]


@pytest.mark.parametrize("package", sorted(structure.PACKAGES))
def test_each_folder_readme_names_its_modules_and_only_those(package):
    """The folder's README table names every module of its package (subpackages as ``name/``), and every
    ``name.py`` or ``name/`` its table names exists."""
    import re
    folder = ROOT / structure.PACKAGES[package]
    text = (folder / "README.md").read_text()
    here = folder / package
    modules = {p.name for p in here.glob("*.py") if p.name != "__init__.py"}
    modules |= {p.name + "/" for p in here.iterdir() if (p / "__init__.py").is_file()}
    named = set()
    for line in text.splitlines():
        if line.startswith("| `"):
            named |= set(re.findall(r"`([\w.]+\.py|\w+/)`", line.split("|")[1]))
    assert modules - named == set(), f"{folder.name}/README.md does not name these"
    assert named - modules == set(), f"{folder.name}/README.md names what is not there"


@pytest.mark.parametrize("package", sorted(structure.PACKAGES))
def test_the_readme_layout_table_names_every_module(package):
    """README.md's "What is here" row of each folder names every module of its package."""
    import re
    folder = structure.PACKAGES[package]
    row = next(line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith(f"| `{folder}/`"))
    here = ROOT / folder / package
    modules = {p.stem for p in here.glob("*.py") if p.name not in ("__init__.py", "__main__.py")}
    modules |= {p.name for p in here.iterdir() if (p / "__init__.py").is_file()}
    assert modules - set(re.findall(r"`(\w+)/?`", row)) == set()
