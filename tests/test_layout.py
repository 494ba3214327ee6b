"""The packages' layering (README, "What is here"): ``hrg_wire`` (dbc/) is the contract and the wire code both
sides need and imports nothing of the rig; ``hrg_node`` (node/) builds on it; the controller never imports
the emulator.  Checked on the import statements of every source file."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
RIG = {"hrg_wire", "hrg_node", "hrg_emulator", "hrg_controller"}


def imported(folder: str) -> set[str]:
    """The top-level packages of the rig that the modules of ``folder`` import (absolute imports only)."""
    found = set()
    for path in (ROOT / folder).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split(".")[0])
    return found & RIG


@pytest.mark.parametrize("folder, allowed", [("dbc", {"hrg_wire"}), ("node", {"hrg_wire", "hrg_node"}),
                                             ("controller", {"hrg_wire", "hrg_node", "hrg_controller"})])
def test_imports_follow_the_layers(folder, allowed):
    assert imported(folder) <= allowed
