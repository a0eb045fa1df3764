"""Sessions end to end: controller process + ring + HDF5 log, on the simulator.

Each test runs a real controller process (spawn) against a virtual subject and checks what
the log holds: rows equal ticks, trial boundaries, paced ≡ unpaced, every injected fault's
response and event, the torque limit and the safe-stop ramp.
"""

from __future__ import annotations

import numpy as np
import pytest
from cli_run import run_cli

from kneeaan.control.flags import Flag
from kneeaan.control.law import LawConfig
from kneeaan.control.plan import Segment, SessionPlan, parse_segment_message
from kneeaan.control.realtime import BackendSpec, LoopSettings, SimFault
from kneeaan.hardware.sim import PAPER_EXO, load_virtual_subject
from kneeaan.hte import HteModel
from kneeaan.storage import read_session_log
from kneeaan.trajectory import SinusoidReference
from kneeaan.workflows.session import SessionRequest, run_session, run_subject_session

RATE = 500.0
QUIET_LOOP = dict(realtime_priority=0, cpu=None)  # tests must not take a CPU from the others


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    root = tmp_path_factory.mktemp("home")
    assert run_cli(root, "subject", "new", "S1", "--from-virtual", "paper-S1") == 0
    return root


def _hte_of(subject):
    """The virtual subject's true HTE coefficients as an HTE model (ground truth)."""
    return HteModel(b0=subject.hte.b0, a1=subject.hte.a1, a2=subject.hte.a2)


def _subject_run(home, **kw):
    paced = kw.pop("paced", False)
    request = SessionRequest(subject_id="S1", paced=paced, **kw)
    return run_subject_session(home, request, loop=LoopSettings(**QUIET_LOOP),
                               handle_signals=False)


def test_log_rows_equal_ticks_and_trials_are_logged(tmp_path):
    subject = load_virtual_subject("paper-S1")
    cfg = LawConfig(mode="passive", preset="safe", knee=PAPER_EXO + subject.limb_params())
    plan = SessionPlan(segments=(
        Segment(label="warm", duration_s=0.6, condition="R"),
        Segment(label="fast-EA", duration_s=0.8, condition="EA",
                reference=SinusoidReference(frequency_hz=0.5)),
    ))
    result = run_session(
        plan, law_config=cfg, log_path=tmp_path / "s.h5",
        attrs={"subject_id": "S1", "mode": "passive", "condition": "R", "backend": "sim"},
        backend=BackendSpec(virtual_subject=subject.model_dump(mode="json")),
        loop=LoopSettings(paced=False, **QUIET_LOOP), handle_signals=False)
    log = read_session_log(result.log_path)
    assert log.complete
    assert result.rows == result.ticks == log.n_ticks
    np.testing.assert_array_equal(log.control["t"], np.arange(log.n_ticks) * (1 / RATE))
    # The plan's 700 ticks, then the safe-stop ramp of the end of plan.
    assert log.n_ticks > 700
    starts = log.events_of("trial-start")
    ends = log.events_of("trial-end")
    assert [parse_segment_message(e[2])["label"] for e in starts] == ["warm", "fast-EA"]
    second = parse_segment_message(starts[1][2])
    assert second["condition"] == "EA" and second["frequency_hz"] == 0.5
    assert [round(e[0] / 0.002) for e in starts] == [0, 300]
    assert [round(e[0] / 0.002) for e in ends] == [300, 700]
    # The new segment restarted the reference clock at 0.6 s; θr ramps in from where the
    # previous reference was (issue 14) instead of jumping back to its minimum.
    i = 300
    assert log.control["ref_phase"][i] == pytest.approx(0.0, abs=1e-9)
    assert log.control["theta_ref"][i] == pytest.approx(log.control["theta_ref"][i - 1],
                                                        abs=2e-3)
    # The simulated person switched to extension assist: true human torque appears.
    tau_h = log.sim["tau_h"]
    assert np.max(np.abs(tau_h[:300])) < np.max(np.abs(tau_h[300:700]))
    assert result.end_reason == "end of plan" and result.completed


