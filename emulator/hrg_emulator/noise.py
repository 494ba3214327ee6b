"""The gyro's random sources with a physical meaning: white noise held per cycle, and Gauss-Markov processes.

docs/equations.md, section 7, has what each source is and the angle random walk or drift it produces.  Every
source draws from a generator of its own, seeded from ``electronics.seed`` and the source's stream number
(:func:`generator`), so switching one source on leaves every other's samples as they were (the pickoff noise
keeps the generator it always had, ``numpy.random.default_rng(seed)``, :class:`.gyro.GyroEmulator`).  A white
stream is drawn in blocks of :data:`BLOCK` samples, block b from its own generator: sample k is the same
number whichever way it is asked for -- one at a time (the nodes' cycles) or a slice (the campaign kernel's
chunks) -- and a chunked run draws what a whole one does.
"""

from __future__ import annotations

import math

import numpy as np

# 1 deg/sqrt(h) of angle random walk in rad/sqrt(s): (pi / 180) rad per sqrt(3600 s).
RAD_RT_S_PER_DEG_RT_H = math.radians(1.0) / 60.0

BLOCK = 1 << 14  # samples per block of a white stream (16384: 8 s at 2 kHz)

# The streams (the second element of each generator's spawn key, after electronics.seed).
RATE_STREAM = 1   # white input-rate noise, one sample a cycle (plant.rate_noise_deg_rt_h)
FORCE_STREAM = 2  # white force noise, four a cycle: on Fxc, Fxs, Fyc, Fys (plant.force_noise_per_rt_hz)
BIAS_STREAM = 3   # the bias-instability terms, 2 per term an update: tau_c's, then tau_s's (plant.bias_instability)


def generator(seed: int, stream: int, block: int) -> np.random.Generator:
    """The generator of one block of one stream: numpy's spawned seed sequence (seed; spawn key stream, block).

    :param seed: ``electronics.seed``
    :param stream: the source's stream number (:data:`RATE_STREAM`, ...)
    :param block: the block's number
    :returns: a fresh generator
    """
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(stream, block)))


class WhiteStream:
    """White Gaussian noise, ``width`` independent values per sample, each of rms ``rms``; random access.

    Sample k is row k % BLOCK of ``rms * standard_normal((BLOCK, width))`` drawn from
    :func:`generator` (seed, stream, k // BLOCK).

    :param seed: ``electronics.seed``
    :param stream: the source's stream number
    :param width: values per sample
    :param rms: their rms
    """

    def __init__(self, seed: int, stream: int, width: int, rms: float):
        self.seed, self.stream, self.width, self.rms = seed, stream, width, rms
        self._block = -1
        self._rows: list[list[float]] = []

    def _draw(self, block: int) -> np.ndarray:
        return self.rms * generator(self.seed, self.stream, block).standard_normal((BLOCK, self.width))

    def row(self, k: int) -> list[float]:
        """Sample ``k`` as Python floats (one block drawn and kept at a time).

        :param k: the sample's index (>= 0)
        :returns: its ``width`` values
        """
        block, i = divmod(k, BLOCK)
        if block != self._block:
            self._rows = self._draw(block).tolist()
            self._block = block
        return self._rows[i]

    def take(self, k0: int, n: int) -> np.ndarray:
        """Samples ``k0`` .. ``k0 + n - 1``, the very numbers :meth:`row` gives.

        :param k0: the first sample's index
        :param n: how many
        :returns: an (n, width) array
        """
        out = np.empty((n, self.width))
        k = k0
        while k < k0 + n:
            block, i = divmod(k, BLOCK)
            m = min(BLOCK - i, k0 + n - k)
            out[k - k0:k - k0 + m] = self._draw(block)[i:i + m]
            k += m
        return out


class GaussMarkov:
    """A sum of first-order Gauss-Markov processes sampled every ``dt``, in ``width`` independent components.

    Term i (correlation time tau_i, stationary rms sigma_i) of component c: x_0 = sigma_i w_0 (started
    stationary), x_j = phi_i x_{j-1} + sigma_i sqrt(1 - phi_i^2) w_j, phi_i = exp(-dt / tau_i), the exact
    discretisation of x' = -x / tau_i + sqrt(2 / tau_i) sigma_i white(t) (docs/equations.md, section 7.4).
    The w_j of sample j are row j of a :class:`WhiteStream` of width ``len(terms) * width``: term 0's
    components, then term 1's, ...  The value at j is the sum over the terms, per component, in their order.

    :param terms: (tau_i [s], sigma_i) per term
    :param dt: the sampling interval [s]
    :param seed: ``electronics.seed``
    :param stream: the stream number (:data:`BIAS_STREAM`)
    :param width: components
    """

    def __init__(self, terms: list[tuple[float, float]], dt: float, seed: int, stream: int = BIAS_STREAM,
                 width: int = 2):
        self.terms = list(terms)
        self.width = width
        self.phi = [math.exp(-dt / tau) for tau, _ in self.terms]
        self.gain = [sigma * math.sqrt(-math.expm1(-2.0 * dt / tau)) for tau, sigma in self.terms]
        self.draws = WhiteStream(seed, stream, len(self.terms) * width, 1.0)
        self._j = -1
        self._x: list[float] = []

    def at(self, j: int) -> tuple[float, ...]:
        """The process at sample ``j``: sequential (recomputed from sample 0 for an earlier ``j``).

        :param j: the sample's index (>= 0)
        :returns: the sum over the terms, per component
        """
        if j < self._j:
            self._j, self._x = -1, []
        while self._j < j:
            self._j += 1
            w = self.draws.row(self._j)
            width = self.width
            if self._j == 0:
                self._x = [self.terms[i // width][1] * w[i] for i in range(len(w))]
            else:
                self._x = [self.phi[i // width] * self._x[i] + self.gain[i // width] * w[i] for i in range(len(w))]
        out = [0.0] * self.width
        for i, x in enumerate(self._x):
            out[i % self.width] += x
        return tuple(out)
