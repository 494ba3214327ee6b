"""The SocketCAN path on a REAL vcan0 (issue #10): closed loop, frame format, candump / cantools decode,
malformed and foreign frames, canplayer, and the bench's socketcan round trip.

Where the vcan0 comes from (``scripts/vcan_vm.py``): the host's own if its kernel has vcan (a laptop),
else a small Linux VM under qemu (TCG, no KVM needed) that mounts the host's ``/`` read-only over 9p and
runs this checkout and this test's python (``sys.executable``) there.  Nothing is mocked.  If neither can
be had (no vcan, no qemu and no way to install it, no kernel package), every test here is skipped with
the reason (``-ra`` prints it).

One boot for the whole file: the module fixture runs one guest script doing every step in turn, each
step's output in its own files in a shared directory; the tests read them.  Software emulation is slow:
emulated code runs ~7x slower than on the host, python start-up far more (``import numpy`` 4-15 s, reads
over 9p), a bare socketcan round trip takes ~2-8 ms; so the guest runs are short (0.5 s simulated).

Time budget, measured on the 2-core reference machine while other jobs loaded it (load average 4-5),
guest kernel and initramfs cached: the whole file 3 min 39 s wall (10 tests) -- host reference loop ~3 s;
boot to the guest script ~4 s; guest script 183 s: 1. ``hrg-run loop`` with candump 93 s (five python
start-ups, 1000 lock-step cycles, the plot), 2. the two nodes with injections 61 s, 3. canplayer 3 s,
4. bench ping 23 s; the two vcan-vm tests (two more boots) ~25 s.  A
first run on a fresh machine adds ~1 min (apt-get install of qemu-system-x86, busybox-static, can-utils;
kernel package download and unpacking ~15 s).  Within the ~10 min CI budget on 2 cores.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import cantools
import pytest
from vcan_support import Guest, numeric_pins, vcan_vm, vcan_vm_or_skip

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "hrg.dbc"
SIM_S = 0.5          # simulated seconds per guest loop (1000 lock-step cycles at 2 kHz)
TRACE_HZ = 10        # low: fewer trace rows to write in the slow guest
# Lock-step re-sends a pickoff frame after run.resend_timeout_ms (20 ms by default) without an answer; under
# emulation an answer can take longer than that, and re-sends, which do not change the result, would make
# the frame counts differ from run to run.  A long timeout keeps them at zero.
RESEND_MS = 5000
GUEST_TIMEOUT_S = 900
# the module's first test boots the VM and runs the whole guest script (~190 s at load 4-5, above): slow, and a
# per-test timeout above the guest's own bound, so that GUEST_TIMEOUT_S speaks first
pytestmark = [pytest.mark.slow, pytest.mark.timeout(GUEST_TIMEOUT_S + 300)]
FD_LENGTHS = (8, 12, 16, 20, 24, 32, 48, 64)



# -- what the DBC says (never hard-coded: the contract changes) ------------------------------------------
def _db():
    return cantools.database.load_file(str(DBC))


def _contract():
    from hrg_wire.contract import Contract
    return Contract.load(DBC)


def injections() -> list[tuple[str, str]]:
    """(what, cansend frame) for the malformed and foreign frames injected during a run, from the DBC:
    an unknown id (CAN FD), the forcer id with a wrong FD length, a classic frame on the forcer's FD id
    (with a length the DBC does not give it), an unknown id as a classic frame.  None of them has an id
    the emulator sends, so the emulator receives all four."""
    db, c = _db(), _contract()
    ids = {m.frame_id for m in db.messages}
    unknown = next(i for i in range(0x700, 0x800) if i not in ids and i + 1 not in ids)
    forcer = c.forcer.message
    wrong_fd = next(n for n in FD_LENGTHS if n != forcer.length)
    classic = 8 if forcer.length != 8 else 7
    return [("unknown id, CAN FD", f"{unknown:03X}##1{'A5' * 12}"),
            ("forcer id, wrong length", f"{forcer.frame_id:03X}##1{'00' * wrong_fd}"),
            ("forcer id, classic frame", f"{forcer.frame_id:03X}#{'00' * classic}"),
            ("unknown id, classic frame", f"{unknown + 1:03X}#0102")]




# -- the guest script ------------------------------------------------------------------------------------
def scenario_args() -> list[str]:
    # a run of SIM_S from a cold start has not locked yet: hrg-run's lock criterion is not asked for; the cycle
    # as plain Python (the same frames, tests/test_compiled.py): the emulated guest CPU is not the host's, so
    # numba's cache misses and a first compile under TCG emulation takes many minutes
    return ["--set", f"run.duration_s={SIM_S}", "--set", f"run.trace_hz={TRACE_HZ}",
            "--set", f"run.resend_timeout_ms={RESEND_MS}", "--set", "run.require_lock=false",
            "--set", "run.compiled=off"]


def loop_args(out: str, iface: list[str]) -> list[str]:
    return ["loop", *iface, *scenario_args(), "--out", out]


def guest_script() -> str:
    """Every step, in order; each writes NAME.out / NAME.err / NAME.rc in the working directory (times.txt:
    the guest's uptime at each step).  Python start-ups are what costs under emulation, so step 2 starts
    the two nodes itself (two processes, not hrg-run's five) and the log is decoded on the host."""
    q = shlex.quote
    c = _contract()
    pick = f"{c.pickoff.frame_id:03X}"
    bus = "-i socketcan -c vcan0"
    hrg = f"python -m hrg_rig.harness {' '.join(q(a) for a in loop_args('loop', bus.split()))}"
    node = f"{bus} {' '.join(q(a) for a in scenario_args())} -q"
    inject = "\n".join(f"cansend vcan0 {frame} >> inject_cansend.err 2>&1; echo $? >> inject_cansend.rc"
                       for _, frame in injections())
    return f"""
set -u
stamp() {{ echo "$1 $(cut -d' ' -f1 /proc/uptime)" >> times.txt; }}
# raw CAN sockets registered on any receive list (a one-id filter goes to rx_sff, no filter to rx_all)
nraw() {{ cat /proc/net/can/rcvlist_* 2>/dev/null | grep -c ' raw$' || true; }}
# wait until more raw sockets listen than $1 (at most $2 x 50 ms): the program just started has bound its socket
listening() {{ i=0; while [ "$(nraw)" -le "$1" ]; do i=$((i+1)); [ $i -gt "${{2:-400}}" ] && return 1; sleep 0.05; done; }}

stamp loop
# 1. the closed loop over vcan0, logged by candump
n=$(nraw); candump -L -r 8388608 vcan0 > loop.log 2> candump.err & CD=$!
listening $n || echo "candump did not start" >> candump.err
{hrg} > loop.out 2> loop.err; echo $? > loop.rc
sleep 0.3; kill $CD; wait $CD 2>/dev/null

stamp inject
# 2. the same run, the two nodes started directly, with malformed and foreign frames injected while they run
mkdir -p inject
n=$(nraw); candump -L -r 8388608 vcan0 > inject.log 2>> candump.err & CD=$!
listening $n || echo "candump did not start" >> candump.err
# the controller first: once its socket is bound the emulator's first pickoff is answered (no start-up re-send)
n=$(nraw); python -m hrg_controller.__main__ {node} --results inject/controller.json > inject_ctl.out 2> inject_ctl.err & CTL=$!
listening $n 2400 || echo "hrg-controller did not open the bus" >> inject_ctl.err
python -m hrg_emulator.__main__ {node} --results inject/emulator.json > inject.out 2> inject.err & EMU=$!
timeout 300 candump -n 1 vcan0,{pick}:7FF > first_pickoff.out 2>&1
{inject}
wait $EMU; echo $? > inject.rc
wait $CTL; echo $? > inject_ctl.rc
sleep 0.3; kill $CD; wait $CD 2>/dev/null

stamp canplayer
# 3. canplayer: replay the logged pickoff frames; a listener must see them all, in order
grep ' vcan0 {pick}#' loop.log | head -n 50 > replay.log
n=$(nraw); timeout 120 candump -L -r 8388608 -n "$(wc -l < replay.log)" vcan0,{pick}:7FF > replayed.log 2> replayed.err & CD=$!
listening $n || echo "candump did not start" >> replayed.err
canplayer -I replay.log > canplayer.out 2> canplayer.err; echo $? > canplayer.rc
wait $CD; echo $? > replayed.rc

stamp bench
# 4. the bench's socketcan round trip
python {q(str(ROOT / 'scripts' / 'bench_transport.py'))} ping --interface socketcan --channel vcan0 --count 300 \\
  --give-up-s 60 > bench.out 2> bench.err; echo $? > bench.rc
stamp end
"""






@pytest.fixture(scope="module")
def guest(tmp_path_factory) -> Guest:
    """Boot once (or use the host's vcan0), run every step; skip the module if no vcan0 can be had."""
    vcan_vm_or_skip()
    work = tmp_path_factory.mktemp("vcan")
    pins = numeric_pins()
    # the reference: the same lock-step run on the host over the default bus (localbus)
    ref = work / "ref"
    p = subprocess.run([sys.executable, "-m", "hrg_rig.harness", *loop_args(str(ref), [])], cwd=work,
                       capture_output=True, text=True, timeout=300, env={**os.environ, **pins})
    assert p.returncode == 0, p.stderr[-2000:]
    (work / "guest.sh").write_text(guest_script())
    try:
        result = vcan_vm.run("sh guest.sh", cwd=str(work), python=sys.executable, env=pins,
                             timeout=GUEST_TIMEOUT_S, stream=False)
    except vcan_vm.VmError as exc:
        if exc.code == vcan_vm.EXIT_TIMEOUT:
            pytest.fail(f"vcan0 guest run: {exc}")
        pytest.skip(f"no real vcan0 here: {exc}")
    assert result.returncode == 0, result.stderr[-2000:]
    return Guest(work, ref, result)


# -- candump -L lines --------------------------------------------------------------------------------------
LINE = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})(##([0-9A-Fa-f])|#)([0-9A-Fa-f]*)\s*$")


def frames(text: str) -> list[dict]:
    """candump -L lines as dicts: t, id, fd, brs, data (bytes); every line must parse."""
    out = []
    for line in text.splitlines():
        m = LINE.match(line)
        assert m, f"not a candump -L data frame line: {line!r}"
        flags = int(m.group(5), 16) if m.group(5) else 0
        out.append({"t": float(m.group(1)), "id": int(m.group(3), 16), "fd": m.group(4).startswith("##"),
                    "brs": bool(flags & 1), "data": bytes.fromhex(m.group(6))})
    return out


# -- the tests ---------------------------------------------------------------------------------------------
def test_closed_loop_on_vcan0_equals_host_run(guest):
    """hrg-run loop -i socketcan -c vcan0: both nodes as processes on a real kernel CAN bus end in exactly
    the state of the same lock-step run on the host over the default localbus (to the last digit)."""
    assert guest.rc("loop") == 0, guest.err("loop")
    s, ref = guest.json("loop/summary.json"), json.loads((guest.ref / "summary.json").read_text())
    assert s["config"]["bus"]["interface"] == "socketcan" and s["config"]["bus"]["channel"] == "vcan0"
    assert s["cycles"] == ref["cycles"] == round(SIM_S * 2000)
    assert s["final"] == ref["final"]                       # exact: every digit of E, Q, Li, theta, dphi
    assert guest.json("loop/emulator.json")["final"] == s["final"]
    assert s["controller_final"] == ref["controller_final"]
    assert not s["errors"]


def test_every_frame_is_can_fd_brs_with_dbc_id_and_length(guest):
    """candump of the whole run: every frame CAN FD with bit-rate switch, its id in the DBC and its length
    the DBC's; and the log holds every frame both nodes sent (candump -r 8388608: none dropped)."""
    log = frames(guest.text("loop.log"))
    length = {m.frame_id: m.length for m in _db().messages}
    assert log
    for f in log:
        assert f["fd"] and f["brs"], f
        assert f["id"] in length, hex(f["id"])
        assert len(f["data"]) == length[f["id"]], (hex(f["id"]), len(f["data"]))
    s = guest.json("loop/summary.json")
    sent = s["frames"]["emulator"]["sent"] + s["frames"]["controller"]["sent"]
    assert len(log) == sent
    c = _contract()
    # the frames the nodes send in every run all appear
    assert {c.pickoff.frame_id, c.forcer.frame_id, c.status.frame_id} <= {f["id"] for f in log}


def test_candump_log_decodes_with_cantools(guest):
    """cantools decode of the candump -L log: one decoded line per frame, every one a DBC message, the
    pickoff counters 0, 1, 2 ... in order, and the last status frame says DONE at the last cycle."""
    p = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC)],
                       input=guest.text("loop.log"), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.splitlines()
    log = frames(guest.text("loop.log"))
    assert len(lines) == len(log)
    db, c = _db(), _contract()
    names = {m.name for m in db.messages}
    decoded = []
    for line in lines:
        m = re.search(r"::\s*(\w+)\((.*)\)\s*$", line)
        assert m and m.group(1) in names, line
        decoded.append((m.group(1), dict(kv.split(": ", 1) for kv in m.group(2).split(", "))))
    counters = [int(v["Counter"]) for n, v in decoded if n == c.pickoff.name]
    cycles = guest.json("loop/summary.json")["cycles"]
    assert counters == [k % c.pickoff.modulo("Counter") for k in range(cycles)]  # no re-sends (RESEND_MS)
    status = [v for n, v in decoded if n == c.status.name]
    assert status[-1]["Mode"] == "DONE" and int(status[-1]["Cycle"]) == cycles


