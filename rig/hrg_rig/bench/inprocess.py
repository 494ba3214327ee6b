"""Both cores in one process, no OS process boundary: direct calls (:mod:`hrg_rig.inprocess`, the in-process
fast path), both bus nodes in one thread over an in-memory bus (the nodes' CPU time without transport), and
two nodes in two threads over python-can's virtual bus."""

from __future__ import annotations

import os
import threading
import time

from .goals import CONTROLLER_CONFIGS, GOALS, H
from .record import emit, med


# -- direct calls (the in-process fast path) -------------------------------------------------------------
def _direct(flat: dict, quantise: bool) -> tuple[float, int]:
    """Wall seconds and cycles of a direct closed loop (hrg_rig.inprocess: sense, controller step, advance),
    optionally with pickoff and commands quantised as the wire carries them; traced at cycle 0 only."""
    from hrg_rig import inprocess
    t0 = time.perf_counter()
    r = inprocess.run(flat, every=2**62, quantise=quantise)
    return time.perf_counter() - t0, r.cycles


def bench_direct(a) -> None:
    cases = [(name, model, quantise) for name in ("pi", "paper_observers_compensation") for model in ("averaged",)
             for quantise in (False, True)] + [("pi", "carrier", False)]
    for name, model, quantise in cases:
        extra = CONTROLLER_CONFIGS[name][0]
        goal = GOALS["inprocess_realtime" if model == "averaged" else "carrier_realtime"]
        walls = []
        for _ in range(a.repeat_loop):
            w, n = _direct({"run.duration_s": a.direct_s, "plant.model": model, **extra}, quantise)
            walls.append(w)
        t = med(walls) / n
        rt = H / t
        emit("direct_calls", config=name, model=model, wire_quantisation=quantise, per_cycle_us=t * 1e6,
             realtime_factor=rt, goal=goal, meets_goal=rt >= goal, sim_s=a.direct_s, repeats=a.repeat_loop)


# -- in-process over the virtual bus ---------------------------------------------------------------------
def _inprocess(flat: dict) -> tuple[float, int]:
    import can

    from hrg_controller.config import controller_params, resolve_controller
    from hrg_controller.node import ControllerNode
    from hrg_emulator.config import build_gyro, resolve_emulator
    from hrg_emulator.node import EmulatorNode
    from hrg_wire.contract import Contract
    channel = f"hrg-bench-{os.getpid()}-{time.monotonic_ns()}"
    ce, cc = resolve_emulator(flat), resolve_controller(flat)
    eb, cb = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    try:
        ctl = ControllerNode(cb, Contract.load(), controller_params(cc), cc)
        gyro, state = build_gyro(ce)
        emu = EmulatorNode(eb, Contract.load(), gyro, state, ce)
        th = threading.Thread(target=ctl.run, daemon=True)
        th.start()
        res = emu.run()
        th.join(30)
    finally:
        eb.shutdown()
        cb.shutdown()
    return res["wall_s"], res["cycles"]


def bench_inprocess(a) -> None:
    walls = []
    for _ in range(a.repeat_loop):
        w, n = _inprocess({"run.duration_s": a.inprocess_s})
        walls.append(w)
    t = med(walls) / n
    emit("inprocess_virtual", config="pi", per_cycle_us=t * 1e6, realtime_factor=H / t, sim_s=a.inprocess_s,
         repeats=a.repeat_loop, note="two threads under the GIL, python-can virtual bus")


# -- both nodes, one thread, no transport -----------------------------------------------------------------
def _nodes_no_transport(flat: dict) -> tuple[float, int]:
    """The two bus nodes (Port, codec, node bookkeeping, cores) in one thread over an in-memory bus that hands
    each frame straight to the peer node: the nodes' CPU time per cycle without any transport."""
    import collections

    import can

    from hrg_controller.config import controller_params, resolve_controller
    from hrg_controller.node import ControllerNode
    from hrg_emulator.config import build_gyro, resolve_emulator
    from hrg_emulator.node import EmulatorNode
    from hrg_wire.contract import Contract

    class MemoryBus(can.BusABC):
        def __init__(self):
            self.queue, self.peer, self.pump = collections.deque(), None, None
            super().__init__(channel="memory")

        def send(self, msg, timeout=None):
            self.peer.queue.append(can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                                               data=bytes(msg.data), is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
                                               is_extended_id=msg.is_extended_id))

        def _recv_internal(self, timeout):
            while not self.queue and self.pump is not None and self.pump():
                pass
            return (self.queue.popleft() if self.queue else None), True

        def shutdown(self):
            super().shutdown()

    ce, cc = resolve_emulator(flat), resolve_controller(flat)
    eb, cb = MemoryBus(), MemoryBus()
    eb.peer, cb.peer = cb, eb
    ctl = ControllerNode(cb, Contract.load(), controller_params(cc), cc)
    gyro, state = build_gyro(ce)
    emu = EmulatorNode(eb, Contract.load(), gyro, state, ce)

    def pump() -> bool:  # one iteration of ControllerNode.run's loop
        if not cb.queue:
            return False
        ctl.handle(*ctl.port.recv(0.0))
        return True

    eb.pump = pump
    try:
        res = emu.run()
    finally:
        eb.shutdown()
        cb.shutdown()
    return res["wall_s"], res["cycles"]


def bench_nodes(a) -> None:
    for name in ("pi", "paper_observers_compensation"):
        extra = CONTROLLER_CONFIGS[name][0]
        walls = []
        for _ in range(a.repeat_loop):
            w, n = _nodes_no_transport({"run.duration_s": a.inprocess_s, **extra})
            walls.append(w)
        t = med(walls) / n
        emit("nodes_no_transport", config=name, per_cycle_us=t * 1e6, realtime_factor=H / t, sim_s=a.inprocess_s,
             repeats=a.repeat_loop, what="EmulatorNode + ControllerNode in one thread, in-memory bus: the nodes' "
             "CPU time per cycle without transport")
