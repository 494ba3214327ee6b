"""What the tests of hrg-run characterise share: a spec file from a text, the command's run, strict JSON."""

from __future__ import annotations

import json
from pathlib import Path

from hrg_rig.harness import main

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = ROOT / "scenarios" / "table1.toml"


def strict(text: str):
    """The JSON ``text``, refusing NaN and infinities (the report is strict JSON)."""
    def refuse(name):
        raise ValueError(f"not strict JSON: {name}")
    return json.loads(text, parse_constant=refuse)


def characterise(argv, capsys):
    """``hrg-run characterise ARGV``: its exit code, stdout and stderr."""
    code = main(["characterise", *map(str, argv)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def write(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    """A spec file of ``text`` with TABLE1 the Table-1 scenario's path."""
    p = tmp_path / name
    p.write_text(text.replace("TABLE1", str(TABLE1)))
    return p
