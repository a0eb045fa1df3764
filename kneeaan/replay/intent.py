"""Drive the control law's intent stage from a recording (``kneeaan replay``).

The replay runs the real :class:`kneeaan.control.law.ControlLaw`, tick by tick, on a
recorded joint stream and recorded raw EMG: signal checks, envelope, HTE horizon, the
reference (halted when μS > R_th with ``adaptation``), FLA and mode weight, in the law's own
order — τ̂h at tick k comes from the EMG read up to tick k − 1 (``docs/control.md``, "One
tick"). Only the optimiser is replaced (:class:`_NoMpc`): the recorded joint state is what
the original controller produced, so a torque planned with other settings could not act on
it; the replay answers what τ̂h, μA, μS and m would have been.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kneeaan.control.law import MPC_COPIES, ControlLaw, LawConfig
from kneeaan.control.presets import PRESET_FIELDS, describe_differences
from kneeaan.control.record import RECORD_DTYPE
from kneeaan.errors import ConfigError, check_option
from kneeaan.hardware.base import EmgChunk, JointFeedback
from kneeaan.mpc.solver import MpcResult, MpcStatus
from kneeaan.trajectory import SinusoidReference

#: The quantities a replay recomputes (``/control`` names).
INTENT_FIELDS = ("tau_h_hat", "mu_a", "mu_s", "mode_weight")

#: A sample at exactly a tick's time was read at the next tick (the simulator delivers the
#: samples with t_start <= t < t_end of each period), s.
_TIME_EPS_S = 1e-9


@dataclass(frozen=True)
class Recording:
    """A recorded joint and EMG stream to replay.

    Attributes
    ----------
    source : str
        The file it came from.
    kind : {"log", "csv", "xdf"}
    t : ndarray, shape (n,)
        Tick times on the control rate, s.
    theta, theta_dot, tau_e_measured : ndarray, shape (n,)
        Joint angle (rad), velocity (rad/s) and measured torque (N·m) per tick.
    emg_t : ndarray, shape (k,)
        EMG sample times on the same clock, s.
    emg_mv : ndarray, shape (k, 2)
        Raw EMG, mV; channel 0 extensor, 1 flexor.
    emg_rate_hz : float
        EMG sampling rate, Hz.
    rate_hz : float
        Control rate, Hz.
    segments : tuple of (float, SinusoidReference)
        Start time (s) and reference of each trial.
    parameters : tuple of (float, str, float)
        Run-time parameter changes (time of the event, name, value) as logged.
    stale_timeout_s : float
        The EMG source reported a stale stream after this long without a sample, s.
    has_joint : bool
        False when the recording has no joint stream (θ held at 0: the FLA does not use it).
    law_config : dict or None
        The law configuration the recording was made with (kneeaan logs).
    original : dict of str to ndarray or None
        The logged τ̂h, μA, μS, m (kneeaan logs).
    attrs : dict
        What is known of the session (``subject_id``, ``mode``, ``condition``...).
    """

    source: str
    kind: str
    t: np.ndarray
    theta: np.ndarray
    theta_dot: np.ndarray
    tau_e_measured: np.ndarray
    emg_t: np.ndarray
    emg_mv: np.ndarray
    emg_rate_hz: float
    rate_hz: float
    segments: tuple = ((0.0, SinusoidReference()),)
    parameters: tuple = ()
    stale_timeout_s: float = 0.05
    has_joint: bool = True
    law_config: dict | None = None
    original: dict | None = None
    attrs: dict = field(default_factory=dict)

    @property
    def n_ticks(self) -> int:
        """Number of control ticks."""
        return int(self.t.shape[0])


@dataclass(frozen=True)
class ReplayResult:
    """What a replay computed.

    Attributes
    ----------
    records : ndarray of RECORD_DTYPE, shape (n,)
        One record per tick, as the law wrote it; ``tau_e`` and ``cost`` are not meaningful
        (no optimiser ran: ``tau_e`` is the supervisor's answer to a zero plan).
    events : list of (float, str, str)
        The law's events (start, halt/resume, EMG faults...) and the trial boundaries.
    config : LawConfig
        The settings replayed with.
    differences : dict
        Settings of ``config`` that differ from the recording's own (``{name: {"original",
        "replay"}}``); empty for a recording without a configuration.
    """

    records: np.ndarray
    events: list
    config: LawConfig
    differences: dict


class _NoMpc:
    """The optimiser's stand-in: the joint state is replayed, so no torque is planned.

    It offers what :class:`ControlLaw` asks of an ``MpcSolver``: the parameter buffers the
    intent kernels fill, a first move (0 N·m) and a result without cost.
    """

    def __init__(self, intervals: int, interval_s: float) -> None:
        self.parameter_buffers = (np.zeros(intervals + 1), np.zeros(intervals),
                                  np.ones(intervals))
        self.last_solve_time_s = 0.0
        self.last_status = MpcStatus.OK
        self._result = MpcResult(
            tau_e=0.0, status=MpcStatus.OK, iterations=0, solve_time_s=0.0, cost=math.nan,
            predicted_theta=np.zeros(intervals + 1),
            predicted_theta_dot=np.zeros(intervals + 1), u_plan=np.zeros(intervals),
            plan_age_s=0.0, interval_s=interval_s, max_state_slack=0.0, qp_violation=0.0)

    def reset(self) -> None:
        """Nothing to forget."""

    def solve(self, *args, **kwargs) -> float:
        """The first move of the (empty) plan, N·m."""
        return 0.0

    def prepare(self) -> None:
        """Nothing to prepare."""

    def complete(self) -> None:
        """Nothing to finish."""

    def step(self, *args, **kwargs) -> MpcResult:
        """A result without cost."""
        return self._result

    def result(self) -> MpcResult:
        """A result without cost."""
        return self._result


def replay_config(base: dict, *, preset: str | None = None, p_a: float | None = None,
                  p_s: float | None = None, overrides: dict | None = None) -> LawConfig:
    """The law configuration to replay with: ``base`` with a new preset, pA or pS.

    A new preset replaces every preset-selected setting that ``base`` took from its own
    preset; the settings ``base`` set apart from its preset stay set.

    Parameters
    ----------
    base : dict
        A ``LawConfig`` as JSON data (the log's ``config`` attribute).
    preset : {"safe", "paper"}, optional
    p_a, p_s : float, optional
        Assistance and safety levels in [0, 1].
    overrides : dict, optional
        Further ``LawConfig`` fields.

    Raises
    ------
    ConfigError
        An unknown preset, a level outside [0, 1] or an invalid configuration.
    """
    from kneeaan.config import validate

    original = validate(LawConfig, base, "the recording's controller configuration")
    data = original.model_dump(mode="json")
    if preset is not None:
        check_option("--preset", preset, ("safe", "paper"))
        if preset != original.preset:
            kept = describe_differences(original)
            for name in PRESET_FIELDS:
                if name not in kept:
                    data.pop(name, None)
            for name in MPC_COPIES:
                data["mpc"].pop(name, None)
            data["preset"] = preset
    for option, name, value in (("--p-a", "p_a", p_a), ("--p-s", "p_s", p_s)):
        if value is None:
            continue
        if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
            raise ConfigError(f"{option} must be in [0, 1], got {value!r}")
        data[name] = float(value)
    data.update(overrides or {})
    return validate(LawConfig, data, "replay configuration")


def config_differences(original: LawConfig | None, replayed: LawConfig) -> dict:
    """Top-level settings that differ between two law configurations."""
    if original is None:
        return {}
    a, b = original.model_dump(mode="json"), replayed.model_dump(mode="json")
    return {name: {"original": a.get(name), "replay": b.get(name)}
            for name in sorted(set(a) | set(b)) if a.get(name) != b.get(name)}


def _chunk_bounds(recording: Recording) -> np.ndarray:
    """Index of the first EMG sample each tick did not read yet (samples before the tick's
    time, less ``_TIME_EPS_S``, were read by it or earlier)."""
    return np.searchsorted(recording.emg_t, recording.t - _TIME_EPS_S, side="left")


def replay_intent(recording: Recording, cfg: LawConfig, *,
                  fixed_parameters: tuple[str, ...] = ()) -> ReplayResult:
    """Run the law's intent stage over a recording.

    Parameters
    ----------
    recording : Recording
    cfg : LawConfig
        Settings to replay with; its ``emg_rate_hz`` and ``rate_hz`` must be the
        recording's.
    fixed_parameters : tuple of str
        Run-time parameters (``p_a``, ``p_s``) the replay sets for the whole recording:
        their logged changes are not applied.

    Returns
    -------
    ReplayResult

    Raises
    ------
    ConfigError
        No HTE model (nothing to replay), or rates that differ from the recording's.
    """
    if cfg.hte is None:
        raise ConfigError(f"{recording.source}: the replay needs an HTE model (the subject "
                          "has no HTE calibration)")
    for name, mine, theirs in (("rate_hz", cfg.rate_hz, recording.rate_hz),
                               ("emg_rate_hz", cfg.emg_rate_hz, recording.emg_rate_hz)):
        if not math.isclose(mine, theirs, rel_tol=1e-9):
            raise ConfigError(f"{recording.source}: {name} of the settings ({mine:g} Hz) is "
                              f"not the recording's ({theirs:g} Hz)")
    law = ControlLaw(cfg, _NoMpc(cfg.mpc.intervals, cfg.mpc.dt_s))
    n = recording.n_ticks
    records = np.zeros(n, dtype=RECORD_DTYPE)
    if n == 0:
        return ReplayResult(records, [], cfg, {})
    t, emg_t, emg = recording.t, recording.emg_t, np.asarray(recording.emg_mv, np.float64)
    bounds = _chunk_bounds(recording)
    feedback = [JointFeedback(float(t[i]), float(recording.theta[i]),
                              float(recording.theta_dot[i]),
                              float(recording.tau_e_measured[i])) for i in range(n)]
    law.start(feedback[0])
    events: list[tuple[float, str, str]] = []
    segments = list(recording.segments)
    changes = [p for p in recording.parameters if p[1] not in fixed_parameters]
    next_segment = 0
    next_change = 0
    last_sample_t = 0.0
    empty_t, empty_x = np.empty(0), np.empty((0, emg.shape[1]))
    start = 0
    for i in range(n):
        t_i = float(t[i])
        while next_change < len(changes) and changes[next_change][0] < t_i - _TIME_EPS_S:
            law.set_parameter(changes[next_change][1], changes[next_change][2])
            next_change += 1
        while next_segment < len(segments) and segments[next_segment][0] <= t_i + _TIME_EPS_S:
            reference = segments[next_segment][1]
            law.set_reference(reference, t_i)
            events.append((t_i, "trial-start", f"segment {next_segment}"))
            next_segment += 1
        law.control(feedback[i], records[i:i + 1].reshape(()))
        end = int(bounds[i])
        if end > start:
            chunk = EmgChunk(emg_t[start:end], emg[start:end], False)
            last_sample_t = float(emg_t[end - 1])
        else:
            chunk = EmgChunk(empty_t, empty_x,
                             t_i - last_sample_t > recording.stale_timeout_s)
        start = end
        law.complete_tick(chunk)
        records[i]["tick"] = i
        records[i]["sim_tau_h"] = math.nan
        records[i]["sim_activation"] = math.nan
    events.extend(law.pop_events())
    events.sort(key=lambda e: e[0])
    original = None
    if recording.law_config is not None:
        from kneeaan.config import validate

        original = validate(LawConfig, recording.law_config, recording.source)
    return ReplayResult(records, events, cfg, config_differences(original, cfg))
