"""hrg_wire.quantisation.on_wire: the in-process path's and the campaign kernel's quantisation is the codec's
encode -> decode, value for value, across and beyond each forcer and pickoff signal's range."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hrg_rig.inprocess import wire_resolutions
from hrg_wire.contract import Contract
from hrg_wire.conventions import FORCER_SIGNALS, PICKOFF_SIGNALS
from hrg_wire.quantisation import on_wire

CONTRACT = Contract.load()
PICKOFF, FORCER = wire_resolutions(CONTRACT)


def _values(r) -> list[float]:
    """Values across the signal's range, at and around its ends, beyond them, and on half LSBs (ties)."""
    rng = np.random.default_rng(7)
    span = r.hi - r.lo
    out = [r.lo, r.hi, 0.0, -0.0, r.lo - span, r.hi + span, r.lo - r.scale / 3, r.hi + r.scale / 3,
           r.lo + r.scale / 3, r.hi - r.scale / 3, 1e300, -1e300]
    out += [(k + 0.5) * r.scale + r.offset for k in range(-6, 7)]                 # ties: half to even
    out += list(rng.uniform(r.lo, r.hi, 300))                                    # across the range
    out += list(rng.normal(0.0, 1.0, 100) * r.scale * 1e3)                       # near zero, many LSBs
    out += list(rng.uniform(r.lo - 0.5 * span, r.hi + 0.5 * span, 100))         # beyond it
    return out


def _through_codec(codec, name: str, value: float) -> float:
    others = {s.name: 0.0 for s in codec.message.signals if s.name not in ("E2eCrc", "E2eCounter")}
    return codec.decode(codec.encode({**others, name: value}))[name]


@pytest.mark.parametrize("codec, name, r", [(CONTRACT.pickoff, n, r) for n, r in zip(PICKOFF_SIGNALS, PICKOFF)]
                         + [(CONTRACT.forcer, n, r) for n, r in zip(FORCER_SIGNALS, FORCER)])
def test_on_wire_is_the_codecs_encode_decode(codec, name, r):
    assert r == codec.resolution(name)
    clamps = codec.saturated
    beyond = 0
    for x in _values(r):
        beyond += not (r.lo <= x <= r.hi)
        want = _through_codec(codec, name, x)
        got = on_wire(x, r)
        assert got == want and math.copysign(1.0, got) == math.copysign(1.0, want), (name, x, got, want)
    assert codec.saturated - clamps == beyond > 0  # the values beyond the range were clamped, by both


def test_ties_round_half_to_even():
    r = FORCER[0]
    assert on_wire(0.5 * r.scale, r) == 0.0
    assert on_wire(1.5 * r.scale, r) == 2 * r.scale
    assert on_wire(-2.5 * r.scale, r) == -2 * r.scale


def test_a_signal_the_codec_does_not_round_has_no_resolution():
    from hrg_wire.contract import ContractError
    import cantools
    db = cantools.database.load_string(
        'VERSION ""\nBU_: A B\nBO_ 1 M: 8 A\n SG_ F : 0|32@1- (1,0) [0|0] "" B\n SG_ G : 32|32@1- (1,0) [0|0] "" B\n'
        'SIG_VALTYPE_ 1 F : 1;\n', strict=False)
    from hrg_wire.contract import Codec
    codec = Codec(db.get_message_by_name("M"))
    with pytest.raises(ContractError, match="M.F: not a linear integer signal"):
        codec.resolution("F")
    assert codec.resolution("G").scale == 1.0
