"""The C firmware (examples/firmware_c) against the emulator on a REAL SocketCAN vcan0: built with the
system ``cc`` from the DBC (cantools generate_c_source at build time), raw CAN_RAW sockets, lock-step.

Where the vcan0 comes from: as in ``tests/test_vcan.py`` (``scripts/vcan_vm.py``): the host's own if its
kernel has vcan, else a small Linux VM under qemu (TCG) that mounts the host's ``/`` read-only over 9p;
the working directory (a tmp dir holding the firmware binary and the results) is writable.  Nothing is
mocked.  No compiler or make: the module is skipped with the reason; no vcan0 and no VM: the bus tests
are skipped with the reason.

One boot for the whole file.  The guest script starts the firmware first (its socket bound before the
emulator's first pickoff frame), then ``hrg-emulator -i socketcan -c vcan0`` for SIM_S simulated
seconds.  With Table-1 gains a cold start takes ~72 s of simulated time to lock, far too long for the
guest, so the firmware runs the amplitude, quadrature and theta-hold loops at STARTUP_GAIN x Table 1 for
STARTUP_S and hands over bumplessly to Table 1 (the PLL at Table 1 throughout); it then locks by ~6.2 s
(E within 0.5 %, Q within 5e-4, |Li| < 1e-4).  The same schedule run by the reference controller
(``controller.startup_gain``/``controller.startup_s``) over the host's default bus is the reference: the
C firmware is written operation for operation like controller/loops.py, so the plant ends in the same
state to the last digit (lock-step is deterministic; numpy pinned as in test_vcan.py).  Every python
process of the test imports this checkout (``checkout_path``), wherever the package was installed from.

Time budget, measured on the 2-core shared host, guest kernel and initramfs cached, two runs (load
average ~3 / lower): the whole file 1 min 39 s / 58 s (5 tests): build ~5 s; host reference run (hrg-run
loop, 8 s simulated) ~10 s; boot 4-6 s; guest script 80 s / 46 s: firmware up <1 s, then the emulator
79 s / 45 s, of which 24 s / 12 s its python start-up and 54 s / 33 s the 16000 lock-step cycles of
SIM_S = 8 s (~300-490 cycles/s; a first trial of 2000 cycles: 8.9 s).
Lock needs ~6.2 s simulated at this schedule, so SIM_S cannot be much shorter; each extra simulated second
costs ~7 s.  ``hrg-run conformance --firmware`` is not run here: its lock-step run alone is 34 s simulated
(68000 cycles, ~4 min in the guest) and its real-time run cannot keep 2 kHz under emulation.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from vcan_support import Guest, numeric_pins, vcan_vm, vcan_vm_or_skip

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "hrg.dbc"
FIRMWARE_DIR = ROOT / "examples" / "firmware_c"
DOCS = ROOT / "docs" / "firmware.md"

CYCLE_HZ = 2000
SIM_S = 8.0            # simulated seconds of the guest run (16000 lock-step cycles)
STARTUP_GAIN = 30.0    # x K_E, K_Q (and the theta-hold) ...
STARTUP_S = 6.0        # ... for the first 6 s, then Table 1
RESEND_MS = 5000       # the slow guest: no lock-step re-sends (test_vcan.py)
TRACE_HZ = 10
GUEST_TIMEOUT_S = 600





def checkout_path(work: Path) -> dict[str, str]:
    """PYTHONPATH that makes the python processes of this test import THIS checkout's packages (symlinks per
    pyproject's package-dir in ``work``, which the guest shares), whatever checkout the package was last
    installed from in editable mode (an editable install from a tmp dir is invisible in the guest, whose
    /tmp is its own)."""
    import tomllib
    dirs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    path = work / "pypath"
    path.mkdir(exist_ok=True)
    for pkg, sub in dirs.items():
        link = path / pkg
        if not link.exists():
            link.symlink_to(ROOT / sub, target_is_directory=True)
    return {"PYTHONPATH": str(path)}


def scenario_args() -> list[str]:
    return ["--set", f"run.duration_s={SIM_S}", "--set", f"run.cycle_hz={CYCLE_HZ}",
            "--set", f"run.resend_timeout_ms={RESEND_MS}", "--set", f"run.trace_hz={TRACE_HZ}"]


def firmware_args() -> list[str]:
    return ["--startup-gain", str(STARTUP_GAIN), "--startup-s", str(STARTUP_S), "--cycle-hz", str(CYCLE_HZ)]


# -- the build ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def firmware(tmp_path_factory) -> Path:
    """examples/firmware_c built into a tmp dir with the system cc (-std=c99 -Wall -Wextra -Werror -O2)."""
    missing = [t for t in ("cc", "make") if shutil.which(t) is None]
    if missing:
        pytest.skip(f"cannot build the C firmware: no {' and no '.join(missing)} on PATH")
    build = tmp_path_factory.mktemp("firmware_c")
    p = subprocess.run(["make", "-C", str(FIRMWARE_DIR), f"BUILD={build}", f"PYTHON={sys.executable}"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    exe = build / "hrg_firmware"
    assert exe.is_file() and os.access(exe, os.X_OK)
    # the generated code is in the build folder, not in the tree
    assert not list(FIRMWARE_DIR.glob("hrg.[ch]")) and not (FIRMWARE_DIR / "hrg_dbc_attrs.h").exists()
    return exe


# -- offline: the worked cycle of docs/firmware.md ---------------------------------------------------------
def _worked_cycle() -> tuple[bytes, list[float], bytes]:
    """The pickoff frame and its (Cx, Sx, Cy, Sy) of step 1, the forcer frame of step 6 of "One cycle worked
    through" (docs/firmware.md, section 3)."""
    text = DOCS.read_text()
    sec = text[text.index("### One cycle worked through"):]
    step1 = re.search(r"1\. Pickoff frame `([0-9a-f]+)`:(.*?)\n2\.", sec, re.S)
    vals = [float(re.search(rf"`{n}` = ([−-]?[0-9]+\.[0-9]+)", step1.group(2)).group(1).replace("−", "-"))
            for n in ("Cx", "Sx", "Cy", "Sy")]
    frame = bytes.fromhex(re.search(r"6\. Forcer frame \(E2E counter 0\): `([0-9a-f]+)`", sec).group(1))
    return bytes.fromhex(step1.group(1)), vals, frame


