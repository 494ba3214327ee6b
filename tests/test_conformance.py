"""``hrg-run conformance`` (emulator/conformance.py): the reference controller passes every clause it is
given; a deliberately broken one (tests/data/broken_firmware.py) fails the clause it breaks."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HARNESS = [sys.executable, "-m", "hrg_emulator.harness", "conformance"]
REFERENCE = f"{sys.executable} -m hrg_controller.cli --quiet"
BROKEN = f"{sys.executable} {ROOT / 'tests' / 'data' / 'broken_firmware.py'}"


def conformance(tmp_path, firmware, *extra):
    out = tmp_path / "conf"
    p = subprocess.run([*HARNESS, "--firmware", firmware, "--out", str(out), "--skip-realtime", *extra],
                       capture_output=True, text=True, timeout=900)
    report = json.loads((out / "conformance.json").read_text())
    return p, {c: r["result"] for c, r in report["clauses"].items()}


def test_the_reference_controller_conforms(tmp_path):
    p, res = conformance(tmp_path, REFERENCE)
    assert p.returncode == 0, p.stderr
    assert all(v == "pass" for c, v in res.items() if c not in ("late_start", "deadline")), res
    assert "PASS" in p.stderr and "sign_quadrature" in p.stderr


@pytest.mark.parametrize("brk, clause", [("fyc_sign", "sign_quadrature"), ("no_echo", "echo"),
                                         ("resend_new", "resend"), ("no_crc_check", "e2e_crc")])
def test_a_broken_controller_fails_the_clause_it_breaks(tmp_path, brk, clause):
    p, res = conformance(tmp_path, f"{BROKEN} {brk} --quiet", "--set", "run.silence_timeout_s=2")
    assert p.returncode == 5, p.stderr
    assert res[clause] == "FAIL", res


def test_without_a_firmware_the_bus_port_is_required(tmp_path):
    p = subprocess.run([*HARNESS, "--out", str(tmp_path / "c")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "port" in p.stderr
