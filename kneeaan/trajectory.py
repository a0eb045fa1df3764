"""Reference trajectories: the paper's sinusoid (eq. 13), minimum-jerk and tabulated cycles.

Every reference is periodic on its own clock and in radians (DESIGN §1):

- ``sine`` (:class:`SinusoidReference`): ``θr(t) = offset + amplitude·cos(2π·f·t − π)`` with
  the paper's offset 0.7 rad, amplitude 0.5 rad and f = 0.25 Hz: θr starts at its minimum
  (0.2 rad), the first half period is extension (θ̇r > 0), the second flexion.
- ``min-jerk`` (:class:`MinJerkReference`): point to point between the ends of the range,
  ``θ = lo + (hi − lo)·(10τ³ − 15τ⁴ + 6τ⁵)`` (zero velocity and acceleration at both ends),
  with a hold at each end: extension, hold at the top, flexion, hold at the bottom.
- ``table`` (:class:`TableReference`): one cycle given as (time, angle) samples, e.g. from a
  CSV file (:func:`kneeaan.exercise.load_cycle_csv`), as a periodic cubic spline (C²).

:class:`HaltingReference` evaluates the reference over the MPC horizon in the control loop,
halted while μS > R_th, with a smooth ramp-in from the angle the leg is at: the reference
``θ_shape(t) + Δ·(1 − s(t/T))``, s the minimum-jerk blend, Δ the start angle's distance from
the shape's start, T the ramp time. The sine runs as a casadi-generated C kernel of its
closed form; the other shapes as one kernel that interpolates a table of θ and θ̇ over the
cycle (``TABLE_POINTS`` samples) at the reference's own clock.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Annotated, Literal

import casadi as ca
import numpy as np
from pydantic import Discriminator, Field, Tag, model_validator

from kneeaan.compiled import codegen
from kneeaan.compiled.binding import check_buffer
from kneeaan.config import FrozenModel

#: Samples of the θ and θ̇ tables over one cycle (the last repeats the first).
TABLE_POINTS = 4097
#: Grid on which tabulated shapes are checked (velocity, acceleration, range), per cycle.
CHECK_POINTS = 20001
#: Default least ramp-in time, s, and the ramp's peak speed, rad/s.
RAMP_S = 2.0
RAMP_SPEED_RAD_S = 0.5


def min_jerk_blend(tau):
    """``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵`` and ``s'(τ) = 30τ²(1 − τ)²`` for τ clipped to [0, 1]."""
    tau = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2), 30.0 * tau**2 * (1.0 - tau) ** 2


def ramp_time_s(distance_rad: float, ramp_s: float = RAMP_S,
                speed_rad_s: float = RAMP_SPEED_RAD_S) -> float:
    """Length of the ramp-in over ``distance_rad``: at least ``ramp_s``, long enough for
    a peak blend speed (1.875·Δ/T) of ``speed_rad_s``, s."""
    return max(ramp_s, 1.875 * abs(distance_rad) / speed_rad_s)


