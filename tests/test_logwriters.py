"""The bus logs (hrg_node.logwriters).  The emulator's log in every python-can writer format the rig writes: frames
marked Tx (sent by the electronics: pickoff, status) and Rx (received: forcer, telemetry) as they happened, where
the format stores a direction, and time stamps that never go backwards.

No value reaches a log writer that it cannot write (issue 20): whatever python-can Message a bus yields,
the node's logging path (hrg_wire.port's, hrg_node.logwriters.GuardedWriter) writes a log python-can reads
back, and the node's own frames carry the bus's channel (issue 19: a ``.log`` on localbus named them
``vcan0``).

The bus of those tests is a stand-in that yields given frames (python-can's ``BusABC`` with ``_recv_internal``), so
that frames no real bus of this host makes (NaN and inf time stamps, foreign channels) can be handed to the
port as a bus would hand them."""

from __future__ import annotations

import math
import subprocess
import sys

import can
import pytest

from hrg_node.logwriters import open_writer
from hrg_wire.contract import Contract
from hrg_node.runtime import flush_before_stop
from hrg_wire.port import Port

FORMATS = (".blf", ".asc", ".log", ".csv", ".trc", ".db")
BAD_STAMPS = (math.nan, math.inf, -math.inf, -5.0, 1e300)


class GivenFrames(can.BusABC):
    """A bus that yields ``frames``, then nothing; sends go nowhere."""

    def __init__(self, frames):
        super().__init__(channel="given")
        self.frames = list(frames)

    def _recv_internal(self, timeout):
        return (self.frames.pop(0) if self.frames else None), False

    def send(self, msg, timeout=None):
        pass


def _forcer_frame(contract: Contract, stamp: float, channel=None) -> can.Message:
    msg = contract.forcer.encode({"CounterEcho": 0, "Fxc": 0.0, "Fxs": 0.0, "Fyc": 0.0, "Fys": 0.0,
                                  "NcoFreqOffset": 0.0})
    msg.timestamp, msg.channel = stamp, channel
    return msg


@pytest.mark.parametrize("suffix", FORMATS)
def test_received_frames_with_bad_time_stamps_are_logged(tmp_path, suffix):
    contract = Contract.load()
    path = tmp_path / f"bus{suffix}"
    logger = open_writer(str(path), "given")
    frames = [_forcer_frame(contract, t) for t in BAD_STAMPS]
    port = Port(GivenFrames(frames), contract, (contract.pickoff,), (contract.forcer,), logger)
    flush_before_stop(logger, port)  # as the nodes do (hrg_node.runtime)
    port.send(contract.pickoff.encode({"Counter": 0, "Cx": 0.1, "Sx": 0.0, "Cy": 0.0, "Sy": 0.0}))
    got = [port.recv(0.01) for _ in BAD_STAMPS]
    assert all(g is not None for g in got)
    assert math.isnan(got[0][1].timestamp)  # the node's frame keeps the bus's stamp; the log gets a copy
    logger.stop()
    assert logger.unwritable == 0, logger.first_error
    with can.LogReader(str(path)) as reader:
        logged = list(reader)
    assert len(logged) == 1 + len(BAD_STAMPS)
    stamps = [m.timestamp for m in logged]
    assert all(math.isfinite(t) for t in stamps), stamps
    assert stamps == sorted(stamps)


@pytest.mark.parametrize("suffix", (".blf", ".asc", ".trc"))
def test_a_frame_the_format_cannot_hold_is_counted_not_fatal(tmp_path, suffix):
    """A channel numbered 70000 (python-can numbers a channel by its name's last digits) is beyond the BLF
    format's 16 bits; the frame is left out and counted, the rest of the log is written."""
    contract = Contract.load()
    path = tmp_path / f"bus{suffix}"
    logger = open_writer(str(path), "given")
    t = 1.8e9
    for i, channel in enumerate(("given", "bench70000", "given")):
        logger.on_message_received(_forcer_frame(contract, t + i, channel))
    logger.stop()
    with can.LogReader(str(path)) as reader:
        logged = list(reader)
    assert len(logged) + logger.unwritable == 3
    assert logger.unwritable == (1 if suffix == ".blf" else 0), logger.first_error


