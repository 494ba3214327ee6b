"""``hrg-run conformance`` (rig/hrg_rig/commands/conformance.py): the reference controller passes every clause it
is given; a deliberately broken one (tests/data/broken_firmware.py) fails the clause it breaks, as the first
failure, the clauses after it "not reached"; the deadline on a loaded host passes or says "host too slow";
--junit is one testcase per clause."""

import json
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HARNESS = [sys.executable, "-m", "hrg_rig.harness", "conformance"]
REFERENCE = f"{sys.executable} -m hrg_controller.__main__ --quiet"
# written from docs/firmware.md, README.md and the DBC alone, by someone who had not read the source
DOCS_ONLY = f"{sys.executable} {ROOT / 'examples' / 'firmware_py' / 'firmware.py'} --quiet"
BROKEN = f"{sys.executable} {ROOT / 'tests' / 'data' / 'broken_firmware.py'}"


def conformance(tmp_path, firmware, *extra):
    out = tmp_path / "conf"
    p = subprocess.run([*HARNESS, "--firmware", firmware, "--out", str(out), "--skip-realtime", *extra],
                       capture_output=True, text=True, timeout=900)
    report = json.loads((out / "conformance.json").read_text())
    return p, {c: r["result"] for c, r in report["clauses"].items()}


@pytest.mark.parametrize("firmware", [REFERENCE, DOCS_ONLY], ids=["reference", "docs_only"])
def test_the_reference_and_a_firmware_from_the_docs_alone_conform(tmp_path, firmware):
    p, res = conformance(tmp_path, firmware)
    assert p.returncode == 0, p.stderr
    assert all(v == "pass" for c, v in res.items() if c not in ("late_start", "deadline")), res
    assert "PASS" in p.stderr and "sign_quadrature" in p.stderr


@pytest.mark.parametrize("brk, clause", [("fyc_sign", "sign_quadrature"),
                                         pytest.param("no_echo", "echo", marks=pytest.mark.slow),
                                         ("resend_new", "resend"), ("no_crc_check", "e2e_crc")])
def test_a_broken_controller_fails_the_clause_it_breaks(tmp_path, brk, clause):
    p, res = conformance(tmp_path, f"{BROKEN} {brk} --quiet", "--set", "run.silence_timeout_s=2")
    assert p.returncode == 5, p.stderr
    assert res[clause] == "FAIL", res
    report = json.loads((tmp_path / "conf" / "conformance.json").read_text())
    assert report["first_failure"] == clause and f"FAIL at {clause}" in p.stderr.splitlines()[-1]


def test_a_wrong_forcer_crc_is_one_failure_and_the_rest_not_reached_in_the_report_and_the_junit(tmp_path):
    junit = tmp_path / "conformance.xml"
    p, res = conformance(tmp_path, f"{BROKEN} bad_crc --quiet", "--set", "run.startup_timeout_s=3",
                         "--junit", str(junit))
    assert p.returncode == 5, p.stderr
    assert [c for c, v in res.items() if v == "FAIL"] == ["e2e_protect"], res
    assert res["frames"] == "pass"
    assert all(v == "not reached" for c, v in res.items() if c not in ("frames", "e2e_protect", "late_start",
                                                                       "deadline")), res
    assert res["late_start"] == res["deadline"] == "not run"   # --skip-realtime
    report = json.loads((tmp_path / "conf" / "conformance.json").read_text())
    assert report["verdict"] == "FAIL" and report["first_failure"] == "e2e_protect"
    assert report["clauses"]["echo"]["detail"] == "needs e2e_protect, which failed"
    assert "before this probe" in report["clauses"]["e2e_crc"]["detail"]   # never "the spoiled frame was answered"
    assert "FAIL at e2e_protect (section 2)" in p.stderr.splitlines()[-1]
    suite = ET.parse(junit).getroot().find("testsuite")
    cases = suite.findall("testcase")
    assert [c.get("name") for c in cases] == list(res) and suite.get("tests") == str(len(res))
    assert [c.get("name") for c in cases if c.find("failure") is not None] == ["e2e_protect"]
    assert suite.get("failures") == "1" and suite.get("skipped") == str(len(res) - 2)
    assert all(c.find("skipped").get("message").startswith(("not reached", "not run")) for c in cases
               if c.get("name") not in ("frames", "e2e_protect"))
    props = {q.get("name"): q.get("value") for q in suite.find("properties")}
    assert props["verdict"] == "FAIL" and props["package"] == "hrg-hil" and "load_avg" in props


