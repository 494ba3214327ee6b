"""``hrg-run conformance`` (emulator/conformance.py): the reference controller passes every clause it is
given; a deliberately broken one (tests/data/broken_firmware.py) fails the clause it breaks."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HARNESS = [sys.executable, "-m", "hrg_emulator.harness", "conformance"]
REFERENCE = f"{sys.executable} -m hrg_controller.cli --quiet"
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


@pytest.mark.parametrize("brk, clause", [("fyc_sign", "sign_quadrature"), ("no_echo", "echo"),
                                         ("resend_new", "resend"), ("no_crc_check", "e2e_crc")])
def test_a_broken_controller_fails_the_clause_it_breaks(tmp_path, brk, clause):
    p, res = conformance(tmp_path, f"{BROKEN} {brk} --quiet", "--set", "run.silence_timeout_s=2")
    assert p.returncode == 5, p.stderr
    assert res[clause] == "FAIL", res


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
