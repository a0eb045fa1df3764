"""Fuzzy logic algorithm (FLA): assistance mode from τ̂h and θ̇r (paper §"Fuzzy Logic Algorithm").

Membership functions (paper, Table of membership functions)::

    sigmoid  f(x) = 1 / (1 + exp(−a·(x − c)))
    Gaussian f(x) = exp(−(x − c)² / (2σ²))

    f^N(τ̂h): sigmoid a = −4, c = −1      f^P(τ̂h): sigmoid a = 4, c = 1
    f^N(θ̇r): sigmoid a = −20, c = −0.1   f^Z(θ̇r): Gaussian σ = 0.1, c = 0
    f^P(θ̇r): sigmoid a = 20, c = 0.1

Larsen product rules::

    μA = f^N(τ̂h)·f^N(θ̇r) + f^P(τ̂h)·f^P(θ̇r)
    μS = f^N(τ̂h)·(f^Z(θ̇r) + f^P(θ̇r)) + f^P(τ̂h)·(f^Z(θ̇r) + f^N(θ̇r))
    m  = 1 − (pA·μA + pS·μS)

μA, μS and m are clipped to [0, 1]: the θ̇r memberships can sum above 1 (DESIGN §1.2).
Units: τ̂h in N·m, θ̇r in rad/s; μA, μS, m dimensionless.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field, model_validator
from scipy.special import expit

from kneeaan.config import FrozenModel
from kneeaan.errors import ConfigError


class Sigmoid(FrozenModel):
    """Sigmoidal membership ``1 / (1 + exp(−a·(x − c)))``.

    Attributes
    ----------
    a : float
        Steepness, 1/unit of x (sign: > 0 rises with x, < 0 falls).
    c : float
        Centre (membership 0.5), unit of x.
    """

    a: float = Field(allow_inf_nan=False)
    c: float = Field(allow_inf_nan=False)

    @model_validator(mode="after")
    def _steep(self):
        if self.a == 0:
            raise ValueError("sigmoid steepness a must not be 0")
        return self

    def __call__(self, x):
        """Membership of ``x`` (array or float)."""
        return expit(self.a * (np.asarray(x, dtype=float) - self.c))


class Gaussian(FrozenModel):
    """Gaussian membership ``exp(−(x − c)² / (2σ²))``.

    Attributes
    ----------
    sigma : float
        Width (> 0), unit of x.
    c : float
        Centre (membership 1), unit of x.
    """

    sigma: float = Field(gt=0, allow_inf_nan=False)
    c: float = Field(0.0, allow_inf_nan=False)

    def __call__(self, x):
        """Membership of ``x`` (array or float)."""
        z = (np.asarray(x, dtype=float) - self.c) / self.sigma
        return np.exp(-0.5 * z * z)


class MembershipSettings(FrozenModel):
    """Membership functions of the FLA; the defaults are the paper's table.

    ``Negative`` sigmoids must fall with x (a < 0) and ``Positive`` ones rise (a > 0), and
    the negative centre must not lie above the positive one.
    """

    torque_negative: Sigmoid = Sigmoid(a=-4.0, c=-1.0)
    torque_positive: Sigmoid = Sigmoid(a=4.0, c=1.0)
    velocity_negative: Sigmoid = Sigmoid(a=-20.0, c=-0.1)
    velocity_zero: Gaussian = Gaussian(sigma=0.1, c=0.0)
    velocity_positive: Sigmoid = Sigmoid(a=20.0, c=0.1)

    @model_validator(mode="after")
    def _orientation(self):
        for name in ("torque_negative", "velocity_negative"):
            if getattr(self, name).a >= 0:
                raise ValueError(f"{name}.a must be negative (membership falls with x), "
                                 f"got {getattr(self, name).a}")
        for name in ("torque_positive", "velocity_positive"):
            if getattr(self, name).a <= 0:
                raise ValueError(f"{name}.a must be positive (membership rises with x), "
                                 f"got {getattr(self, name).a}")
        for kind in ("torque", "velocity"):
            neg, pos = getattr(self, f"{kind}_negative"), getattr(self, f"{kind}_positive")
            if neg.c > pos.c:
                raise ValueError(f"{kind}_negative.c ({neg.c}) must not exceed "
                                 f"{kind}_positive.c ({pos.c})")
        return self


PAPER_MEMBERSHIP = MembershipSettings()


@dataclass(frozen=True)
class AssistanceMode:
    """FLA output.

    Attributes
    ----------
    mu_a : ndarray or float
        Active-assist likelihood μA ∈ [0, 1].
    mu_s : ndarray or float
        Safety likelihood μS ∈ [0, 1].
    mode_weight : ndarray or float
        m = 1 − (pA·μA + pS·μS) ∈ [0, 1]: the MPC's tracking-weight factor.
    """

    mu_a: np.ndarray
    mu_s: np.ndarray
    mode_weight: np.ndarray


def _check_penalties(p_a: float, p_s: float) -> None:
    for name, value in (("p_a", p_a), ("p_s", p_s)):
        if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
            raise ConfigError(f"FLA parameter {name!r} must lie in [0, 1], got {value!r}")


def assistance_mode(tau_h_hat, theta_dot_ref, *, p_a: float = 0.5, p_s: float = 1.0,
                    membership: MembershipSettings = PAPER_MEMBERSHIP) -> AssistanceMode:
    """μA, μS and the mode weight m, vectorised over any broadcastable inputs.

    Parameters
    ----------
    tau_h_hat : array_like
        Estimated human torque τ̂h, N·m.
    theta_dot_ref : array_like
        Reference angular velocity θ̇r, rad/s.
    p_a, p_s : float
        Active-assist and safety penalties, each in [0, 1] (paper: 0.5 and 1.0).
    membership : MembershipSettings
        Membership functions (default: the paper's).

    Returns
    -------
    AssistanceMode
        Arrays of the broadcast shape; NaN inputs give NaN outputs.
    """
    _check_penalties(p_a, p_s)
    mf = membership
    tau = np.asarray(tau_h_hat, dtype=float)
    vel = np.asarray(theta_dot_ref, dtype=float)
    t_neg, t_pos = mf.torque_negative(tau), mf.torque_positive(tau)
    v_neg, v_zero, v_pos = mf.velocity_negative(vel), mf.velocity_zero(vel), \
        mf.velocity_positive(vel)
    mu_a = np.clip(t_neg * v_neg + t_pos * v_pos, 0.0, 1.0)
    mu_s = np.clip(t_neg * (v_zero + v_pos) + t_pos * (v_zero + v_neg), 0.0, 1.0)
    m = np.clip(1.0 - (p_a * mu_a + p_s * mu_s), 0.0, 1.0)
    return AssistanceMode(mu_a=mu_a, mu_s=mu_s, mode_weight=m)


def _sigmoid(z: float) -> float:
    """1 / (1 + exp(−z)) without overflow."""
    if z >= 0.0:
        return 1.0 / (1.0 + math.exp(-z))
    e = math.exp(z)
    return e / (1.0 + e)


class ModeDetector:
    """The FLA for the control loop: scalar fast path and an allocation-free horizon path.

    Parameters
    ----------
    p_a, p_s : float
        Penalties in [0, 1].
    membership : MembershipSettings
    horizon_steps : int
        Length N of the horizon arrays :meth:`evaluate_horizon` fills.

    Attributes
    ----------
    mu_a, mu_s, mode_weight : ndarray, shape (N,)
        Outputs of the last :meth:`evaluate_horizon`.
    """

    def __init__(self, p_a: float = 0.5, p_s: float = 1.0,
                 membership: MembershipSettings = PAPER_MEMBERSHIP, horizon_steps: int = 1):
        _check_penalties(p_a, p_s)
        self.membership = membership
        self.horizon_steps = n = int(horizon_steps)
        mf = membership
        # rows: τ negative, τ positive, θ̇ negative, θ̇ positive (sigmoids), θ̇ zero (Gaussian)
        self._sig = [(mf.torque_negative.a, mf.torque_negative.c),
                     (mf.torque_positive.a, mf.torque_positive.c),
                     (mf.velocity_negative.a, mf.velocity_negative.c),
                     (mf.velocity_positive.a, mf.velocity_positive.c)]
        g = mf.velocity_zero
        self._gc, self._g_scale = g.c, 1.0 / (math.sqrt(2.0) * g.sigma)
        self._gain = np.array([[s[0]] for s in self._sig] + [[self._g_scale]])
        self._offset = np.array([[s[0] * s[1]] for s in self._sig] + [[self._g_scale * g.c]])
        self._gain_tau, self._gain_vel = self._gain[:2], self._gain[2:]
        self._z = np.empty((5, n))
        self._z_tau, self._z_vel = self._z[:2], self._z[2:]
        self._f = np.empty((5, n))
        self._f_sig, self._f_gauss = self._f[:4], self._f[4]
        self._z_sig, self._z_gauss = self._z[:4], self._z[4]
        # products f_τ[i]·f_θ̇[j]: τ rows (N, P) × θ̇ rows (N, P, Z), as persistent views
        self._prod = np.empty((2, 3, n))
        self._prod_flat = self._prod.reshape(6, n)
        self._f_tau_b = self._f[0:2, None, :]
        self._f_vel_b = self._f[None, 2:5, :]
        # μA, μS as weighted sums of the six products, θ̇ order (N, P, Z)
        self._rules = np.array([[1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                                [0.0, 1.0, 1.0, 1.0, 0.0, 1.0]])
        self._mu = np.empty((2, n))
        self._ones = np.ones((2, n))  # clip bounds as arrays: cheaper than Python floats
        self._zeros_n = np.zeros(n)
        self.mu_a, self.mu_s = self._mu[0], self._mu[1]
        self.mode_weight = np.empty(n)
        self.set_penalties(p_a, p_s)

    def set_penalties(self, p_a: float, p_s: float) -> None:
        """Change pA and pS (e.g. a therapist's command during a session)."""
        _check_penalties(p_a, p_s)
        self.p_a, self.p_s = float(p_a), float(p_s)
        self._penalties = np.array([self.p_a, self.p_s])

    def evaluate(self, tau_h_hat: float, theta_dot_ref: float) -> tuple[float, float, float]:
        """Scalar FLA: ``(mu_a, mu_s, mode_weight)`` for one τ̂h (N·m) and θ̇r (rad/s)."""
        (a0, c0), (a1, c1), (a2, c2), (a3, c3) = self._sig
        t_neg = _sigmoid(a0 * (tau_h_hat - c0))
        t_pos = _sigmoid(a1 * (tau_h_hat - c1))
        v_neg = _sigmoid(a2 * (theta_dot_ref - c2))
        v_pos = _sigmoid(a3 * (theta_dot_ref - c3))
        z = (theta_dot_ref - self._gc) * self._g_scale
        v_zero = math.exp(-z * z)
        mu_a = min(max(t_neg * v_neg + t_pos * v_pos, 0.0), 1.0)
        mu_s = min(max(t_neg * (v_zero + v_pos) + t_pos * (v_zero + v_neg), 0.0), 1.0)
        m = min(max(1.0 - (self.p_a * mu_a + self.p_s * mu_s), 0.0), 1.0)
        return mu_a, mu_s, m

    def evaluate_horizon(self, tau_h_hat: np.ndarray, theta_dot_ref: np.ndarray) -> np.ndarray:
        """FLA over the horizon into preallocated arrays; returns :attr:`mode_weight`.

        Parameters
        ----------
        tau_h_hat : ndarray, shape (N,)
            τ̂h over the horizon, N·m.
        theta_dot_ref : ndarray, shape (N,)
            θ̇r over the horizon, rad/s.
        """
        z = self._z
        # z = gain·x − offset per membership row (the inputs broadcast over their rows)
        np.multiply(tau_h_hat, self._gain_tau, out=self._z_tau)
        np.multiply(theta_dot_ref, self._gain_vel, out=self._z_vel)
        np.subtract(z, self._offset, out=z)
        expit(self._z_sig, out=self._f_sig)
        g = self._f_gauss
        np.square(self._z_gauss, out=g)
        np.negative(g, out=g)
        np.exp(g, out=g)
        np.multiply(self._f_tau_b, self._f_vel_b, out=self._prod)
        np.dot(self._rules, self._prod_flat, out=self._mu)
        # clip to [0, 1]: the products are ≥ 0 already, and with μ ≤ 1 and pA, pS ≥ 0, m ≤ 1
        np.minimum(self._mu, self._ones, out=self._mu)
        m = self.mode_weight
        np.dot(self._penalties, self._mu, out=m)
        np.subtract(self._ones[0], m, out=m)
        np.maximum(m, self._zeros_n, out=m)
        return m
