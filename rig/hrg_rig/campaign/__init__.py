"""Monte Carlo campaigns: many gyros drawn from distributions, each a closed loop of the emulator's and the
reference controller's cores compiled into one kernel (:mod:`hrg_rig.kernel`), chunked, resumable,
local or on Dask.

:mod:`.spec` the campaign file, :mod:`.figures` a gyro's figures of merit, :mod:`.runner` chunks and
executors, :mod:`.report` table, summary and plots; the command line is :mod:`hrg_rig.commands.campaign`.
"""
