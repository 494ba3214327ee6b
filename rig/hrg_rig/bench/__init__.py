"""Benchmarks of every path of hrg-hil (issues 4 and 11), ``scripts/bench``'s package: one JSON line per
measurement on stdout, and BENCHMARKS.md.

One module per measured path or concern:

- :mod:`.record`     the JSON lines: each row with the host's load average and the CPU share other jobs took
- :mod:`.machine`    the machine's facts (CPU, versions, git revision, load average)
- :mod:`.cores`      the pure cores in isolation: codec, plant step, controller step
- :mod:`.inprocess`  both cores in one process: direct calls, both bus nodes without transport, virtual bus
- :mod:`.transport`  the bare round trip of a bus between two processes (:mod:`hrg_rig.bench.roundtrip`)
- :mod:`.loops`      one ``hrg-run loop`` as a user runs it, and the figures of its summary
- :mod:`.lockstep`   lock-step loops against their bus's round trip, two loops at once, SocketCAN
- :mod:`.scenarios`  the default 120 s loop (on the host and in ``unshare -rn``), the paper observer scenario
- :mod:`.cycle`      where a lock-step cycle goes: time stamps of every send and receive, the nodes' CPU
                     time and context switches per cycle, cProfile of each node
- :mod:`.realtime`   deadline misses and answer latency in real time at 1, 2, 4 kHz
- :mod:`.latency`    ``hrg-run latency`` of the reference controller (1, 2, 4 kHz, repeated runs)
- :mod:`.markdown`   BENCHMARKS.md from the rows
- :mod:`.steps`      the measurements in order, their sizes (default, ``--long``, ``--smoke``), a whole run

Every figure of one run is measured on the same host within minutes; the ratios are of figures of the same
run.
"""
