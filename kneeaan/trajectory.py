"""Reference trajectories: the paper's sinusoid (eq. 13) and its derivative.

``θr(t) = offset + amplitude·cos(2π·f·t − π)`` with the paper's offset 0.7 rad, amplitude
0.5 rad and f = 0.25 Hz: θr starts at its minimum (0.2 rad), the first half period is
extension (θ̇r > 0), the second flexion.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import casadi as ca
import numpy as np
from pydantic import Field

from kneeaan.compiled import codegen
from kneeaan.compiled.binding import check_buffer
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

    def horizon(self, t_s: float, n_points: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """θr and θ̇r at ``t_s + j·dt_s``, j = 0..n_points−1.

        Parameters
        ----------
        t_s : float
            Start time on the reference's clock, s.
        n_points : int
            Number of samples (the MPC takes N + 1 angles).
        dt_s : float
            Spacing, s.

        Returns
        -------
        theta_ref : ndarray, shape (n_points,)
            rad.
        theta_dot_ref : ndarray, shape (n_points,)
            rad/s.
        """
        t = t_s + dt_s * np.arange(int(n_points))
        return self.theta(t), self.theta_dot(t)


class HaltingSettings(FrozenModel):
    """Trajectory adaptation of the paper's Appendix (DESIGN §1.7).

    Attributes
    ----------
    enabled : bool
        Halt the reference while μS > R_th.
    r_th : float
        Human resistance threshold R_th on μS, in [0, 1].
    """

    enabled: bool = Field(False, description="halt while mu_s > r_th")
    r_th: float = Field(0.5, ge=0.0, le=1.0, description="resistance threshold R_th")


def reference_function(horizon_points: int, dt_s: float) -> ca.Function:
    """The sinusoid over the horizon, halted or not, as a casadi Function (generated to C for
    the control loop; the same operations as :meth:`HaltingReference.advance`).

    ``reference_horizon(state[5]) -> (theta_ref[n], theta_dot_ref[n], theta_dot_fla[n])``
    with ``state = (clock_s, ω rad/s, amplitude rad, offset rad, halted 0|1)``; sample j lies
    ``j·dt_s`` after ``clock_s``.
    """
    n = int(horizon_points)
    state = ca.SX.sym("state", 5)
    clock, w, amplitude, offset, halted = (state[i] for i in range(5))
    arg = (ca.DM(dt_s * np.arange(n)) + clock) * w - math.pi
    theta_dot_fla = ca.sin(arg) * (-amplitude * w)
    held = offset + amplitude * ca.cos(w * clock - math.pi)
    theta_ref = ca.if_else(halted, ca.repmat(held, n, 1), ca.cos(arg) * amplitude + offset)
    theta_dot_ref = ca.if_else(halted, ca.DM.zeros(n), theta_dot_fla)
    return ca.Function("reference_horizon", [state], [theta_ref, theta_dot_ref, theta_dot_fla],
                       ["state"], ["theta_ref", "theta_dot_ref", "theta_dot_fla"])


@functools.lru_cache(maxsize=16)
def _reference_kernel(n: int, dt_s: float, cache_dir: Path | str | None):
    """The compiled :func:`reference_function`, built once per process and shape (a new
    trial segment inside the loop only binds its buffers), or None without a compiler."""
    return codegen.build_kernel(reference_function(n, dt_s), "kneeaan_reference", cache_dir)


class HaltingReference:
    """The reference over the MPC horizon, halted while μS > R_th (paper Appendix).

    The reference keeps its own clock. While μS > R_th the clock stands still, θr stays at
    the angle where it stopped and θ̇r = 0; when μS falls back to R_th or below the clock
    runs on from the frozen phase, so θr continues without a jump (the Appendix's formula
    with wall-clock time would jump by up to the full amplitude on release, DESIGN §1.7).
    While halted, :attr:`theta_dot_fla` holds the velocity the reference would have had on
    resuming: the FLA is fed that, not the zero θ̇r, which would keep μS latched high.

    Parameters
    ----------
    reference : SinusoidReference
    horizon_points : int
        Samples of the horizon (N + 1 for the MPC's angles).
    dt_s : float
        Spacing of the horizon samples, s (the MPC interval).
    settings : HaltingSettings, optional
        Default: halting off (the reference follows its clock unconditionally).
    theta_ref_out : ndarray, optional
        Contiguous float64 buffer of shape (horizon_points,) to hold :attr:`theta_ref`
        (e.g. the MPC's parameter vector, filled in place); default a new array.
    compiled : bool
        Fill the horizon with :func:`reference_function` generated to C (compiled once and
        cached like the MPC): one foreign call instead of ~8 numpy calls, for the control
        loop. Falls back to numpy when no C compiler is found.
    cache_dir : path, optional
        Library cache of the compiled kernel (default: the MPC's).

    Attributes
    ----------
    clock_s : float
        The reference's own time, s.
    halted : bool
        Whether the last :meth:`advance` halted the reference.
    theta_ref, theta_dot_ref, theta_dot_fla : ndarray, shape (horizon_points,)
        θr (rad), θ̇r (rad/s) and the FLA's velocity input (rad/s) over the horizon,
        overwritten by every :meth:`advance` (no allocation).
    """

    def __init__(self, reference: SinusoidReference, horizon_points: int, dt_s: float,
                 settings: HaltingSettings | None = None, *,
                 theta_ref_out: np.ndarray | None = None, compiled: bool = False,
                 cache_dir: Path | str | None = None):
        self.reference = reference
        self.settings = settings or HaltingSettings()
        n = int(horizon_points)
        self._offsets = dt_s * np.arange(n)
        self._w = 2 * math.pi * reference.frequency_hz
        self._arg = np.empty(n)
        # the constant factors of _fill as arrays: a ufunc with a Python-float operand costs
        # ~0.7 µs more per call than with an array (same values, element by element)
        self._w_n = np.full(n, self._w)
        self._pi_n = np.full(n, math.pi)
        self._dot_gain_n = np.full(n, -reference.amplitude_rad * self._w)
        self._amp_n = np.full(n, reference.amplitude_rad)
        self._offset_n = np.full(n, reference.offset_rad)
        self.theta_ref = (np.empty(n) if theta_ref_out is None
                          else check_buffer(theta_ref_out, (n,), "theta_ref_out"))
        self.theta_dot_ref = np.empty(n)
        self.theta_dot_fla = np.empty(n)
        self._kernel_call = None
        kernel = _reference_kernel(n, float(dt_s), cache_dir) if compiled else None
        if kernel is not None:
            # state: clock, ω, amplitude, offset, halted (clock and halted set per tick)
            self._state = np.array([0.0, self._w, reference.amplitude_rad,
                                    reference.offset_rad, 0.0])
            self._kernel_call = kernel.bind(
                [self._state], [self.theta_ref, self.theta_dot_ref, self.theta_dot_fla])
        self.reset()

    @property
    def backend(self) -> str:
        """``"compiled"`` (the generated C kernel) or ``"numpy"``."""
        return "numpy" if self._kernel_call is None else "compiled"

    def reset(self, clock_s: float = 0.0) -> None:
        """Restart at ``clock_s`` on the reference's clock, not halted."""
        self.clock_s = float(clock_s)
        self.halted = False
        self._fill()

    @property
    def phase(self) -> float:
        """Position in the reference cycle, [0, 1)."""
        return (self.clock_s * self.reference.frequency_hz) % 1.0

    def advance(self, dt_s: float, mu_s: float) -> bool:
        """Move to the next tick given the last μS; return whether the reference is halted.

        Parameters
        ----------
        dt_s : float
            Time since the previous tick, s.
        mu_s : float
            Safety likelihood of the previous tick (the Appendix: μS at k decides θr(k+1)).
        """
        self.halted = self.settings.enabled and mu_s > self.settings.r_th
        if not self.halted:
            self.clock_s += dt_s
        self._fill()
        return self.halted

    def _fill(self) -> None:
        if self._kernel_call is not None:
            state = self._state
            state[0] = self.clock_s
            state[4] = 1.0 if self.halted else 0.0
            self._kernel_call()
            return
        ref, w, arg = self.reference, self._w, self._arg
        np.add(self._offsets, self.clock_s, out=arg)
        np.multiply(arg, self._w_n, out=arg)
        np.subtract(arg, self._pi_n, out=arg)
        # θ̇ the reference has (or would have, on resuming) at each horizon sample
        np.sin(arg, out=self.theta_dot_fla)
        np.multiply(self.theta_dot_fla, self._dot_gain_n, out=self.theta_dot_fla)
        if self.halted:
            self.theta_ref.fill(ref.offset_rad + ref.amplitude_rad
                                * math.cos(w * self.clock_s - math.pi))
            self.theta_dot_ref.fill(0.0)
        else:
            np.cos(arg, out=self.theta_ref)
            np.multiply(self.theta_ref, self._amp_n, out=self.theta_ref)
            np.add(self.theta_ref, self._offset_n, out=self.theta_ref)
            np.copyto(self.theta_dot_ref, self.theta_dot_fla)
