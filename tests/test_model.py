"""The knee model: numpy and casadi agree, RK4 converges, parameters validate."""

import math

import casadi as ca
import numpy as np
import pytest

from kneeaan.errors import ConfigError
from kneeaan.model import KneeParams, rk4_step, static_equilibrium, theta_ddot

EXO = KneeParams(0.0377, 0.0207, 1.7536)
S1 = EXO + KneeParams(0.4315, 0.1676, 14.256)


def test_equation_value_by_value():
    # J θ̈ + B θ̇ + τg sin θ − τh = τe
    th, thd, tau_e, tau_h = 0.6, -0.3, 4.0, 1.5
    acc = theta_ddot(th, thd, tau_e, tau_h, S1)
    lhs = S1.inertia * acc + S1.damping * thd + S1.gravity_torque * math.sin(th) - tau_h
    assert lhs == pytest.approx(tau_e, abs=1e-12)


def test_numpy_and_casadi_agree():
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    h = ca.SX.sym("h")
    f = ca.Function("f", [x, u, h], [rk4_step(x, u, h, S1, 0.01, 3)])
    rng = np.random.default_rng(0)
    for _ in range(20):
        x0 = rng.uniform([-0.5, -2], [1.5, 2])
        uu, hh = rng.uniform(-20, 20, 2)
        np.testing.assert_allclose(
            np.asarray(f(x0, uu, hh)).ravel(), rk4_step(x0, uu, hh, S1, 0.01, 3), atol=1e-12
        )


def test_rk4_fourth_order_convergence():
    x0 = np.array([1.0, 0.0])
    ref = rk4_step(x0, 0.0, 0.0, S1, 1.0, 4000)
    e1 = np.abs(rk4_step(x0, 0.0, 0.0, S1, 1.0, 20) - ref).max()
    e2 = np.abs(rk4_step(x0, 0.0, 0.0, S1, 1.0, 40) - ref).max()
    assert 12 < e1 / e2 < 20  # ≈ 2^4


def test_static_equilibrium_and_period():
    th = static_equilibrium(5.0, 0.0, S1)
    assert S1.gravity_torque * math.sin(th) == pytest.approx(5.0)
    expected = 2 * math.pi * math.sqrt(S1.inertia / S1.gravity_torque)
    assert S1.natural_period_s == pytest.approx(expected)
    with pytest.raises(ConfigError):
        static_equilibrium(100.0, 0.0, S1)


@pytest.mark.parametrize("bad", [dict(inertia=0.0), dict(damping=-1.0),
                                 dict(gravity_torque=float("nan"))])
def test_params_validate(bad):
    kw = dict(inertia=0.1, damping=0.1, gravity_torque=1.0) | bad
    with pytest.raises(ConfigError):
        KneeParams(**kw)
