#!/usr/bin/env python3
"""Stand-alone HRG controller firmware for the hrg-hil emulator, written from docs/firmware.md (contract
version 2) alone: E2E profile 5 run-bound by the nonce of HRG_STATUS, pickoff frames judged by their Counter
against the last one taken (a re-send answered from the cache, replayed and out-of-window frames not used).

Loops (eq. 15 of Pi & Bang 2013 as docs/firmware.md section 3 states them):
    f_as = +K_E [(E - E_cmd)     + I_E  / (2 tau_E)]    amplitude
    f_qc = -K_Q [(Q - Q_cmd)     + I_Q  / (2 tau_Q)]    quadrature
    f_qs = +K_Q [(th - th_cmd)   + I_th / (2 tau_Q)]    pattern-angle hold
    NcoFreqOffset = -K_Li [Li + I_Li / (2 tau_Li)] / (2 pi)   PLL, in Hz
with I the forward sum of e*dt (the current sample included), as in the worked cycle of the docs.
The integrators are kept in force units (A += g*K*e*dt/(2 tau)) so that a change of the gain
factor g (optional start-up boost) is bumpless; with g = 1 this is exactly the law above.

Only python-can, cantools (to read the DBC), and the standard library are used.
"""
from __future__ import annotations

import argparse
import binascii
import gc
import json
import math
import os
import signal
import sys
import time

import can
import can.cli
import cantools

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_DBC = os.path.normpath(os.path.join(HERE, "..", "..", "dbc", "hrg.dbc"))
DEFAULT_INTERFACE, DEFAULT_CHANNEL = "localbus", "hrg"  # docs/firmware.md, section 7: the embedded bus

CONTRACT_VERSION = 2  # the version of docs/firmware.md this firmware implements (HRG_STATUS ContractVersion)

# E2E check statuses (AUTOSAR E2E_P05Check)
ERROR, REPEATED, OK, OKSOMELOST, WRONGSEQUENCE = "error", "repeated", "ok", "ok_some_lost", "wrong_sequence"


# --------------------------------------------------------------------------------------------
# Frame codec built from the DBC (ids, lengths, scales, E2E attributes read, not copied)
# --------------------------------------------------------------------------------------------
class Codec:
    """Fast pack/unpack of one DBC message (Intel signals, any bit position) plus its E2E P05 header."""

    def __init__(self, msg):
        self.name = msg.name
        self.frame_id = msg.frame_id
        self.length = msg.length
        self.is_fd = bool(msg.is_fd)
        self.is_extended = bool(msg.is_extended_frame)
        attrs = {k: v.value for k, v in msg.dbc.attributes.items()} if msg.dbc else {}
        if attrs.get("E2EProfile") != "P05":
            raise ValueError(f"{msg.name}: E2EProfile {attrs.get('E2EProfile')!r}, only P05 supported")
        self.data_id = int(attrs["E2EDataID"])
        self.max_delta = int(attrs.get("E2EMaxDeltaCounter", 3))
        self.cycle_time_us = attrs.get("GenMsgCycleTimeUs")
        self.sigs = {}
        for s in msg.signals:
            if s.byte_order != "little_endian":
                raise ValueError(f"{msg.name}.{s.name}: only Intel signals supported")
            self.sigs[s.name] = (s.start, s.length, bool(s.is_signed), float(s.scale), float(s.offset),
                                 s.choices, s.minimum, s.maximum)
        crc = self.sigs["E2eCrc"]
        cnt = self.sigs["E2eCounter"]
        if crc[0] % 8 or crc[1] != 16 or cnt[0] % 8 or cnt[1] != 8:
            raise ValueError(f"{msg.name}: E2E header not byte aligned")
        self.crc_off = crc[0] // 8
        self.cnt_off = cnt[0] // 8
        if self.cnt_off != self.crc_off + 2:
            raise ValueError(f"{msg.name}: E2eCounter must follow E2eCrc (profile 5 header)")
        self.id_bytes = bytes((self.data_id & 0xFF, (self.data_id >> 8) & 0xFF))
        self.payload = [n for n in self.sigs if n not in ("E2eCrc", "E2eCounter")]

    # --- signals ---
    def decode(self, data) -> dict:
        raw = int.from_bytes(data, "little")
        out = {}
        for name in self.payload:
            start, length, signed, scale, offset = self.sigs[name][:5]
            v = (raw >> start) & ((1 << length) - 1)
            if signed and v >> (length - 1):
                v -= 1 << length
            out[name] = v * scale + offset if scale != 1.0 or offset != 0.0 else v
        return out

    def pack(self, values: dict) -> bytearray:
        """Payload with the E2E header zero; padding bytes zero; values saturated to the signal's declared
        [min|max], then to the raw range."""
        raw = 0
        for name, phys in values.items():
            start, length, signed, scale, offset, _, lo_phys, hi_phys = self.sigs[name]
            if lo_phys is not None and hi_phys is not None:
                phys = min(max(phys, lo_phys), hi_phys)
            v = int(round((phys - offset) / scale))
            if signed:
                lo, hi = -(1 << (length - 1)), (1 << (length - 1)) - 1
            else:
                lo, hi = 0, (1 << length) - 1
            v = lo if v < lo else hi if v > hi else v
            raw |= (v & ((1 << length) - 1)) << start
        return bytearray(raw.to_bytes(self.length, "little"))

    # --- E2E profile 5, run-bound (docs section 2) ---
    def crc(self, frame, nonce=None) -> int:
        """The profile-5 CRC, continued over the run nonce's 4 bytes (LE) when one is given (every message but
        HRG_STATUS, which is plain profile 5)."""
        o = self.crc_off
        tail = self.id_bytes if nonce is None else self.id_bytes + nonce.to_bytes(4, "little")
        return binascii.crc_hqx(bytes(frame[:o]) + bytes(frame[o + 2:]) + tail, 0xFFFF)

    def protect(self, frame: bytearray, counter: int, nonce=None) -> bytearray:
        """E2E_P05Protect: header zero on entry; write counter, then CRC (little endian)."""
        frame[self.cnt_off] = counter & 0xFF
        c = self.crc(frame, nonce)
        frame[self.crc_off] = c & 0xFF
        frame[self.crc_off + 1] = c >> 8
        return frame

    def counter_of(self, frame) -> int:
        return frame[self.cnt_off]

    def crc_ok(self, frame, nonce=None) -> bool:
        o = self.crc_off
        return (frame[o] | (frame[o + 1] << 8)) == self.crc(frame, nonce)


