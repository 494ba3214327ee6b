"""``hrg-run paper``'s figures in README.md (rig/hrg_rig/paper_report.py, scripts/paper_readme): the block
between the markers is what the renderer makes of docs/paper.json, and docs/paper.json's Fig. 6 figure is
what a rerun of that run gives (lock-step: deterministic)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hrg_emulator.config import plant_params, resolve_emulator
from hrg_node import scenario
from hrg_node.cli import EXIT_OK, EXIT_UNLOCKED
from hrg_rig import paper_report, readme
from hrg_rig.commands import paper
from hrg_rig.readme import README

ROOT = Path(__file__).parents[1]
PAPER_JSON = ROOT / "docs" / "paper.json"
SCRIPT = ROOT / "scripts" / "paper_readme"


def _figures() -> dict:
    return json.loads(PAPER_JSON.read_text())


def test_readme_block_is_what_the_renderer_makes_of_docs_paper_json():
    assert readme.read_between(README, paper_report.BEGIN, paper_report.END) == paper_report.render(_figures())


def test_readme_shows_the_figures_the_script_copies():
    text = README.read_text()
    for name in paper_report.FIGURES:
        assert f"(docs/{name})" in text and (ROOT / "docs" / name).is_file(), name


def test_the_prose_follows_the_numbers():
    """Where the run decides a claim (worse than no compensation, runs away), the claim follows the numbers."""
    fig = _figures()
    text = paper_report.render(fig)
    assert "worse than no compensation at θ0 = 70°, 80°" in text and "runs away at θ0 = 60°, 70°, 80°" in text
    sweep = fig["sweep_paper"]
    sweep["compensated_deg_per_h"] = [1e-3 * x for x in sweep["uncompensated_deg_per_h"]]
    text = paper_report.render(fig)
    assert "worse than no compensation at no θ0" in text and "runs away at no θ0." in text


def test_fig6_is_a_rerun(tmp_path):
    """The ``fig6`` run alone (80 s simulated, lock-step over localbus, two processes), its error growth as
    ``summarise`` computes it: docs/paper.json's to 1e-9."""
    truth = plant_params(resolve_emulator(scenario.load(None)))
    truth = {k: getattr(truth, k) for k in paper_report.PARAMS}
    want = _figures()
    assert truth == pytest.approx(want["truth"], rel=1e-15)
    path = tmp_path / "fig6.toml"
    path.write_text(scenario.to_toml(paper.plan_first(truth, 0.01)["fig6"]))
    out = tmp_path / "fig6"
    proc = subprocess.run([sys.executable, "-m", "hrg_rig.harness", "loop", "--scenario", str(path), "--out",
                           str(out)], capture_output=True, text=True, timeout=900)
    assert proc.returncode in (EXIT_OK, EXIT_UNLOCKED), proc.stderr
    got = paper.fig6_error_growth(out, truth)
    assert set(got) == set(want["fig6"])
    for key, value in want["fig6"].items():
        assert got[key] == pytest.approx(value, rel=1e-9), key


def _readme(tmp_path: Path, markers: bool = True) -> Path:
    path = tmp_path / "README.md"
    path.write_text(f"before\n{paper_report.BEGIN}\nold\n{paper_report.END}\nafter\n" if markers else "no block\n")
    return path


def _run(*argv) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, argv)], capture_output=True, text=True, timeout=120)


def _summary_missing(tmp_path: Path) -> Path:
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text(json.dumps({"truth": _figures()["truth"]}))
    return out


@pytest.mark.parametrize("case, words", [
    ("no folder", "no such folder"),
    ("no summary", "summary.json: no such file"),
    ("missing keys", "not hrg-run paper's summary (KeyError: 'observer')"),
    ("not json", "not readable as JSON"),
    ("no markers", "has no markers"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, case, words):
    readme_path = _readme(tmp_path, markers=case != "no markers")
    before = readme_path.read_text()
    docs = tmp_path / "docs"
    docs.mkdir()
    out = tmp_path / "run"
    if case in ("no summary", "no markers"):
        out.mkdir()
    elif case == "missing keys":
        out = _summary_missing(tmp_path)
    elif case == "not json":
        out.mkdir()
        (out / "summary.json").write_text("{")
    proc = _run(out, "--readme", readme_path, "--docs", docs)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.startswith("scripts/paper_readme: error:") and proc.stderr.count("\n") == 1, proc.stderr
    assert words in proc.stderr
    assert readme_path.read_text() == before and list(docs.iterdir()) == []

