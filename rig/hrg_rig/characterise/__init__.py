"""A gyro test lab: the characterisation procedures of IEEE Std 1431 run against a firmware and a gyro
(``hrg-run characterise SPEC --out DIR``).

:mod:`.spec` the spec file, :mod:`.backends` what runs a gyro (the compiled kernel, or both nodes over the
bus with any firmware) and its angle readout, :mod:`.allan` the Allan deviation and the figures read off its
slopes, :mod:`.procedures` the procedures and their figures, :mod:`.report` the spec sheet's limits and the
report, :mod:`.figures` the plots; the command line is :mod:`hrg_rig.commands.characterise`.
"""
