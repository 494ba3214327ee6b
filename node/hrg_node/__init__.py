"""What every node process of the rig shares (the emulator, the controller CLI and ``hrg-run``): opening the
bus, command-line plumbing (exit codes, one-line errors), scenario files, checks of output paths and logs
before a run, per-cycle traces and bus logs (node/README.md: one line per module).

The wire contract itself and the wire code both nodes need are in :mod:`hrg_wire` (``dbc/``); this package
imports it, :mod:`hrg_wire` never imports this one.
"""
