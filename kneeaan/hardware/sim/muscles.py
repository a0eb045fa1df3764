"""Two antagonist muscle groups: drive → activation → electromechanical delay → torque.

Channel 0 is the extensor (vastus medialis), channel 1 the flexor (biceps femoris). The
neural drive ``u`` sets the (electrical) activation ``a`` through first-order dynamics
with separate activation and deactivation time constants; the EMG shows ``a``; the torque
follows ``a`` after the electromechanical delay, through the nonlinear relation
``f(a) = (e^{A·a} − 1)/(e^A − 1)`` scaled by a force–velocity factor (less torque while
the muscle shortens, more while it is stretched), so a linear HTE fits only approximately.

The EMG amplitude per unit activation is chosen so that a linear fit of envelope → torque
over the subject's working range gives the subject's HTE gains ``a1``, ``a2``.
"""

from __future__ import annotations

import math

import numpy as np

from kneeaan.hardware.sim.scalar import PairDelay, at_least, clamp
from kneeaan.hardware.sim.subjects import MuscleParams, VirtualSubject


def torque_fraction(activation, shape: float):
    """``f(a) = (e^{A·a} − 1)/(e^A − 1)``: torque as a fraction of the maximum.

    Parameters
    ----------
    activation : float or ndarray
        Activation in [0, 1].
    shape : float
        Curvature A (< 0).
    """
    return np.expm1(shape * np.asarray(activation)) / math.expm1(shape)


def activation_for_fraction(fraction, shape: float):
    """Inverse of ``torque_fraction``: the activation giving ``fraction`` of the maximum."""
    y = np.clip(np.asarray(fraction, dtype=float), 0.0, 1.0)
    return np.log1p(y * math.expm1(shape)) / shape


def _fraction(activation: float, shape: float, full_fraction: float) -> float:
    """Scalar ``torque_fraction`` (the per-tick path); ``full_fraction`` is ``e^A − 1``."""
    return math.expm1(shape * activation) / full_fraction


def _activation(fraction: float, shape: float, full_fraction: float) -> float:
    """Scalar ``activation_for_fraction`` (the per-tick path); ``full_fraction`` is
    ``e^A − 1``."""
    return math.log1p(clamp(fraction, 0.0, 1.0) * full_fraction) / shape


def linear_fit_slope(shape: float, max_activation: float, n: int = 401) -> float:
    """Least-squares slope of ``f(a)`` against ``a`` over ``a ∈ [0, max_activation]``.

    What a linear fit through (and with an offset for) the nonlinear relation gives when
    the activations spread evenly over the working range; per unit activation.
    """
    a = np.linspace(0.0, max_activation, n)
    f = torque_fraction(a, shape)
    return float(np.polyfit(a, f, 1)[0])


def emg_gains_mv(subject: VirtualSubject) -> np.ndarray:
    """EMG envelope (mV, mean rectified) at full activation for the two channels.

    Chosen so that ``torque ≈ a1·env0 + a2·env1`` in the least-squares sense over each
    muscle's working range (up to the larger of the subject's assist and resist peaks,
    times the flexion strength ratio for the flexor), at zero velocity.

    Returns
    -------
    ndarray, shape (2,)
        [extensor, flexor] gain, mV per unit activation.
    """
    m, b = subject.muscles, subject.behaviour
    peak = max(b.assist_peak_torque_nm, b.resist_peak_torque_nm)
    gains = []
    for max_torque, hte_gain, working_peak in (
        (m.extensor_max_torque_nm, subject.hte.a1, peak),
        (m.flexor_max_torque_nm, -subject.hte.a2, peak * b.flexion_strength_ratio),
    ):
        working = float(
            activation_for_fraction(min(1.0, working_peak / max_torque), m.torque_shape)
        )
        slope_nm = max_torque * linear_fit_slope(m.torque_shape, max(working, 0.05))
        gains.append(slope_nm / hte_gain)
    return np.array(gains)


