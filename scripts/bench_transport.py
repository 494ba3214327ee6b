"""Bare transport round trip for scripts/bench: a CAN FD ping-pong between two processes
(:mod:`hrg_rig.bench.transport`, whose docstring has the options).

    python scripts/bench_transport.py ping [--interface localbus|udp_multicast|socketcan] [--channel C]
                                          [--port P] [--count N]
"""

import sys

from hrg_rig.bench.transport import main

if __name__ == "__main__":
    sys.exit(main())