def test_paced_and_unpaced_give_identical_records(tmp_path):
    subject = load_virtual_subject("paper-S1")
    # Timing faults (slow solves, late bursts on this shared machine) are real-time events
    # and would legitimately differ; here the budgets are wide so both runs see none.
    cfg = LawConfig(mode="aan", preset="safe", knee=PAPER_EXO + subject.limb_params(),
                    hte=_hte_of(subject), safety={"solve_budget_s": 1.0})
    runs = []
    for paced in (False, True):
        runs.append(run_session(
            SessionPlan.single("EA", 1.0), law_config=cfg, log_path=tmp_path / f"{paced}.h5",
            attrs={"subject_id": "S1", "mode": "aan", "condition": "EA", "backend": "sim"},
            backend=BackendSpec(virtual_subject=subject.model_dump(mode="json"),
                                condition="EA", seed=3),
            loop=LoopSettings(paced=paced, burst_count=500, burst_window_ticks=500,
                              **QUIET_LOOP),
            handle_signals=False))
    fast, paced = runs
    a, b = read_session_log(fast.log_path), read_session_log(paced.log_path)
    assert a.n_ticks == b.n_ticks
    timing = {"compute_time", "lateness", "solve_time"}
    for name, values in a.control.items():
        if name in timing:
            continue
        other = b.control[name]
        if name == "flags":
            mask = np.uint32(~(Flag.LATE | Flag.OVERRUN) & 0xFFFFFFFF)
            values, other = values & mask, other & mask
        np.testing.assert_array_equal(values, other, err_msg=name)
    np.testing.assert_array_equal(a.emg_raw, b.emg_raw)
    for name in a.sim:
        np.testing.assert_array_equal(a.sim[name], b.sim[name], err_msg=name)
    assert a.attrs["pacing"] == "fast" and b.attrs["pacing"] == "realtime"
    assert np.all(b.control["lateness"] >= 0) and np.any(b.control["lateness"] > 0)
    assert np.all(a.control["lateness"] == 0)


def _stop_checks(log, *, cause_kind):
    """Shared assertions after a fault that must end in a safe stop."""
    cfg = log.attrs["config"]
    limit = cfg["safety"]["tau_limit_nm"]
    tau_e = log.control["tau_e"]
    assert np.all(np.abs(tau_e) <= limit + 1e-9)
    causes = log.events_of(cause_kind)
    assert causes, [e[1] for e in log.events]
    stops = log.events_of("safe-stop")
    assert stops and stops[0][0] >= causes[0][0] - 1e-9
    t = log.control["t"]
    flags = log.control["flags"]
    t_stop = stops[0][0]
    ramp = max(cfg["safety"]["safe_stop_ramp_s"], cfg["safety"]["estop_ramp_s"])
    after = t >= t_stop + ramp + 1e-9
    assert np.all(flags[t >= t_stop + 1e-9] & Flag.SAFE_STOP)
    assert cfg["safety"]["safe_torque"] == "zero"
    np.testing.assert_allclose(tau_e[after], 0.0, atol=1e-12)
    assert log.events_of("stopped")
    return t_stop


@pytest.mark.parametrize("kind, cause, latency_s", [
    ("encoder-nan", "encoder-fault", 0.01),
    ("joint-limit", "state-limit", 0.6),  # the push needs time to drive the leg there
    ("solver-failure", "mpc-fallback-exhausted", 0.05),  # ≤ k fallback ticks first
    ("overrun", "mpc-fallback-exhausted", 0.05),
])
def test_fault_ends_in_safe_stop(home, kind, cause, latency_s):
    result = _subject_run(home, mode="aan", condition="R", duration_s=1.5,
                          faults=(SimFault(kind=kind, at_s=0.5),))
    log = read_session_log(result.log_path)
    t_stop = _stop_checks(log, cause_kind=cause)
    assert 0.5 - 1e-9 <= t_stop <= 0.5 + latency_s
    assert not result.completed
    assert log.attrs["sim_faults"] == [f"{kind}@0.5"]
    if kind in ("solver-failure", "overrun"):
        fell_back = log.control["flags"] & Flag.MPC_FALLBACK
        assert np.any(fell_back[log.control["t"] >= 0.5])  # previous plan first, then stop
    assert any(f["kind"] == cause for f in result.summary["faults"])


def test_emg_faults_switch_hte_off_and_session_continues(home):
    result = _subject_run(home, mode="aan", condition="EA", duration_s=2.4,
                          faults=(SimFault(kind="emg-dropout", at_s=1.0),
                                  SimFault(kind="emg-saturation", at_s=2.0)))
    log = read_session_log(result.log_path)
    t = log.control["t"]
    flags = log.control["flags"]
    emg_events = log.events_of("emg-fault")
    assert len(emg_events) >= 1 and emg_events[0][0] >= 1.0
    off = (flags & Flag.EMG_FAULT) != 0
    assert off[(t > 1.2) & (t < 1.9)].all()
    # HTE off → τ̂h = 0 → passive mode: m = 1 (after its rate-limited rise, if any).
    np.testing.assert_array_equal(log.control["tau_h_hat"][off], 0.0)
    rise = log.attrs["config"].get("mode_weight_rise_per_s")
    settled = off & (t >= t[np.argmax(off)] + (1.0 / rise if rise else 0.0))
    assert settled.sum() > 100
    np.testing.assert_array_equal(log.control["mode_weight"][settled], 1.0)
    # Before the fault the assisting person's τ̂h was seen.
    assert np.max(np.abs(log.control["tau_h_hat"][(t > 0.2) & (t < 1.0)])) > 0.5
    assert result.end_reason == "end of plan" and result.completed
    assert not log.events_of("encoder-fault")
    limit = log.attrs["config"]["safety"]["tau_limit_nm"]
    assert np.all(np.abs(log.control["tau_e"]) <= limit + 1e-9)
