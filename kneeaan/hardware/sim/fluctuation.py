"""Random sources of the simulator: standard normal draws one at a time, and slow
random fluctuations (people and electrodes are not constant)."""

from __future__ import annotations

import math

import numpy as np

#: Draws a ``NormalStream`` takes from its generator at once.
_DRAWS_PER_BLOCK = 1024


class NormalStream:
    """Standard normal numbers from one generator, handed out one at a time.

    ``draw()`` returns exactly the numbers, in the same order, that calling
    ``rng.standard_normal()`` once per number would (a ``numpy.random.Generator`` fills
    an array with the draws it would make one by one); drawing a block at a time only
    saves the per-call cost of a tick. The stream draws ahead, so the generator must have
    no other user.

    Parameters
    ----------
    rng : numpy.random.Generator
        The source; owned by the stream from now on.
    """

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._ahead = iter(())

    def draw(self) -> float:
        """The next standard normal number."""
        try:
            return next(self._ahead)
        except StopIteration:
            self._ahead = iter(self._rng.standard_normal(_DRAWS_PER_BLOCK).tolist())
            return next(self._ahead)


class SlowFluctuation:
    """A unit-variance Ornstein–Uhlenbeck process sampled once per tick (exact update).

    Parameters
    ----------
    time_constant_s : float
        Correlation time, s.
    dt_s : float
        Sampling interval, s.
    rng : numpy.random.Generator
        Source of the innovations (owned by the process: see ``NormalStream``).
    n : int
        Number of independent components.
    """

    def __init__(self, time_constant_s: float, dt_s: float, rng: np.random.Generator,
                 n: int = 1) -> None:
        self._decay = math.exp(-dt_s / time_constant_s)
        self._kick = math.sqrt(1.0 - self._decay**2)
        self._innovations = NormalStream(rng)
        #: Current values, one per component (N(0, 1) in the long run, starting from 0).
        self.value = [0.0] * n

    def step(self) -> list[float]:
        """Advance one interval; returns the new values (one per component)."""
        decay, kick, innovations = self._decay, self._kick, self._innovations
        self.value = [decay * v + kick * innovations.draw() for v in self.value]
        return self.value
