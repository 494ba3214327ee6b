"""``hrg-run conformance``: does a firmware keep the contract of docs/firmware.md?

One lock-step run of the emulator (``hrg-emulator``, its own process, bus log on) against the firmware --
already on the bus, or a command this starts with the bus options appended -- with scripted probes
(``faults.inject``) at known cycles, then one clause checked per probe from the emulator's results and the
bus log.  With ``--firmware`` a short real-time run follows (the deadline clause), the firmware started
before the emulator in the first run and after it in the second (late start of either side).

=================  =============================================================================  =======
clause             what is checked                                                                 section
=================  =============================================================================  =======
frames             every HRG_FORCER frame is CAN FD, 11-bit id, the DBC's length                    1
echo               every pickoff answered, ``CounterEcho`` = ``Counter`` (the run completes,        4
                   no stale frame)
e2e_protect        every forcer frame passes the E2E check: CRC right, counter +1 per new frame     2
resend             a re-sent pickoff is answered with the same command (echo, signals; a new frame)  4
e2e_crc            a pickoff with a corrupted CRC is not answered                                   2
e2e_counter        a pickoff repeating the last E2E counter with new data is not answered           2
foreign            unknown ids, random bytes on the pickoff id, wrong lengths: every cycle still    1, 6
                   answered
sign_amplitude     E stepped up: f_as grows (E' ~ -(a/w) f_as)                                      3
sign_quadrature    Q stepped up: f_qc falls (Q' ~ (a/w) f_qc)                                       3
sign_angle         theta stepped up: f_qs grows (theta-hold; n/a without one)                       3
sign_nco           delta-phi stepped up: NcoFreqOffset falls (delta-phi' ~ 2 pi NcoFreqOffset)      3
late_start         the firmware started first (run 1) and last (run 2)                              4
deadline           real time: at most 1 % of the cycles without an answer by their tick             4
=================  =============================================================================  =======

The pattern-frame forces are recovered from the x/y amplitudes by the inverse of docs/firmware.md's
rotation, with the pattern angle of the pickoff frame each command answers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import can

from hrg_node import scenario
from hrg_node.bus import EMBEDDED_INTERFACE, UDP_MULTICAST, add_bus_arguments, bus_config
from hrg_node.cli import EXIT_OK, OutputError, strict, write_json
from hrg_wire import conventions
from hrg_wire.contract import Contract

from ..config import resolve_emulator
from ..firmware import FirmwareFailed, add_firmware_argument, firmware_command, report_failure
from ..runner import child_bus_args, emulator_command, run_with_firmware

PROG = "hrg-run conformance"
EXIT_NONCONFORMING = 5
CYCLE_HZ = 2000.0
RUN_S = 18.0                  # the probes' last window ends at 17.5 s
REALTIME_S = 6.0
PROBES = {                    # [s] -> the probe's fault table (at one cycle each, or a window)
    "sign_amplitude": (4.0, {"fault": "perturb", "dE": 0.005}),
    "sign_quadrature": (6.0, {"fault": "perturb", "dQ": 0.005}),
    "sign_angle": (8.0, {"fault": "perturb", "dtheta_deg": 2.0}),
    "sign_nco": (10.0, {"fault": "perturb", "dphi_deg": 2.0}),
    "resend": (12.0, {"fault": "drop", "frame": "forcer"}),
    "e2e_crc": (13.0, {"fault": "corrupt", "frame": "pickoff"}),
    "e2e_counter": (14.0, {"fault": "freeze_counter", "frame": "pickoff"}),
}
FOREIGN = [  # (from_s, to_s, babble table)
    (15.0, 15.5, {"fault": "babble", "rate_hz": 2000.0, "id": 0x7A5, "length": 64}),
    (16.0, 16.5, {"fault": "babble", "rate_hz": 2000.0}),              # random bytes on the pickoff id
    (17.0, 17.5, {"fault": "babble", "rate_hz": 2000.0, "length": 8}),  # the pickoff id, wrong length
]
FOREIGN_RESENT_LIMIT = 0.01   # share of the babble windows' cycles re-sent (a loaded host re-sends some)
SECTION = {"frames": "1", "echo": "4", "e2e_protect": "2", "resend": "4", "e2e_crc": "2", "e2e_counter": "2",
           "foreign": "1, 6", "sign_amplitude": "3", "sign_quadrature": "3", "sign_angle": "3",
           "sign_nco": "3", "late_start": "4", "deadline": "4"}


def add_parser(sub) -> None:
    p = sub.add_parser("conformance", help="check a firmware against the contract (docs/firmware.md)",
                       description="Run the emulator against a firmware with one probe per clause of "
                       "docs/firmware.md and print a pass/fail table (and OUT/conformance.json). Exit code 0 "
                       f"if every clause passes, {EXIT_NONCONFORMING} if one fails.")
    add_firmware_argument(p, "Without it the firmware must already be on the bus, and the two clauses that "
                          "need starting it are not run")
    p.add_argument("--out", default="out/conformance", metavar="DIR", help="output folder")
    p.add_argument("--dbc", metavar="PATH", help="DBC contract (default: the bundled hrg.dbc)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="emulator scenario key for the runs (repeatable), e.g. --set plant.split_hz=0.5")
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of the table")
    p.add_argument("--skip-realtime", action="store_true", help="with --firmware: no real-time run (the "
                   "deadline clause and the emulator-first start are not checked)")
    add_bus_arguments(p)
    p.set_defaults(run=run_conformance)


def _probe_faults(contract: Contract) -> list[dict[str, Any]]:
    out = [{**table, "at_cycles": [round(t * CYCLE_HZ)]} for t, table in PROBES.values()]
    for f in out:  # corrupt a bit of Cx, not of the counter: a firmware that skips the CRC answers cycle c
        if f["fault"] == "corrupt":
            f["bit"] = contract.pickoff.message.get_signal_by_name("Cx").start + 8
    out += [{**table, "from_s": a, "to_s": b} for a, b, table in FOREIGN]
    return out


def run_conformance(args: argparse.Namespace) -> int:
    try:
        return _conformance(args)
    except FirmwareFailed as exc:  # the firmware exited: no clause can be judged
        return report_failure(PROG, exc, Path(args.out) / "conformance.json",
                              {"firmware": args.firmware, "clauses": {}})


def _conformance(args: argparse.Namespace) -> int:
    contract = Contract.load(args.dbc)
    base = scenario.load(None, args.overrides)
    main_sets = {**base, "run.cycle_hz": CYCLE_HZ, "run.duration_s": RUN_S, "run.mode": "lockstep",
                 "faults.inject": _probe_faults(contract)}
    resolve_emulator(main_sets)
    firmware = firmware_command(args)
    interface = bus_config(args).get("interface")
    if not args.firmware and ((interface == EMBEDDED_INTERFACE and "channel" not in args) or (
            interface == UDP_MULTICAST and "port" not in (getattr(args, "bus_kwargs", {}) or {}))):
        raise OutputError("without --firmware give the bus the firmware listens on, e.g. -c CHANNEL (localbus) "
                          "or --bus-kwargs port=N (udp_multicast)")
    bus_args, cfg = child_bus_args(args)   # with --firmware: a channel of its own on localbus
    out = Path(args.out)
    results: dict[str, dict[str, Any]] = {}

    emu1 = run_with_firmware(out / "lockstep", emulator_command(out / "lockstep", main_sets, bus_args, args.dbc),
                             bus_args, firmware, firmware_first=True)
    results.update(check_lockstep(out / "lockstep", emu1, contract))
    emu2: dict[str, Any] = {}
    if firmware and not args.skip_realtime:
        rt_sets = {**base, "run.cycle_hz": CYCLE_HZ, "run.duration_s": REALTIME_S, "run.mode": "realtime"}
        emu2 = run_with_firmware(out / "realtime", emulator_command(out / "realtime", rt_sets, bus_args, args.dbc),
                                 bus_args, firmware, firmware_first=False)
        results["late_start"] = _verdict(emu1.get("error") is None and emu2.get("error") is None,
                                         f"firmware first: {emu1.get('error') or 'ran'}; emulator first: "
                                         f"{emu2.get('error') or 'ran'}")
        f = emu2.get("frames", {})
        answered = max(emu2.get("cycles", 0) - f.get("startup_unanswered", 0), 1)
        share = f.get("missing", 0) / answered
        results["deadline"] = _verdict(emu2.get("error") is None and share <= 0.01,
                                       f"{100 * share:.2f} % of {answered} cycles without an answer by their tick "
                                       f"(limit 1 %; {f.get('late', 0)} answers late)")
    else:
        for clause in ("late_start", "deadline"):
            results[clause] = {"result": "not run", "detail": "needs --firmware" if not firmware else
                               "--skip-realtime"}
    for clause, r in results.items():
        r["section"] = SECTION[clause]
    failed = [c for c, r in results.items() if r["result"] == "FAIL"]
    report = {"firmware": args.firmware, "firmware_status": {"lockstep": emu1.get("firmware_status"),
                                                            "realtime": emu2.get("firmware_status")},
              "bus": {k: v for k, v in cfg.items() if k != "can_filters"},
              "clauses": results, "passed": not failed}
    write_json(out / "conformance.json", report)
    if args.json:
        print(json.dumps(strict(report), indent=2))
    else:
        print(format_table(results), file=sys.stderr)
        print(f"{PROG}: {'PASS' if not failed else 'FAIL: ' + ', '.join(failed)}; {out / 'conformance.json'}",
              file=sys.stderr)
    return EXIT_OK if not failed else EXIT_NONCONFORMING


def _verdict(ok: bool, detail: str) -> dict[str, Any]:
    return {"result": "pass" if ok else "FAIL", "detail": detail}


def check_lockstep(folder: Path, emu: dict[str, Any], contract: Contract) -> dict[str, dict[str, Any]]:
    """The clauses of the lock-step run, from the emulator's results and the bus log."""
    r: dict[str, dict[str, Any]] = {}
    frames = emu.get("frames", {})
    want = round(RUN_S * CYCLE_HZ)
    log = _read_log(folder / "bus.blf")
    pick, forcer = contract.pickoff, contract.forcer
    rx_forcer = [m for m in log if m.is_rx and m.arbitration_id == forcer.frame_id]
    bad = [m for m in rx_forcer if not m.is_fd or m.is_extended_id or len(m.data) != forcer.message.length]
    r["frames"] = _verdict(bool(rx_forcer) and not bad and frames.get("wrong_format", 0) == 0,
                           f"{len(rx_forcer)} forcer frames, {len(bad)} not CAN FD / 11-bit / "
                           f"{forcer.message.length} bytes")
    done = emu.get("cycles", 0) == want and emu.get("error") is None
    r["echo"] = _verdict(done and frames.get("stale", 0) == 0,
                         f"{emu.get('cycles', 0)} of {want} cycles, {frames.get('stale', 0)} stale answers"
                         + (f"; {emu['error']}" if emu.get("error") else ""))
    e = frames.get("e2e", {}).get(forcer.name, {})
    r["e2e_protect"] = _verdict(bool(e) and e.get("error", 1) == 0 and e.get("wrong_sequence", 1) == 0,
                                f"E2E of the forcer frames: {e}")
    if not log:
        for clause in ("resend", "e2e_crc", "e2e_counter", "foreign", *[c for c in PROBES if c.startswith("sign")]):
            r[clause] = _verdict(False, "no bus log")
        return r

    def decode(m, codec):
        try:
            return codec.decode(m)
        except Exception:  # noqa: BLE001 -- a malformed frame is not an answer
            return None

    answers: dict[int, list[can.Message]] = {}
    for m in rx_forcer:
        v = decode(m, forcer) if len(m.data) == forcer.message.length else None
        if v is not None:
            answers.setdefault(int(v["CounterEcho"]), []).append(m)
    pickoffs: dict[int, list[tuple[float, dict]]] = {}
    for m in log:
        if not m.is_rx and m.arbitration_id == pick.frame_id and len(m.data) == pick.message.length:
            v = decode(m, pick)
            if v is not None and pick.crc_ok(m.data, emu.get("run_nonce")):
                pickoffs.setdefault(int(v["Counter"]), []).append((m.timestamp, v))

    c = round(PROBES["resend"][0] * CYCLE_HZ)
    got = answers.get(c, [])
    # the same command: every signal but the E2E header (each answer is a new frame, docs/firmware.md section 4)
    same = len({tuple((k, v) for k, v in decode(m, forcer).items() if not k.startswith("E2e")) for m in got}) == 1
    r["resend"] = _verdict(len(got) >= 2 and same, f"cycle {c}: {len(got)} answers, "
                           f"{'the same' if same else 'different'} command")
    for clause in ("e2e_crc", "e2e_counter"):
        # the cycle's frames as they went out: the spoiled one first (its counter bits may be the corrupted
        # ones), then the clean re-sent ones: the first answer must come after the first clean one
        c = round(PROBES[clause][0] * CYCLE_HZ)
        clean = sorted(t for t, _ in pickoffs.get(c, []))
        if len(clean) < 1 + (clause == "e2e_counter"):
            r[clause] = _verdict(False, f"cycle {c}: the spoiled frame was answered (no re-send was needed)")
            continue
        resent_at = clean[1] if clause == "e2e_counter" else clean[0]
        if not answers.get(c):
            r[clause] = _verdict(False, f"cycle {c}: never answered")
            continue
        ok = min(m.timestamp for m in answers[c]) >= resent_at
        r[clause] = _verdict(ok, f"cycle {c}: first answer {'after' if ok else 'before'} the clean re-sent frame")
    resent = 0
    window = 0
    for a, b, _ in FOREIGN:
        for k in range(round(a * CYCLE_HZ), round(b * CYCLE_HZ)):
            window += 1
            resent += len(pickoffs.get(k, [])) > 1
    r["foreign"] = _verdict(done and resent <= FOREIGN_RESENT_LIMIT * window,
                            f"{resent} of {window} cycles re-sent while foreign frames were on the bus")
    for clause, expect in (("sign_amplitude", ("f_as", +1)), ("sign_quadrature", ("f_qc", -1)),
                           ("sign_angle", ("f_qs", +1)), ("sign_nco", ("nco", -1))):
        k = round(PROBES[clause][0] * CYCLE_HZ)
        d = _response(k, answers, pickoffs, forcer)
        if d is None:
            r[clause] = _verdict(False, f"cycle {k}: no answer to compare")
            continue
        name, sign = expect
        delta, scale = d[name], d["scale"][name]
        if clause == "sign_angle" and abs(delta) <= 1e-6 * max(scale, 1.0):
            r[clause] = {"result": "n/a", "detail": "f_qs does not respond to theta: no theta-hold loop"}
            continue
        r[clause] = _verdict(delta * sign > 0, f"{name} changed by {delta:+.6g} (expected sign {sign:+d})")
    return r


