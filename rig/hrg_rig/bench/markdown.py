"""BENCHMARKS.md from the rows of a run (:mod:`.record`): the goals with measured figure, load and status,
then every path's table, and where the time goes."""

from __future__ import annotations

from .goals import CYCLE_HZ, GOALS
from .record import BUSY_SHARE, rows

LATENCY_KEYS = ("p50_us", "p99_us", "p99.9_us", "max_us")


def _f(x, fmt="{:.1f}"):
    return "–" if x is None else fmt.format(x)


def _busy(r: dict) -> str:
    """A marker for figures measured while other jobs took a share of the CPUs."""
    share = r.get("foreign_cpu_share")
    return f" ⚠ other jobs used {100 * share:.0f} % of the CPUs" if share is not None and share > BUSY_SHARE else ""


def _load(r: dict) -> str:
    """The 1-minute load average a row was measured at (rows of runs before it was recorded: "–")."""
    return _f(r.get("loadavg_1min"), "{:.2f}")


def _sw(r: dict) -> str:
    """A round trip row's context switches per round trip, slept / preempted."""
    sw = r.get("switches_per_rtt") or {}
    return f"{_f(sw.get('voluntary'), '{:.2f}')} / {_f(sw.get('involuntary'), '{:.2f}')}"


def _met(ok) -> str:
    return "met" if ok else "**not met**"