class E2EChecker:
    """E2E_P05Check plus the contract's rule for taking a frame as new data (docs section 2); ``nonce``: the run
    nonce the frames are bound to (None: plain profile 5)."""

    def __init__(self, codec: Codec, nonce=None):
        self.codec = codec
        self.nonce = nonce
        self.stored = 0xFF          # counter of the last frame whose CRC was right
        self.taken = None           # E2E counter of the frame taken last
        self.counts = {ERROR: 0, REPEATED: 0, OK: 0, OKSOMELOST: 0, WRONGSEQUENCE: 0}

    def check(self, frame) -> str:
        if not self.codec.crc_ok(frame, self.nonce):
            st = ERROR
        else:
            c = self.codec.counter_of(frame)
            d = (c - self.stored) & 0xFF
            st = REPEATED if d == 0 else OK if d == 1 else OKSOMELOST if d <= self.codec.max_delta \
                else WRONGSEQUENCE
            self.stored = c
        self.counts[st] += 1
        return st

    def takes(self, frame, st: str) -> bool:
        """May this frame (already checked, status st) be taken as new data?"""
        if st == ERROR:
            return False
        c = self.codec.counter_of(frame)
        if self.taken is None:
            return st in (OK, OKSOMELOST)
        if c == self.taken:
            return False
        d = (c - self.taken) & 0xFF
        return 1 <= d <= self.codec.max_delta or st in (OK, OKSOMELOST)

    def take(self, frame):
        self.taken = self.codec.counter_of(frame)


