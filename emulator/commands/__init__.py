"""The subcommands of ``hrg-run`` (:mod:`hrg_emulator.harness`), one module each."""