def _pattern_forces(v: dict, theta: float) -> dict[str, float]:
    """f_as, f_qc, f_qs of a forcer frame's x/y amplitudes (:func:`hrg_wire.conventions.pattern_forces`)."""
    f_as, f_qc, f_qs = conventions.pattern_forces(theta, v["Fxc"], v["Fxs"], v["Fyc"], v["Fys"])
    return {"f_as": f_as, "f_qc": f_qc, "f_qs": f_qs, "nco": v["NcoFreqOffset"]}


def _response(k: int, answers, pickoffs, forcer) -> dict | None:
    """The change of the pattern-frame command from cycle k to k+1: the step applied at the start of k shows
    first in the pickoff of k+1 (the mean over cycle k, docs/firmware.md section 3)."""
    out = []
    for cyc in (k, k + 1):
        if not answers.get(cyc) or not pickoffs.get(cyc):
            return None
        v = forcer.decode(answers[cyc][-1])
        p = pickoffs[cyc][0][1]
        theta = conventions.pattern_angle(conventions.slow_variables(p["Cx"], p["Sx"], p["Cy"], p["Sy"]))
        out.append(_pattern_forces(v, theta))
    delta = {n: out[1][n] - out[0][n] for n in out[0]}
    delta["scale"] = {n: abs(out[0][n]) for n in out[0]}
    return delta


def _read_log(path: Path) -> list[can.Message]:
    try:
        return list(can.LogReader(str(path)))
    except Exception:  # noqa: BLE001 -- a missing or cut log: the clauses that need it fail
        return []


def format_table(results: dict[str, dict[str, Any]]) -> str:
    rows = [f"{'clause':16s} {'§':5s} {'result':8s} detail", "-" * 100]
    rows += [f"{c:16s} {r['section']:5s} {r['result']:8s} {r['detail']}" for c, r in results.items()]
    return "\n".join(rows)