def _cycle0(exe: Path, *args: str) -> bytes:
    p = subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=30)
    assert p.returncode == 0, p.stderr
    return bytes.fromhex(p.stdout.split()[0])


def test_worked_cycle_gives_the_docs_forcer_frame(firmware):
    """docs/firmware.md, "One cycle worked through": the pickoff frame of step 1, E2E-checked, unpacked with
    the generated code and run through the control law as the first frame of a run, gives the forcer frame
    of step 6 byte for byte; so do its signal values."""
    pick, vals, want = _worked_cycle()
    assert _cycle0(firmware, "--cycle0-frame", pick.hex()) == want
    assert _cycle0(firmware, "--cycle0", *(repr(v) for v in vals)) == want
    # a corrupted pickoff frame is not taken
    bad = bytearray(pick)
    bad[5] ^= 1
    p = subprocess.run([str(firmware), "--cycle0-frame", bad.hex()], capture_output=True, text=True, timeout=30)
    assert p.returncode == 1 and "not taken" in p.stderr


def test_usage_errors_exit_2(firmware):
    """No interface, or one that is not there: exit 2 and one error line (no hang)."""
    p = subprocess.run([str(firmware)], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and p.stderr.startswith("usage:")
    p = subprocess.run([str(firmware), "nosuchcan9"], capture_output=True, text=True, timeout=30)
    assert p.returncode == 2 and p.stderr.strip() == "hrg_firmware: error: no CAN interface nosuchcan9: No such device"


# -- on vcan0 ----------------------------------------------------------------------------------------------
def guest_script(exe: str) -> str:
    q = shlex.quote
    fw = " ".join(q(a) for a in [exe, "vcan0", *firmware_args(), "--results", "fw.json"])
    emu = " ".join(q(a) for a in [sys.executable, "-m", "hrg_emulator.cli", "-i", "socketcan", "-c", "vcan0",
                                  *scenario_args(), "-q", "--results", "emu.json"])
    return f"""
set -u
stamp() {{ echo "$1 $(cut -d' ' -f1 /proc/uptime)" >> times.txt; }}
nraw() {{ cat /proc/net/can/rcvlist_* 2>/dev/null | grep -c ' raw$' || true; }}
listening() {{ i=0; while [ "$(nraw)" -le "$1" ]; do i=$((i+1)); [ $i -gt "${{2:-400}}" ] && return 1; sleep 0.05; done; }}
stamp start
# the firmware first: once its socket is bound the emulator's first pickoff frame is answered
n=$(nraw); {fw} > fw.out 2> fw.err & FW=$!
listening $n 200 || echo "hrg_firmware did not open vcan0" >> fw.err
stamp firmware_up
{emu} > emu.out 2> emu.err; echo $? > emu.rc
stamp emulator_done
wait $FW; echo $? > fw.rc
stamp end
"""






@pytest.fixture(scope="module")
def guest(firmware, tmp_path_factory) -> Guest:
    """One boot (or the host's vcan0): the C firmware and the emulator on vcan0; and the reference run."""
    vcan_vm_or_skip()
    work = tmp_path_factory.mktemp("firmware_c_vcan")
    exe = work / "hrg_firmware"          # the guest's /tmp is its own: the binary goes in the shared cwd
    shutil.copy2(firmware, exe)
    pins = {**numeric_pins(), **checkout_path(work)}
    # the reference: the reference controller with the same start-up schedule, over the host's default bus
    ref = work / "ref"
    p = subprocess.run([sys.executable, "-m", "hrg_emulator.harness", "loop", *scenario_args(),
                        "--set", f"controller.startup_gain={STARTUP_GAIN}", "--set", f"controller.startup_s={STARTUP_S}",
                        "--set", "run.require_lock=false", "--out", str(ref)],
                       cwd=work, capture_output=True, text=True, timeout=600, env={**os.environ, **pins})
    assert p.returncode == 0, p.stderr[-2000:]
    (work / "guest.sh").write_text(guest_script(str(exe)))
    try:
        result = vcan_vm.run("sh guest.sh", cwd=str(work), python=sys.executable, env=pins,
                             timeout=GUEST_TIMEOUT_S, stream=False)
    except vcan_vm.VmError as exc:
        if exc.code == vcan_vm.EXIT_TIMEOUT:
            pytest.fail(f"vcan0 guest run: {exc}")
        pytest.skip(f"no real vcan0 here: {exc}")
    assert result.returncode == 0, result.stderr[-2000:]
    return Guest(work, ref)


def test_c_firmware_locks_the_emulator_on_vcan0(guest):
    """Emulator results: no error, every cycle run, no E2E error on HRG_FORCER, and the plant locked at the
    end: E within 0.5 % of 0.1, Q within 5e-4 of 0.01, |Li| < 1e-4."""
    assert guest.rc("emu") == 0, guest.err("emu")
    emu = guest.json("emu.json")
    assert emu["error"] is None
    assert emu["bus"]["interface"] == "socketcan" and emu["bus"]["channel"] == "vcan0"
    assert emu["cycles"] == round(SIM_S * CYCLE_HZ)
    f = emu["frames"]
    assert f["e2e"]["HRG_FORCER"]["error"] == 0
    assert f["e2e"]["HRG_FORCER"]["ok"] == emu["cycles"]          # one new frame per cycle, in sequence
    assert f["e2e"]["HRG_CTRL_TELEMETRY"]["error"] == 0 and f["telemetry"] > 0
    for k in ("stale", "unknown_id", "wrong_format", "wrong_length", "foreign_own_id", "undecodable"):
        assert f[k] == 0, (k, f)
    fin = emu["final"]
    assert fin["E"] == pytest.approx(0.1, rel=5e-3)
    assert abs(fin["Q"] - 0.01) < 5e-4
    assert abs(fin["Li"]) < 1e-4
    assert abs(fin["theta_deg"]) < 0.1


def test_c_firmware_ends_on_done_with_clean_counts(guest):
    """The firmware stopped on the E2E-valid DONE (exit 0), answered every pickoff once, saw no E2E errors."""
    assert guest.rc("fw") == 0, guest.err("fw")
    fw = guest.json("fw.json")
    assert fw["end"] == "done" and fw["cycles"] == round(SIM_S * CYCLE_HZ)
    fr = fw["frames"]
    assert fr["pickoff_taken"] == fr["forcer_sent"] == fw["cycles"]
    assert fr["resent"] == fr["stale"] == fr["lost_cycles"] == fr["send_errors"] == fr["clamps"] == 0
    assert fr["e2e"]["HRG_PICKOFF"]["error"] == fr["e2e"]["HRG_STATUS"]["error"] == 0
    # the firmware's last sample is the plant's state at the start of the last cycle: locked too
    assert abs(fw["final"]["Q"] - 0.01) < 5e-4 and abs(fw["final"]["Li"]) < 1e-4


def test_c_firmware_equals_the_reference_controller(guest):
    """The same start-up schedule with the reference controller (Python, host, the default localbus): the plant ends
    in exactly the same state (every digit of E, Q, Li, theta, dphi), and the same frames flowed."""
    ref = json.loads((guest.ref / "emulator.json").read_text())
    emu = guest.json("emu.json")
    assert emu["cycles"] == ref["cycles"]
    assert emu["final"] == ref["final"]
    assert emu["frames"]["e2e"]["HRG_FORCER"] == ref["frames"]["e2e"]["HRG_FORCER"]