# --------------------------------------------------------------------------------------------
# The control law (pure; no bus)
# --------------------------------------------------------------------------------------------
class Loops:
    def __init__(self, a):
        self.E_cmd, self.Q_cmd = a.E_cmd, a.Q_cmd
        self.th_cmd = math.radians(a.theta_cmd_deg)
        self.theta_hold = not a.no_theta_hold
        self.K_E, self.tau_E = a.K_E, a.tau_E
        self.K_Q, self.tau_Q = a.K_Q, a.tau_Q
        self.K_Li, self.tau_Li = a.K_Li, a.tau_Li
        self.limit = a.force_limit
        self.k_ang = a.angular_gain
        self.boost, self.boost_tau = a.boost_gain, a.boost_tau
        self.boost_s, self.ramp_s = a.boost_s, a.boost_ramp_s
        self.A_E = self.A_Q = self.A_th = self.A_Li = 0.0   # integrators, in output units
        self.theta = None
        self.dphi = None
        self.t = 0.0

    def gain_factor(self):
        """(factor on K_E, K_Q; divisor of every tau) of the optional start-up stage, else (1, 1)."""
        if self.t >= self.boost_s + self.ramp_s or (self.boost == 1.0 and self.boost_tau == 1.0):
            return 1.0, 1.0
        if self.t < self.boost_s:
            return self.boost, self.boost_tau
        # logarithmic ramp to Table 1 (bumpless: the integrators are kept in force units)
        x = 1.0 - (self.t - self.boost_s) / self.ramp_s
        return self.boost ** x, self.boost_tau ** x

    @staticmethod
    def _nearest(raw, prev):
        if prev is None:
            return raw
        return raw + math.pi * round((prev - raw) / math.pi)

    def measure(self, Cx, Sx, Cy, Sy):
        E = Cx * Cx + Sx * Sx + Cy * Cy + Sy * Sy
        Q = 2.0 * (Cx * Sy - Cy * Sx)
        R = Cx * Cx + Sx * Sx - Cy * Cy - Sy * Sy
        S = 2.0 * (Cx * Cy + Sx * Sy)
        Lr = Cx * Cx + Cy * Cy - Sx * Sx - Sy * Sy
        Li = 2.0 * (Cx * Sx + Cy * Sy)
        self.theta = self._nearest(0.5 * math.atan2(S, R), self.theta)   # continuous branch
        self.dphi = self._nearest(0.5 * math.atan2(Li, Lr), self.dphi)
        return E, Q, Li

    def _pi(self, K, tau, e, acc_name, dt, sign):
        """sign*K*(e + I/(2 tau)) with the integrator (forward sum) in output units, clamped."""
        acc = getattr(self, acc_name) + sign * K * e * dt / (2.0 * tau)
        u = sign * K * e + acc
        if abs(u) > self.limit:                      # conditional integration (anti-windup)
            u = math.copysign(self.limit, u)
            if (acc > getattr(self, acc_name)) == (u > 0):
                acc = getattr(self, acc_name)
        setattr(self, acc_name, acc)
        return u

    def step(self, Cx, Sx, Cy, Sy, dt):
        E, Q, Li = self.measure(Cx, Sx, Cy, Sy)
        return self.law(E, Q, Li, self.theta, dt)

    def law(self, E, Q, Li, th, dt):
        g, gt = self.gain_factor()
        f_as = self._pi(g * self.K_E, self.tau_E / gt, E - self.E_cmd, "A_E", dt, +1.0)
        f_qc = self._pi(g * self.K_Q, self.tau_Q / gt, Q - self.Q_cmd, "A_Q", dt, -1.0)
        f_qs = self._pi(g * self.K_Q, self.tau_Q / gt, th - self.th_cmd, "A_th", dt, +1.0) \
            if self.theta_hold else 0.0
        # PLL: NcoFreqOffset = -K_Li [Li + I/(2 tau_Li)] / (2 pi), in Hz
        self.A_Li += -self.K_Li * Li * dt / (2.0 * self.tau_Li / gt)
        nco_hz = (-self.K_Li * Li + self.A_Li) / (2.0 * math.pi)
        self.t += dt
        c, s = math.cos(th), math.sin(th)
        L = self.limit

        def clamp(v):
            return L if v > L else -L if v < -L else v

        forces = {
            "Fxc": clamp(-s * f_qc),
            "Fxs": clamp(c * f_as - s * f_qs),
            "Fyc": clamp(c * f_qc),
            "Fys": clamp(s * f_as + c * f_qs),
            "NcoFreqOffset": nco_hz,
        }
        meas = {"E": E, "Q": Q, "Li": Li, "theta": th, "dphi": self.dphi,
                "f_as": f_as, "f_qc": f_qc, "f_qs": f_qs, "gain_factor": g, "tau_divisor": gt}
        return forces, meas


# --------------------------------------------------------------------------------------------
def wrapped(x: float, period: float) -> float:
    """x modulo period, in [-period/2, period/2)."""
    return x - period * math.floor(x / period + 0.5)


# Self test: the docs' E2E test vectors, the worked cycle, and the taking rules of section 4
# --------------------------------------------------------------------------------------------
DOCS_NONCE = 0x1A2B3C4D   # the run nonce of the docs' test vectors and worked cycle
VECTORS = [   # message, E2E counter, payload with header zero, protected frame, signal values (docs section 2)
    ("HRG_PICKOFF", 0,
     "00000034120000b640d912ffffffff00000000807be1ff00",
     "bb910034120000b640d912ffffffff00000000807be1ff00",
     {"Counter": 0x1234, "Cx": 0.316227766, "Sx": -1e-9, "Cy": 0, "Sy": -0.002}),
    ("HRG_FORCER", 1,
     "0000003412000010270000000000006e3ae9fbffffffff0000000000000000a861000000000000b23fffff0000000000",
     "63fc013412000010270000000000006e3ae9fbffffffff0000000000000000a861000000000000b23fffff0000000000",
     {"CounterEcho": 0x1234, "Fxc": 1, "Fxs": -6860.1234, "Fyc": 0, "Fys": 2.5, "NcoFreqOffset": -0.4923}),
    ("HRG_STATUS", 255,
     "00000001040080a903000000000000000000000000000000000003000000000000000000000000004d3c2b1a02000000",
     "3043ff01040080a903000000000000000000000000000000000003000000000000000000000000004d3c2b1a02000000",
     {"Mode": 1, "FaultFlags": 4, "Cycle": 240000, "UnknownIdFrames": 3, "RunNonce": DOCS_NONCE,
      "ContractVersion": 2}),
    ("HRG_CTRL_TELEMETRY", 17,
     "0000003412000000e1f505809698000000000000000000342cb003788459ffd846a1fef827c2ff000000000000000000",
     "ef53113412000000e1f505809698000000000000000000342cb003788459ffd846a1fef827c2ff000000000000000000",
     {"Counter": 0x1234, "E": 0.1, "Q": 0.01, "OmegaCHat": 6.18773, "OmegaSHat": -1.09106, "TauCHat": -0.022985,
      "TauSHat": -0.004053}),
]
# docs section 3, "One cycle worked through": the pickoff frame of step 1, the forcer frame of step 6
WORKED_PICKOFF = "50780000000000d0758e12c90bebff62a24503f9d5760000"
WORKED_FORCER = "33e00000000000df7fe5ffffffffff35f562fcffffffffb54a960000000000be2c7e1400000000000000000000000000"


