"""A smoke run of scripts/bench (rig/hrg_rig/bench): every measurement once at tiny sizes, its JSON lines and
Markdown, and its bad input in one line."""

import json
import subprocess
import sys
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(not (ROOT / "scripts" / "bench").exists(), reason="scripts/bench not present")
def test_bench_quick_writes_json_lines_and_markdown(tmp_path):
    md = tmp_path / "BENCHMARKS.md"
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench"), "--smoke", "--markdown", str(md)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    lines = [json.loads(ln) for ln in p.stdout.splitlines() if ln.strip()]
    names = {ln["bench"] for ln in lines}
    assert {"machine", "codec", "plant_step", "controller_step", "lockstep", "lockstep_parallel", "transport_rtt",
            "default_loop", "inprocess_virtual", "direct_calls", "socketcan", "cycle_profile", "cycle_cprofile",
            "transport_floor", "transport_parts", "latency"} <= names, names
    assert {ln["interface"] for ln in lines if ln["bench"] == "transport_rtt"} == {"localbus", "udp_multicast"}
    # every measured row says the load it was measured at; the cycle's parts, counters and cProfile are there
    assert all(isinstance(ln["loadavg_1min"], float) for ln in lines if ln["bench"] != "machine")
    cycle = next(ln for ln in lines if ln["bench"] == "cycle_profile")
    assert set(cycle["per_cycle"]) == {"emulator", "controller"} and cycle["cycles"] > 0
    assert all(x["user_cpu_us"] > 0 for x in cycle["per_cycle"].values())
    prof = next(ln for ln in lines if ln["bench"] == "cycle_cprofile")
    assert all(prof[node]["top"] and prof[node]["profiled_us_per_cycle"] > 0 for node in ("emulator", "controller"))
    models = {(ln["bench"], ln.get("model")) for ln in lines}
    assert {("plant_step", "carrier"), ("direct_calls", "carrier")} <= models, models
    text = md.read_text()
    assert "nproc" in text and "python" in text and "numpy" in text
    assert "carrier-resolved model" in text
    # --render writes the same markdown from the JSON lines, measuring nothing
    jsonl = tmp_path / "bench.jsonl"
    jsonl.write_text(p.stdout)
    again = tmp_path / "again.md"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench"), "--render", str(jsonl), "--markdown",
                        str(again)], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert again.read_text() == text


@pytest.mark.parametrize("args, says", [(["--only", "codec,nosuch"], "--only: unknown nosuch"),
                                        (["--render", "no/such.jsonl"], "--render: cannot read JSON lines"),
                                        (["--render", "EMPTY"], "is not a complete run of scripts/bench")])
def test_bench_bad_input_is_one_line(tmp_path, args, says):
    """scripts/bench's bad options: one ``prog: error:`` line, exit 2, before anything is measured."""
    empty = tmp_path / "empty.jsonl"
    empty.write_text('{"bench": "codec"}\n')
    args = [str(empty) if x == "EMPTY" else x for x in args]
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench"), *args, "--markdown", "-"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2 and p.stdout == ""
    err = p.stderr.strip().splitlines()
    assert err[-1].startswith("scripts/bench: error: ") and says in err[-1] and "Traceback" not in p.stderr, err


def test_a_new_run_keeps_the_campaign_section(tmp_path):
    """scripts/bench rewrites BENCHMARKS.md but for scripts/bench_campaign's section, which it keeps as it is."""
    from hrg_rig.bench import steps
    md = tmp_path / "B.md"
    campaign = f"{steps.CAMPAIGN_HEADING} (`scripts/bench_campaign`)\n\n| figure | measured |\n|---|---|\n| x | 1 |\n"
    md.write_text("# Benchmarks\n\nold rows\n\n" + campaign)
    steps.write_markdown(md, "# Benchmarks\n\nnew rows\n")
    assert md.read_text() == "# Benchmarks\n\nnew rows\n\n" + campaign
    fresh = tmp_path / "new.md"
    steps.write_markdown(fresh, "# Benchmarks\n\nnew rows\n")
    assert fresh.read_text() == "# Benchmarks\n\nnew rows\n"


def test_frames_lost_leaves_out_the_start_up_handshake():
    """The emulator's pickoff 0 and its status frame, sent again until the controller answers, may go out before
    the controller has joined (it loads its compiled cycle first): up to two frames per ``resent_startup`` missing
    at the controller are not losses; a frame missing beyond them, or in the other direction, is."""
    from hrg_emulator.status import DONE_REPEATS
    from hrg_rig.bench.user_loop import frames_lost

    def summary(e_sent, resent_startup, c_received, c_sent, e_received):
        return {"frames": {"emulator": {"sent": e_sent, "resent_startup": resent_startup, "received": e_received},
                           "controller": {"sent": c_sent, "received": c_received}}}
    done = DONE_REPEATS - 1
    assert frames_lost(summary(1000 + done, 0, 1000, 990, 990)) == 0
    assert frames_lost(summary(1006 + done, 3, 1000, 990, 990)) == 0     # six sent before the controller joined
    assert frames_lost(summary(1006 + done, 3, 1006, 990, 990)) == 0     # ... or all received after all
    assert frames_lost(summary(1008 + done, 3, 1000, 990, 990)) == 2     # two more than the handshake explains
    assert frames_lost(summary(1000 + done, 0, 1000, 990, 989)) == 1     # a forcer frame lost
