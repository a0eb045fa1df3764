"""The compliance dial measured on a virtual person: one closed-loop run per (condition, pA,
pS, seed) and the numbers of issue 13 over the condition's phase of interest.

The law is calibrated with the virtual subject's ground truth (knee model = the simulator's
exoskeleton + the subject's limb, HTE = the subject's coefficients with the lead its
enveloped EMG has), so what is measured is the controller, not a calibration. Used by
``benchmarks/aan_dial.py`` and the closed-loop dial tests.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from kneeaan.control.law import ControlLaw, LawConfig
from kneeaan.control.runner import control_arrays, run_closed_loop
from kneeaan.emg import EnvelopeSettings, causal_delay
from kneeaan.hardware.sim import PAPER_EXO, SimBackend, SimulatorSettings
from kneeaan.hte import HteModel
from kneeaan.report.metrics import braking_share, phase_masks, phase_metrics, tick_period
from kneeaan.trajectory import SinusoidReference

#: The phase each condition is judged in: the assisted / resisted one; R over the whole cycle.
CONDITION_PHASE = {"R": None, "EA": "extension", "ER": "extension", "FA": "flexion",
                   "FR": "flexion"}

#: Sign that makes θ − θr positive when the robot yields to the person in the condition's
#: phase: ahead of the reference when assisting (EA: extension, FA: flexion), behind it when
#: resisting (ER, FR).
YIELD_SIGN = {"R": 1.0, "EA": 1.0, "FA": -1.0, "ER": -1.0, "FR": 1.0}


def truth_law_config(subject, preset: str = "safe", mode: str = "aan",
                     sim: SimulatorSettings | None = None, **fields) -> LawConfig:
    """A law configuration for a virtual ``subject`` calibrated with its ground truth.

    The wall-clock overrun check is off (unpaced runs must not depend on the machine's load).
    ``fields`` are further ``LawConfig`` fields (``p_a``, ``p_s``, ``mpc`` ...).
    """
    sim = sim or SimulatorSettings()
    lead = (subject.muscles.electromechanical_delay_s
            - causal_delay(EnvelopeSettings(), sim.timing.emg_rate_hz).total_s)
    hte = HteModel(b0=subject.hte.b0, a1=subject.hte.a1, a2=subject.hte.a2, lead_s=lead)
    safety = {"solve_budget_s": None, **fields.pop("safety", {})}
    return LawConfig(preset=preset, mode=mode, knee=PAPER_EXO + subject.limb_params(),
                     hte=hte, safety=safety, **fields)


@dataclass(frozen=True)
class DialPoint:
    """One run's numbers over its condition's phase (after ``skip_s``).

    Attributes
    ----------
    mean_mode_weight : float
        Mean m, 1.
    median_error_rad, rms_error_rad : float
        θ − θr, rad (positive: the leg ahead in extension / behind in flexion).
    median_abs_error_rad : float
    mean_tau_e_nm, rms_tau_e_nm : float
        Exoskeleton torque, N·m.
    r_h : float
        Human torque ratio (paper eq. 14), 1.
    braking_work_j : float
        ``∫min(0, τe·θ̇)dt``, J (≤ 0).
    braking_beyond_support_j : float
        ``∫min(0, (τe − clip(τe, 0, τg·sin θ))·θ̇)dt``, J (≤ 0): braking by the robot's
        torque beyond carrying the leg's weight (holding up a descending leg by up to its
        weight is support, not braking the person who lowers it).
    human_work_j, human_positive_work_j : float
        ``∫τh·θ̇ dt`` and ``∫max(0, τh·θ̇)dt`` with the simulator's true τh, J.
    max_abs_theta_dot, theta_min, theta_max : float
        Over the whole run after ``skip_s``, rad/s and rad.
    events : dict
        Safety events of the run by kind (start and reference events left out).
    """

    condition: str
    p_a: float
    p_s: float
    seed: int
    mean_mode_weight: float
    median_error_rad: float
    median_abs_error_rad: float
    rms_error_rad: float
    mean_tau_e_nm: float
    rms_tau_e_nm: float
    r_h: float
    braking_work_j: float
    braking_beyond_support_j: float
    human_work_j: float
    human_positive_work_j: float
    max_abs_theta_dot: float
    theta_min: float
    theta_max: float
    events: dict

    @property
    def braking_share(self) -> float:
        """Braking work as a share of the person's positive work, 1 (NaN without work)."""
        return braking_share(self.braking_work_j, self.human_positive_work_j)

    @property
    def braking_beyond_support_share(self) -> float:
        """Braking beyond the leg's support as a share of the person's positive work, 1."""
        return braking_share(self.braking_beyond_support_j, self.human_positive_work_j)

    def as_dict(self) -> dict:
        return {**asdict(self), "braking_share": self.braking_share,
                "braking_beyond_support_share": self.braking_beyond_support_share}