class _ListBus:
    """A bus that only records the frames sent on one id (the self-test drives the node by hand)."""

    def __init__(self, frame_id):
        self.frame_id, self.sent = frame_id, []

    def send(self, msg):
        if msg.arbitration_id == self.frame_id:
            self.sent.append(bytes(msg.data))


def self_test(db, args) -> int:
    results = []

    def check(what, good):
        print(f"{what}: {'ok' if good else 'FAIL'}")
        results.append(bool(good))

    check("CRC-16/CCITT-FALSE of '123456789' is 0x29B1", binascii.crc_hqx(b"123456789", 0xFFFF) == 0x29B1)
    for name, counter, plain, prot, values in VECTORS:
        cod = Codec(db.get_message_by_name(name))
        nonce = None if name == "HRG_STATUS" else DOCS_NONCE   # HRG_STATUS: plain profile 5
        plain_b, prot_b = bytes.fromhex(plain), bytes.fromhex(prot)
        r = bytes(cod.protect(bytearray(plain_b), counter, nonce)) == prot_b
        r = r and bytes(cod.pack(values)) == plain_b   # our packer from the signal values gives the payload
        msg = db.get_message_by_name(name)
        r = r and bytes(msg.encode({**dict.fromkeys(msg.signal_tree, 0), **values})) == plain_b
        chk = E2EChecker(cod, nonce)
        chk.stored = (counter - 1) & 0xFF
        r = r and chk.check(prot_b) == OK and E2EChecker(cod, nonce).check(plain_b) == ERROR
        if nonce is not None:   # bound to the run: another run's receiver, or a plain one, refuses it
            r = r and E2EChecker(cod, nonce ^ 1).check(prot_b) == ERROR and E2EChecker(cod).check(prot_b) == ERROR
        check(f"E2E vector {name:20s} counter {counter:3d}", r)

    # the node itself, frame by frame, from the worked cycle on (docs sections 2-4)
    args.quiet = True
    fw = Firmware(_ListBus(db.get_message_by_name("HRG_FORCER").frame_id), db, args)
    fw.loops.boost = fw.loops.boost_tau = 1.0
    pick, stat = fw.pick, fw.stat
    sent = fw.bus.sent    # the forcer frames it sent

    def status(counter, mode=0, cycle=0, nonce=DOCS_NONCE, version=CONTRACT_VERSION):
        return bytes(stat.protect(stat.pack({"Mode": mode, "Cycle": cycle, "RunNonce": nonce,
                                             "ContractVersion": version}), counter))

    def pickoff(counter, k, nonce=DOCS_NONCE):
        return bytes(pick.protect(pick.pack({"Counter": k, "Cx": 0.3113, "Sx": 0.0, "Cy": 0.0549, "Sy": 0.0078}),
                                  counter, nonce))

    worked = bytes.fromhex(WORKED_PICKOFF)
    check("a pickoff before any status frame (no run nonce) is not used",
          not fw.on_pickoff(worked) and not sent and fw.n["pickoff_before_nonce"] == 1)
    check("a status frame of contract version 1 is not taken",
          not fw.on_status(status(0, version=1)) and fw.nonce is None and fw.n["wrong_version"] == 1)
    check("a CRC-valid status frame gives the run nonce, E2E-new or not (WRONGSEQUENCE: not taken)",
          not fw.on_status(status(9, nonce=DOCS_NONCE + 7)) and fw.nonce == DOCS_NONCE + 7)
    check("until the first pickoff the nonce of the latest status frame is followed",
          fw.on_status(status(10)) and fw.nonce == DOCS_NONCE)
    check("the worked cycle: the pickoff frame of step 1 answered with the forcer frame of step 6",
          fw.on_pickoff(worked) and [f.hex() for f in sent] == [WORKED_FORCER])
    meas = fw.last_meas
    print(f"    E={meas['E']:.10f} Q={meas['Q']:.10f} theta={math.degrees(meas['theta']):.6f} deg "
          f"f_qc={meas['f_qc']:.4f} f_qs={meas['f_qs']:.3f}")
    resent = bytes(pick.protect(bytearray(bytes(3) + worked[3:]), 1, DOCS_NONCE))   # the next E2E counter
    t = fw.loops.t
    check("a re-sent pickoff (Counter = L, the next E2E counter) gets the same command, the next E2E counter, "
          "no control step",
          fw.on_pickoff(resent) and len(sent) == 2 and sent[1][3:] == sent[0][3:] and sent[1][2] == 1
          and fw.forc.crc_ok(sent[1], DOCS_NONCE) and fw.loops.t == t and fw.n["resent_answers"] == 1)
    check("the next cycle (Counter L + 1) is stepped and answered, CounterEcho 1",
          fw.on_pickoff(pickoff(2, 1)) and len(sent) == 3 and fw.forc.decode(sent[2])["CounterEcho"] == 1
          and sent[2][2] == 2 and fw.loops.t > t)
    check("an old pickoff replayed (Counter < L) is not used",
          not fw.on_pickoff(pickoff(3, 0)) and len(sent) == 3 and fw.n["replayed"] == 1)
    check(f"a pickoff further ahead than W = {fw.window} cycles is not used",
          not fw.on_pickoff(pickoff(4, 1 + fw.window + 1)) and len(sent) == 3 and fw.n["out_of_window"] == 1)
    check("a pickoff of another run fails its CRC",
          not fw.on_pickoff(pickoff(5, 2, DOCS_NONCE ^ 0x100)) and fw.n["pickoff_e2e_bad"] == 1)
    check(f"a pickoff W cycles ahead is taken ({fw.window - 1} lost cycles counted)",
          fw.on_pickoff(pickoff(6, 1 + fw.window)) and len(sent) == 4 and fw.n["lost_cycles"] == fw.window - 1)
    check("a status frame of another run is not used, nor does its DONE end the run",
          not fw.on_status(status(11, mode=3, cycle=fw.last_counter + 1, nonce=DOCS_NONCE + 1))
          and fw.end_reason is None and fw.n["foreign_run"] == 1 and fw.nonce == DOCS_NONCE)
    check("a DONE whose Cycle is behind L does not end the run",
          not fw.on_status(status(12, mode=3, cycle=fw.last_counter - 1)) and fw.end_reason is None
          and fw.n["status_replayed"] == 1)
    check("a DONE taken ends the run",
          fw.on_status(status(13, mode=3, cycle=fw.last_counter + 1)) and fw.end_reason == "DONE")
    return 0 if all(results) else 1