class _Shape(FrozenModel):
    """What every reference shape offers (θ, θ̇, θ̈ on its clock; period; range)."""

    def phase(self, t_s):
        """Position in the cycle in [0, 1)."""
        return np.mod(np.asarray(t_s) / self.period_s, 1.0)

    def horizon(self, t_s: float, n_points: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """θr (rad) and θ̇r (rad/s) at ``t_s + j·dt_s``, j = 0..n_points−1 (``t_s`` on the
        reference's clock, s)."""
        t = t_s + dt_s * np.arange(int(n_points))
        return self.theta(t), self.theta_dot(t)

    def cycle_samples(self, n: int = CHECK_POINTS) -> tuple[np.ndarray, ...]:
        """t (s), θ (rad), θ̇ (rad/s), θ̈ (rad/s²) at ``n`` points over one cycle."""
        t = np.linspace(0.0, self.period_s, int(n))
        return t, self.theta(t), self.theta_dot(t), self.theta_ddot(t)

    def table(self, n: int = TABLE_POINTS) -> tuple[np.ndarray, np.ndarray]:
        """θ (rad) and θ̇ (rad/s) at ``n`` equally spaced phases 0..1 of the cycle."""
        t = np.linspace(0.0, self.period_s, int(n))
        return self.theta(t), self.theta_dot(t)

    def describe(self) -> str:
        """One line for the log's events."""
        raise NotImplementedError


class SinusoidReference(_Shape):
    """The paper's sinusoidal knee reference.

    Attributes
    ----------
    shape : "sine"
    offset_rad : float
        Mean angle, rad.
    amplitude_rad : float
        Half the peak-to-peak excursion, rad.
    frequency_hz : float
        Repetition frequency, Hz (one exercise cycle lasts 1/f s).
    """

    shape: Literal["sine"] = "sine"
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

    def describe(self) -> str:
        return (f"shape=sine offset={self.offset_rad:g} rad amplitude={self.amplitude_rad:g} "
                f"rad frequency={self.frequency_hz:g} Hz")


class MinJerkReference(_Shape):
    """Minimum-jerk moves between the ends of the range, with a hold at each end.

    One cycle of ``period_s``: extension ``lo → hi`` in T = period/2 − hold, hold at ``hi``
    for ``hold_s``, flexion ``hi → lo`` in T, hold at ``lo`` for ``hold_s``. Peak velocity
    1.875·(hi − lo)/T at mid-move, peak acceleration (10/√3)·(hi − lo)/T².

    Attributes
    ----------
    shape : "min-jerk"
    theta_min_rad, theta_max_rad : float
        The ends of the movement, rad.
    period_s : float
        Cycle length, s.
    hold_s : float
        Hold at each end, s (less than half the period).
    """

    shape: Literal["min-jerk"] = "min-jerk"
    theta_min_rad: float
    theta_max_rad: float
    period_s: float = Field(4.0, gt=0, le=600, description="cycle, s")
    hold_s: float = Field(0.0, ge=0, description="hold at each end, s")

    @model_validator(mode="after")
    def _consistent(self):
        if not self.theta_min_rad < self.theta_max_rad:
            raise ValueError(f"min-jerk range must have min < max, got "
                             f"{self.theta_min_rad:g}..{self.theta_max_rad:g} rad")
        if not self.hold_s < self.period_s / 2:
            raise ValueError(f"hold_s {self.hold_s:g} s must be less than half the period "
                             f"({self.period_s / 2:g} s)")
        return self

    @property
    def frequency_hz(self) -> float:
        """Repetition frequency, Hz."""
        return 1.0 / self.period_s

    @property
    def move_s(self) -> float:
        """Length of one move (extension or flexion), s."""
        return self.period_s / 2 - self.hold_s

    def _evaluate(self, t_s):
        t = np.mod(np.asarray(t_s, dtype=float), self.period_s)
        move, hold = self.move_s, self.hold_s
        span = self.theta_max_rad - self.theta_min_rad
        up = t < move
        down = (t >= move + hold) & (t < 2 * move + hold)
        tau = np.where(up, t / move, np.where(down, (t - move - hold) / move, 0.0))
        tau = np.clip(tau, 0.0, 1.0)
        s = tau**3 * (10 - 15 * tau + 6 * tau**2)
        ds = 30 * tau**2 * (1 - tau) ** 2 / move
        dds = 60 * tau * (1 - tau) * (1 - 2 * tau) / move**2
        top = (t >= move) & (t < move + hold)
        theta = np.where(up, self.theta_min_rad + span * s,
                         np.where(top, self.theta_max_rad,
                                  np.where(down, self.theta_max_rad - span * s,
                                           self.theta_min_rad)))
        sign = np.where(up, 1.0, np.where(down, -1.0, 0.0))
        return theta, sign * span * ds, sign * span * dds

    def theta(self, t_s):
        """θr, rad."""
        return self._evaluate(t_s)[0]

    def theta_dot(self, t_s):
        """θ̇r, rad/s."""
        return self._evaluate(t_s)[1]

    def theta_ddot(self, t_s):
        """θ̈r, rad/s²."""
        return self._evaluate(t_s)[2]

    def describe(self) -> str:
        return (f"shape=min-jerk range={self.theta_min_rad:g}..{self.theta_max_rad:g} rad "
                f"period={self.period_s:g} s hold={self.hold_s:g} s")


class TableReference(_Shape):
    """One cycle given as samples, looped as a periodic cubic spline.

    Attributes
    ----------
    shape : "table"
    source : str
        Where the samples came from (a CSV file), for the log.
    t_s : tuple of float
        Sample times, s, strictly increasing from 0; the last closes the cycle (its angle is
        the first's), so the period is ``t_s[-1]``.
    theta_rad : tuple of float
        Angles at ``t_s``, rad.
    """

    shape: Literal["table"] = "table"
    source: str = ""
    t_s: tuple[float, ...] = Field(min_length=4)
    theta_rad: tuple[float, ...] = Field(min_length=4)

    @model_validator(mode="after")
    def _consistent(self):
        t, theta = np.asarray(self.t_s), np.asarray(self.theta_rad)
        where = f"{self.source}: " if self.source else ""
        if t.size != theta.size:
            raise ValueError(f"{where}{t.size} times but {theta.size} angles")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(theta))):
            raise ValueError(f"{where}times and angles must be finite numbers")
        if t[0] != 0.0 or not np.all(np.diff(t) > 0):
            raise ValueError(f"{where}times must start at 0 s and increase strictly")
        if theta[-1] != theta[0]:
            raise ValueError(f"{where}the cycle must end at its start angle")
        return self

    @property
    def period_s(self) -> float:
        """Duration of one cycle, s."""
        return float(self.t_s[-1])

    @property
    def frequency_hz(self) -> float:
        """Repetition frequency, Hz."""
        return 1.0 / self.period_s

    @functools.cached_property
    def _spline(self):
        from scipy.interpolate import CubicSpline

        return CubicSpline(np.asarray(self.t_s), np.asarray(self.theta_rad),
                           bc_type="periodic")

    def _at(self, t_s, nu: int):
        return self._spline(np.mod(np.asarray(t_s, dtype=float), self.period_s), nu)

    def theta(self, t_s):
        """θr, rad."""
        return self._at(t_s, 0)

    def theta_dot(self, t_s):
        """θ̇r, rad/s."""
        return self._at(t_s, 1)

    def theta_ddot(self, t_s):
        """θ̈r, rad/s²."""
        return self._at(t_s, 2)

    def describe(self) -> str:
        return (f"shape=table source={self.source or '-'} period={self.period_s:g} s "
                f"samples={len(self.t_s)}")