def measure(subject, condition: str, *, preset: str = "safe", p_a: float = 0.5,
            p_s: float = 1.0, seed: int = 1, duration_s: float = 12.0, skip_s: float = 4.0,
            **fields) -> DialPoint:
    """Run ``subject`` in ``condition`` under the ground-truth-calibrated ``aan`` law and
    measure the condition's phase (see :data:`CONDITION_PHASE`).

    Parameters
    ----------
    subject : kneeaan.hardware.sim.VirtualSubject
    condition : {"R", "EA", "ER", "FA", "FR"}
    preset : {"paper", "safe"}
    p_a, p_s : float
        Assistance and safety levels, 1.
    seed : int
        Simulator seed.
    duration_s, skip_s : float
        Run length and leading time left out, s.
    fields
        Further ``LawConfig`` fields.
    """
    sim = SimulatorSettings()
    cfg = truth_law_config(subject, preset, sim=sim, p_a=p_a, p_s=p_s, **fields)
    law = ControlLaw.from_config(cfg)
    backend = SimBackend(sim, subject, condition, seed=seed)
    backend.open()
    try:
        records = run_closed_loop(law, backend, duration_s)
    finally:
        backend.close()
    kinds = [kind for _, kind, _ in law.pop_events() if kind not in ("start", "reference")]
    control = control_arrays(records)
    t = control["t"]
    keep = t >= t[0] + skip_s
    phase = CONDITION_PHASE[condition]
    mask = keep & (phase_masks(control["ref_phase"])[phase] if phase else True)
    dt = tick_period(t)
    m = phase_metrics(control, mask, dt)
    human_power = control["sim_tau_h"][mask] * control["theta_dot"][mask]
    tau_e = control["tau_e"][mask]
    support = cfg.knee.gravity_torque * np.sin(control["theta"][mask])
    beyond_support = tau_e - np.clip(tau_e, 0.0, support)
    braking_beyond = np.minimum(0.0, beyond_support * control["theta_dot"][mask])
    return DialPoint(
        condition=condition, p_a=p_a, p_s=p_s, seed=seed,
        mean_mode_weight=float(np.mean(control["mode_weight"][mask])),
        median_error_rad=m.tracking_error.median,
        median_abs_error_rad=float(np.median(np.abs(control["theta"][mask]
                                                    - control["theta_ref"][mask]))),
        rms_error_rad=m.abs_error_rms,
        mean_tau_e_nm=m.mean_tau_e, rms_tau_e_nm=m.rms_tau_e, r_h=m.r_h,
        braking_work_j=m.braking_work_j,
        braking_beyond_support_j=float(np.sum(braking_beyond) * dt),
        human_work_j=float(np.sum(human_power) * dt),
        human_positive_work_j=m.human_work_j,
        max_abs_theta_dot=float(np.abs(control["theta_dot"][keep]).max()),
        theta_min=float(control["theta"][keep].min()),
        theta_max=float(control["theta"][keep].max()),
        events={k: kinds.count(k) for k in sorted(set(kinds))},
    )


def transparent_run(subject, condition: str, seed: int, duration_s: float = 12.0,
                    skip_s: float = 4.0) -> dict:
    """The virtual person alone (issue 13, item 6): ``subject`` in ``condition`` (EA or FA)
    with a robot that is transparent in every assisted phase (gravity compensation of leg
    and exoskeleton only) and tracks the reference in the other (PD + gravity
    compensation), unpaced.

    Returns
    -------
    dict
        Over the assisted phases after ``skip_s`` (the person's own movement):
        ``median_error_rad`` (θ − θr, rad), ``max_abs_theta_dot`` (rad/s), ``theta_min``,
        ``theta_max`` (rad); with ``subject``, ``condition`` and ``seed``.
    """
    ref = SinusoidReference()
    dt = 0.002
    tau_g = (PAPER_EXO + subject.limb_params()).gravity_torque
    direction = 1.0 if condition == "EA" else -1.0
    backend = SimBackend(SimulatorSettings(), subject, condition, seed=seed)
    backend.open()
    err, speed, theta = [], [], []
    for _ in range(int(round(duration_s / dt))):
        fb = backend.actuator.read()
        backend.emg.read()
        th_r, thd_r = float(ref.theta(fb.t_s)), float(ref.theta_dot(fb.t_s))
        tau = tau_g * np.sin(fb.theta)
        assisted = direction * thd_r > 0
        if not assisted:
            tau += 60.0 * (th_r - fb.theta) + 5.0 * (thd_r - fb.theta_dot)
        if fb.t_s >= skip_s and assisted:
            speed.append(abs(fb.theta_dot))
            theta.append(fb.theta)
            err.append(fb.theta - th_r)
        backend.actuator.command_torque(tau)
        backend.show_reference(th_r, thd_r)
        backend.advance(dt)
    backend.close()
    return {"subject": subject.name, "condition": condition, "seed": seed,
            "median_error_rad": float(np.median(err)), "max_abs_theta_dot": max(speed),
            "theta_min": min(theta), "theta_max": max(theta)}
