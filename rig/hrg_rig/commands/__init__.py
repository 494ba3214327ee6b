"""The subcommands of ``hrg-run`` (:mod:`hrg_rig.harness`), one module each."""