def test_malformed_and_foreign_frames_are_counted_and_ignored(guest):
    """cansend of an unknown id, a wrong length, a classic frame on the FD forcer id, ... while the loop
    runs: the run ends normally, its final state is that of the clean run, and the emulator counted them.

    Each is counted by its kind (docs/firmware.md, section 6): the two unknown ids as ``unknown_id``, the
    forcer id with a wrong FD length as ``wrong_length``, the classic frame on the forcer's FD id as
    ``wrong_format``."""
    inj = injections()
    assert guest.text("inject_cansend.rc").split() == ["0"] * len(inj), guest.err("inject_cansend")
    assert guest.rc("inject") == 0, guest.err("inject")
    assert guest.rc("inject_ctl") == 0, guest.err("inject_ctl")
    clean, hit = json.loads((guest.ref / "emulator.json").read_text()), guest.json("inject/emulator.json")
    assert hit["final"] == clean["final"] == guest.json("loop/emulator.json")["final"]
    assert hit["cycles"] == clean["cycles"]
    # the injected frames went onto vcan0 while the emulator was running (between its first and last pickoff)
    log, c = frames(guest.text("inject.log")), _contract()
    picks = [i for i, f in enumerate(log) if f["id"] == c.pickoff.frame_id]
    wanted = [frames(f"(0.0) vcan0 {fr}")[0] for _, fr in inj]
    at = [next(i for i, f in enumerate(log) if (f["id"], f["fd"], f["data"]) == (w["id"], w["fd"], w["data"]))
          for w in wanted]
    assert all(picks[0] < i < picks[-1] for i in at), (at, picks[0], picks[-1])
    from hrg_wire.port import RX_KINDS
    want = {**dict.fromkeys(RX_KINDS, 0), "unknown_id": 2, "wrong_length": 1, "wrong_format": 1}
    assert {k: hit["frames"][k] for k in RX_KINDS} == want
    assert {k: clean["frames"][k] for k in RX_KINDS} == dict.fromkeys(RX_KINDS, 0)
    # every re-sent pickoff goes with a status frame before it (docs/firmware.md): a re-send is two frames, and
    # how many the start-up needs depends on when the controller joins in the guest, not on the injection
    def own(r):
        return r["frames"]["sent"] - 2 * (r["frames"]["resent"] + r["frames"]["resent_startup"])
    assert own(hit) == own(clean)


