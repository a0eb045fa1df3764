"""The calibration workflow: exoskeleton, ROM, limb and HTE (paper, "Parametric Identification").

Each step plans its trials, runs them through :func:`kneeaan.workflows.session.run_session`
(so every trial is in a real session log, with its boundaries and condition as
``trial-start`` / ``trial-end`` events), analyses *the logs* and writes the profile only when
the analysis succeeds. Because the numbers are computed from the log files alone,
``--from-log`` on the logs of a live run reproduces them exactly.

1. **exo** (:mod:`.exo`) — no person attached; the paper's sinusoid at 0.1, 0.2, 0.25, 0.5
   and 1.0 Hz under a proportional controller; J, B, τg of the device by least squares
   (:func:`kneeaan.identification.identify_knee`) → device profile.
2. **rom** (:mod:`.rom`) — the device transparent while the therapist moves the leg through
   its comfortable range → subject profile.
3. **limb** (:mod:`.limb`) — the same trials as the exo step with the relaxed subject
   attached; the combined parameters by least squares, the limb by superposition (combined −
   exoskeleton). The EMG envelope is watched: a trial whose envelope shows voluntary effort
   is flagged and repeated. → subject profile.
4. **hte** (:mod:`.hte`) — the MPC with m = 1 (``passive``), a high tracking weight and no
   human torque in its model, through R, EA, ER, FA, FR (six cycles each after a lead-in
   cycle, a hold between conditions); τhr = τe,R − τe,C aligned by phase of the cycle, then
   :func:`kneeaan.hte.fit_hte` (lead included, cross-validated RMSE) → subject profile.

Shared parts: :mod:`.settings` (settings, steps, errors), :mod:`.trials` (trials read back
from logs, their selection, a step's result), :mod:`.identification` (the exo and limb
analysis) and :mod:`.run` (live trials, repeats, the operator's accept).

Trial selection from logs is deterministic: per frequency (or condition) the last complete
trial without effort wins, else the longest truncated one; trials that are missing,
truncated, too short or flagged are reported as issues. Too little left is a
``DataError`` (exit 2).
"""

from kneeaan.workflows.calibration.exo import calibrate_exo
from kneeaan.workflows.calibration.hte import (
    HteFitData,
    analyse_hte,
    calibrate_hte,
    hte_fit_data,
    hte_plan,
    select_hte_trials,
)
from kneeaan.workflows.calibration.identification import (
    analyse_exo,
    analyse_limb,
    identification_plan,
    select_identification_trials,
)
from kneeaan.workflows.calibration.limb import calibrate_limb
from kneeaan.workflows.calibration.rom import RomSettings, analyse_rom, calibrate_rom
from kneeaan.workflows.calibration.run import CalibrationRun, describe_result, result_rows
from kneeaan.workflows.calibration.settings import (
    BACKENDS,
    STEPS,
    CalibrationIncomplete,
    CalibrationInterrupted,
    CalibrationSettings,
)
from kneeaan.workflows.calibration.trials import (
    LoggedTrial,
    LogOrigin,
    Selection,
    StepResult,
    check_log_origin,
    envelope_effort_mv,
    origin_extra,
    read_trials,
    trials_from_log,
)

__all__ = [
    "BACKENDS", "STEPS", "CalibrationIncomplete", "CalibrationInterrupted", "CalibrationRun",
    "CalibrationSettings", "HteFitData", "LogOrigin", "LoggedTrial", "RomSettings", "Selection",
    "StepResult", "analyse_rom", "calibrate_rom",
    "analyse_exo", "analyse_hte", "analyse_limb", "calibrate_exo", "calibrate_hte",
    "calibrate_limb", "check_log_origin", "describe_result", "envelope_effort_mv",
    "hte_fit_data", "hte_plan", "identification_plan", "origin_extra", "read_trials", "result_rows",
    "select_hte_trials", "select_identification_trials", "trials_from_log",
]
