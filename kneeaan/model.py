"""The 1-DOF seated knee model, written once for numpy and casadi.

``J·θ̈ + B·θ̇ + τg·sin θ − τh = τe`` (paper eq. 1), so
``θ̈ = (τe + τh − B·θ̇ − τg·sin θ) / J`` (DESIGN §1.1: the MPC constraint printed in the
paper has its signs flipped; this is the model equation).

Every function here accepts floats, numpy arrays or casadi ``SX``/``MX``/``DM`` values and
returns the same kind, so the MPC builds its dynamics from exactly this code.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import casadi as ca
import numpy as np

from kneeaan.errors import ConfigError

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


def _is_symbolic(*values) -> bool:
    return any(isinstance(v, _CASADI_TYPES) for v in values)


def _sin(x):
    return ca.sin(x) if isinstance(x, _CASADI_TYPES) else np.sin(x)


@dataclass(frozen=True)
class KneeParams:
    """Lumped parameters of the knee model.

    Parameters
    ----------
    inertia : float
        J, kg·m², > 0 (exoskeleton alone, limb alone or both, see ``__add__``).
    damping : float
        B, N·m·s/rad, ≥ 0.
    gravity_torque : float
        τg, N·m, ≥ 0: the gravity torque of the shank at θ = π/2.
    """

    inertia: float
    damping: float
    gravity_torque: float

    def __post_init__(self) -> None:
        for name in ("inertia", "damping", "gravity_torque"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ConfigError(f"KneeParams.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.inertia <= 0:
            raise ConfigError(f"KneeParams.inertia must be > 0 kg*m^2, got {self.inertia!r}")
        if self.damping < 0:
            raise ConfigError(f"KneeParams.damping must be >= 0 N*m*s/rad, got {self.damping!r}")
        if self.gravity_torque < 0:
            raise ConfigError(
                f"KneeParams.gravity_torque must be >= 0 N*m, got {self.gravity_torque!r}"
            )

    def __add__(self, other: KneeParams) -> KneeParams:
        """Superpose two rigidly coupled bodies (exoskeleton + limb)."""
        return KneeParams(
            self.inertia + other.inertia,
            self.damping + other.damping,
            self.gravity_torque + other.gravity_torque,
        )

    def as_dict(self) -> dict[str, float]:
        """Plain dict ``{inertia, damping, gravity_torque}`` (units: see ``kneeaan.units``)."""
        return asdict(self)

    @property
    def natural_period_s(self) -> float:
        """Small-oscillation period ``2π·sqrt(J/τg)`` about θ = 0, s (inf without gravity)."""
        if self.gravity_torque == 0:
            return math.inf
        return 2 * math.pi * math.sqrt(self.inertia / self.gravity_torque)


def theta_ddot(theta, theta_dot, tau_e, tau_h, params: KneeParams):
    """Angular acceleration of the knee.

    Parameters
    ----------
    theta, theta_dot : float, ndarray or casadi value
        Joint angle, rad, and velocity, rad/s.
    tau_e, tau_h : float, ndarray or casadi value
        Exoskeleton and human torque, N·m (positive = extension).
    params : KneeParams
        Model parameters.

    Returns
    -------
    Same kind as the inputs: θ̈ in rad/s².
    """
    return (
        tau_e + tau_h - params.damping * theta_dot - params.gravity_torque * _sin(theta)
    ) / params.inertia


def torque_for_motion(theta, theta_dot, theta_ddot_, tau_h, params: KneeParams):
    """Inverse dynamics: the exoskeleton torque τe (N·m) that produces the given motion."""
    return (
        params.inertia * theta_ddot_
        + params.damping * theta_dot
        + params.gravity_torque * _sin(theta)
        - tau_h
    )


def state_derivative(x, tau_e, tau_h, params: KneeParams):
    """Time derivative of the state ``x = [θ, θ̇]``.

    ``x`` may be a length-2 sequence/array (numpy; a trailing batch axis is allowed, shape
    ``(2, ...)``) or a 2×1 casadi vector; the result has the same kind and shape.
    """
    theta, theta_dot = x[0], x[1]
    acc = theta_ddot(theta, theta_dot, tau_e, tau_h, params)
    if _is_symbolic(x, tau_e, tau_h, acc):
        return ca.vertcat(theta_dot, acc)
    return np.stack([np.asarray(theta_dot, dtype=float), np.asarray(acc, dtype=float)])


def rk4_step(x, tau_e, tau_h, params: KneeParams, dt_s: float, steps: int = 1):
    """Integrate the knee model over ``dt_s`` with ``steps`` classic RK4 sub-steps.

    Torques are held constant over the interval (zero-order hold).

    Parameters
    ----------
    x : array-like or casadi vector
        State ``[θ (rad), θ̇ (rad/s)]``.
    tau_e, tau_h : float or casadi value
        Exoskeleton and human torque, N·m.
    params : KneeParams
        Model parameters.
    dt_s : float
        Interval length, s (> 0).
    steps : int
        Number of RK4 sub-steps (≥ 1).

    Returns
    -------
    The state after ``dt_s``, same kind as ``x``.
    """
    if steps < 1:
        raise ConfigError(f"rk4_step: steps must be >= 1, got {steps}")
    if not _is_symbolic(x):
        x = np.asarray(x, dtype=float)
    h = dt_s / steps
    for _ in range(steps):
        k1 = state_derivative(x, tau_e, tau_h, params)
        k2 = state_derivative(x + 0.5 * h * k1, tau_e, tau_h, params)
        k3 = state_derivative(x + 0.5 * h * k2, tau_e, tau_h, params)
        k4 = state_derivative(x + h * k3, tau_e, tau_h, params)
        x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def static_equilibrium(tau_e: float, tau_h: float, params: KneeParams) -> float:
    """Angle θ (rad) where a constant torque balances gravity: ``τg·sin θ = τe + τh``.

    Returns the solution in [−π/2, π/2]; raises ``ConfigError`` when gravity cannot balance
    the torque (|τe + τh| > τg).
    """
    total = tau_e + tau_h
    if params.gravity_torque == 0 or abs(total) > params.gravity_torque:
        raise ConfigError(
            f"no static equilibrium: |tau_e + tau_h| = {abs(total):.3g} N*m exceeds "
            f"gravity_torque = {params.gravity_torque:.3g} N*m"
        )
    return math.asin(total / params.gravity_torque)