def test_canplayer_replay_is_heard_in_order(guest):
    """canplayer of a recorded candump log (50 pickoff frames of the run) onto vcan0: a listener receives
    each frame, FD with BRS, same id and payload, in the recorded order."""
    assert guest.rc("canplayer") == 0, guest.err("canplayer")
    assert guest.rc("replayed") == 0, guest.err("replayed")
    sent, heard = frames(guest.text("replay.log")), frames(guest.text("replayed.log"))
    assert len(sent) == 50
    assert [(f["id"], f["fd"], f["brs"], f["data"]) for f in heard] == \
           [(f["id"], f["fd"], f["brs"], f["data"]) for f in sent]


def test_bench_socketcan_round_trip(guest):
    """scripts/bench_transport.py ping on socketcan vcan0 prints one JSON line with a round-trip figure."""
    assert guest.rc("bench") == 0, guest.err("bench")
    lines = [ln for ln in guest.text("bench.out").splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    r = json.loads(lines[0])
    assert r["interface"] == "socketcan" and r["channel"] == "vcan0" and r["count"] == 300
    assert 0 < r["p10_us"] <= r["median_us"] <= r["p90_us"]


def test_bench_ping_gives_up_when_its_child_dies():
    """The ping side used to re-send for ever when its pong child died (socketcan: ``--port None``).  Now:
    one error line and exit 1, within seconds.  Runs anywhere: localbus, a child that cannot start."""
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_transport.py"), "ping", "--count", "10",
                        "--pong-bytes", "-1", "--give-up-s", "20"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 1
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("bench_transport: error: ") and "pong side exited" in err[0], err


def test_bench_ping_without_the_socketcan_channel_fails_at_once():
    """A socketcan channel that is not there: one error line, exit 2, no hang (host side, no vcan needed)."""
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_transport.py"), "ping", "--interface",
                        "socketcan", "--channel", "nosuchcan9", "--count", "1"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("bench_transport: error: cannot open bus (interface=socketcan, "
                                               "channel=nosuchcan9"), err


# -- scripts/vcan-vm itself ---------------------------------------------------------------------------------
def test_vcan_vm_run_passes_output_and_exit_code_through():
    """scripts/vcan-vm run: the command's stdout, stderr and exit code come back; cwd is the caller's;
    vcan0 is there, CAN FD (mtu 72)."""
    vcan_vm_or_skip()
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "vcan-vm"), "run", "--timeout", "120", "--",
                        "pwd; cat /sys/class/net/vcan0/mtu; echo to-stderr >&2; exit 7"],
                       cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert p.returncode == 7, p.stderr
    assert p.stdout.split() == [str(ROOT), "72"]
    assert p.stderr.strip() == "to-stderr"


def test_vcan_vm_timeout_kills_the_guest():
    """A command that outlives --timeout: one error line, exit 124, and scripts/vcan-vm returns promptly."""
    vcan_vm_or_skip()
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "vcan-vm"), "run", "--timeout", "15", "--",
                        "sleep 300"], capture_output=True, text=True, timeout=60)
    assert p.returncode == vcan_vm.EXIT_TIMEOUT
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("vcan-vm: error: timeout"), err