def test_a_runaway_angle_and_a_saturated_forcer_are_named(tmp_path):
    """f_qs with the wrong sign: every probe's immediate answer looks right, the loop runs theta away."""
    p, res = conformance(tmp_path, f"{BROKEN} fqs_sign --quiet")
    assert p.returncode == 5, p.stderr
    assert [c for c, v in res.items() if v == "FAIL"] == ["stability"], res
    last = p.stderr.splitlines()[-1]
    assert "FAIL at stability" in last and "theta ran away" in last and "the forcer saturated in" in last


@pytest.mark.realtime
def test_the_deadline_of_the_reference_under_two_busy_loops_passes_or_says_the_host_is_too_slow(tmp_path):
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        out = tmp_path / "rt"
        p = subprocess.run([*HARNESS, "--firmware", REFERENCE, "--out", str(out), "--realtime-only"],
                           capture_output=True, text=True, timeout=600)
    finally:
        for b in busy:
            b.kill()
            b.wait()
    report = json.loads((out / "conformance.json").read_text())
    deadline = report["clauses"]["deadline"]["result"]
    assert (p.returncode, report["verdict"], deadline) in ((0, "PASS", "pass"),
                                                           (6, "HOST TOO SLOW", "host too slow")), p.stderr
    assert report["failed"] == [] and "FAIL" not in p.stderr
    assert len(report["host"]["load_avg_before_realtime"]) == 3 and len(report["provenance"]["load_avg"]) == 3
    if deadline == "host too slow":
        assert "the reference controller on this host" in report["clauses"]["deadline"]["detail"]
        assert p.stderr.splitlines()[-1].startswith("hrg-run conformance: HOST TOO SLOW")


def test_without_a_firmware_the_bus_channel_is_required(tmp_path):
    p = subprocess.run([*HARNESS, "--out", str(tmp_path / "c")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "-c CHANNEL" in p.stderr


def test_the_firmware_from_the_docs_alone_locks(hrg_rig):
    """examples/firmware_py with its own start-up boost (x30 K_E, K_Q and 1/30 tau for 4 s, ramped back to
    Table 1 over 3 s): locked within the tolerances over the last 2 s of a 10 s run."""
    import subprocess as sp
    rig = hrg_rig({"run.duration_s": 10.0})
    fw = sp.Popen([*DOCS_ONLY.split(), "--boost-gain", "30", "--boost-tau", "30", "--boost-s", "4",
                   "--boost-ramp-s", "3", *rig.cli_args()], stderr=sp.PIPE, text=True)
    res = rig.wait(timeout=600)
    _, err = fw.communicate(timeout=60)
    assert fw.returncode == 0, err        # it stopped on DONE
    assert res.error is None and res.frames["e2e"]["HRG_FORCER"]["error"] == 0
    assert res.locked(E_cmd=0.1, Q_cmd=0.01, theta_cmd_deg=0.0, window_s=2.0), res.lock_reason


def test_the_firmware_from_the_docs_alone_checks_the_documented_vectors():
    p = subprocess.run([*DOCS_ONLY.split(), "--self-test"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "FAIL" not in p.stdout
    for name in ("HRG_PICKOFF", "HRG_FORCER", "HRG_STATUS", "HRG_CTRL_TELEMETRY"):
        assert re.search(rf"^E2E vector {name} +counter +\d+: ok$", p.stdout, re.M), name
    for check in ("the worked cycle: the pickoff frame of step 1 answered with the forcer frame of step 6",
                  "a re-sent pickoff (Counter = L", "an old pickoff replayed (Counter < L) is not used",
                  "a status frame of another run is not used"):
        assert re.search(rf"^{re.escape(check)}.*: ok$", p.stdout, re.M), check


@pytest.mark.parametrize("extra, message", [
    (["--firmware", REFERENCE, "--junit", "/proc/no/such.xml"], "--junit /proc/no/such.xml"),
    (["-c", "bench1", "--realtime-only"], "--realtime-only needs --firmware"),
    (["--firmware", REFERENCE, "--max-late-fraction", "1.5"], "--max-late-fraction must be in [0, 1)"),
])
def test_bad_conformance_options_are_one_line_before_any_run(tmp_path, extra, message):
    p = subprocess.run([*HARNESS, "--out", str(tmp_path / "c"), *extra], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and message in p.stderr, p.stderr
    assert not (tmp_path / "c").exists()