def _shape_of(data) -> str:
    if isinstance(data, dict):
        return data.get("shape", "sine")
    return getattr(data, "shape", "sine")


#: Any reference shape; data without ``shape`` is the paper's sine (logs before issue 14).
Reference = Annotated[
    Annotated[SinusoidReference, Tag("sine")] | Annotated[MinJerkReference, Tag("min-jerk")]
    | Annotated[TableReference, Tag("table")],
    Discriminator(_shape_of),
]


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


def _ramp_terms(t, delta, ramp_s):
    """Ramp-in blend Δ·(1 − s(t/T)) and its rate (casadi expressions)."""
    tau = ca.fmin(ca.fmax(t / ramp_s, 0), 1)
    blend = delta * (1 - tau**3 * (10 - 15 * tau + 6 * tau**2))
    rate = -delta * 30 * tau**2 * (1 - tau) ** 2 / ramp_s
    return blend, rate


def _halt_outputs(theta_run, theta_dot_run, halted, n: int):
    theta_ref = ca.if_else(halted, ca.repmat(theta_run[0], n, 1), theta_run)
    theta_dot_ref = ca.if_else(halted, ca.DM.zeros(n), theta_dot_run)
    return theta_ref, theta_dot_ref


def reference_function(horizon_points: int, dt_s: float) -> ca.Function:
    """The sinusoid over the horizon, halted or not, with the ramp-in, as a casadi Function
    (generated to C for the control loop; the same operations as
    :meth:`HaltingReference.advance`).

    ``reference_horizon(state[7]) -> (theta_ref[n], theta_dot_ref[n], theta_dot_fla[n])``
    with ``state = (clock_s, ω rad/s, amplitude rad, offset rad, halted 0|1, ramp Δ rad,
    ramp T s)``; sample j lies ``j·dt_s`` after ``clock_s``.
    """
    n = int(horizon_points)
    state = ca.SX.sym("state", 7)
    clock, w, amplitude, offset, halted, delta, ramp_s = (state[i] for i in range(7))
    t = ca.DM(dt_s * np.arange(n)) + clock
    arg = t * w - math.pi
    blend, rate = _ramp_terms(t, delta, ramp_s)
    theta_dot_fla = ca.sin(arg) * (-amplitude * w) + rate
    theta_run = ca.cos(arg) * amplitude + offset + blend
    theta_ref, theta_dot_ref = _halt_outputs(theta_run, theta_dot_fla, halted, n)
    return ca.Function("reference_horizon", [state], [theta_ref, theta_dot_ref, theta_dot_fla],
                       ["state"], ["theta_ref", "theta_dot_ref", "theta_dot_fla"])


