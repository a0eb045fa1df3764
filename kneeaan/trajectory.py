"""Reference trajectories: the paper's sinusoid (eq. 13) and its derivative.

``θr(t) = offset + amplitude·cos(2π·f·t − π)`` with the paper's offset 0.7 rad, amplitude
0.5 rad and f = 0.25 Hz: θr starts at its minimum (0.2 rad), the first half period is
extension (θ̇r > 0), the second flexion.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from kneeaan.config import FrozenModel


class SinusoidReference(FrozenModel):
    """The paper's sinusoidal knee reference.

    Attributes
    ----------
    offset_rad : float
        Mean angle, rad.
    amplitude_rad : float
        Half the peak-to-peak excursion, rad.
    frequency_hz : float
        Repetition frequency, Hz (one exercise cycle lasts 1/f s).
    """

    offset_rad: float = Field(0.7, description="mean angle, rad")
    amplitude_rad: float = Field(0.5, ge=0, description="amplitude, rad")
    frequency_hz: float = Field(0.25, gt=0, le=5.0, description="repetition frequency, Hz")

    @property
    def period_s(self) -> float:
        """Duration of one cycle, s."""
        return 1.0 / self.frequency_hz

    def theta(self, t_s):
        """Reference angle θr (rad) at time(s) ``t_s`` (s)."""
        w = 2 * math.pi * self.frequency_hz
        return self.offset_rad + self.amplitude_rad * np.cos(w * np.asarray(t_s) - math.pi)

    def theta_dot(self, t_s):
        """Reference velocity θ̇r (rad/s) at time(s) ``t_s`` (s)."""
        w = 2 * math.pi * self.frequency_hz
        return -self.amplitude_rad * w * np.sin(w * np.asarray(t_s) - math.pi)

    def theta_ddot(self, t_s):
        """Reference acceleration (rad/s²) at time(s) ``t_s`` (s)."""
        w = 2 * math.pi * self.frequency_hz
        return -self.amplitude_rad * w * w * np.cos(w * np.asarray(t_s) - math.pi)

    def phase(self, t_s):
        """Position in the cycle in [0, 1): < 0.5 extension, ≥ 0.5 flexion."""
        return np.mod(np.asarray(t_s) * self.frequency_hz, 1.0)
