"""The latency budget's figures in README.md (rig/hrg_rig/budget_report.py, scripts/budget): the theory table
between its markers is what the code renders, and the cheapest lock-step row is what a rerun measures."""

import pytest

from hrg_rig import budget_report, readme
from hrg_rig.readme import README

def _rows(table: str) -> dict[str, str]:
    return {line.split("|")[1].strip(): line for line in table.splitlines()[2:]}

def test_readme_theory_table_is_what_the_code_renders():
    assert readme.read_between(README, *budget_report.THEORY) == budget_report.theory_table()

def test_readme_lockstep_row_is_a_rerun(tmp_path):
    """1 kHz, the default sweep (d = 0..3): four lock-step runs of 2.6 s over the bus, deterministic."""
    report = budget_report.run_sweep((1000.0,), tmp_path)
    row = _rows(budget_report.lockstep_table(report))["1 kHz"]
    assert _rows(readme.read_between(README, *budget_report.LOCKSTEP))["1 kHz"] == row

def test_markers_are_replaced_and_required(tmp_path):
    path = tmp_path / "README.md"
    begin, end = budget_report.THEORY
    path.write_text(f"before\n{begin}\nold\n{end}\nafter\n")
    readme.write_between(path, begin, end, "new\ntable")
    assert path.read_text() == f"before\n{begin}\nnew\ntable\n{end}\nafter\n"
    assert readme.read_between(path, begin, end) == "new\ntable"
    with pytest.raises(ValueError, match="no markers"):
        readme.write_between(path, *budget_report.LOCKSTEP, "x")

@pytest.mark.parametrize("argv, words", [(["--rates", "0"], "--rates"),
                                         (["--readme", "/nonexistent/README.md"], "README.md"),
                                         (["--figure", "/nonexistent/budget.png"], "--figure")])
def test_bad_input_is_one_line_exit_2_before_any_run(tmp_path, capsys, argv, words):
    assert budget_report.main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("scripts/budget: error:") and words in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()