def table_reference_function(horizon_points: int, dt_s: float,
                             table_points: int = TABLE_POINTS) -> ca.Function:
    """Any tabulated cycle over the horizon: linear interpolation of θ and θ̇ tables at the
    phase of each horizon sample (one cell lookup for both), halted or not, with the
    ramp-in.

    ``table_reference_horizon(state[5], table[2m]) -> (theta_ref[n], theta_dot_ref[n],
    theta_dot_fla[n])`` with ``state = (clock_s, period s, halted 0|1, ramp Δ rad, ramp T
    s)`` and ``table`` θ and θ̇ interleaved (θ0, θ̇0, θ1, θ̇1, ...) at phases
    ``linspace(0, 1, m)``.
    """
    n, m = int(horizon_points), int(table_points)
    # an equidistant grid: the sample's cell is found by division, not by a search
    lut = ca.interpolant("reference_table", "linear", [np.linspace(0.0, 1.0, m)], 2,
                         {"lookup_mode": ["exact"]})
    state = ca.MX.sym("state", 5)
    table = ca.MX.sym("table", 2 * m)
    clock, period, halted, delta, ramp_s = (state[i] for i in range(5))
    t = ca.DM(dt_s * np.arange(n)) + clock
    cycles = t / period
    phase = (cycles - ca.floor(cycles)).T
    blend, rate = _ramp_terms(t, delta, ramp_s)
    values = lut(phase, table)  # (2, n): θ and θ̇
    theta_run = values[0, :].T + blend
    theta_dot_fla = values[1, :].T + rate
    theta_ref, theta_dot_ref = _halt_outputs(theta_run, theta_dot_fla, halted, n)
    return ca.Function("table_reference_horizon", [state, table],
                       [theta_ref, theta_dot_ref, theta_dot_fla],
                       ["state", "table"], ["theta_ref", "theta_dot_ref", "theta_dot_fla"])


@functools.lru_cache(maxsize=16)
def _reference_kernel(n: int, dt_s: float, tabulated: bool, cache_dir: Path | str | None):
    """The compiled sine or table kernel, built once per process and horizon (a new trial
    segment or shape inside the loop only binds its buffers), or None without a compiler."""
    if tabulated:
        return codegen.build_kernel(table_reference_function(n, dt_s),
                                    "kneeaan_table_reference", cache_dir)
    return codegen.build_kernel(reference_function(n, dt_s), "kneeaan_reference", cache_dir)