def markdown(a, elapsed_s: float) -> str:
    m = rows("machine")[0]
    L = ["# Benchmarks", "",
         f"Written by `scripts/bench{' ' + ' '.join(a.argv) if a.argv else ''}` on {m['date']} "
         f"(git {m['git']}), in {elapsed_s:.0f} s.  Every figure below is a median over the "
         "repeats of this one run, on this machine; ratios are between figures of this run.  The JSON lines the "
         "script prints have every number, including the individual runs.", "",
         "## Machine", "",
         f"- nproc {m['nproc']} (affinity {m['affinity']}), CPU `{m['cpu']}`, kernel {m['kernel']}",
         f"- python {m['python']}, numpy {m['numpy']}, python-can {m['python_can']}, cantools {m['cantools']}",
         f"- load average at start {', '.join(f'{x:.2f}' for x in m['loadavg_start'])}; at end "
         f"{', '.join(f'{x:.2f}' for x in m.get('loadavg_end', []))}; other jobs used "
         f"{_f(None if m.get('foreign_cpu_share') is None else 100 * m['foreign_cpu_share'], '{:.0f}')} % of the "
         "CPUs over the whole run"
         + ("  **(busy host: figures are pessimistic and noisy)**"
            if (m.get("foreign_cpu_share") or 0) > BUSY_SHARE else ""),
         f"- rows marked ⚠ were measured while other jobs used more than {100 * BUSY_SHARE:.0f} % of the CPUs "
         "(all CPUs' wall time minus /proc/stat idle time, minus this script's and its children's CPU time): on a "
         "shared host they are pessimistic",
         "- on a virtual machine the same figure can vary by up to ~1.7x between runs even with no other job in the "
         "guest (the hypervisor's other guests; seen on the reference VM): compare figures within one run", ""]

    L += ["## Goals (issues 4, 11 and 21)", "",
          "Load = the host's 1-minute load average when the row was measured (2 CPUs).", "",
          "| goal | measured | load | status |", "|---|---|---|---|"]

    def goal(text: str, measured: str, r: dict, status: str) -> None:
        L.append(f"| {text}{_busy(r)} | {measured} | {_load(r)} | {status} |")

    tr = rows("transport_rtt", interface="localbus")
    udp_rtt = rows("transport_rtt", interface="udp_multicast")
    if tr:
        r = tr[0]
        goal(f"bare round trip of the embedded bus ≤ {GOALS['rtt_us']:g} µs (median)",
             f"localbus **{_f(r['median_us'])} µs** (medians of {r['repeats']} runs: {r['runs']}); python-can's "
             f"udp_multicast {_f(udp_rtt[0]['median_us'] if udp_rtt else None)} µs", r, _met(r['meets_goal']))
    ls = rows("lockstep", interface="localbus", config="pi")
    if ls:
        r = ls[0]
        paired = f"; each loop over the round trip measured just before it: {r['ratios_paired']}" \
            if r.get("ratios_paired") else ""
        goal(f"lock-step per cycle ≤ {GOALS['lockstep_ratio']}x its own bare round trip, 2 kHz",
             f"{_f(r['per_cycle_us'])} µs per cycle (medians of {r['repeats']} runs: {r['runs_per_cycle_us']}) = "
             f"**{_f(r['ratio_to_rtt'], '{:.2f}')}x** localbus's {_f(r['rtt_us'])} µs{paired}", r,
             _met(r['meets_goal']) + " (profile below)" * (not r['meets_goal']))
    dl = [r for r in rows("default_loop", where="host") if r.get("harness_wall_s")]
    if dl:
        r = dl[0]
        goal(f"the default loop (`hrg-run loop`, {r['sim_s']:g} s) ≥ {GOALS['default_realtime']:g}x real time, "
             "start-up included", f"{_f(r['harness_wall_s'])} s wall (runs {r['runs_wall_s']}) = "
             f"**{_f(r['harness_realtime_factor'], '{:.2f}')}x** (the emulator's loop alone "
             f"{_f(r['realtime_factor'], '{:.2f}')}x)", r, _met(r['meets_goal']))
    lp = rows("lockstep_parallel")
    if lp:
        r = lp[0]
        lost = r["frames_lost"]
        goal(f"zero frames lost, two loops at once (4 processes on {m['nproc']} CPUs)",
             f"frames lost {lost}, lock-step re-sends {r['resent']} ({r.get('repeats', 1)} runs of two "
             f"{r['sim_s']:g} s loops)", r, _met(bool(lost) and all(x == 0 for x in lost)))
    ns = rows("default_loop", where="unshare -rn")
    if ns:
        r = ns[0]
        text = "the default loop in a network namespace without interfaces (`unshare -rn`)"
        if r.get("harness_wall_s"):
            ran = all(x == 0 for x in r["exits"]) and r["complete"]
            goal(text, f"{'every cycle run' if r['complete'] else 'cycles missing'}, exits {r['exits']}, locked "
                 f"{r['locked']}, {_f(r['harness_wall_s'])} s wall = {_f(r['harness_realtime_factor'], '{:.2f}')}x",
                 r, _met(ran))
        else:
            goal(text, str(r.get("reason") or r.get("status")), r, "not measured")
    pp = rows("paper_observer")
    if pp and pp[0].get("status") == "error":
        r = pp[0]
        goal(f"paper observer scenario (120 s, 2 kHz) ≥ {GOALS['paper_realtime']:g}x real time, two processes",
             f"the run failed: {r.get('error')}", r, "not measured")
    elif pp and pp[0].get("realtime_factor"):
        r = pp[0]
        goal(f"paper observer scenario (120 s, 2 kHz) ≥ {GOALS['paper_realtime']:g}x real time, two processes",
             f"{_f(r['harness_wall_s'])} s wall for {r['scenario']['run.duration_s']:g} s = "
             f"**{_f(r['harness_realtime_factor'], '{:.2f}')}x** (start-up included; emulator loop alone "
             f"{_f(r['realtime_factor'], '{:.2f}')}x)", r, _met(r['meets_goal']))
    dc = rows("direct_calls", config="pi", model="averaged", wire_quantisation=False)
    if dc:
        best = dc[0]
        obs = rows("direct_calls", config="paper_observers_compensation", model="averaged", wire_quantisation=False)
        goal(f"in-process fast path ≥ {GOALS['inprocess_realtime']:g}x real time",
             f"direct calls of the two cores, PI controller: **{_f(best['realtime_factor'])}x** "
             f"({_f(best['per_cycle_us'], '{:.2f}')} µs/cycle); with the paper observers + compensation: "
             f"**{_f(obs[0]['realtime_factor'] if obs else None)}x** "
             f"({_f(obs[0]['per_cycle_us'] if obs else None, '{:.2f}')} µs/cycle)", best,
             f"{_met(best['meets_goal'])} for the PI controller; {_met(bool(obs) and obs[0]['meets_goal'])} with "
             "observers (controller step, see Cores)")
    cp = rows("plant_step", model="carrier")
    cd = rows("direct_calls", model="carrier")
    if cp and cd:
        const, ramp = cp[0], cp[-1]
        goal(f"carrier-resolved model ≥ {GOALS['carrier_realtime']:g}x real time",
             f"closed loop, direct calls, PI controller: **{_f(cd[0]['realtime_factor'])}x** "
             f"({_f(cd[0]['per_cycle_us'], '{:.2f}')} µs/cycle); the model alone **{_f(const['sim_s_per_wall_s'])}x**; "
             f"under a rate ramp **{_f(ramp['sim_s_per_wall_s'])}x**", cd[0],
             f"{_met(cd[0]['meets_goal'])} (closed loop, constant rate); {_met(ramp['meets_goal'])} for the model "
             "under a ramp")
    steps_ = {r["config"]: r for r in rows("controller_step")}
    imp = steps_.get("improved (compiled)")
    if imp and "goal_us" in imp:
        goal(f"the controller's step with the improved estimator ≤ {imp['goal_us']:g} µs (compiled)",
             f"**{_f(imp['median_call_us'], '{:.2f}')} µs** median call ({_f(imp['per_cycle_us'], '{:.2f}')} µs per "
             f"cycle; plain Python {_f(steps_.get('improved', {}).get('per_cycle_us'), '{:.1f}')} µs)", imp,
             _met(imp["meets_goal"]) + " (below)" * (not imp["meets_goal"]))
    _wire_goals(goal)
    L.append("")
    L.append("A campaign's gyro-seconds per wall second per core (issue 21: ≥ 2000) is `scripts/bench_campaign`'s "
             "figure, in its section at the end.")
    L.append("")

    L += ["## Two processes, lock-step, 2 kHz", "",
          "Per cycle = the emulator's own loop wall time / cycles (process start-up excluded); the harness "
          "factor includes start-up (~1 s).", "",
          "| path | per cycle [µs] | x real time | bare RTT [µs] | per cycle / RTT | load |", "|---|---|---|---|---|---|"]
    for r in rows("lockstep"):
        L.append(f"| {r['interface']}, {r['config']} ({r.get('repeats')} x {r.get('sim_s'):g} s){_busy(r)} | "
                 f"{_f(r['per_cycle_us'])} | {_f(r['realtime_factor'], '{:.2f}')} | {_f(r['rtt_us'])} | "
                 f"{_f(r['ratio_to_rtt'], '{:.2f}')} | {_load(r)} |")
    for r in rows("paper_observer"):
        if r.get("per_cycle_us"):
            L.append(f"| localbus, paper observer scenario (1 x {r['scenario']['run.duration_s']:g} s){_busy(r)} | "
                     f"{_f(r['per_cycle_us'])} | {_f(r['realtime_factor'], '{:.2f}')} | – | – | {_load(r)} |")
    for r in rows("lockstep_parallel"):
        L.append(f"| localbus, two loops at once (4 processes){_busy(r)} | "
                 f"{' / '.join(_f(x) for x in r['per_cycle_us'])} | "
                 f"{' + '.join(_f(x, '{:.2f}') for x in r['realtime_factor_each'])} = {_f(r['realtime_factor_total'], '{:.2f}')} "
                 f"(one loop alone: {_f(r['single_loop_realtime_factor'], '{:.2f}')}) | – | – | {_load(r)} |")
    sc = rows("socketcan")
    if sc and sc[0].get("status") == "skipped":
        L.append(f"| socketcan | skipped: {sc[0]['reason']} | | | | |")
    elif sc:
        r = sc[0]
        L.append(f"| socketcan {r['channel']} | {_f(r['per_cycle_us'])} | {_f(r['realtime_factor'], '{:.2f}')} | "
                 f"{_f(r['rtt_us'])} | {_f(r['ratio_to_rtt'], '{:.2f}')} | {_load(r)} |")
    L.append("")
    L += ["Bare transport round trip (20-byte frame out, 24-byte frame back, two processes):", "",
          "| bus | median [µs] | p10 | p90 | p99 | runs (medians) | context switches per round trip, slept / preempted "
          "| load |", "|---|---|---|---|---|---|---|---|"]
    for r in rows("transport_rtt") + rows("transport_floor"):
        L.append(f"| {r.get('interface', 'floor')}: {r['what']}{_busy(r)} | {_f(r['median_us'])} | {_f(r['p10_us'])} | "
                 f"{_f(r['p90_us'])} | {_f(r.get('p99_us'))} | {r['runs']} | {_sw(r)} | {_load(r)} |")
    L.append("")
    for r in rows("transport_parts"):
        L += [f"Per call, in one process, warm, nobody waiting (no wake-up in these){_busy(r)}, load {_load(r)}: "
              f"localbus `send` {r['localbus_send_us']:.2f} µs, `recv` {r['localbus_recv_us']:.2f} µs; of them the "
              f"datagram's `wire.pack` {r['wire_pack_us']:.2f} µs and `wire.unpack` {r['wire_unpack_us']:.2f} µs "
              f"(a python-can Message alone {r['message_us']:.2f} µs); raw AF_UNIX send + recv of the same datagram "
              f"{r['raw_send_recv_us']:.2f} µs.", ""]

    L += ["## In one process", "", "| path | per cycle [µs] | x real time | load |", "|---|---|---|---|"]
    for r in rows("direct_calls"):
        L.append(f"| direct calls, {r['config']}{', carrier model' if r['model'] == 'carrier' else ''}"
                 f"{', wire quantisation' if r['wire_quantisation'] else ''}{_busy(r)} | "
                 f"{_f(r['per_cycle_us'], '{:.2f}')} | {_f(r['realtime_factor'])} | {_load(r)} |")
    for r in rows("nodes_no_transport"):
        L.append(f"| both bus nodes, one thread, in-memory bus (no transport), {r['config']}{_busy(r)} | "
                 f"{_f(r['per_cycle_us'], '{:.2f}')} | {_f(r['realtime_factor'])} | {_load(r)} |")
    for r in rows("inprocess_virtual"):
        L.append(f"| two nodes, two threads, virtual bus{_busy(r)} | {_f(r['per_cycle_us'], '{:.2f}')} | "
                 f"{_f(r['realtime_factor'], '{:.2f}')} | {_load(r)} |")
    L.append("")

    L += ["## Cores", "", "| what | per cycle [µs] | sim-s per wall-s | load |", "|---|---|---|---|"]
    for r in rows("plant_step"):
        if r.get("status") == "pending":
            L.append(f"| plant, {r['model']}: {r['what']} | pending | | {_load(r)} |")
        else:
            L.append(f"| plant, {r['model']}: {r['what']} | {_f(r['per_cycle_us'], '{:.2f}')} | "
                     f"{_f(r['sim_s_per_wall_s'], '{:.0f}')} | {_load(r)} |")
    for r in rows("controller_step"):
        if r.get("per_cycle_us") is not None:
            L.append(f"| controller step, {r['config']}: {r['what']} | {_f(r['per_cycle_us'], '{:.2f}')} "
                     f"(median call {_f(r['median_call_us'], '{:.2f}')}) | {_f(r['sim_s_per_wall_s'], '{:.0f}')} | {_load(r)} |")
    L.append("")
    L += ["Codec, per call [µs] (the nodes use the struct path where the DBC layout allows; cantools otherwise):", "",
          "| frame | path | encode | decode | cantools encode | cantools decode | speed-up enc / dec | load |",
          "|---|---|---|---|---|---|---|---|"]
    for r in rows("codec"):
        L.append(f"| {r['message']} | {r['path']} | {_f(r['struct_encode_us'], '{:.2f}')} | {_f(r['struct_decode_us'], '{:.2f}')} | "
                 f"{_f(r['cantools_encode_us'], '{:.2f}')} | {_f(r['cantools_decode_us'], '{:.2f}')} | "
                 f"{_f(r['encode_speedup'], '{:.1f}')} / {_f(r['decode_speedup'], '{:.1f}')} | {_load(r)} |")
    L.append("")

    rt = rows("realtime")
    if rt:
        L += [f"## Real time ({rt[0].get('duration_s', 0):g} s per rate, two processes, localbus)", "",
              "Counts from `frames.emulator` of the summary.  The run starts with a handshake (pickoff 0 re-sent "
              "until the controller's first answer, which is tick 0), so start-up ticks (unanswered ticks "
              "before that answer) are 0 unless cycle 0 went silent.  From that answer on (steady state): "
              "missing = ticks without the answer to the previous pickoff (the command held), as a share of "
              "the steady-state ticks; late = answers after their tick; sends dropped = frames the bus could "
              "not take at once while the clock ran (`frames.tx_dropped`).", "",
              "Latency: per cycle, the pickoff frame's send to the forcer frame's arrival at the emulator "
              "(`hrg_emulator.stopwatch`; kernel receive time stamps on udp_multicast and SocketCAN, one monotonic clock on localbus), over the whole run.", "",
              "| cycle rate | cycles | start-up ticks | steady-state ticks | missing | late | sends dropped | "
              "latency p50 / p99 / p99.9 / max [µs] | final Li | load |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for r in rt:
            if r.get("cycles"):
                frac = r.get("missing_fraction")
                L.append(f"| {r['cycle_hz']} Hz{_busy(r)} | {r['cycles']} | {r.get('startup_unanswered')} | "
                         f"{r.get('steady_ticks')} | {r['missing']} ({_f(None if frac is None else 100 * frac, '{:.3f}')} %) | "
                         f"{r['late']} | {_f(r.get('tx_dropped'), '{}')} | {' / '.join(_f((r.get('latency') or {}).get(k), '{:.0f}') for k in LATENCY_KEYS)} | "
                         f"{_f(r['final_Li'], '{:.1e}')} | {_load(r)} |")
            else:
                L.append(f"| {r['cycle_hz']} Hz | error | | | | | | | | {_load(r)} |")
        L.append("")

    L += latency()
    L += gaps(m)
    L += ["## Where the time goes", ""]
    if ls and ls[0].get("rtt_us"):
        r = ls[0]
        nodes = rows("nodes_no_transport", config="pi")
        emu = rows("plant_step", what="GyroEmulator.sense + advance (electronics + plant)")
        ctl = rows("controller_step", config="pi")
        cod = {x["message"]: x for x in rows("codec")}
        parts = []
        if emu:
            parts.append(f"plant + electronics {emu[0]['per_cycle_us']:.1f} µs")
        if ctl:
            parts.append(f"controller step {ctl[0]['per_cycle_us']:.1f} µs")
        if "HRG_PICKOFF" in cod and "HRG_FORCER" in cod:
            c = cod["HRG_PICKOFF"]["struct_encode_us"] + cod["HRG_PICKOFF"]["struct_decode_us"] + \
                cod["HRG_FORCER"]["struct_encode_us"] + 2 * cod["HRG_FORCER"]["struct_decode_us"]
            parts.append(f"codec {c:.1f} µs (pickoff encode + decode, forcer encode + 2 decodes)")
        L.append(f"A lock-step cycle ({r['per_cycle_us']:.1f} µs) is one bare round trip of the same transport "
                 f"({r['rtt_us']:.1f} µs) plus {r['per_cycle_us'] - r['rtt_us']:.1f} µs of CPU work on the critical "
                 "path."
                 + (f"  Both nodes together, without any transport, take {nodes[0]['per_cycle_us']:.1f} µs per cycle "
                    "(one thread, in-memory bus)" if nodes else "")
                 + "; of that, measured warm in isolation: " + ", ".join(parts)
                 + "; the rest is the nodes' bookkeeping (Port, python-can Message objects, the bus's packing, trace, status and "
                 "telemetry frames).  The cores alone (direct calls) are the in-process figure above.")
        L.append("")
        cp = rows("cycle_profile")
        if cp and cp[0].get("consistent"):
            c = cp[0]
            med_ = {k[:-3]: v["p50"] for k, v in c.items() if k.endswith("_us") and isinstance(v, dict)}
            replies = med_["controller_reply"] + med_["emulator_reply"]
            L.append(f"Profile of the lock-step cycle (`hrg_rig.bench.cycle`: every send and receive of both "
                     f"processes time-stamped with the shared monotonic clock, one {c['sim_s']:g} s run{_busy(c)}), "
                     f"medians: hop emulator → controller {med_['hop_emulator_to_controller']:.1f} µs, the controller's "
                     f"reply (pickoff in: E2E check, decode, PI step, encode) {med_['controller_reply']:.1f} µs, hop back "
                     f"{med_['hop_controller_to_emulator']:.1f} µs, the emulator's reply (forcer in: E2E check, decode, "
                     f"plant step, encode) {med_['emulator_reply']:.1f} µs; cycle {med_['cycle']:.1f} µs median, "
                     f"{c['mean_cycle_us']:.1f} µs mean.  The two hops are the bare round trip; the replies "
                     f"({replies:.1f} µs) are what a lock-step cycle adds to it, so per cycle / RTT ≤ "
                     f"{GOALS['lockstep_ratio']} needs the two replies within half a round trip: the faster the bus, "
                     "the harder that ratio.  What the replies are: the plant step and the PI step (Cores above), "
                     "the codec (a frame encode is half python-can Message building), Port and the bus's send "
                     "(packing, one sendto).")
            L.append("")
        if cp and cp[0].get("per_cycle"):
            L += [f"The nodes' own counters over that run (getrusage from each node's first send to its bus's "
                  f"shutdown), per cycle{_busy(cp[0])}, load {_load(cp[0])}:", "",
                  "| node | user CPU [µs] | system CPU [µs] | voluntary switches (slept) | involuntary (preempted) |",
                  "|---|---|---|---|---|"]
            for node, x in cp[0]["per_cycle"].items():
                L.append(f"| {node} | {x['user_cpu_us']:.1f} | {x['system_cpu_us']:.1f} | "
                         f"{x['voluntary_switches']:.3f} | {x['involuntary_switches']:.3f} |")
            L.append("")
        cpr = rows("cycle_cprofile")
        if cpr:
            c = cpr[0]
            L += [f"cProfile of each node over a second such run ({c['sim_s']:g} s, mean cycle {c['mean_cycle_us']:.1f} "
                  "µs under the profiler; its overhead inflates every call alike, so the shares are the figure), "
                  f"load {_load(c)}: own time per cycle", ""]
            for node in ("emulator", "controller"):
                if node in c:
                    x = c[node]
                    L += [f"| {node}: function (profiled {x['profiled_us_per_cycle']:.1f} µs per cycle) | own [µs] | "
                          "share | calls per cycle |", "|---|---|---|---|"]
                    L += [f"| `{t['function']}` | {t['own_us_per_cycle']:.2f} | {100 * t['share']:.1f} % | "
                          f"{t['calls_per_cycle']:g} |" for t in x["top"]]
                    L.append("")
        cores = {r["config"]: r for r in rows("controller_step")}
        py, cc = cores.get("paper_observers_compensation"), cores.get("paper_observers_compensation (compiled)")
        if py and cc:
            L.append(f"In one process with the paper observers, the controller step in plain Python ({py['per_cycle_us']:.1f} "
                     f"µs per cycle) is the gap to 50x: the observer update (`observer.paper_step`: the model f(x, u, "
                     "p) of eq. 7 at mid-cycle, phi and Phi of eq. 11-12 for both pairs, about 20 Python calls and a "
                     "few hundred float operations per cycle, no single hot spot).  Compiled (`run.compiled`, the "
                     f"nodes' default where numba is installed) the same step takes {cc['per_cycle_us']:.1f} µs (Cores "
                     "above); the direct-call rows run the plain-Python cores, the reference.")
            L.append("")
        L.append("Real time: without `--rt` the steady-state misses are not the nodes' work but wake-ups and "
                 "preemptions (both nodes poll between frames, the cyclic GC paused).  With `--rt` (SCHED_FIFO, "
                 "memory locked, a CPU per node) nothing of this host's own runs before the nodes, yet the "
                 "wake-up lateness still reaches milliseconds (the `--rt` table above): the vCPU itself was not "
                 "running -- the hypervisor's other guests (steal) -- which no process in the guest can shorten.  "
                 "On a kernel with PREEMPT_RT, an isolated core and no hypervisor the same loop has a bounded "
                 "wake-up (README, \"Real time\").")
        L.append("")
        L.append("The embedded bus (`localbus/`, python-can interface `localbus`): one AF_UNIX datagram per frame "
                 "and member; a node's receive polls up to `poll_us` = 300 µs before it sleeps, paused while the "
                 "process waits for a CPU (`can_localbus.polling`).  Why poll: measured by hand on the quiet reference "
                 "VM (2026-12-15, no other job), sleeping at once gave a round trip of ~90 µs and a lock-step cycle "
                 "of ~170 µs (a halted idle vCPU is woken through the hypervisor: ~45 µs per hop), polling ~7 µs "
                 "per hop; under load, with the CPUs busy, sleeping costs ~20 µs per round trip and polling pauses.  "
                 "python-can's udp_multicast (rows above) is as python-can ships it.")
    L.append("")
    return "\n".join(L) + "\n"


def gaps(m: dict) -> list[str]:
    """The goals not met (issues 11, 21): where the microseconds go, from this run's rows, what would close it."""
    L = ["## Where the goals' microseconds go", ""]
    tr, fl = rows("transport_rtt", interface="localbus"), {r["poll"]: r for r in rows("transport_floor")}
    pa, cp = rows("transport_parts"), rows("cycle_profile")
    if tr and fl.get(True) and pa:
        r, f, x = tr[0], fl[True], pa[0]
        lib = 2 * (x["localbus_send_us"] + x["localbus_recv_us"])
        raw = 2 * x["raw_send_recv_us"]
        rest = r["median_us"] - f["median_us"] - (lib - raw)
        sleeping = f" ({fl[False]['median_us']:.1f} µs sleeping in recv)" if fl.get(False) else ""
        L.append(f"**Round trip** ({'met' if r['meets_goal'] else 'not met'}: {r['median_us']:.1f} µs against "
                 f"{GOALS['rtt_us']:g}).  The same round trip over raw AF_UNIX datagrams between two Python "
                 f"processes, polling as localbus does, takes {f['median_us']:.1f} µs{sleeping}: that is the floor "
                 f"on this host (four syscalls, the peer noticing the datagram).  Per round trip localbus and "
                 f"python-can run two sends and two receives, {lib:.1f} µs of Python measured warm in one process "
                 f"against {raw:.1f} µs for the raw syscalls: {lib - raw:.1f} µs over the floor (the datagram's "
                 f"pack, its unpack into a python-can Message, the member and poll checks).  Floor + that = "
                 f"{f['median_us'] + lib - raw:.1f} µs; the remaining {rest:.1f} µs are not attributed to code (the "
                 "polling loop's sched_yield and readiness checks between tries, cache and scheduling effects of two "
                 "processes).  What would close it: at most "
                 f"{max(GOALS['rtt_us'] - f['median_us'], 0) / 4:.1f} µs of work per send and per receive, i.e. a "
                 "receive that builds the Message without python-can's per-field `__init__`, no per-frame "
                 "membership check on send, and a poll that tries `recv` itself (no separate readiness call); "
                 "in Python the floor leaves little room, a compiled fast path would have it.")
        L.append("")
    ls = rows("lockstep", interface="localbus", config="pi")
    if ls and ls[0].get("rtt_us") and cp and cp[0].get("consistent"):
        r, c = ls[0], cp[0]
        med_ = {k[:-3]: v["p50"] for k, v in c.items() if k.endswith("_us") and isinstance(v, dict)}
        budget = (GOALS["lockstep_ratio"] - 1.0) * r["rtt_us"]
        replies = med_["controller_reply"] + med_["emulator_reply"]
        emu = rows("plant_step", what="GyroEmulator.sense + advance (electronics + plant)")
        ctl = rows("controller_step", config="pi")
        cores = (emu[0]["per_cycle_us"] + ctl[0]["per_cycle_us"]) if emu and ctl else None
        cpu = c.get("per_cycle") or {}
        cpu_text = "; ".join(f"{n} {v['user_cpu_us'] + v['system_cpu_us']:.1f} µs CPU per cycle, "
                             f"{v['voluntary_switches']:.2f} sleeps and {v['involuntary_switches']:.2f} preemptions"
                             for n, v in cpu.items())
        L.append(f"**Lock-step ratio** ({'met' if r['meets_goal'] else 'not met'}: {r['ratio_to_rtt']:.2f}x).  "
                 f"≤ {GOALS['lockstep_ratio']}x a round trip of {r['rtt_us']:.1f} µs leaves {budget:.1f} µs per cycle "
                 f"for both nodes' replies together; their medians are {replies:.1f} µs (controller "
                 f"{med_['controller_reply']:.1f}, emulator {med_['emulator_reply']:.1f}), the two hops "
                 f"{med_['hop_emulator_to_controller'] + med_['hop_controller_to_emulator']:.1f} µs, the cycle "
                 f"{med_['cycle']:.1f} µs median and {c['mean_cycle_us']:.1f} µs mean (instrumented run)."
                 + (f"  The cores alone, warm, take {cores:.1f} µs (plant + electronics, PI step: Cores below), "
                    f"{'more' if cores > budget else 'less'} than the whole budget." if cores is not None else "")
                 + (f"  Counters: {cpu_text}." if cpu_text else "")
                 + "  The cProfile tables below name the rest (codec, E2E, Port, python-can Message, localbus "
                 "send and receive).  What would close it: the replies within the budget, i.e. compiled cores "
                 "(numba or C) and a node path that builds no python-can Message per frame; the ratio is "
                 "hardest on the fastest bus (against python-can's udp_multicast round trip the same cycle "
                 "is a smaller multiple).")
        L.append("")
    st = {r["config"]: r for r in rows("controller_step")}
    imp, pic = st.get("improved (compiled)"), st.get("pi (compiled)")
    if imp and pic and "goal_us" in imp and not imp["meets_goal"]:
        L.append(f"**Controller step** (not met: {imp['median_call_us']:.2f} µs against {imp['goal_us']:g}).  The "
                 f"compiled PI step alone costs {pic['median_call_us']:.2f} µs a call, where the campaign kernel runs "
                 "the same compiled loops in ~0.3 µs a cycle (its `cycle` rows): the rest of a call is its "
                 "boundary -- numba's dispatcher unboxing the call's 19 arguments (13 arrays: parameters, state, "
                 "normal equations, codec tables), and the command and readout built as NamedTuples from the "
                 f"output array.  The estimator's own compiled work is the difference, "
                 f"{imp['median_call_us'] - pic['median_call_us']:.2f} µs.  What would close it: fewer, larger "
                 "arguments (one state buffer), or the node's whole receive-step-send cycle inside one compiled "
                 "call so the boundary is crossed once per frame, not per step.")
        L.append("")
    wl = [r for r in rows("wire_latency") if r.get("status") != "error"]
    if wl and not wl[0]["meets_goal"]:
        r = wl[0]
        over = r["timed"]["p50_us"] - r["predicted_p50_us"]
        over10 = r["timed"]["p10_us"] - r["bare"]["p10_us"] - r["frames_wire_us"]
        L.append(f"**Round trip on an emulated 1M/5M bus** (not met: {100 * r['error']:+.1f} %).  The timed round "
                 f"trip is {over:.1f} µs above bare + the two frames' wire time at the median ({over10:.1f} µs at "
                 "p10), about half of that per frame.  cProfile of both ends (5000 round trips of these frames, "
                 "measured apart on 2026-12-25, shared host; the profiler inflates every call alike) names it: "
                 "per round trip each end takes the channel's lock (`fcntl.flock` on the /dev/shm schedule, "
                 "`can_localbus.schedule`) 4 times, and blocks there while the other end holds it; and per frame "
                 "it computes the frame's exact bit stream in Python (`bittime.wire_bits`, ~8-10 µs profiled: "
                 "stuff bits from the actual bits, the CRC), settles the schedule (`settle`, 3 calls) and reads "
                 "the frames' ends (`ends`), ~35 µs profiled per frame and side, none of which runs without wire "
                 "time.  What would close it: the bit count compiled or table-driven (the CRC by bytes), one lock "
                 "per frame instead of two.")
        L.append("")
    dl = [x for x in rows("default_loop", where="host") if x.get("harness_wall_s")]
    if dl and dl[0].get("per_cycle_us"):
        r = dl[0]
        cycles = round(r["sim_s"] * CYCLE_HZ)
        startup = r["harness_wall_s"] - cycles * r["per_cycle_us"] * 1e-6
        allowed = r["sim_s"] / GOALS["default_realtime"]
        per = (allowed - startup) / cycles * 1e6
        L.append(f"**Default loop** ({'met' if r['meets_goal'] else 'not met'}: {r['harness_realtime_factor']:.2f}x).  "
                 f"{r['harness_wall_s']:.1f} s wall = start-up and shut-down {startup:.1f} s (two Python processes "
                 f"importing numpy, scipy, python-can, cantools; the DBC; results, traces, plot) + {cycles} cycles "
                 f"x {r['per_cycle_us']:.1f} µs.  {GOALS['default_realtime']:g}x is {allowed:.1f} s: "
                 + (f"with this start-up, {per:.1f} µs per cycle -- the lock-step cycle above is the gap; the "
                    f"start-up alone is {100 * startup / allowed:.0f} % of the budget." if per > 0 else
                    "the start-up alone is more."))
        L.append("")
    return L


def latency_rt() -> list[str]:
    """``hrg-run latency --rt`` beside the same without ``--rt`` (issue 21's goals, :data:`.goals.GOALS`)."""
    by = {(r["cycle_hz"], bool(r.get("rt"))): r for r in rows("latency") if r.get("cycle_hz")}
    rates = sorted({hz for hz, rt in by if rt})
    if not rates:
        return []
    L = ["### With `--rt` (SCHED_FIFO, memory locked, a CPU per node; README, \"Real time\")", "",
         "Goals (issue 21): deadline misses < 1e-4 at 1 and 2 kHz, < 1e-3 at 4 kHz with `--rt`; the worst answer "
         "latency < one cycle at 2 kHz.", "",
         "| cycle rate | misses without `--rt` | misses with `--rt` | goal | answer p50 / p99.9 / max without | "
         "with [µs] | wake-up lateness p50, max without / with [µs] | load |", "|---|---|---|---|---|---|---|---|"]

    def misses(r):
        if r is None:
            return "–"
        return f"{r['deadline_misses']} of {r['deadline_cycles']} ({_f(r.get('missing_fraction'), '{:.1e}')})"

    def answer(r):
        q = (r or {}).get("pooled") or {}
        return " / ".join(_f(q.get(k), "{:.0f}") for k in ("p50_us", "p99.9_us", "max_us"))

    def wake(r):
        w = ((r or {}).get("timing") or {}).get("wake_late") or {}
        return f"{_f(w.get('p50_us'), '{:.0f}')}, {_f(w.get('max_us'), '{:.0f}')}"

    for hz in rates:
        plain, rt = by.get((hz, False)), by[(hz, True)]
        met = {True: "met", False: "**not met**", None: "–"}[rt.get("missing_met")]
        worst = (f"; worst answer {_f(rt.get('answer_max_cycles'), '{:.2f}')} cycles: "
                 f"{'met' if rt.get('answer_max_met') else '**not met**'}" if "answer_max_cycles" in rt else "")
        L.append(f"| {hz:g} Hz{_busy(rt)} | {misses(plain)} | {misses(rt)} | < {rt.get('goal_missing'):g}: {met}"
                 f"{worst} | {answer(plain)} | {answer(rt)} | {wake(plain)} / {wake(rt)} | {_load(rt)} |")
    L.append("")
    return L


def latency() -> list[str]:
    """The ``hrg-run latency`` rows, and the latency budget measured apart (``hrg-run latency --budget``)."""
    lat = [r for r in rows("latency") if r.get("cycle_hz") and not r.get("rt")]
    L = []
    if lat:
        r0 = lat[0]
        L += [f"## Loop latency (`hrg-run latency --repeat {r0['repeats']}`, bus {r0['bus']})", "",
              f"The reference controller in real time, {r0['duration_s']:g} s per rate, {r0['repeats']} runs per "
              f"rate interleaved; percentiles: the median over the runs; deadline misses and the bare round trip "
              f"(measured before each run, same bus) pooled.  Clock: {r0['clock']}.", "",
              "| cycle rate | latency p50 | p90 | p99 | p99.9 | max [µs] | deadline misses | runs' p50 [µs] | "
              "bare round trip p50 / p99 [µs] | load |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in lat:
            q = r["median_of_runs"]
            share = 100 * r["deadline_misses"] / r["deadline_cycles"] if r["deadline_cycles"] else None
            L.append(f"| {r['cycle_hz']:g} Hz{_busy(r)} | "
                     + " | ".join(_f(q.get(k), "{:.0f}") for k in ("p50_us", "p90_us", "p99_us", "p99.9_us", "max_us"))
                     + f" | {r['deadline_misses']} of {r['deadline_cycles']} ({_f(share, '{:.2f}')} %) | "
                     f"{[round(x) for x in r['runs_p50_us'] if x is not None]} | {_f(r['rtt'].get('p50_us'), '{:.0f}')} / "
                     f"{_f(r['rtt'].get('p99_us'), '{:.0f}')} | {_load(r)} |")
        L.append("")
    L += latency_rt()
    L += ["Latency budget (`hrg-run latency --budget`; measured apart, not by scripts/bench; README, \"Latency "
          "budget\"): in lock-step (deterministic) the PLL loses lock from an added command delay of 1 cycle at 1 "
          "kHz, 3 at 2 kHz, 6 at 4 kHz (theory: 1, 3, 6).  In real time with `--rt` (2026-12-25, this host, load "
          "~1, 2.6 s runs): from 0 at 1 kHz and 2 at 2 kHz (theory 0 and 2; the stable runs' measured decay "
          "within 0.006 of the theory's), every run's deadline misses 0.04-0.3 %; at 4 kHz no run counted (1-6 % "
          "misses).  On localbus with 1M/5M wire time (`--bus-kwargs bitrate=1000000 data_bitrate=5000000`) at 2 "
          "kHz the same: from 2, the two frames' wire time 38-44 % of the cycle.", ""]
    return L


def _wire_goals(goal) -> None:
    """The goals of issue 21's wire time (:mod:`.wiretime`), where measured."""
    wt, wl = rows("wire_time"), [r for r in rows("wire_latency") if r.get("status") != "error"]
    if wt:
        r = wt[0]
        goal(f"localbus wire time within {100 * GOALS['wire_time_error']:g} % of the arithmetic (1M/5M)",
             f"bursts of {r['burst']} {r['frame_bytes']}-byte frames: {_f(r['measured_span_us'])} µs vs "
             f"{_f(r['arithmetic_span_us'])} µs = **{100 * r['error']:+.2f} %**", r, _met(r["meets_goal"]))
    if wl:
        r = wl[0]
        goal(f"round trip on an emulated 1M/5M bus = bare + the two frames' wire time ± "
             f"{100 * GOALS['wire_latency_error']:g} %",
             f"{_f(r['timed']['p50_us'])} µs vs {_f(r['bare']['p50_us'])} + {_f(r['frames_wire_us'])} = "
             f"{_f(r['predicted_p50_us'])} µs: **{100 * r['error']:+.1f} %**", r, _met(r["meets_goal"]))