def test_own_frames_carry_the_bus_channel_in_a_dot_log(tmp_path):
    """hrg-run loop on a localbus channel of the user's: every line of the .log, Tx and Rx, names it."""
    channel = f"logchan{abs(hash(tmp_path)) % 1000}x"
    p = subprocess.run([sys.executable, "-m", "hrg_rig.harness", "loop", "--out", str(tmp_path), "-c", channel,
                        "--log", "bus.log", "--set", "run.duration_s=0.2", "--set", "run.require_lock=false"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    lines = (tmp_path / "bus.log").read_text().splitlines()
    assert len(lines) > 800
    tx = [ln for ln in lines if ln.endswith(" T")]
    assert tx and len(tx) < len(lines)
    named = {ln.split()[1] for ln in lines}
    assert named == {channel}, named


@pytest.mark.parametrize("suffix", FORMATS)
def test_any_message_a_bus_may_yield(tmp_path, suffix):
    """Property: whatever python-can Message reaches the node's logging path (hrg_wire.port.loggable, then the
    GuardedWriter), logging and stopping never raise, and the log reads back: every frame in it or counted."""
    from hypothesis import HealthCheck, given, settings, strategies as st

    from hrg_wire.port import loggable

    message = st.builds(
        lambda t, ch, ext, ident, fd, data, rx, kind: can.Message(
            timestamp=t, channel=ch, is_extended_id=ext, arbitration_id=ident if ext else ident & 0x7FF,
            is_fd=fd, bitrate_switch=fd, data=data if fd else data[:8], is_rx=rx, is_error_frame=kind == "error",
            is_remote_frame=kind == "remote" and not fd, check=False),
        st.floats(allow_nan=True, allow_infinity=True) | st.floats(1.7e9, 1.9e9),
        st.none() | st.text(max_size=12) | st.integers(0, 1 << 20),
        st.booleans(), st.integers(0, (1 << 29) - 1), st.booleans(), st.binary(max_size=64), st.booleans(),
        st.sampled_from(["data", "data", "error", "remote"]))

    @settings(max_examples=10, deadline=None, suppress_health_check=list(HealthCheck))
    @given(st.lists(message, min_size=1, max_size=20))
    def check(frames):
        path = tmp_path / f"bus{suffix}"
        path.unlink(missing_ok=True)
        logger = open_writer(str(path), "given")
        for msg in sorted((loggable(m) for m in frames), key=lambda m: m.timestamp):
            logger.on_message_received(msg)
        logger.stop()
        with can.LogReader(str(path)) as reader:
            logged = list(reader)
        assert len(logged) + logger.unwritable == len(frames), logger.first_error

    check()


HARNESS = [sys.executable, "-m", "hrg_rig.harness"]


TX_IDS, RX_IDS = {0x100, 0x200}, {0x110, 0x300}   # dbc/hrg.dbc: electronics' frames, the firmware's


WITH_DIRECTION = (".blf", ".asc", ".log", ".trc")   # python-can's .csv and .db (SQLite) store no direction


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log", ".csv", ".trc", ".db"])
def test_log_marks_direction_and_is_monotonic(tmp_path, suffix):
    p = subprocess.run([*HARNESS, "loop", "--out", str(tmp_path), "--log", f"bus{suffix}", "--set",
                        "run.duration_s=0.5", "--set", "run.require_lock=false"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    with can.LogReader(str(tmp_path / f"bus{suffix}")) as reader:
        frames = list(reader)
    ids = [m.arbitration_id for m in frames]
    assert ids.count(0x100) >= 1000 and ids.count(0x110) >= 1000   # 0.5 s at 2 kHz: every cycle's frames
    stamps = [m.timestamp for m in frames]
    back = [(i, b - a) for i, (a, b) in enumerate(zip(stamps, stamps[1:])) if b < a]
    assert not back, f"{len(back)} steps back in {len(frames)} frames, first {back[:3]}"
    if suffix in WITH_DIRECTION:
        wrong = [(hex(m.arbitration_id), m.is_rx) for m in frames
                 if (m.arbitration_id in TX_IDS and m.is_rx) or (m.arbitration_id in RX_IDS and not m.is_rx)]
        assert not wrong, f"{len(wrong)} of {len(frames)} frames marked the wrong way, e.g. {wrong[:3]}"


@pytest.mark.parametrize("suffix", FORMATS)
def test_a_frame_stamped_minus_zero_is_logged(tmp_path, suffix):
    """Hypothesis's find: a frame stamped -0.0 after frames at 0.0; python-can's ASC writer printed
    "-0.000000", which its reader skipped (7 frames read back of 8).  hrg_wire.port.loggable stamps it 0.0."""
    from hrg_wire.port import loggable
    path = tmp_path / f"bus{suffix}"
    logger = open_writer(str(path), "given")
    frames = [can.Message(timestamp=0.0, arbitration_id=i, is_extended_id=False, data=b"") for i in range(7)]
    frames.append(can.Message(timestamp=-0.0, arbitration_id=7, is_extended_id=False, data=b""))
    for msg in frames:
        logger.on_message_received(loggable(msg))
    logger.stop()
    with can.LogReader(str(path)) as reader:
        logged = list(reader)
    assert len(logged) + logger.unwritable == len(frames) and logger.unwritable == 0, logger.first_error
