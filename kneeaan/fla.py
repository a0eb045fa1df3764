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

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
from pydantic import Field, model_validator
from scipy.special import expit

from kneeaan.compiled import codegen
from kneeaan.compiled.binding import check_buffer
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


def fla_function(membership: MembershipSettings, horizon_steps: int,
                 rise_offsets: tuple[float, ...] | None = None) -> ca.Function:
    """The FLA over a horizon as a casadi Function (generated to C for the control loop).

    ``fla_horizon(tau_h_hat[N], theta_dot_ref[N], penalties[2], m_cap[1])
    -> (mu_a[N], mu_s[N], m[N])`` with ``penalties = (pA, pS)``: the same equations and
    clipping as :func:`assistance_mode` (τ̂h in N·m, θ̇r in rad/s). A clip that meets NaN
    keeps it (as numpy's ``minimum``/``maximum`` do; C's ``fmin`` would drop it).

    With ``rise_offsets`` (r_j, how much m may rise from now to horizon step j) m is rate
    limited as :class:`ModeDetector` documents: ``m_now = min(m_0, m_cap)``,
    ``m_j ← min(m_j, m_now + r_j)``; without, ``m_cap`` is ignored.
    """
    n = int(horizon_steps)
    tau = ca.SX.sym("tau_h_hat", n)
    vel = ca.SX.sym("theta_dot_ref", n)
    penalties = ca.SX.sym("penalties", 2)
    m_cap = ca.SX.sym("m_cap", 1)
    mf = membership

    def sigmoid(member: Sigmoid, x):
        return 1.0 / (1.0 + ca.exp(-member.a * (x - member.c)))

    g = mf.velocity_zero
    t_neg, t_pos = sigmoid(mf.torque_negative, tau), sigmoid(mf.torque_positive, tau)
    v_neg, v_pos = sigmoid(mf.velocity_negative, vel), sigmoid(mf.velocity_positive, vel)
    v_zero = ca.exp(-0.5 * ((vel - g.c) / g.sigma) ** 2)
    # products are >= 0: only the upper clip of μ and the lower clip of m can act
    mu_a = t_neg * v_neg + t_pos * v_pos
    mu_a = ca.if_else(mu_a > 1.0, 1.0, mu_a)
    mu_s = t_neg * (v_zero + v_pos) + t_pos * (v_zero + v_neg)
    mu_s = ca.if_else(mu_s > 1.0, 1.0, mu_s)
    m = 1.0 - (penalties[0] * mu_a + penalties[1] * mu_s)
    m = ca.if_else(m < 0.0, 0.0, m)
    if rise_offsets is not None:
        m_now = ca.if_else(m_cap < m[0], m_cap, m[0])  # Python's min(m_0, m_cap)
        ceiling = m_now + ca.DM(rise_offsets)
        m = ca.if_else(ceiling < m, ceiling, m)
    return ca.Function("fla_horizon", [tau, vel, penalties, m_cap], [mu_a, mu_s, m],
                       ["tau_h_hat", "theta_dot_ref", "penalties", "m_cap"],
                       ["mu_a", "mu_s", "m"])