class HaltingReference:
    """The reference over the MPC horizon, halted while μS > R_th (paper Appendix).

    The reference keeps its own clock. While μS > R_th the clock stands still, θr stays at
    the angle where it stopped and θ̇r = 0; when μS falls back to R_th or below the clock
    runs on from the frozen phase, so θr continues without a jump (the Appendix's formula
    with wall-clock time would jump by up to the full amplitude on release, DESIGN §1.7).
    While halted, :attr:`theta_dot_fla` holds the velocity the reference would have had on
    resuming: the FLA is fed that, not the zero θ̇r, which would keep μS latched high.
    Any shape works: the sine by its closed form, the others by a table over the cycle
    indexed by the reference's clock.

    Parameters
    ----------
    reference : SinusoidReference, MinJerkReference or TableReference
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
        Fill the horizon with a kernel generated to C (compiled once and cached like the
        MPC): one foreign call instead of ~8 numpy calls, for the control loop. Falls back
        to numpy when no C compiler is found.
    cache_dir : path, optional
        Library cache of the compiled kernel (default: the MPC's).

    Attributes
    ----------
    clock_s : float
        The reference's own time, s.
    halted : bool
        Whether the last :meth:`advance` halted the reference.
    ramp_delta_rad, ramp_s : float
        The ramp-in: distance of its start angle from the shape's (rad) and its length (s).
    theta_ref, theta_dot_ref, theta_dot_fla : ndarray, shape (horizon_points,)
        θr (rad), θ̇r (rad/s) and the FLA's velocity input (rad/s) over the horizon,
        overwritten by every :meth:`advance` (no allocation).
    """

    def __init__(self, reference, horizon_points: int, dt_s: float,
                 settings: HaltingSettings | None = None, *,
                 theta_ref_out: np.ndarray | None = None, compiled: bool = False,
                 cache_dir: Path | str | None = None):
        self.reference = reference
        self.settings = settings or HaltingSettings()
        n = int(horizon_points)
        self._offsets = dt_s * np.arange(n)
        self._sine = isinstance(reference, SinusoidReference)
        self._period = reference.period_s
        self.theta_ref = (np.empty(n) if theta_ref_out is None
                          else check_buffer(theta_ref_out, (n,), "theta_ref_out"))
        self.theta_dot_ref = np.empty(n)
        self.theta_dot_fla = np.empty(n)
        self._t = np.empty(n)
        self.ramp_delta_rad = 0.0
        self.ramp_s = RAMP_S
        if self._sine:
            self._w = 2 * math.pi * reference.frequency_hz
            state = [0.0, self._w, reference.amplitude_rad, reference.offset_rad, 0.0, 0.0,
                     RAMP_S]
        else:
            self._grid = np.linspace(0.0, 1.0, TABLE_POINTS)
            self._table = np.ascontiguousarray(np.column_stack(reference.table(TABLE_POINTS)))
            self._theta_table, self._theta_dot_table = self._table[:, 0], self._table[:, 1]
            state = [0.0, self._period, 0.0, 0.0, RAMP_S]
        self._state = np.array(state)
        self._kernel_call = None
        kernel = (_reference_kernel(n, float(dt_s), not self._sine, cache_dir)
                  if compiled else None)
        if kernel is not None:
            inputs = [self._state] if self._sine else [self._state, self._table.reshape(-1)]
            self._kernel_call = kernel.bind(
                inputs, [self.theta_ref, self.theta_dot_ref, self.theta_dot_fla])
        self.reset()

    @property
    def backend(self) -> str:
        """``"compiled"`` (the generated C kernel) or ``"numpy"``."""
        return "numpy" if self._kernel_call is None else "compiled"

    def reset(self, clock_s: float = 0.0, *, ramp_from_rad: float | None = None) -> None:
        """Restart at ``clock_s`` on the reference's clock, not halted.

        Parameters
        ----------
        clock_s : float
            The reference's clock, s.
        ramp_from_rad : float, optional
            Ramp in from this angle (rad; e.g. the leg's) to the shape; None: no ramp.
        """
        self.clock_s = float(clock_s)
        self.halted = False
        delta = 0.0
        if ramp_from_rad is not None and math.isfinite(ramp_from_rad):
            delta = float(ramp_from_rad) - float(self.reference.theta(self.clock_s))
        self.ramp_delta_rad = delta
        self.ramp_s = ramp_time_s(delta)
        state = self._state
        state[-2], state[-1] = delta, self.ramp_s
        self._fill()

    @property
    def phase(self) -> float:
        """Position in the reference cycle, [0, 1)."""
        return (self.clock_s / self._period) % 1.0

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

    def rewind(self, clock_s: float, halted: bool) -> None:
        """Go back to an earlier state of :meth:`advance`: the clock ``clock_s`` (s) and the
        halted flag, with the horizon refilled (the ramp-in is kept)."""
        self.clock_s = float(clock_s)
        self.halted = bool(halted)
        self._fill()

    def _fill(self) -> None:
        state = self._state
        if self._kernel_call is not None:
            state[0] = self.clock_s
            state[4 if self._sine else 2] = 1.0 if self.halted else 0.0
            self._kernel_call()
            return
        t = self._t
        np.add(self._offsets, self.clock_s, out=t)
        if self._sine:
            ref = self.reference
            np.subtract(t * self._w, math.pi, out=self.theta_ref)
            np.sin(self.theta_ref, out=self.theta_dot_fla)
            self.theta_dot_fla *= -ref.amplitude_rad * self._w
            np.cos(self.theta_ref, out=self.theta_ref)
            self.theta_ref *= ref.amplitude_rad
            self.theta_ref += ref.offset_rad
        else:
            phase = np.mod(t / self._period, 1.0)
            self.theta_ref[:] = np.interp(phase, self._grid, self._theta_table)
            self.theta_dot_fla[:] = np.interp(phase, self._grid, self._theta_dot_table)
        if self.ramp_delta_rad != 0.0 and self.clock_s < self.ramp_s:
            s, ds = min_jerk_blend(t / self.ramp_s)
            self.theta_ref += self.ramp_delta_rad * (1.0 - s)
            self.theta_dot_fla -= self.ramp_delta_rad * ds / self.ramp_s
        if self.halted:
            self.theta_ref.fill(self.theta_ref[0])
            self.theta_dot_ref.fill(0.0)
        else:
            np.copyto(self.theta_dot_ref, self.theta_dot_fla)