class MuscleModel:
    """State of the two muscles, stepped once per control tick.

    Parameters
    ----------
    params : MuscleParams
        Dynamics and capacity.
    dt_s : float
        Tick length, s.
    """

    def __init__(self, params: MuscleParams, dt_s: float) -> None:
        self.params = params
        shape = params.torque_shape
        self._shape = shape
        self._full_fraction = math.expm1(shape)  # e^A − 1, the denominator of f(a)
        self._max = (float(params.extensor_max_torque_nm), float(params.flexor_max_torque_nm))
        self._alpha_up = -math.expm1(-dt_s / params.activation_time_constant_s)
        self._alpha_down = -math.expm1(-dt_s / params.deactivation_time_constant_s)
        ext_rest = params.rest_activation
        flex_rest_fraction = self._max[0] * torque_fraction(ext_rest, shape)
        flex_rest = float(activation_for_fraction(flex_rest_fraction / self._max[1], shape))
        self._rest_drive = (float(ext_rest), flex_rest)
        self._rest_fraction = tuple(torque_fraction(np.array(self._rest_drive), shape).tolist())
        #: Activations (extensor, flexor) now, in [0, 1].
        self.activation: tuple[float, float] = self._rest_drive
        self._delay_line = PairDelay(int(round(params.electromechanical_delay_s / dt_s)),
                                     self.activation)
        self.tau_h = 0.0

    @property
    def delayed_activation(self) -> tuple[float, float]:
        """Activation ``electromechanical_delay_s`` ago: what makes the torque now."""
        return self._delay_line.delayed()

    def torque(self, theta_dot: float) -> float:
        """Net muscle torque at the knee, N·m (positive = extension), at joint velocity
        ``theta_dot`` (rad/s; extension shortens the extensor and stretches the flexor).

        The force–velocity factor acts on the voluntary part only (above the resting
        tone), so a relaxed leg has exactly zero muscle torque at any velocity.
        """
        p = self.params
        effect = p.force_velocity_gain * math.tanh(theta_dot / p.force_velocity_scale_rad_s)
        # torque_fraction of the pair: e^{A·a} − 1 as one array operation, the np.expm1
        # the rest of the model uses (math.expm1 need not round the same way)
        ext_delayed, flex_delayed = self.delayed_activation
        ext_expm1, flex_expm1 = np.expm1([self._shape * ext_delayed,
                                          self._shape * flex_delayed]).tolist()
        ext_fraction = ext_expm1 / self._full_fraction
        flex_fraction = flex_expm1 / self._full_fraction
        ext_rest, flex_rest = self._rest_fraction
        ext = self._max[0] * (ext_rest + (ext_fraction - ext_rest) * (1.0 - effect))
        flex = self._max[1] * (flex_rest + (flex_fraction - flex_rest) * (1.0 + effect))
        return ext - flex

    def drives_for_torque(self, tau_intended_nm: float) -> tuple[float, float]:
        """Neural drives (extensor, flexor) that aim for a net torque, with co-contraction.

        The agonist's drive makes up for the antagonist's co-contraction torque; both are
        limited to full activation (limited strength).
        """
        shape, full = self._shape, self._full_fraction
        agonist = 0 if tau_intended_nm >= 0 else 1
        antagonist = 1 - agonist
        magnitude = abs(tau_intended_nm)
        max_agonist = self._max[agonist]
        first_guess = _activation(magnitude / max_agonist, shape, full)
        antagonist_drive = at_least(self.params.co_contraction * first_guess,
                                    self._rest_drive[antagonist])
        antagonist_torque = self._max[antagonist] * _fraction(antagonist_drive, shape, full)
        agonist_drive = at_least(
            _activation((magnitude + antagonist_torque) / max_agonist, shape, full),
            self._rest_drive[agonist],
        )
        if agonist == 0:
            return agonist_drive, antagonist_drive
        return antagonist_drive, agonist_drive

    def _toward(self, activation: float, drive: float) -> float:
        """One tick of first-order activation dynamics from ``activation`` toward ``drive``
        (clipped to [0, 1]), faster up than down."""
        alpha = self._alpha_up if drive > activation else self._alpha_down
        return activation + alpha * (clamp(drive, 0.0, 1.0) - activation)

    def step(self, drive: tuple[float, float], theta_dot: float) -> None:
        """Advance the activation dynamics by one tick toward ``drive`` (extensor, flexor;
        each clipped to [0, 1]) and update ``tau_h`` (N·m, held over the next tick) at
        joint velocity ``theta_dot``."""
        ext, flex = self.activation
        ext_drive, flex_drive = drive
        self.activation = (self._toward(ext, ext_drive), self._toward(flex, flex_drive))
        self._delay_line.push(*self.activation)
        self.tau_h = self.torque(theta_dot)