@functools.lru_cache(maxsize=16)
def _fla_kernel(membership: MembershipSettings, horizon_steps: int,
                rise_offsets: tuple[float, ...] | None, cache_dir: Path | str | None):
    """The compiled :func:`fla_function`, built once per process and shape, or None
    without a C compiler."""
    return codegen.build_kernel(fla_function(membership, horizon_steps, rise_offsets),
                                "kneeaan_fla", cache_dir)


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
    rise_offsets : array_like, shape (N,), optional
        Rate limit of m over the horizon (the `safe` preset's): m may fall at once but rise
        at most ``rise_offsets[j]`` from now to step j (0 at j = 0, e.g. ``rise·t_j``), and
        not above :attr:`m_cap` now: ``m_now = min(m_0, m_cap)``,
        ``m_j ← min(m_j, m_now + rise_offsets[j])``. Default: no limit.
    compiled : bool
        Evaluate the horizon with the FLA generated to C (:func:`fla_function`, compiled
        once and cached like the MPC): one foreign call instead of ~13 numpy calls, for the
        control loop. Falls back to numpy when no C compiler is found.
    cache_dir : path, optional
        Library cache of the compiled kernel (default: the MPC's).

    Attributes
    ----------
    mu_a, mu_s, mode_weight : ndarray, shape (N,)
        Outputs of the last :meth:`evaluate_horizon`.
    m_cap : ndarray, shape (1,)
        With ``rise_offsets``: the largest m allowed now, set by the caller before each
        horizon evaluation (e.g. the last m plus the rise allowed since), 1.
    """

    def __init__(self, p_a: float = 0.5, p_s: float = 1.0,
                 membership: MembershipSettings = PAPER_MEMBERSHIP, horizon_steps: int = 1,
                 *, rise_offsets=None, compiled: bool = False,
                 cache_dir: Path | str | None = None):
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
        self._penalties = np.zeros(2)
        self.set_penalties(p_a, p_s)
        self.m_cap = np.full(1, np.inf)
        self._rise = None
        if rise_offsets is not None:
            self._rise = np.array(rise_offsets, dtype=float)
            if self._rise.shape != (n,) or not np.isfinite(self._rise).all():
                raise ConfigError(f"rise_offsets must be {n} finite values, got "
                                  f"{rise_offsets!r}")
            self._ceiling = np.empty(n)
        self._kernel = None
        if compiled:
            rise = None if self._rise is None else tuple(self._rise.tolist())
            self._kernel = _fla_kernel(membership, n, rise, cache_dir)
            if self._kernel is not None:
                self._tau_in = np.zeros(n)
                self._vel_in = np.zeros(n)
                self._kernel_call = self._kernel.bind(
                    [self._tau_in, self._vel_in, self._penalties, self.m_cap],
                    [self.mu_a, self.mu_s, self.mode_weight])

    @property
    def backend(self) -> str:
        """``"compiled"`` (the generated C kernel) or ``"numpy"``: how the horizon is
        evaluated."""
        return "compiled" if self._kernel is not None else "numpy"

    def set_penalties(self, p_a: float, p_s: float) -> None:
        """Change pA and pS (e.g. a therapist's command during a session)."""
        _check_penalties(p_a, p_s)
        self.p_a, self.p_s = float(p_a), float(p_s)
        self._penalties[:] = (self.p_a, self.p_s)  # in place: a bound kernel reads it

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
        if self._kernel is not None:
            self._tau_in[:] = tau_h_hat
            self._vel_in[:] = theta_dot_ref
            self._kernel_call()
            return self.mode_weight
        return self._evaluate_numpy(tau_h_hat, theta_dot_ref)

    def bind(self, tau_h_hat: np.ndarray, theta_dot_ref: np.ndarray,
             mode_weight: np.ndarray | None = None) -> Callable[[], object]:
        """A zero-argument callable evaluating the horizon FLA on these buffers.

        The control loop binds its persistent horizon arrays once; each call then reads
        them and writes :attr:`mu_a`, :attr:`mu_s` and ``mode_weight`` without any
        argument conversion (compiled: one foreign call).

        Parameters
        ----------
        tau_h_hat, theta_dot_ref : ndarray, shape (N,)
            Contiguous float64 buffers the caller fills before each call, N·m and rad/s.
        mode_weight : ndarray, shape (N,), optional
            Where m goes (default :attr:`mode_weight`).
        """
        n = self.horizon_steps
        for name, a in (("tau_h_hat", tau_h_hat), ("theta_dot_ref", theta_dot_ref)):
            check_buffer(a, (n,), f"FLA buffer {name!r}", writable=False, error=ConfigError)
        if mode_weight is not None:
            check_buffer(mode_weight, (n,), "FLA buffer 'mode_weight'", error=ConfigError)
        out = self.mode_weight if mode_weight is None else mode_weight
        if self._kernel is not None:
            return self._kernel.bind([tau_h_hat, theta_dot_ref, self._penalties, self.m_cap],
                                     [self.mu_a, self.mu_s, out])

        def evaluate() -> None:
            m = self._evaluate_numpy(tau_h_hat, theta_dot_ref)
            if out is not m:
                out[:] = m

        return evaluate

    def _evaluate_numpy(self, tau_h_hat: np.ndarray, theta_dot_ref: np.ndarray) -> np.ndarray:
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
        self.limit_rise(m)
        return m

    def limit_rise(self, mode_weight: np.ndarray) -> None:
        """Apply the rate limit of ``rise_offsets`` and :attr:`m_cap` to a horizon of m in
        place (no-op without ``rise_offsets``): what the horizon evaluation does to its
        own m, for an m from elsewhere (the control law's m = 1 while the HTE is off)."""
        if self._rise is not None:
            m_now = min(float(mode_weight[0]), float(self.m_cap[0]))
            np.add(self._rise, m_now, out=self._ceiling)
            np.minimum(mode_weight, self._ceiling, out=mode_weight)