# --------------------------------------------------------------------------------------------
# The node
# --------------------------------------------------------------------------------------------
class Firmware:
    def __init__(self, bus, db, args):
        self.bus, self.args = bus, args
        self.pick = Codec(db.get_message_by_name("HRG_PICKOFF"))
        self.stat = Codec(db.get_message_by_name("HRG_STATUS"))
        self.forc = Codec(db.get_message_by_name("HRG_FORCER"))
        self.tele = Codec(db.get_message_by_name("HRG_CTRL_TELEMETRY"))
        self.pick_chk = E2EChecker(self.pick)
        self.stat_chk = E2EChecker(self.stat)
        self.own_ids = {self.forc.frame_id, self.tele.frame_id}
        modes = self.stat.sigs["Mode"][5] or {}
        self.mode_names = {int(k): str(v) for k, v in modes.items()}
        self.end_modes = {k for k, v in self.mode_names.items() if v in ("DONE", "SAFE")}
        cyc_us = self.pick.cycle_time_us
        cycle_hz = args.cycle_hz or (1e6 / cyc_us if cyc_us else 2000.0)
        self.dt = 1.0 / cycle_hz
        tele_us = self.tele.cycle_time_us or 10000
        self.tele_every = max(1, int(round(tele_us * 1e-6 / self.dt)))
        # W: the furthest a pickoff's Counter may be ahead of L (docs section 4, "Taking a pickoff")
        self.window = max(1, math.ceil(args.silence_timeout_s * cycle_hz))
        self.loops = Loops(args)
        self.nonce = None               # the run nonce: of the latest status frame until the first pickoff
        self.forcer_ctr = 0
        self.tele_ctr = 0
        self.last_command = None        # the forcer payload (header zero) answering pickoff L
        self.last_counter = None        # L: Counter of the pickoff taken last
        self.tele_acc = 0
        self.n = {"pickoff_taken": 0, "pickoff_not_taken": 0, "pickoff_before_nonce": 0, "resent_answers": 0,
                  "replayed": 0, "out_of_window": 0, "forcer_sent": 0, "telemetry_sent": 0,
                  "status_taken": 0, "status_not_taken": 0, "foreign_run": 0, "status_replayed": 0,
                  "wrong_version": 0, "lost_cycles": 0,
                  "own_echo": 0, "unknown_id": 0, "wrong_format": 0, "wrong_length": 0,
                  "error_frame": 0, "remote_frame": 0, "undecodable": 0, "send_errors": 0,
                  "status_e2e_bad": 0, "pickoff_e2e_bad": 0}
        self.last_meas = None
        self.last_status = None
        self.end_reason = None
        self.wake_us, self.proc_us = [], []     # latency statistics (results only)

    def send(self, msg):
        try:
            self.bus.send(msg)
        except Exception as exc:       # a full TX queue must not kill the node
            self.n["send_errors"] += 1
            if not self.args.quiet and self.n["send_errors"] <= 5:
                print(f"firmware: send failed: {exc}", file=sys.stderr)

    def msg(self, codec, data):
        return can.Message(arbitration_id=codec.frame_id, is_extended_id=codec.is_extended,
                           is_fd=True, bitrate_switch=True, data=data, dlc=codec.length)

    # --- pickoff ---
    def answer(self, payload):
        """Send the forcer payload (header zero) with the next E2E counter: every frame sent, a re-send
        included, carries the next counter (docs section 2)."""
        frame = self.forc.protect(bytearray(payload), self.forcer_ctr, self.nonce)
        self.forcer_ctr = (self.forcer_ctr + 1) & 0xFF
        self.send(self.msg(self.forc, bytes(frame)))
        self.n["forcer_sent"] += 1

    def on_pickoff(self, data) -> bool:
        """Judge one pickoff frame (docs sections 2 and 4); True if it was taken or answered."""
        if self.nonce is None:           # no run nonce yet: its CRC cannot be checked
            self.n["pickoff_before_nonce"] += 1
            return False
        chk = self.pick_chk
        st = chk.check(data)
        if st == ERROR:
            self.n["pickoff_e2e_bad"] += 1
            return False
        if not chk.takes(data, st):
            self.n["pickoff_not_taken"] += 1
            return False
        v = self.pick.decode(data)
        k = int(v["Counter"])
        L = self.last_counter
        if L is not None and k == L:
            # the electronics re-sent pickoff L (its answer was lost or late): the same command, no step
            chk.take(data)
            self.answer(self.last_command)
            self.n["resent_answers"] += 1
            return True
        if L is not None and k < L:
            self.n["replayed"] += 1           # an old frame replayed
            return False
        if L is not None and k - L > self.window:
            self.n["out_of_window"] += 1      # further ahead than any silence we would have survived
            return False
        chk.take(data)
        jump = 1 if L is None else k - L
        if jump > 1:
            self.n["lost_cycles"] += jump - 1
        self.last_counter = k
        steps = min(jump, 20)     # integrate over the cycles that passed (capped)
        forces, meas = self.loops.step(v["Cx"], v["Sx"], v["Cy"], v["Sy"], self.dt * steps)
        self.last_command = self.forc.pack({"CounterEcho": k, **forces})
        self.answer(self.last_command)                 # reply first, bookkeeping after
        self.n["pickoff_taken"] += 1
        self.last_meas = meas
        self.tele_acc += steps
        if self.tele_acc >= self.tele_every:
            self.tele_acc %= self.tele_every
            self.telemetry(k, meas)
        return True

    def telemetry(self, k, meas):
        th = meas["theta"]  # tracked; sent modulo 2 pi, the readout modulo 360 deg (docs, section 1)
        tv = {"Counter": k, "E": meas["E"], "Q": meas["Q"], "Theta": wrapped(th, 2 * math.pi), "DeltaPhi": meas["dphi"],
              "OmegaCHat": 0.0, "OmegaSHat": 0.0, "TauCHat": 0.0, "TauSHat": 0.0,   # no observer here
              "AngleReadout": wrapped(-math.degrees(th) / self.args.angular_gain, 360.0)}
        frame = self.tele.protect(self.tele.pack(tv), self.tele_ctr, self.nonce)
        self.tele_ctr = (self.tele_ctr + 1) & 0xFF
        self.send(self.msg(self.tele, bytes(frame)))
        self.n["telemetry_sent"] += 1

    # --- status ---
    def on_status(self, data) -> bool:
        """Judge one status frame (plain profile 5; docs sections 2 and 4); True if it was taken."""
        chk = self.stat_chk
        st = chk.check(data)
        if st == ERROR:                  # never ends a run, never gives a nonce
            self.n["status_e2e_bad"] += 1
            return False
        v = self.stat.decode(data)
        if int(v["ContractVersion"]) != CONTRACT_VERSION:
            self.n["wrong_version"] += 1
            if self.n["wrong_version"] == 1 and not self.args.quiet:
                print(f"firmware: the electronics speak contract version {int(v['ContractVersion'])}, "
                      f"this firmware {CONTRACT_VERSION}: ignored", file=sys.stderr)
            return False
        nonce = int(v["RunNonce"])
        if self.last_counter is None:    # until the first pickoff is taken: the nonce of the latest status
            self.nonce = self.pick_chk.nonce = nonce
        elif nonce != self.nonce:
            self.n["foreign_run"] += 1   # a status frame of another run
            return False
        if not chk.takes(data, st):      # a replayed / out-of-sequence frame
            self.n["status_not_taken"] += 1
            return False
        if self.last_counter is not None and int(v["Cycle"]) < self.last_counter:
            self.n["status_replayed"] += 1   # an old status frame: behind the last pickoff taken
            return False
        chk.take(data)
        self.n["status_taken"] += 1
        self.last_status = v
        mode = int(v["Mode"])
        if mode in self.end_modes:
            self.end_reason = self.mode_names.get(mode, str(mode))
        return True

    # --- main loop ---
    def run(self) -> int:
        a = self.args
        t_start = time.monotonic()
        t_last_valid = None
        pick_id, stat_id = self.pick.frame_id, self.stat.frame_id
        pick_len, stat_len = self.pick.length, self.stat.length
        recv = self.bus.recv
        wall, perf = time.time, time.perf_counter
        wake, proc = self.wake_us, self.proc_us
        while self.end_reason is None:
            now = time.monotonic()
            if t_last_valid is None:
                left = a.startup_timeout_s - (now - t_start)
            else:
                left = a.silence_timeout_s - (now - t_last_valid)
            if left <= 0:
                self.end_reason = "silence" if t_last_valid is not None else "startup_timeout"
                break
            try:
                m = recv(timeout=min(left, 0.5))
            except can.CanError:
                self.n["undecodable"] += 1
                continue
            if m is None:
                continue
            if m.is_error_frame:
                self.n["error_frame"] += 1
                continue
            if m.is_remote_frame:
                self.n["remote_frame"] += 1
                continue
            aid = m.arbitration_id
            if m.is_extended_id:
                self.n["unknown_id"] += 1
                continue
            if aid in self.own_ids:           # our own frames, looped back by udp_multicast
                self.n["own_echo"] += 1
                continue
            if aid != pick_id and aid != stat_id:
                self.n["unknown_id"] += 1
                continue
            if not m.is_fd:
                self.n["wrong_format"] += 1
                continue
            data = bytes(m.data)
            if aid == pick_id:
                if len(data) != pick_len:
                    self.n["wrong_length"] += 1
                    continue
                t_in = perf()
                w = wall() - m.timestamp if m.timestamp else None   # kernel rx stamp -> we run
                if self.on_pickoff(data):
                    t_last_valid = time.monotonic()
                    if w is not None and len(proc) < 400000:
                        wake.append(w * 1e6)
                        proc.append((perf() - t_in) * 1e6)
            else:
                if len(data) != stat_len:
                    self.n["wrong_length"] += 1
                    continue
                if self.on_status(data):
                    t_last_valid = time.monotonic()
        return {"DONE": 0}.get(self.end_reason, 3)

    def results(self, code):
        m = self.last_meas or {}
        return {
            "end": self.end_reason, "exit_code": code, "dt_s": self.dt, "run_nonce": self.nonce,
            "window_cycles": self.window,
            "kernel_filter": getattr(self, "kernel_filter", False),
            "frames": self.n,
            "e2e": {"HRG_PICKOFF": self.pick_chk.counts, "HRG_STATUS": self.stat_chk.counts},
            "final": {k: m.get(k) for k in ("E", "Q", "Li", "theta", "dphi")} |
                     {"theta_deg": math.degrees(m["theta"]) if m else None, "t_s": self.loops.t},
            "last_status": self.last_status,
            "latency_us": {name: _pct(v) for name, v in (("rx_to_run", self.wake_us),
                                                            ("run_to_sent", self.proc_us))},
        }


