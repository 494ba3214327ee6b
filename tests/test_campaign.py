"""Monte Carlo campaigns (hrg-run campaign): spec checks, draws, figures, chunked and resumed runs, Dask, and a
member equal to the same gyro's two-process bus run."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hrg_controller.config import resolve_controller
from hrg_rig import inprocess, kernel
from hrg_rig.campaign import figures, spec
from hrg_emulator.config import resolve_emulator
from hrg_rig.harness import main
from hrg_node import scenario

SPEC = """
[campaign]
gyros = 5
seed = 7
chunk = 2

[set]
run.duration_s = 1.0
controller.estimator = "improved"
controller.improved_window_s = [0.1, 0.9]

[vary]
plant.split_hz = {{ uniform = [0.5, 2.0] }}
plant.q_factor = {{ loguniform = [5e4, 2e5] }}
plant.theta_omega_deg = {{ normal = [0.0, 10.0] }}
electronics.pickoff_gain = {{ choice = [0.99, 1.0, 1.01] }}

[figures]
estimates_at_s = 0.9
drift_window_s = [0.5, 1.0]

[fail]
{fail}
"""


def write_spec(tmp_path: Path, fail: str = "", **replace) -> Path:
    text = SPEC.format(fail=fail)
    for old, new in replace.items():
        text = text.replace(old, new)
    p = tmp_path / "spec.toml"
    p.write_text(text)
    return p


def run_cli(argv, capsys):
    code = main(["campaign", *map(str, argv)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def read_table(path: Path) -> list[dict[str, str]]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_draws_depend_on_seed_and_index_only(tmp_path):
    s5 = spec.load(write_spec(tmp_path))
    s50 = spec.load(write_spec(tmp_path, **{"gyros = 5": "gyros = 50", "chunk = 2": "chunk = 7"}))
    assert [spec.draw(s5, i) for i in range(5)] == [spec.draw(s50, i) for i in range(5)]
    draws = [spec.draw(s50, i) for i in range(50)]
    split = np.array([d["plant.split_hz"] for d in draws])
    q = np.array([d["plant.q_factor"] for d in draws])
    assert split.min() >= 0.5 and split.max() <= 2.0 and len(set(split)) == 50
    assert q.min() >= 5e4 and q.max() <= 2e5
    assert {d["electronics.pickoff_gain"] for d in draws} == {0.99, 1.0, 1.01}
    other = spec.load(write_spec(tmp_path, **{"seed = 7": "seed = 8"}))
    assert spec.draw(other, 0) != spec.draw(s5, 0)


def test_a_campaign_runs_stores_chunks_and_equals_its_members(tmp_path, capsys):
    p = write_spec(tmp_path, fail="tau_err_pct = 1e9\nlocked = 1")
    out = tmp_path / "out"
    code, stdout, err = run_cli([p, "--out", out, "--jobs", "1"], capsys)
    assert code == 4, err  # 1 s is no time to lock: every gyro fails 'locked', none the loose limit
    assert sorted(f.name for f in (out / "chunks").iterdir()) == ["000000.json", "000001.json", "000002.json"]
    rows = read_table(out / "gyros.csv")
    assert [r["gyro"] for r in rows] == ["0", "1", "2", "3", "4"]
    assert all(r["fail_reasons"] == "locked" and r["failed"] == "1" for r in rows)
    s = json.loads((out / "summary.json").read_text())
    assert s["gyros"] == 5 and s["failed"] == 5 and s["errors"] == 0 and s["sim_s"] == 5.0
    assert (out / "figures.png").stat().st_size > 10_000 and (out / "scatter.png").stat().st_size > 10_000
    assert "5/5 gyros" in err
    # gyro 3's row is its own scalar direct run's figures, to 1e-9 (the compiled kernel rounds otherwise only in
    # the estimator's solves)
    sp = spec.load(p)
    flat = spec.member(sp, 3)
    emu, ctl = resolve_emulator(flat), resolve_controller(flat)
    r = inprocess.run(flat, every=int(emu["run.cycle_hz"] / emu["run.trace_hz"]))
    f = figures.figures(r, emu, ctl, 0.9, (0.5, 1.0))
    for name, v in f.items():
        assert (rows[3][name] == "") if v is None else float(rows[3][name]) == pytest.approx(v, rel=1e-9), name
    assert f["omega_err_pct"] is not None and f["drift_deg_h"] is not None
    assert float(rows[3]["plant.split_hz"]) == spec.draw(sp, 3)["plant.split_hz"]


def test_a_rerun_does_only_missing_chunks_and_another_spec_is_refused(tmp_path, capsys):
    p = write_spec(tmp_path)
    out = tmp_path / "out"
    assert run_cli([p, "--out", out, "--jobs", "1", "-q"], capsys)[0] == 0
    first = (out / "gyros.csv").read_text()
    kept = out / "chunks" / "000000.json"
    kept_stamp = kept.stat().st_mtime_ns
    (out / "chunks" / "000001.json").unlink()
    code, _, err = run_cli([p, "--out", out, "--jobs", "1"], capsys)
    assert code == 0 and "resuming" in err and "3 of 5 gyros done" in err
    assert kept.stat().st_mtime_ns == kept_stamp           # a finished chunk is never redone
    assert (out / "chunks" / "000001.json").exists()
    assert (out / "gyros.csv").read_text() == first          # and the result is the same
    assert "compiling the kernel" in err and "kernel ready in" in err
    s = json.loads((out / "summary.json").read_text())       # its speed: the work of this invocation alone
    assert s["resumed_gyros"] == 3 and s["sim_s"] == 5.0 and s["run_sim_s"] == 2.0
    assert s["gyro_s_per_wall_s"] == pytest.approx(2.0 / s["wall_s"]) and s["provenance"]["package"] == "hrg-hil"
    code, stdout, err = run_cli([p, "--out", out, "--jobs", "1"], capsys)   # nothing left to run
    s = json.loads((out / "summary.json").read_text())
    assert code == 0 and s["run_sim_s"] == 0 and s["gyro_s_per_wall_s"] is None and s["compile_s"] is None
    assert "no gyro run by this invocation" in stdout and "compiling" not in err
    p2 = write_spec(tmp_path, **{"seed = 7": "seed = 9"})
    code, _, err = run_cli([p2, "--out", out, "--jobs", "1"], capsys)
    assert code == 2 and err.count("\n") == 1 and "another spec" in err
    assert run_cli([p2, "--out", out, "--jobs", "1", "-q", "--restart"], capsys)[0] == 0
    assert (out / "gyros.csv").read_text() != first


def test_processes_and_a_dask_local_cluster_give_the_in_process_table(tmp_path, capsys):
    p = write_spec(tmp_path)
    tables = {}
    for name, extra in (("one", ["--jobs", "1"]), ("pool", ["--jobs", "2"]), ("dask", ["--jobs", "2", "--dask", "local"])):
        out = tmp_path / name
        code, _, err = run_cli([p, "--out", out, "-q", *extra], capsys)
        assert code == 0, err
        tables[name] = (out / "gyros.csv").read_text()
    assert tables["pool"] == tables["one"] and tables["dask"] == tables["one"]
    assert json.loads((tmp_path / "dask" / "summary.json").read_text())["executor"] == "dask local"


@pytest.mark.parametrize("edit, message", [
    ({"gyros = 5": "gyros = 0"}, "campaign.gyros must be in [1,"),
    ({"seed = 7\n": ""}, "campaign.seed is required"),
    ({"chunk = 2": "chunks = 2"}, "unknown key campaign.chunks"),
    ({"{ uniform = [0.5, 2.0] }": "{ uniform = [2.0, 0.5] }"}, "needs low < high"),
    ({"{ loguniform = [5e4, 2e5] }": "{ loguniform = [0, 2e5] }"}, "loguniform needs 0 < low"),
    ({"{ normal = [0.0, 10.0] }": "{ gauss = [0.0, 10.0] }"}, "must be one distribution"),
    ({"plant.split_hz =": "plant.spilt_hz ="}, "unknown key 'plant.spilt_hz'"),
    ({"{ uniform = [0.5, 2.0] }": "{ uniform = [-2.0, 2.0] }"}, "plant.split_hz"),
    ({"estimates_at_s = 0.9": "estimates_at_s = 5.0"}, "after the run's end"),
    ({"drift_window_s = [0.5, 1.0]": "drift_window_s = [1.0, 0.5]"}, "0 <= start < end"),
    ({"[fail]": "[fail]\nsettle_s = 3"}, "unknown figure fail.settle_s"),
    ({"[set]": "[set]\nplant.rate_profile = [[0.0, 0.0], [1.0, 10.0]]"}, "campaigns run a constant input rate"),
    ({"[set]": '[set]\nplant.model = "carrier"'}, "campaigns run the averaged model"),
    ({"[set]": "[sett]"}, "unknown table 'sett'"),
    ({"gyros = 5": "gyros = 5\n]"}, "not valid TOML"),
])
def test_a_bad_spec_is_one_line_and_exit_2_before_any_gyro_runs(tmp_path, capsys, edit, message):
    p = write_spec(tmp_path, **edit)
    code, out, err = run_cli([p, "--out", tmp_path / "out", "--jobs", "1"], capsys)
    assert code == 2 and err.count("\n") == 1 and message in err, err
    assert err.startswith("hrg-run: error: ") and not (tmp_path / "out" / "chunks").exists()


def test_bad_options_are_one_line(tmp_path, capsys, monkeypatch):
    p = write_spec(tmp_path)
    assert run_cli([tmp_path / "nope.toml", "--out", tmp_path / "o"], capsys)[2].count("no such campaign spec") == 1
    code, _, err = run_cli([p, "--out", tmp_path / "o", "--jobs", "0"], capsys)
    assert code == 2 and "--jobs must be >= 1" in err
    (tmp_path / "file").write_text("x")
    code, _, err = run_cli([p, "--out", tmp_path / "file"], capsys)
    assert code == 2 and "not a folder" in err
    code, _, err = run_cli([p, "--out", tmp_path / "o", "--dask", "tcp://127.0.0.1:9"], capsys)
    assert code == 2 and "cannot reach the scheduler" in err and err.count("\n") == 1
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "numba", None)  # what an installation without numba finds
        code, _, err = run_cli([p, "--out", tmp_path / "o"], capsys)
    assert code == 2 and err.count("\n") == 1 and "campaigns need numba" in err


def test_a_member_equals_the_two_process_bus_run_of_the_same_gyro(tmp_path):
    """The campaign's core is the nodes' core: gyro 2 run by hrg-run loop (two processes, DBC frames over the
    embedded bus) and by the campaign's kernel give the same plant trace to 1e-9."""
    sp = spec.load(write_spec(tmp_path))
    flat = {**spec.member(sp, 2), "run.require_lock": False}
    scen = tmp_path / "gyro2.toml"
    scen.write_text(scenario.to_toml(flat))
    out = tmp_path / "bus"
    proc = subprocess.run([sys.executable, "-m", "hrg_rig.harness", "loop", "--scenario", str(scen), "--out",
                           str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    bus = dict(np.load(out / "emulator_trace.npz"))
    emu = resolve_emulator(flat)
    r = kernel.run(flat, every=int(emu["run.cycle_hz"] / emu["run.trace_hz"]))
    n = len(r.emulator["t"])
    assert len(bus["t"]) >= n > 50
    for key in ("E", "Q", "Li", "theta", "dphi"):
        assert np.max(np.abs(bus[key][:n] - r.emulator[key])) <= 1e-9, key


def test_histograms_of_errors_far_below_their_limit_are_binned_in_log():
    from hrg_rig.campaign.report import histogram_bins
    errors = np.geomspace(1e-7, 1e-5, 100)          # estimate errors [%], the limit 1 %
    bins, log = histogram_bins(errors, (1.0,))
    assert log and bins[0] == 1e-7 and bins[-1] >= 1e-5 and np.allclose(np.diff(np.log(bins)), np.log(bins[1] / bins[0]))
    assert np.histogram(errors, bins)[0].sum() == 100  # every value in a bin
    assert histogram_bins(np.linspace(153.0, 156.0, 100), ()) == (10, False)       # settling times
    assert histogram_bins(np.linspace(-3e-4, 3e-4, 100), (-0.01, 0.01)) == (10, False)  # signed drifts
