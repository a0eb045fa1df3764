"""Slow random fluctuations (people and electrodes are not constant)."""

from __future__ import annotations

import math

import numpy as np


class SlowFluctuation:
    """A unit-variance Ornstein–Uhlenbeck process sampled once per tick (exact update).

    Parameters
    ----------
    time_constant_s : float
        Correlation time, s.
    dt_s : float
        Sampling interval, s.
    rng : numpy.random.Generator
        Source of the innovations.
    n : int
        Number of independent components.
    """

    def __init__(self, time_constant_s: float, dt_s: float, rng: np.random.Generator,
                 n: int = 1) -> None:
        self._decay = math.exp(-dt_s / time_constant_s)
        self._kick = math.sqrt(1.0 - self._decay**2)
        self._rng = rng
        self.value = np.zeros(n)

    def step(self) -> np.ndarray:
        """Advance one interval; returns the new values (shape (n,), stationary N(0, 1)
        in the long run, starting from 0)."""
        self.value = self._decay * self.value + self._kick * self._rng.standard_normal(
            self.value.shape
        )
        return self.value
