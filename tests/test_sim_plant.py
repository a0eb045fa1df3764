"""The simulated plant and sensors against analytic truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, signal

from kneeaan.hardware.base import Backend
from kneeaan.hardware.sim import (
    PAPER_EXO,
    VIRTUAL_SUBJECTS,
    SimBackend,
    SimulatorSettings,
    load_virtual_subject,
)
from kneeaan.model import static_equilibrium

RATE = 500.0
DT = 1.0 / RATE


def _free_run(subject, seconds, *, theta0, tau_e=0.0, settings=None, seed=0):
    """Command a constant torque for ``seconds``; return true t, θ, θ̇ and the readings."""
    settings = (settings or SimulatorSettings()).model_copy(update={"initial_theta_rad": theta0})
    backend = SimBackend(settings, subject, "R", seed=seed)
    backend.open()
    n = int(round(seconds * RATE))
    out = {k: np.empty(n + 1) for k in ("theta", "theta_dot", "read", "read_dot", "tau_m",
                                        "tau_h")}
    for i in range(n + 1):
        truth = backend.ground_truth()
        fb = backend.actuator.read()
        out["theta"][i], out["theta_dot"][i] = truth["theta"], truth["theta_dot"]
        out["read"][i], out["read_dot"][i], out["tau_m"][i] = fb.theta, fb.theta_dot, \
            fb.tau_e_measured
        out["tau_h"][i] = truth["tau_h"]
        if i < n:
            backend.actuator.command_torque(tau_e)
            backend.advance(DT)
    out["t"] = np.arange(n + 1) * DT
    return backend, out


def _subjects():
    return [None] + [load_virtual_subject(name) for name in VIRTUAL_SUBJECTS]


def _params(subject):
    return PAPER_EXO if subject is None else PAPER_EXO + subject.limb_params()


def test_backend_satisfies_protocol():
    backend = SimBackend(SimulatorSettings(), load_virtual_subject("paper-S1"))
    assert isinstance(backend, Backend)
    assert backend.actuator.torque_limit_nm == 25.0
    assert backend.emg.rate_hz == 2048.0 and backend.emg.n_channels == 2


def test_plant_is_exo_plus_limb():
    s2 = load_virtual_subject("paper-S2")
    backend = SimBackend(SimulatorSettings(), s2)
    assert backend.plant_params.inertia == pytest.approx(0.0377 + 0.1927)
    assert backend.plant_params.damping == pytest.approx(0.0207 + 0.1534)
    assert backend.plant_params.gravity_torque == pytest.approx(1.7536 + 7.5008)
    assert SimBackend(SimulatorSettings(), None).plant_params == PAPER_EXO


@pytest.mark.parametrize(("index", "torque_fraction"),
                         [(0, 0.4), (1, 0.4), (2, 0.0), (3, -0.3)],
                         ids=["exo", "S1", "S2-hanging", "S3-flexed"])
def test_free_swing_settles_to_the_analytic_equilibrium(index, torque_fraction):
    subject = _subjects()[index]
    params = _params(subject)
    tau_e = torque_fraction * params.gravity_torque
    expected = static_equilibrium(tau_e, 0.0, params)
    _, out = _free_run(subject, 12.0, theta0=expected + 0.15, tau_e=tau_e)
    assert np.all(np.abs(out["tau_h"]) < 1e-9), "a relaxed person exerts no torque"
    tail = out["t"] > 12.0 - params.natural_period_s
    centre = 0.5 * (out["read"][tail].max() + out["read"][tail].min())
    assert centre == pytest.approx(expected, abs=1e-3)
    # What is left of the swing is what exp(-B/(2J)·t) leaves of the initial amplitude.
    left = 0.15 * math.exp(-params.damping / (2 * params.inertia) * out["t"][tail][0])
    assert np.ptp(out["read"][tail]) < 2.2 * left + 1e-4


def _upward_crossings(t, x):
    i = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    return t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])


@pytest.mark.parametrize("index", range(4), ids=["exo", *VIRTUAL_SUBJECTS])
def test_small_oscillation_period_and_decay(index):
    subject = _subjects()[index]
    params = _params(subject)
    _, out = _free_run(subject, 12.0, theta0=0.05)
    crossings = _upward_crossings(out["t"], out["theta"])
    period = np.mean(np.diff(crossings))
    assert period == pytest.approx(params.natural_period_s, rel=0.02)
    # Amplitude decays as exp(-B/(2J)·t): fit the log of the positive peaks (encoder read).
    peaks, _ = signal.find_peaks(out["read"], distance=int(0.5 * period * RATE))
    rate = -np.polyfit(out["t"][peaks], np.log(out["read"][peaks]), 1)[0]
    assert rate == pytest.approx(params.damping / (2 * params.inertia), rel=0.05)


def test_energy_lost_equals_damping_work():
    subject = load_virtual_subject("paper-S1")
    params = _params(subject)
    _, out = _free_run(subject, 8.0, theta0=0.45)  # inside the end stops
    energy = 0.5 * params.inertia * out["theta_dot"] ** 2 + params.gravity_torque * (
        1 - np.cos(out["theta"]))
    work = params.damping * integrate.trapezoid(out["theta_dot"] ** 2, x=out["t"])
    assert energy[0] - energy[-1] == pytest.approx(work, rel=0.01)


def test_end_stop_holds_the_leg_at_full_extension():
    settings = SimulatorSettings()
    _, out = _free_run(None, 3.0, theta0=1.0, tau_e=25.0)
    k = settings.end_stop_stiffness_nm_per_rad
    expected = settings.theta_max_rad + (25.0 - PAPER_EXO.gravity_torque) / k
    assert out["read"][-1] == pytest.approx(expected, abs=1e-4)
    assert out["theta"].max() < settings.theta_max_rad + 0.2
    _, low = _free_run(None, 3.0, theta0=0.0, tau_e=-25.0)
    expected_low = settings.theta_min_rad - (25.0 - PAPER_EXO.gravity_torque * math.sin(
        -settings.theta_min_rad)) / k
    assert low["read"][-1] == pytest.approx(expected_low, abs=1e-4)


def test_torque_is_clamped_at_the_hard_limit_and_measured_with_noise():
    backend, out = _free_run(None, 1.0, theta0=0.0, tau_e=80.0)
    assert backend.actuator.tau_e_applied == 25.0
    measured = out["tau_m"][1:]
    assert abs(measured.mean() - 25.0) < 0.02
    assert 0.02 < measured.std() < 0.1
    backend.actuator.command_torque(float("nan"))
    assert backend.actuator.tau_e_applied == 0.0
    backend.actuator.command_torque(-1e6)
    assert backend.actuator.tau_e_applied == -25.0


def test_encoder_quantisation_and_first_order_velocity_filter():
    settings = SimulatorSettings()
    _, out = _free_run(load_virtual_subject("paper-S3"), 4.0, theta0=0.7, settings=settings)
    step = 2 * math.pi / settings.encoder_counts_per_rev
    counts = out["read"] / step
    assert np.allclose(counts, np.round(counts), atol=1e-6)
    assert np.max(np.abs(out["read"] - out["theta"])) <= step / 2 + 1e-12
    # theta_dot = first-order 5 Hz Butterworth of the difference quotient, value by value.
    b, a = signal.butter(1, 5.0, fs=RATE)
    raw = np.diff(out["read"]) / DT
    zi = signal.lfiltic(b, a, y=[0.0], x=[0.0])
    expected, _ = signal.lfilter(b, a, raw, zi=zi)
    assert np.allclose(out["read_dot"][1:], expected, atol=1e-9)


def test_advance_needs_open_and_the_configured_period():
    backend = SimBackend(SimulatorSettings(), None)
    with pytest.raises(Exception, match="open"):
        backend.advance(DT)
    backend.open()
    with pytest.raises(ValueError, match="control period"):
        backend.advance(0.001)


def test_settings_reject_a_plant_rate_below_2khz():
    with pytest.raises(ValueError, match="2000"):
        SimulatorSettings(substeps=2)