def _pct(v):
    if not v:
        return None
    v = sorted(v)
    return {f"p{p}": round(v[min(len(v) - 1, int(len(v) * p / 100))], 1) for p in (50, 90, 99)} | \
        {"max": round(v[-1], 1), "n": len(v)}


def drop_own_frames_in_kernel(bus, own_ids) -> bool:
    """udp_multicast loops our own frames back to us: drop them in the kernel with a classic BPF socket
    filter, so that they cost no wake-up (the docs say the project's nodes do the same).

    python-can's udp_multicast datagram is a msgpack map whose first entries are "timestamp" (always a
    float64) and "arbitration_id"; the id's encoding (0xcd + uint16 big endian) then sits at a fixed
    offset. A UDP socket filter sees the UDP header (8 bytes) first. If the layout were different the
    filter would match nothing and the frames would be dropped in Python instead (as they still are)."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None or not sys.platform.startswith("linux"):
        return False
    import ctypes
    import socket as _socket
    from can.interfaces.udp_multicast.utils import pack_message
    probe = pack_message(can.Message(arbitration_id=0x7FF, is_extended_id=False, is_fd=True, dlc=0))
    head = probe.index(b"\xcd\x07\xff")               # offset of the id's encoding
    if probe[0] != 0x8B or any(i > 0xFFFF for i in own_ids):
        return False
    # BPF: A = byte[8]; if A != 0x8b accept; A = word[8+head]; if A == id0 or id1 drop; accept
    BPF_LD_B_ABS, BPF_LD_W_ABS, BPF_JEQ_K, BPF_RET_K = 0x30, 0x20, 0x15, 0x06
    ids = sorted(own_ids)
    words = [((0xCD << 24) | (i << 8) | probe[head + 3]) for i in ids]
    n = len(words)
    prog = [(BPF_LD_B_ABS, 0, 0, 8), (BPF_JEQ_K, 0, n + 1, 0x8B), (BPF_LD_W_ABS, 0, 0, 8 + head)]
    for j, w in enumerate(words):
        prog.append((BPF_JEQ_K, n - j, 0, w))        # match -> jump to "drop"
    prog += [(BPF_RET_K, 0, 0, 0xFFFFFFFF), (BPF_RET_K, 0, 0, 0)]
    buf = b"".join(ctypes.c_uint16(c).value.to_bytes(2, sys.byteorder) + bytes((jt, jf)) +
                   k.to_bytes(4, sys.byteorder) for c, jt, jf, k in prog)
    filt = ctypes.create_string_buffer(buf, len(buf))

    class SockFprog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]

    fprog = SockFprog(len(prog), ctypes.addressof(filt))
    SO_ATTACH_FILTER = 26
    try:
        sock.setsockopt(_socket.SOL_SOCKET, SO_ATTACH_FILTER, bytes(memoryview(fprog)))
    except OSError:
        return False
    return True


def open_bus(ns):
    """python-can bus from the CLI; else config file / CAN_* env; else the embedded localbus default."""
    if "interface" not in ns:
        try:
            cfg = can.util.load_config()
        except Exception:
            cfg = {}
        if not cfg.get("interface"):
            ns.interface = DEFAULT_INTERFACE
            if "channel" not in ns:
                ns.channel = DEFAULT_CHANNEL
    kwargs = dict(getattr(ns, "bus_kwargs", {}) or {})
    iface = getattr(ns, "interface", None) or can.util.load_config().get("interface")
    if iface == "udp_multicast" and "hop_limit" not in kwargs:
        kwargs["hop_limit"] = 0                    # nothing leaves the host
    ns.bus_kwargs = kwargs
    if "fd" not in ns:
        ns.fd = True                               # the contract is CAN FD only
    bus = can.cli.create_bus_from_namespace(ns)
    bus_desc = {k: getattr(ns, k) for k in ("interface", "channel", "bitrate", "fd", "data_bitrate")
                if k in ns}
    bus_desc.update(kwargs)
    return bus, bus_desc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="HRG controller firmware (eq. 15 PI loops + theta hold) "
                                            "for the hrg-hil emulator, per docs/firmware.md.")
    p.add_argument("--dbc", default=DEFAULT_DBC, help="DBC contract (default: %(default)s)")
    p.add_argument("--E-cmd", dest="E_cmd", type=float, default=0.1)
    p.add_argument("--Q-cmd", dest="Q_cmd", type=float, default=0.01)
    p.add_argument("--theta-cmd-deg", type=float, default=0.0)
    p.add_argument("--no-theta-hold", action="store_true")
    p.add_argument("--K-E", dest="K_E", type=float, default=2e5)
    p.add_argument("--tau-E", dest="tau_E", type=float, default=1.7)
    p.add_argument("--K-Q", dest="K_Q", type=float, default=2e5)
    p.add_argument("--tau-Q", dest="tau_Q", type=float, default=1.7)
    p.add_argument("--K-Li", dest="K_Li", type=float, default=5e3)
    p.add_argument("--tau-Li", dest="tau_Li", type=float, default=1.7)
    p.add_argument("--cycle-hz", type=float, default=None,
                   help="control rate (default: from the DBC's GenMsgCycleTimeUs of HRG_PICKOFF, 2000 Hz)")
    p.add_argument("--force-limit", type=float, default=1e6, help="clamp of each force (electronics.force_limit)")
    p.add_argument("--angular-gain", type=float, default=0.3, help="k for AngleReadout = -theta/k")
    p.add_argument("--boost-gain", type=float, default=1.0,
                   help="start-up factor on K_E and K_Q (not part of Table 1; default 1 = off)")
    p.add_argument("--boost-tau", type=float, default=1.0,
                   help="start-up divisor of tau_E, tau_Q, tau_Li (integral rates; default 1 = off)")
    p.add_argument("--boost-s", type=float, default=0.0, help="simulated seconds of boosted gains")
    p.add_argument("--boost-ramp-s", type=float, default=2.0, help="ramp from boosted to Table-1 gains [s]")
    p.add_argument("--silence-timeout-s", type=float, default=5.0, help="give up with no valid pickoff [s]")
    p.add_argument("--startup-timeout-s", type=float, default=30.0, help="give up before the first pickoff [s]")
    p.add_argument("--no-kernel-filter", action="store_true",
                   help="udp_multicast: do not drop our own looped-back frames with a socket filter")
    p.add_argument("--sched-fifo", type=int, metavar="PRIO", default=0,
                   help="Linux: run under SCHED_FIFO at this priority (needs the right; default 0 = off)")
    p.add_argument("--results", metavar="JSON", help="write this node's results here")
    p.add_argument("-q", "--quiet", action="store_true")
    p.add_argument("--self-test", action="store_true", help="check E2E test vectors and the worked cycle, exit")
    can.cli.add_bus_arguments(p)
    args = p.parse_args(argv)
    try:
        db = cantools.database.load_file(args.dbc)
    except Exception as exc:
        p.error(f"cannot load DBC {args.dbc}: {exc}")
    if args.self_test:
        return self_test(db, args)
    try:
        bus, bus_desc = open_bus(args)
    except Exception as exc:
        p.error(f"cannot open bus: {exc.__cause__ or exc}")
    if args.sched_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.sched_fifo))
        except (AttributeError, OSError) as exc:
            print(f"firmware: SCHED_FIFO not set: {exc}", file=sys.stderr)
    fw = Firmware(bus, db, args)
    fw.kernel_filter = drop_own_frames_in_kernel(bus, fw.own_ids) if not args.no_kernel_filter else False
    if not args.quiet:
        print(f"firmware: bus {bus_desc} (own frames dropped in the kernel: {fw.kernel_filter}), dt {fw.dt * 1e3:g} ms, telemetry every {fw.tele_every} cycles",
              flush=True)

    def _stop(signum, frame):
        raise KeyboardInterrupt

    for s in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, _stop)
    gc.collect()
    gc.freeze()
    gc.disable()                       # no collector pauses inside the control cycle
    code = 130
    t0 = time.monotonic()
    try:
        code = fw.run()
    except KeyboardInterrupt:
        fw.end_reason = "interrupted"
        code = 130
    finally:
        try:
            bus.shutdown()
        except Exception:
            pass
    res = fw.results(code)
    res["wall_s"] = time.monotonic() - t0
    res["bus"] = bus_desc
    res["argv"] = sys.argv[1:]
    if args.results:
        with open(args.results, "w") as f:
            json.dump(res, f, indent=1, default=str)
    if not args.quiet:
        fin = res["final"]
        print(f"firmware: end {fw.end_reason}, {fw.n['pickoff_taken']} cycles, "
              f"{fw.n['resent_answers']} re-sent answers, E={fin['E']} Q={fin['Q']} Li={fin['Li']}", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
