"""Closed-loop behaviour of the AAN law on the simulator (issue 5, "Done when").

paper-S1, calibrated with its ground truth, in the five conditions. 8 s runs (two 4 s
cycles of the 0.25 Hz reference; the paper's trials are 24 s), metrics from 2 s on, per
movement phase as the report computes them.
"""

import numpy as np
import pytest
from control_truth import run_law, truth_config

from kneeaan.config import CONDITIONS
from kneeaan.control.flags import Flag
from kneeaan.control.law import ControlLaw

DURATION_S = 8.0
SKIP_S = 2.0
#: The movement phase each non-relaxed condition acts in.
PHASE = {"EA": "extension", "FA": "flexion", "ER": "extension", "FR": "flexion"}


def _runs(preset):
    law = ControlLaw.from_config(truth_config(preset))
    return {c: run_law(law, c, DURATION_S, skip_s=SKIP_S) for c in CONDITIONS}


@pytest.fixture(scope="module")
def paper():
    return _runs("paper")


@pytest.fixture(scope="module")
def safe():
    return _runs("safe")


def _phase(run, phase):
    return run.metrics.phases[phase]


@pytest.mark.parametrize("preset", ["paper", "safe"])
def test_no_run_is_cut_short_and_torque_stays_within_the_limit(preset, request):
    runs = request.getfixturevalue(preset)
    for cond, run in runs.items():
        assert "safe-stop" not in run.kinds, (preset, cond, run.events_of("safe-stop"))
        assert np.abs(run.records["tau_e"]).max() <= 25.0, (preset, cond)
        assert np.isfinite(run.records["tau_e"]).all()


def test_paper_relaxed_stays_passive_with_small_error(paper):
    for phase in ("extension", "flexion"):
        m = _phase(paper["R"], phase)
        assert m.rms_mode_weight > 0.9, phase
        assert abs(m.tracking_error.median) < 0.02 and m.abs_error_rms < 0.02, phase
        assert m.r_h < 0.1, phase


@pytest.mark.parametrize("cond", ["EA", "FA"])
def test_paper_assistance_raises_mu_a_and_the_robot_yields(paper, cond):
    phase = PHASE[cond]
    m, relaxed = _phase(paper[cond], phase), _phase(paper["R"], phase)
    assert m.rms_mu_a > 0.5 and m.rms_mu_a > relaxed.rms_mu_a + 0.4
    assert m.rms_mu_a > m.rms_mu_s  # active-assist, not safety, dominates
    assert m.r_h > relaxed.r_h + 0.2
    # yields: more compliance (tracking error) or less robot torque than when relaxed
    assert m.abs_error_rms > 2 * relaxed.abs_error_rms or m.rms_tau_e < 0.8 * relaxed.rms_tau_e


@pytest.mark.parametrize("cond", ["ER", "FR"])
def test_paper_resistance_raises_mu_s_and_is_most_compliant(paper, cond):
    phase = PHASE[cond]
    m, relaxed = _phase(paper[cond], phase), _phase(paper["R"], phase)
    assert m.rms_mu_s > 0.5 and m.rms_mu_s > relaxed.rms_mu_s + 0.4
    assert m.rms_mode_weight < 0.5
    assert m.r_h > relaxed.r_h + 0.2
    # the largest tracking error of any condition in this phase
    others = [_phase(paper[c], phase).abs_error_rms for c in CONDITIONS if c != cond]
    assert m.abs_error_rms > 2 * max(others)


@pytest.mark.parametrize("cond", CONDITIONS)
def test_safe_preset_never_drops_the_leg(safe, cond):
    rec = safe[cond].records
    # the joint's limits (DESIGN §1: θ ∈ [0, 1.4] rad, |θ̇| ≤ 2 rad/s) hold in every condition:
    # the preset keeps the MPC's soft bounds a margin inside them
    assert np.abs(rec["theta_dot"]).max() <= 2.0
    assert rec["theta"].min() > 0.0  # lower joint limit (θ = 0, shank hanging)
    assert rec["theta"].max() < 1.4


@pytest.mark.parametrize("cond", ["ER", "FR"])
def test_safe_preset_is_compliant_and_carries_the_leg_when_resisted(safe, cond):
    phase = PHASE[cond]
    m, relaxed = _phase(safe[cond], phase), _phase(safe["R"], phase)
    assert m.rms_mu_s > 0.5 and m.abs_error_rms > 10 * relaxed.abs_error_rms
    if cond == "ER":  # pushed toward flexion: the gravity-referenced torque cost keeps
        assert m.mean_tau_e > 2.0  # carrying the leg in safety mode


def test_safe_preset_moves_the_mpc_bounds_inside_the_limits():
    cfg = truth_config("safe")
    solver = cfg.solver_settings()
    assert solver.theta_bounds == pytest.approx((0.05, 1.35))
    assert solver.theta_dot_bounds == pytest.approx((-1.5, 1.5))
    assert truth_config("paper").solver_settings().theta_bounds == cfg.mpc.theta_bounds
    assert "bound_margin_rad" in truth_config("paper", bound_margin_rad=0.1).differences()


def test_soft_start_begins_at_the_measured_torque_without_a_jump(safe):
    rec = safe["R"].records
    ramp = rec["t"] < 1.0
    assert (rec["flags"][ramp] & Flag.SOFT_START).all()
    assert not (rec["flags"][~ramp] & Flag.SOFT_START).any()
    assert abs(rec["tau_e"][0]) < 0.5  # the simulator starts with no torque applied
    assert np.abs(np.diff(rec["tau_e"][ramp])).max() < 0.5  # N·m per 2 ms tick


def test_paper_preset_has_no_soft_start(paper):
    assert not (paper["R"].records["flags"] & Flag.SOFT_START).any()
