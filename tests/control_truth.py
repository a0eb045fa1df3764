"""Shared set-up of the control tests: paper-S1 with its ground truth as the calibration.

The knee model is the simulator's exoskeleton plus the subject's limb; the HTE model is the
virtual subject's coefficients with the lead its EMG has once enveloped (electromechanical
delay minus the causal envelope's delay): what a perfect calibration would find.
"""

from __future__ import annotations

import numpy as np

from kneeaan.control.law import ControlLaw, LawConfig
from kneeaan.control.runner import control_arrays, run_closed_loop
from kneeaan.emg import EnvelopeSettings, causal_delay
from kneeaan.hardware.sim import PAPER_EXO, SimBackend, SimulatorSettings, load_virtual_subject
from kneeaan.hte import HteModel
from kneeaan.report.metrics import session_metrics

SUBJECT = load_virtual_subject("paper-S1")
SIM = SimulatorSettings()

#: MPC settings the control tests override: none, the law runs with the default MPC (its
#: acceptance of QP residuals included; docs/mpc.md, "Resisting human").
MPC_FOR_TESTS: dict = {}


def truth_hte() -> HteModel:
    """HTE model of paper-S1 from its ground truth."""
    lead = (SUBJECT.muscles.electromechanical_delay_s
            - causal_delay(EnvelopeSettings(), SIM.timing.emg_rate_hz).total_s)
    return HteModel(b0=SUBJECT.hte.b0, a1=SUBJECT.hte.a1, a2=SUBJECT.hte.a2, lead_s=lead)


#: The paper's HTE fit RMSE, N·m (a calibration's is held within a factor two of it).
PAPER_HTE_RMSE_NM = 2.82


def assert_hte_calibration_recovers_truth(values: dict, fit: dict,
                                          conditions=("R", "EA", "ER", "FA", "FR")) -> None:
    """An HTE calibration of paper-S1 (``calibrate hte --json``'s ``values`` and ``fit``)
    against its truth: the signs of a1/a2, the lead its EMG has once enveloped, the RMSE
    near the paper's, every condition fitted and tracked (paper: RMS error < 0.0835 rad)."""
    assert values["a1"] > 0 and values["a2"] < 0
    # the EMG leads the torque by the electromechanical delay; the causal envelope lags
    delay = causal_delay(EnvelopeSettings(lowpass_hz=fit["envelope_lowpass_hz"]),
                         SIM.timing.emg_rate_hz)
    expected_lead = SUBJECT.muscles.electromechanical_delay_s - delay.total_s
    # within 35 ms: the person's torque also depends on the joint's velocity (force–velocity,
    # gain 0.5 since issue 13's regulating person), which the linear envelope model cannot
    # hold; its lead absorbs part of it (paper-S1, 3 cycles after a 5 s pause: 31 ms early;
    # without the pauses 17 ms)
    assert abs(values["lead_s"] - expected_lead) <= 0.035, (values["lead_s"], expected_lead)
    assert PAPER_HTE_RMSE_NM / 2 <= fit["rmse_nm"] <= 2 * PAPER_HTE_RMSE_NM, fit["rmse_nm"]
    assert abs(fit["accuracy"] - (1 - fit["nrmse"])) < 1e-12
    assert fit["cv_rmse_nm"] >= fit["rmse_nm"]
    assert set(fit["conditions"]) == set(conditions)
    # ER's virtual person, whose stretched hamstrings resist with up to +50 %
    # (force–velocity, docs/simulator.md), pulls the leg off by ≈ 0.094 rad RMS: 0.1 there
    rms = {name: c["tracking_rms_rad"] for name, c in fit["conditions"].items()}
    assert all(value < (0.1 if name == "ER" else 0.0835) for name, value in rms.items()), rms


def truth_config(preset: str = "safe", mode: str = "aan", **fields) -> LawConfig:
    """A law configuration for paper-S1 calibrated with its ground truth.

    The wall-clock overrun check is off (``solve_budget_s=None``): the tests run unpaced on
    a shared machine and must not depend on its load; injected overruns still count.
    """
    safety = {"solve_budget_s": None, **fields.pop("safety", {})}
    mpc = {**MPC_FOR_TESTS, **fields.pop("mpc", {})}
    return LawConfig(preset=preset, mode=mode, knee=PAPER_EXO + SUBJECT.limb_params(),
                     hte=truth_hte(), safety=safety, mpc=mpc, **fields)


class Run:
    """One closed-loop run: records, events and the report's metrics."""

    def __init__(self, records: np.ndarray, events: list, skip_s: float) -> None:
        self.records = records
        self.events = events
        self.kinds = [kind for _, kind, _ in events]
        self.metrics = session_metrics(control_arrays(records), skip_s=skip_s)

    def events_of(self, kind: str) -> list:
        return [e for e in self.events if e[1] == kind]


def run_law(law: ControlLaw, condition: str, duration_s: float, *, skip_s: float = 0.0,
            faults=(), seed: int = 1, subject=SUBJECT, before_tick=None,
            backend: SimBackend | None = None) -> Run:
    """Run ``law`` on a fresh simulator in ``condition`` (faults: (kind, at_s, duration))."""
    if backend is None:
        backend = SimBackend(SIM, subject, condition, seed=seed)
    for kind, at_s, dur in faults:
        backend.schedule_fault(kind, at_s, dur)
    backend.open()
    records = run_closed_loop(law, backend, duration_s, before_tick=before_tick)
    backend.close()
    return Run(records, law.pop_events(), skip_s)
