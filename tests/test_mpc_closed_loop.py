"""Closed loop on the simulator: 24 s, m = 1, relaxed paper-S1 (issue 4)."""

import numpy as np
from console import run_kneeaan

from kneeaan.hardware.sim import PAPER_EXO, SimBackend, SimulatorSettings, load_virtual_subject
from kneeaan.mpc import MpcSettings
from kneeaan.mpc.benchmark import run_closed_loop
from kneeaan.trajectory import SinusoidReference


def test_tracks_paper_s1_relaxed_within_5_mrad_without_violating_bounds(mpc_solver):
    settings = MpcSettings()
    subject = load_virtual_subject("paper-S1")
    params = PAPER_EXO + subject.limb_params()
    solver = mpc_solver(settings, params)
    backend = SimBackend(SimulatorSettings(), subject, condition="R", seed=3)
    backend.open()
    ref = SinusoidReference()
    n, dt, tick = settings.intervals, settings.dt_s, settings.tick_s
    offsets = np.arange(n + 1) * dt
    zeros, ones = np.zeros(n), np.ones(n)
    ticks = int(round(24.0 / tick))
    errors, taus, thetas, theta_dots, statuses = [], [], [], [], []
    for i in range(ticks):
        t = i * tick
        fb = backend.actuator.read()
        theta_ref = ref.theta(t + offsets)
        backend.show_reference(theta_ref[0], ref.theta_dot(t))
        result = solver.step(fb.theta, fb.theta_dot, theta_ref, zeros, ones)
        statuses.append(result.ok)
        backend.actuator.command_torque(result.tau_e)
        errors.append(fb.theta - theta_ref[0])
        taus.append(result.tau_e)
        thetas.append(fb.theta)
        theta_dots.append(fb.theta_dot)
        backend.advance(tick)
    backend.close()
    assert all(statuses)
    rms = float(np.sqrt(np.mean(np.square(errors[250:]))))  # after the first 0.5 s
    assert rms <= 5e-3, rms
    assert np.max(np.abs(taus)) <= 25.0
    assert min(thetas) >= settings.theta_bounds[0] - 1e-6
    assert max(thetas) <= settings.theta_bounds[1] + 1e-6
    assert np.max(np.abs(theta_dots)) <= settings.theta_dot_bounds[1]


def test_benchmark_loop_rti_is_near_optimal(mpc_cache_dir):
    """RTI in closed loop: sub-optimality against IPOPT ≤ 1e-4 once warm."""
    run = run_closed_loop(MpcSettings(), ticks=1500, compare_every=250,
                          cache_dir=mpc_cache_dir)
    assert run.failures == 0
    assert run.rms_error_rad <= 5e-3
    assert np.max(run.suboptimality) <= 1e-4, run.suboptimality
    assert np.min(run.suboptimality) >= -1e-6


def test_benchmark_in_phases_is_the_same_loop_with_the_feedback_timed_apart(mpc_cache_dir):
    """``phases=True`` runs each tick as the control law does (prepare, feedback,
    outputs): the same closed loop bit for bit, the feedback timed inside the step."""
    settings = MpcSettings(qp_solver="daqp")
    whole, split = (run_closed_loop(settings, ticks=600, compare_every=300,
                                    cache_dir=mpc_cache_dir, phases=phases)
                    for phases in (False, True))
    assert whole.feedback_us.size == 0 and split.feedback_us.size == 600
    assert split.rms_error_rad == whole.rms_error_rad and split.failures == 0
    np.testing.assert_array_equal(split.suboptimality, whole.suboptimality)
    assert np.all(split.feedback_us < split.solve_us)
    summary = split.summary()
    assert summary["feedback_us"]["median"] < summary["solve_us"]["median"]


def test_bench_mpc_prints_the_feedback_columns_with_phases(tmp_path, mpc_cache_dir):
    result = run_kneeaan(tmp_path, "bench", "mpc", "--intervals", "20", "--ticks", "200",
                         "--compare-every", "100", "--solvers", "daqp", "--phases",
                         env={"KNEEAAN_CACHE_DIR": str(mpc_cache_dir), "COLUMNS": "200"},
                         timeout=600)
    assert result.code == 0, result.stderr
    assert "feedback median" in result.stdout and "feedback p99" in result.stdout
