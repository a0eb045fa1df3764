"""The per-tick control law (DESIGN §3): EMG envelope → signal checks → HTE → reference →
FLA → MPC → safety supervisor → τe.

``ControlLaw`` is pure in the sense of DESIGN §3: it touches no clock, file or device; the
loop hands it the actuator reading and the new EMG samples of a tick and commands the torque
it returns. All per-tick buffers are allocated when the law is built.

``LawConfig`` is the whole configuration as plain, JSON-serialisable data (it is sent to the
controller process); ``law_config_from_profiles`` builds one from a subject's and the
device's profiles and refuses a mode whose calibration is missing.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from kneeaan.config import FrozenModel, validate
from kneeaan.control.flags import Flag
from kneeaan.control.modes import (
    MODES,
    MPC_MODES,
    ModeName,
    fixed_mode_weight,
    require_calibrations,
)
from kneeaan.control.presets import (
    DEFAULT_PRESET,
    PRESET_FIELDS,
    PRESETS,
    PresetName,
    PresetSettings,
    describe_differences,
)
from kneeaan.control.record import MAX_EMG_PER_TICK, RECORD_DTYPE
from kneeaan.control.safety import SafetySettings, SafetySupervisor
from kneeaan.emg import EnvelopeFilter, EnvelopeSettings
from kneeaan.errors import ConfigError, check_option
from kneeaan.fla import ModeDetector
from kneeaan.hardware.base import EmgChunk, JointFeedback
from kneeaan.hte import HorizonPredictor, HorizonSettings, HteModel
from kneeaan.model import KneeParams
from kneeaan.mpc import MpcSettings, MpcSolver
from kneeaan.trajectory import HaltingReference, HaltingSettings, Reference, SinusoidReference

FAULT_KINDS = ("solver-failure", "overrun")

#: The record's float fields the law writes every tick, in record order. They are contiguous
#: in ``RECORD_DTYPE``, so one float64 view over them takes the whole row in one assignment
#: (a structured field write costs ~0.15 µs on a 0-d record and ~0.5 µs on a ``np.void``).
_TICK_FLOATS = ("t", "theta", "theta_dot", "theta_ref", "theta_dot_ref", "ref_phase", "tau_e",
                "tau_e_measured", "tau_h_hat", "mu_a", "mu_s", "mode_weight", "cost",
                "solve_time")
_TICK_FLOATS_OFFSET = RECORD_DTYPE.fields[_TICK_FLOATS[0]][1]
_COST_INDEX = _TICK_FLOATS.index("cost")
_TICK_FLOATS_CONTIGUOUS = all(
    RECORD_DTYPE.fields[name] == (np.dtype(np.float64), _TICK_FLOATS_OFFSET + 8 * i)
    for i, name in enumerate(_TICK_FLOATS))

#: Preset settings the MPC settings hold a copy of (always equal to the law's).
MPC_COPIES = ("torque_reference", "human_torque_in_model", "tracking_weight_decades",
               "human_torque_tracking_exponent")

#: Run-time adjustable parameters (``ControlLaw.set_parameter``) and their ranges.
RUNTIME_PARAMETERS = {"p_a": (0.0, 1.0), "p_s": (0.0, 1.0), "r_th": (0.0, 1.0)}


class InjectedFault(FrozenModel):
    """A controller-side fault injected for tests and ``--sim-fault``.

    Written ``KIND@SECONDS`` (persistent from that time on) or ``KIND@SECONDS+DURATION``.

    Attributes
    ----------
    kind : {"solver-failure", "overrun"}
        ``solver-failure``: every MPC step reports failure; ``overrun``: every MPC step
        counts as having exceeded its time budget.
    at_s : float
        Session time the fault begins, s.
    duration_s : float or None
        How long it lasts, s (None: until the end of the session).
    """

    kind: Literal["solver-failure", "overrun"]
    at_s: float = Field(ge=0.0)
    duration_s: float | None = Field(None, gt=0.0)

    @model_validator(mode="before")
    @classmethod
    def _parse(cls, data):
        if not isinstance(data, str):
            return data
        kind, sep, when = data.partition("@")
        if not sep:
            raise ValueError(f"fault {data!r} must be written KIND@SECONDS[+DURATION]")
        check_option("fault kind", kind, FAULT_KINDS)
        at, plus, dur = when.partition("+")
        try:
            out = {"kind": kind, "at_s": float(at)}
            if plus:
                out["duration_s"] = float(dur)
        except ValueError:
            raise ValueError(f"fault {data!r}: SECONDS and DURATION must be numbers") from None
        return out

    def active(self, t_s: float) -> bool:
        """Whether the fault is active at session time ``t_s`` (s)."""
        if t_s < self.at_s:
            return False
        return self.duration_s is None or t_s < self.at_s + self.duration_s

    def __str__(self) -> str:
        tail = "" if self.duration_s is None else f"+{self.duration_s:g}"
        return f"{self.kind}@{self.at_s:g}{tail}"


class PdGains(FrozenModel):
    """Gains of the ``pd`` mode: ``τe = kp·(θr − θ) + kd·(θ̇r − θ̇) + gravity_nm·sin θ``.

    Attributes
    ----------
    kp : float
        Proportional gain, N·m/rad.
    kd : float
        Derivative gain, N·m·s/rad (0: the paper's proportional controller).
    gravity_nm : float
        Gravity compensation τg, N·m (0: none). With kp = kd = 0 the device is
        transparent: it carries its own weight only (``kneeaan calibrate rom``).
    """

    kp: float = Field(40.0, ge=0.0)
    kd: float = Field(0.0, ge=0.0)
    gravity_nm: float = Field(0.0, ge=0.0)


class LawConfig(PresetSettings):
    """Everything the control law needs, as plain data.

    The settings a preset selects (``torque_reference``, ``human_torque_in_model``,
    ``horizon_prediction``, ``soft_start_s``, ``adaptation``, ``mode_weight_rise_per_s``)
    take the preset's value unless given; ``describe_differences(cfg)`` lists those that
    differ. ``mpc``'s own ``torque_reference``, ``human_torque_in_model``,
    ``tracking_weight_decades`` and ``human_torque_tracking_exponent`` always equal the
    law's.

    Attributes
    ----------
    mode : {"aan", "passive", "assist", "safety", "pd"}
    preset : {"paper", "safe"}
    torque_reference, human_torque_in_model, horizon_prediction, soft_start_s, adaptation,
    mode_weight_rise_per_s, bound_margin_rad, bound_margin_rad_s, tracking_weight_decades,
    human_torque_tracking_exponent
        See ``kneeaan.control.presets.PresetSettings``.
    p_a, p_s : float
        Assistance and safety levels pA, pS in [0, 1] (paper 0.5 and 1.0).
    r_th : float
        Halting threshold R_th on μS in [0, 1] (used when ``adaptation`` is on).
    mpc : MpcSettings
    envelope : EnvelopeSettings
    emg_rate_hz : float
        EMG sampling rate, Hz.
    n_emg_channels : int
    hte : HteModel or None
        Human torque estimation; None when not calibrated (τ̂h = 0).
    knee : KneeParams or None
        Combined exoskeleton + limb parameters the MPC model uses; None when not calibrated.
    reference : SinusoidReference, MinJerkReference or TableReference
        The exercise's reference (``kneeaan.trajectory``); a plan's segments replace it.
    pd : PdGains
    safety : SafetySettings
    rate_hz : float
        Control rate, Hz.
    faults : tuple of InjectedFault
        Controller-side faults to inject (``"solver-failure@3"``, ``"overrun@2+0.05"``).
    """

    mode: ModeName = "aan"
    preset: PresetName = DEFAULT_PRESET
    p_a: float = Field(0.5, ge=0.0, le=1.0)
    p_s: float = Field(1.0, ge=0.0, le=1.0)
    r_th: float = Field(0.8, ge=0.0, le=1.0)
    mpc: MpcSettings = MpcSettings()
    envelope: EnvelopeSettings = EnvelopeSettings()
    emg_rate_hz: float = Field(2048.0, gt=0.0)
    n_emg_channels: int = Field(2, ge=1, le=2)
    hte: HteModel | None = None
    knee: KneeParams | None = None
    reference: Reference = SinusoidReference()
    pd: PdGains = PdGains()
    safety: SafetySettings = SafetySettings()
    rate_hz: float = Field(500.0, gt=0.0, le=10000.0)
    faults: tuple[InjectedFault, ...] = ()

    @model_validator(mode="before")
    @classmethod
    def _fill_from_preset(cls, data):
        if not isinstance(data, dict):
            return data
        data = dict(data)
        preset = data.get("preset", DEFAULT_PRESET)
        check_option("preset", preset, tuple(PRESETS))
        chosen = PRESETS[preset]
        mpc = data.get("mpc")
        mpc_given: dict = {}
        if isinstance(mpc, MpcSettings):
            mpc_given = {k: getattr(mpc, k) for k in mpc.model_fields_set}
        elif isinstance(mpc, dict):
            mpc_given = mpc
        for name in PRESET_FIELDS:
            in_mpc = name in MPC_COPIES and name in mpc_given
            if name not in data or (data[name] is None and name != "mode_weight_rise_per_s"):
                data[name] = mpc_given[name] if in_mpc else getattr(chosen, name)
            elif in_mpc and mpc_given[name] != data[name]:
                raise ValueError(
                    f"{name} is {data[name]!r} but mpc.{name} is {mpc_given[name]!r}: set it "
                    "once (on the law configuration)")
        update = {name: data[name] for name in MPC_COPIES}
        if isinstance(mpc, MpcSettings):
            data["mpc"] = mpc.model_copy(update=update)
        else:
            data["mpc"] = {**(mpc or {}), **update}
        return data

    def differences(self) -> dict[str, dict[str, object]]:
        """Settings that differ from the preset (see ``describe_differences``)."""
        return describe_differences(self)

    def solver_settings(self) -> MpcSettings:
        """The MPC settings the solver is built with: ``mpc`` with its state bounds moved
        ``bound_margin_rad`` / ``bound_margin_rad_s`` inside the configured limits.

        Raises
        ------
        ConfigError
            If a margin leaves an empty bound interval.
        """
        (th_lo, th_hi), (v_lo, v_hi) = self.mpc.theta_bounds, self.mpc.theta_dot_bounds
        th = (th_lo + self.bound_margin_rad, th_hi - self.bound_margin_rad)
        v = (v_lo + self.bound_margin_rad_s, v_hi - self.bound_margin_rad_s)
        if not (th[0] < th[1] and v[0] < v[1]):
            raise ConfigError(
                f"bound margins {self.bound_margin_rad} rad / {self.bound_margin_rad_s} rad/s "
                f"leave no room inside theta_bounds {self.mpc.theta_bounds} / "
                f"theta_dot_bounds {self.mpc.theta_dot_bounds}")
        return self.mpc.model_copy(update={"theta_bounds": th, "theta_dot_bounds": v})


class _RecordViews:
    """Views over the fields of one 0-d record of ``RECORD_DTYPE`` the law writes per tick."""

    def __init__(self, out: np.ndarray) -> None:
        self.record = out
        self.floats = np.frombuffer(out, np.float64, len(_TICK_FLOATS), _TICK_FLOATS_OFFSET)
        self.emg_t = out["emg_t"]
        self.emg_raw = out["emg_raw"]
        self.emg_envelope = out["emg_envelope"]


def _record_views(out) -> _RecordViews | None:
    """Views over ``out`` if it is a writable 0-d record (None: write field by field)."""
    if (_TICK_FLOATS_CONTIGUOUS and isinstance(out, np.ndarray) and out.dtype == RECORD_DTYPE
            and out.ndim == 0 and out.flags.c_contiguous and out.flags.writeable):
        return _RecordViews(out)
    return None


class ControlLaw:
    """The per-tick law of DESIGN §3 with its safety supervisor.

    Build with :meth:`from_config`; call :meth:`start` with the first reading, then
    :meth:`tick` once per control period.
    """

    def __init__(self, cfg: LawConfig, solver: MpcSolver | None) -> None:
        self.cfg = cfg
        self.mode = cfg.mode
        self._solver = solver
        self._p_a = cfg.p_a
        self._p_s = cfg.p_s
        self._r_th = cfg.r_th
        self._uses_mpc = cfg.mode in MPC_MODES
        n = cfg.mpc.intervals
        self._n = n
        self._interval_s = cfg.mpc.dt_s
        self._offsets = np.arange(n + 1) * self._interval_s
        # the MPC's horizon inputs live in its parameter vector: the kernels fill them in
        # place and the solver copies nothing (without an MPC: plain arrays)
        if solver is not None:
            self._theta_ref_h, self._tau_h_h, self._mode_weight_h = solver.parameter_buffers
        else:
            self._theta_ref_h, self._tau_h_h = np.zeros(n + 1), np.zeros(n)
            self._mode_weight_h = np.empty(n)
        self._mode_weight_h.fill(1.0)
        rise = cfg.mode_weight_rise_per_s
        # how much m may rise from now to each interval start: rise · t_k (constant)
        self._m_rise = self._offsets[:n] * rise if rise is not None else None
        self._m_last = 1.0
        self._plan = np.zeros(n)
        self._plan_t = -math.inf
        self._have_plan = False
        self._envelope = EnvelopeFilter(cfg.emg_rate_hz, cfg.n_emg_channels, cfg.envelope)
        self._hte = cfg.hte
        # τ̂h is predicted at every control tick of the horizon; the MPC takes the ticks at
        # the start of its intervals (interval k starts round(k·Δ·rate) ticks ahead)
        tick_s = 1.0 / cfg.rate_hz
        self._hte_index = np.rint(self._offsets[:n] / tick_s).astype(np.intp)
        self._predictor = (
            HorizonPredictor(cfg.hte, int(self._hte_index[-1]) + 1, tick_s,
                             HorizonSettings(strategy=cfg.horizon_prediction),
                             sample_ticks=self._hte_index, out=self._tau_h_h, compiled=True)
            if cfg.hte is not None else None
        )
        # in aan mode the FLA's kernel also limits m's rise (the safe preset's)
        self._fla = ModeDetector(
            cfg.p_a, cfg.p_s, horizon_steps=n, compiled=True,
            rise_offsets=self._m_rise if cfg.mode == "aan" else None)
        self._safety = SafetySupervisor(cfg.safety, cfg.soft_start_s,
                                        emg_rate_hz=cfg.emg_rate_hz,
                                        n_emg_channels=cfg.n_emg_channels)
        self._faults = cfg.faults
        self._events: list[tuple[float, str, str]] = []
        self._set_href(HaltingReference(cfg.reference, n + 1, self._interval_s,
                                        self._halting_settings(),
                                        theta_ref_out=self._theta_ref_h, compiled=True))
        self._started = False
        self._t_last = 0.0
        self._t_start = math.nan
        self._theta_start = math.nan
        self._mu_s_last = 0.0
        self._estop = False
        self._pending_stop: tuple[str, str, bool] | None = None
        self._views: _RecordViews | None = None  # of the last record passed to tick
        self._pending_record: tuple | None = None  # control() done, complete_tick() due
        self._no_emg = EmgChunk(np.empty(0), np.empty((0, cfg.n_emg_channels)), False)
        self._hte_on = False  # the prepared horizon's state (set by start/_prepare_intent)
        self._tau_h_hat_now = 0.0
        # the reference and FLA horizon of the next tick (_advance_horizon), prepared by
        # complete_tick for a reading one period later; control() takes it for a reading
        # within half a period of that, else recomputes it for the reading's own time
        self._period_s = 1.0 / cfg.rate_hz
        self._dt_tolerance_s = 0.5 * self._period_s
        self._prepared_dt: float | None = None
        self._horizon_before = (0.0, False, self._m_last, self._mu_s_last)
        self._mu_a_now = 0.0

    # ------------------------------------------------------------------ build
    @classmethod
    def from_config(cls, cfg: LawConfig, *, on_compile=None) -> ControlLaw:
        """Build the law (and its MPC solver, for the MPC modes); ``on_compile(estimate_s)``
        before the MPC is compiled (a first build, see ``MpcSolver.build``).

        Raises
        ------
        NotCalibratedError
            If ``cfg.mode`` needs knee parameters or an HTE model that ``cfg`` lacks.
        """
        require_calibrations(cfg.mode, has_knee=cfg.knee is not None,
                             has_hte=cfg.hte is not None)
        solver = None
        if cfg.mode in MPC_MODES:
            solver = MpcSolver.build(cfg.solver_settings(), cfg.knee, on_compile=on_compile)
        return cls(cfg, solver)

    # ------------------------------------------------------------------ state
    @property
    def stopped(self) -> bool:
        """True once a safe stop has reached the safe torque."""
        return self._safety.stopped

    @property
    def stopping(self) -> bool:
        """True while a safe stop is in progress or complete."""
        return self._safety.stopping

    @property
    def p_a(self) -> float:
        """Current assistance level pA (1)."""
        return self._p_a

    @property
    def p_s(self) -> float:
        """Current safety level pS (1)."""
        return self._p_s

    @property
    def r_th(self) -> float:
        """Current halting threshold R_th (1)."""
        return self._r_th

    def _event(self, t_s: float, kind: str, message: str) -> None:
        self._events.append((float(t_s), kind, message))

    def pop_events(self) -> list[tuple[float, str, str]]:
        """Events ``(t_s, kind, message)`` produced since the previous call, in time order."""
        if not (self._events or self._safety.events):  # most ticks: nothing to merge
            return []
        events = self._events + self._safety.pop_events()
        self._events = []
        events.sort(key=lambda e: e[0])
        return events

    def start(self, feedback: JointFeedback) -> None:
        """Begin a session at the reading ``feedback`` (soft start from its measured torque).

        Resets the filter, the supervisor, the solver's warm start and the reference clock.
        """
        # a record left open by a previous run; nothing prepared: the session starts over
        self.complete_tick(self._no_emg, prepare=False)
        self._drop_prepared_horizon()
        t = feedback.t_s
        tau0 = feedback.tau_e_measured if math.isfinite(feedback.tau_e_measured) else 0.0
        self._safety.reset(t, tau0)
        self._envelope.reset()
        if self._predictor is not None:
            self._predictor.reset()
        self._have_plan = False
        self._plan.fill(tau0)
        self._t_last = t
        # the reference ramps in from where the leg is (issue 14)
        self._t_start = t
        self._theta_start = feedback.theta
        self._href.reset(0.0, ramp_from_rad=feedback.theta)
        if self._solver is not None:
            self._solver.reset()
            self._warm_up(feedback)
        self._prepare_intent(t, self._no_emg)  # the first tick's horizon: no EMG yet
        self._mu_s_last = 0.0
        self._started = True
        diffs = describe_differences(self.cfg)
        diff_txt = ", ".join(f"{k}={v['value']!r} (preset {v['preset']!r})"
                             for k, v in diffs.items()) or "none"
        faults = ", ".join(str(f) for f in self._faults)
        self._event(t, "start",
                    f"mode={self.mode} preset={self.cfg.preset}; differs from preset: "
                    f"{diff_txt}" + (f"; injected faults: {faults}" if faults else ""))

    def _halting_settings(self) -> HaltingSettings:
        return HaltingSettings(enabled=self.cfg.adaptation, r_th=self._r_th)

    def _warm_up(self, feedback: JointFeedback) -> None:
        """Converge the first (cold) MPC solution before the first tick (DESIGN §5)."""
        if not (math.isfinite(feedback.theta) and math.isfinite(feedback.theta_dot)):
            return
        self._tau_h_h.fill(0.0)
        self._mode_weight_h.fill(1.0 if self.mode == "aan" else
                                 fixed_mode_weight(self.mode, self._p_a, self._p_s))
        result = self._solver.step(feedback.theta, feedback.theta_dot, self._href.theta_ref,
                                   self._tau_h_h, self._mode_weight_h)
        if result.ok:
            self._plan[:] = result.u_plan
            self._plan_t = feedback.t_s
            self._have_plan = True

    def _set_href(self, href: HaltingReference) -> None:
        """Use ``href`` from now on; the FLA is bound to its velocity buffer and writes m
        straight into the MPC's mode-weight horizon."""
        self._href = href
        self._fla_horizon = self._fla.bind(self._tau_h_h, href.theta_dot_fla[:self._n],
                                           self._mode_weight_h)

    def set_reference(self, reference: Reference, t_start_s: float) -> None:
        """Switch to a new reference (a new trial segment) whose clock starts at ``t_start_s``
        on the session clock (the next tick advances it by one period). It ramps in from the
        leg's angle at the session's start, or later from the reference in force."""
        self._drop_prepared_horizon()
        ramp_from = (self._theta_start if self._t_last == self._t_start
                     else float(self._theta_ref_h[0]))
        self._set_href(HaltingReference(reference, self._n + 1, self._interval_s,
                                        self._halting_settings(),
                                        theta_ref_out=self._theta_ref_h, compiled=True))
        self._href.reset(self._t_last - t_start_s, ramp_from_rad=ramp_from)
        self._event(t_start_s, "reference",
                    f"reference {reference.describe()}; ramp-in "
                    f"{self._href.ramp_delta_rad:+.4f} rad over {self._href.ramp_s:g} s")

    def set_parameter(self, name: str, value: float) -> None:
        """Change ``p_a``, ``p_s`` or ``r_th`` at run time (takes effect next tick).

        Raises
        ------
        ConfigError
            Unknown name or a value outside [0, 1].
        """
        check_option("parameter", name, tuple(RUNTIME_PARAMETERS))
        self._drop_prepared_horizon()
        lo, hi = RUNTIME_PARAMETERS[name]
        value = float(value)
        if not (lo <= value <= hi):
            raise ConfigError(f"parameter {name!r} must be in [{lo:g}, {hi:g}], got {value!r}")
        setattr(self, "_" + name, value)
        self._fla.set_penalties(self._p_a, self._p_s)
        self._href.settings = self._halting_settings()
        self._event(self._t_last, "parameter", f"{name} = {value:g}")

    def request_stop(self, reason: str, *, emergency: bool = False) -> None:
        """Ramp to the safe torque (loop-level fault, e-stop, end of plan), from the next
        tick on; an emergency stop ramps within ``safety.estop_ramp_s``."""
        kind = "estop" if emergency else "stop-requested"
        if self._pending_stop is None or emergency:
            self._pending_stop = (kind, reason, emergency)  # acted on at the next tick

    # ------------------------------------------------------------------ tick
    def _fault_active(self, kind: str, t_s: float) -> bool:
        for fault in self._faults:
            if fault.kind == kind and fault.active(t_s):
                return True
        return False

    def _note_injected_solver_faults(self, t_s: float) -> None:
        """An injected solver fault active while the MPC is not run (a safe stop, an
        unusable reading) is still reported, so that coinciding faults are all logged."""
        failure = self._fault_active("solver-failure", t_s)
        overrun = self._fault_active("overrun", t_s)
        if failure or overrun:
            what = "injected overrun" if overrun else "injected solver failure"
            self._safety.check_solver(t_s, False, overrun, f"{what} (MPC not run)")

    def tick(self, feedback: JointFeedback, emg: EmgChunk, out) -> float:
        """Run one control period: :meth:`control` then :meth:`complete_tick`.

        Parameters
        ----------
        feedback : JointFeedback
            The actuator reading of this tick.
        emg : EmgChunk
            EMG samples that arrived since the previous tick.
        out : numpy.void or 0-d structured ndarray of ``RECORD_DTYPE``
            As for :meth:`control`; complete on return.

        Returns
        -------
        float
            τe to command, N·m, already checked by the safety supervisor.
        """
        tau_e = self.control(feedback, out)
        self.complete_tick(emg)
        return tau_e

    def control(self, feedback: JointFeedback, out) -> float:
        """The tick's critical path, from the joint reading to the torque to command:
        reference, FLA, MPC (or PD) and the safety supervisor, on the human-torque horizon
        the previous :meth:`complete_tick` prepared from the EMG.

        The real-time loop commands the returned τe, then reads the EMG and calls
        :meth:`complete_tick`: the EMG half of the cycle (signal checks, envelope, HTE
        horizon) runs after the command, for the next tick, so the control latency is the
        joint state's path only. τ̂h at tick k is thereby built from the EMG read up to
        tick k − 1 (2 ms older; the 2 Hz envelope itself lags by ≈ 115 ms).

        Parameters
        ----------
        feedback : JointFeedback
            The actuator reading of this tick.
        out : numpy.void or 0-d structured ndarray of ``RECORD_DTYPE``
            The tick's record; after :meth:`complete_tick` every field except ``tick``,
            ``compute_time``, ``lateness`` and ``sim_*`` is written. The real-time loop
            passes the same 0-d record every tick: the law keeps views over its fields
            (writing a ``np.void`` field by field costs several µs more).

        Returns
        -------
        float
            τe to command, N·m, already checked by the safety supervisor.

        Notes
        -----
        Calling :meth:`control` again without :meth:`complete_tick` completes the previous
        tick with no EMG (an empty chunk: staleness keeps counting).
        """
        if self._pending_record is not None:
            self.complete_tick(self._no_emg)
        if not self._started:
            self.start(feedback)
        views = self._views
        if views is None or views.record is not out:
            views = self._views = _record_views(out)
        cfg = self.cfg
        sup = self._safety
        sup.begin_tick()
        t = feedback.t_s
        dt = t - self._t_last
        if dt < 0.0:
            dt = 0.0
        self._t_last = t
        theta = feedback.theta
        theta_dot = feedback.theta_dot
        if self._pending_stop is not None:
            kind, reason, emergency = self._pending_stop
            self._pending_stop = None
            sup.trigger_stop(t, kind, reason, emergency=emergency)
            self._estop = self._estop or emergency

        # 1. joint-state checks; the HTE horizon (_tau_h_h) was prepared after the last
        # command from the EMG read then (complete_tick)
        state_ok = sup.check_feedback(feedback)
        tau_h_hat = self._tau_h_hat_now

        # 2.–3. reference and FLA over the horizon: prepared after the previous command for
        # one control period later (complete_tick), with the MPC step's preparation on it;
        # recomputed here only when this reading is not one period after the last (the
        # first tick, a skipped deadline) or a new reference or parameter came in between
        href = self._href
        prepared_dt = self._prepared_dt
        self._prepared_dt = None
        prepared = (prepared_dt is not None
                    and abs(dt - prepared_dt) <= self._dt_tolerance_s)
        if not prepared:
            if prepared_dt is not None:
                self._undo_horizon()
            self._advance_horizon(dt)
        was_halted, mu_s_before = self._horizon_before[1], self._horizon_before[3]
        halted = href.halted
        if halted != was_halted:
            self._event(t, "halt" if halted else "resume",
                        f"mu_s={mu_s_before:.3f} {'>' if halted else '<='} "
                        f"R_th={self._r_th:g}")
        theta_ref = float(href.theta_ref[0])
        theta_dot_ref = float(href.theta_dot_ref[0])
        mu_a, mu_s = self._mu_a_now, self._mu_s_last

        # 4. MPC (or PD) → τe
        cost = math.nan
        solve_time = 0.0
        mpc_used = False
        if not state_ok or sup.stopping:
            tau_law = 0.0
            if self._faults and self._uses_mpc:
                self._note_injected_solver_faults(t)
        elif self._uses_mpc:
            solver = self._solver
            # the first move only: the plan and cost are packaged after the command
            tau_mpc = solver.solve(theta, theta_dot, href.theta_ref, self._tau_h_h,
                                   self._mode_weight_h, prepared=prepared)
            solve_time = solver.last_solve_time_s
            ok = math.isfinite(tau_mpc)  # NaN unless the step succeeded
            detail = ""  # the event text, built only when the step is not used
            if not ok:
                detail = f"solver status {solver.last_status!r}"
            if self._faults and self._fault_active("solver-failure", t):
                ok, detail = False, "injected solver failure"
            budget = cfg.safety.solve_budget_s
            overrun = budget is not None and solve_time > budget
            if self._faults and self._fault_active("overrun", t):
                overrun, detail = True, "injected overrun"
            elif overrun:
                detail = f"solve took {solve_time * 1e3:.3f} ms"
            if sup.check_solver(t, ok, overrun, detail):
                tau_law = tau_mpc
                mpc_used = True  # complete_tick takes its plan (fallback) and cost (record)
                self._plan_t = t
                self._have_plan = True
            else:
                # the shifted previous plan; no solver reset: a failed step leaves the
                # solver's last good solution as the next tick's warm start, and a cold
                # solve would cost milliseconds inside the tick (docs/mpc.md)
                k = int((t - self._plan_t) / self._interval_s) if self._have_plan else 0
                tau_law = float(self._plan[k if k < self._n else self._n - 1])
        else:
            pd = cfg.pd
            tau_law = pd.kp * (theta_ref - theta) + pd.kd * (theta_dot_ref - theta_dot)
            if pd.gravity_nm:
                tau_law += pd.gravity_nm * math.sin(theta)

        # 5. safety supervisor shapes and checks the torque
        tau_e = sup.shape_torque(t, tau_law, theta_dot)
        flags = sup.flags
        if halted:
            flags |= Flag.HALTED
        if self._estop:
            flags |= Flag.ESTOP
        if sup.emg_flagged:
            flags |= Flag.EMG_FAULT

        row = [t, theta, theta_dot, theta_ref, theta_dot_ref, href.phase, tau_e,
               feedback.tau_e_measured, tau_h_hat, mu_a, mu_s, self._mode_weight_h[0], cost,
               solve_time]
        self._pending_record = (out, views, row, int(flags), t, mpc_used)
        return tau_e

    def complete_tick(self, emg: EmgChunk, *, prepare: bool = True) -> None:
        """After the torque command: write the tick's record and prepare the next tick's
        human-torque horizon from the EMG read now.

        The record's ``emg_envelope`` and ``tau_h_hat`` are the values this tick used
        (EMG up to the previous tick); its ``emg_t``/``emg_raw`` the samples of ``emg``.
        ``emg`` then goes through the signal checks (non-finite, stale; the window checks
        — flat, saturated, mains — every ``check_interval_s``), the envelope filter and
        the HTE predictor. No-op before the first :meth:`control`.

        Parameters
        ----------
        emg : EmgChunk
            EMG samples that arrived since the previous tick.
        prepare : bool
            Then also run :meth:`prepare_next`. False leaves it to the caller: the
            real-time loop runs it shortly before the next deadline, so that the next
            tick finds its data in the caches.
        """
        pending = self._pending_record
        if pending is None:
            return
        self._pending_record = None
        out, views, row, flags, t, mpc_used = pending
        if self._solver is not None:
            self._solver.complete()  # the step's outputs, before the horizon below changes
        if mpc_used:
            result = self._solver.result()
            row[_COST_INDEX] = result.cost
            self._plan[:] = result.u_plan  # the shifted plan a failed step falls back to
        env = self._envelope.latest  # the envelope this tick's τ̂h came from
        n_raw = emg.samples_mv.shape[0]
        k_raw = n_raw if n_raw <= MAX_EMG_PER_TICK else MAX_EMG_PER_TICK
        out["flags"] = flags
        out["emg_count"] = k_raw
        if views is not None:
            views.floats[:] = row
            views.emg_envelope[:env.shape[0]] = env
            emg_t, emg_raw = views.emg_t, views.emg_raw
        else:
            for name, value in zip(_TICK_FLOATS, row, strict=True):
                out[name] = value
            out["emg_envelope"][:env.shape[0]] = env
            emg_t, emg_raw = out["emg_t"], out["emg_raw"]
        if k_raw:
            emg_t[:k_raw] = emg.t_s[n_raw - k_raw:]
            emg_raw[:k_raw, :emg.samples_mv.shape[1]] = emg.samples_mv[n_raw - k_raw:]
        if k_raw < n_raw:
            self._event(t, "emg-overflow",
                        f"{n_raw} EMG samples in one tick; the record keeps the newest "
                        f"{MAX_EMG_PER_TICK} (the envelope used all)")
        self._prepare_intent(t, emg)
        if prepare:
            self.prepare_next()

    def prepare_next(self) -> None:
        """The next tick's part that needs no joint reading, for a reading one control
        period after this tick's: the reference and the FLA over the horizon (μA, μS, m)
        and the MPC step's preparation on them (:meth:`MpcSolver.prepare`), so that the
        next :meth:`control` runs only the MPC's feedback.

        After :meth:`complete_tick` (which runs it unless told not to) and before the next
        :meth:`control`; once per tick: a no-op when already prepared, before the first
        :meth:`control`, or while a tick's record is still open.
        """
        if (self._prepared_dt is not None or self._pending_record is not None
                or not self._started):
            return
        self._advance_horizon(self._period_s)
        self._prepared_dt = self._period_s
        if self._uses_mpc and self._solver is not None:
            self._solver.prepare()

    def _prepare_intent(self, t: float, emg: EmgChunk) -> None:
        """Signal checks, envelope and HTE horizon from ``emg`` (read at tick time ``t``)
        for the next :meth:`control`."""
        sup = self._safety
        if sup.check_emg(t, emg):
            env = self._envelope.update(emg.samples_mv)
        else:
            env = self._envelope.latest
        sup.observe_emg()
        self._hte_on = self._predictor is not None and sup.emg_ok
        if self._hte_on:
            self._tau_h_hat_now = float(self._predictor.update(env)[0])  # fills _tau_h_h
        else:
            self._tau_h_hat_now = 0.0
            self._tau_h_h.fill(0.0)
            if self._predictor is not None:
                self._predictor.reset()

    def _advance_horizon(self, dt: float) -> None:
        """Advance the reference by ``dt`` s and run the FLA: θr, θ̇r and m over the horizon,
        μA and μS now (``_mu_a_now``, ``_mu_s_last``), on the τ̂h horizon prepared by
        :meth:`_prepare_intent`. What it changes is kept in ``_horizon_before`` for
        :meth:`_undo_horizon`."""
        href = self._href
        self._horizon_before = (href.clock_s, href.halted, self._m_last, self._mu_s_last)
        # halting: the reference's own clock stops while μS of the tick before > R_th
        href.advance(dt, self._mu_s_last)
        # FLA → μA, μS, m (fed the velocity the reference would have had); in aan mode m may
        # fall at once but rise at most `rise` per second, over the horizon too: the FLA
        # applies the limit (m_cap, its rise_offsets)
        rise = self.cfg.mode_weight_rise_per_s if self.mode == "aan" else None
        fla = self._fla
        if rise is not None:
            fla.m_cap[0] = self._m_last + rise * dt
        hte_on = self._hte_on
        if hte_on:
            self._fla_horizon()  # μA, μS over the horizon; m into _mode_weight_h
            mu_a = float(fla.mu_a[0])
            mu_s = float(fla.mu_s[0])
        else:
            mu_a = mu_s = 0.0
        if self.mode == "aan":
            if not hte_on:
                self._mode_weight_h.fill(1.0)
                fla.limit_rise(self._mode_weight_h)
            self._m_last = float(self._mode_weight_h[0])
        elif self._uses_mpc:
            self._mode_weight_h.fill(fixed_mode_weight(self.mode, self._p_a, self._p_s))
        else:
            self._mode_weight_h.fill(math.nan)
        self._mu_a_now = mu_a
        self._mu_s_last = mu_s

    def _undo_horizon(self) -> None:
        """Put back the state :meth:`_advance_horizon` changed: the reference as it was (its
        buffers refilled), m and μS of the tick before (the FLA's buffers are refilled by
        the next :meth:`_advance_horizon`)."""
        clock_s, halted, m_last, mu_s_last = self._horizon_before
        self._href.rewind(clock_s, halted)
        self._m_last = m_last
        self._mu_s_last = mu_s_last

    def _drop_prepared_horizon(self) -> None:
        """Forget the horizon prepared for the next tick (its inputs are about to change);
        the next :meth:`control` computes it."""
        if self._prepared_dt is not None:
            self._prepared_dt = None
            self._undo_horizon()


def _merge(base: dict, update: dict) -> dict:
    """``base`` with ``update`` merged in, nested dicts merged key by key."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def law_config_from_profiles(subject_profile, device_profile, *, mode: str | None = None,
                             preset: str | None = None,
                             overrides: dict | None = None) -> LawConfig:
    """The law configuration of a session from the subject's and the device's profiles.

    Mode, preset, pA, pS, R_th and adaptation come from the subject's controller
    preferences unless given; the knee model is the device's exoskeleton parameters plus the
    subject's limb parameters (superposition); the HTE model and the envelope cut-off it was
    fitted with come from the subject's HTE calibration; the torque limit is the smaller of
    the device's and the subject's; the joint range is the device's.

    Parameters
    ----------
    subject_profile : kneeaan.storage.SubjectProfile
    device_profile : kneeaan.storage.DeviceProfile or None
    mode, preset : str, optional
        Override the subject's preferences.
    overrides : dict, optional
        Further ``LawConfig`` fields (nested dicts merge into ``mpc``, ``safety``, ...).

    Raises
    ------
    NotCalibratedError
        If the mode needs a calibration the profiles lack (names it and the command).
    ConfigError
        If the resulting configuration is invalid (one line naming the field).
    """
    prefs = subject_profile.controller
    mode = prefs.mode if mode is None else mode
    preset = prefs.preset if preset is None else preset
    check_option("mode", mode, MODES)
    check_option("preset", preset, tuple(PRESETS))
    subject_profile.require_calibrations(mode, device_profile)
    exo = device_profile.exo if device_profile is not None else None
    limb = subject_profile.limb
    knee = exo.knee_params() + limb.knee_params() if exo is not None and limb is not None \
        else None
    limits = [device_profile.torque_limit_nm] if device_profile is not None else []
    if prefs.torque_limit_nm is not None:
        limits.append(prefs.torque_limit_nm)
    data: dict = {
        "mode": mode, "preset": preset, "p_a": prefs.p_a, "p_s": prefs.p_s,
        "r_th": prefs.r_th, "adaptation": prefs.adaptation,
        "knee": knee.as_dict() if knee is not None else None,
    }
    mpc: dict = {}
    safety: dict = {}
    if limits:
        limit = min(limits)
        mpc["tau_bounds"] = (-limit, limit)
        safety["tau_limit_nm"] = limit
    if device_profile is not None:
        mpc["theta_bounds"] = tuple(device_profile.theta_bounds)
        safety["theta_limits_rad"] = tuple(device_profile.theta_bounds)
    hte = subject_profile.hte
    if hte is not None:
        data["hte"] = {"b0": hte.b0, "a1": hte.a1, "a2": hte.a2, "lead_s": hte.lead_s}
        data["envelope"] = {"lowpass_hz": hte.envelope_lowpass_hz}
    data["mpc"] = mpc
    data["safety"] = safety
    if overrides:
        data = _merge(data, dict(overrides))
    return validate(LawConfig, data, f"controller configuration of {subject_profile.subject_id}")
