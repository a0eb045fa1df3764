"""One controlled session: the supervisor side of the real-time controller (DESIGN §4, §9).

:func:`run_session` starts the controller process, drains its ring buffer into the HDF5
session log (flushed at least every 0.5 s, readable while written), forwards Ctrl-C and
SIGTERM as a safe stop, watches the controller's heartbeat, and returns the log path with
summary metrics. :func:`run_subject_session` is what ``kneeaan session`` does: resolve the
subject's profile, the preset and the overrides into a law configuration, pick the log path
under ``subjects/<ID>/sessions/`` and run one trial.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from kneeaan.config import CONDITIONS, MAX_SESSION_S, FrozenModel, validate
from kneeaan.control.flags import Flag
from kneeaan.control.plan import Segment, SessionPlan, parse_segment_message, segment_message
from kneeaan.control.realtime import (
    BACKEND_FAULTS,
    LAW_FAULTS,
    BackendSpec,
    Command,
    ControllerProcess,
    ControllerSpec,
    LoopSettings,
    SimFault,
    State,
    law_limits,
)
from kneeaan.errors import ConfigError, KneeaanError, SafetyFault, check_option
from kneeaan.exercise import ExercisePrescription
from kneeaan.limits import ceiling_for, check_torque

__all__ = [
    "Segment", "SessionPlan", "SessionResult", "LiveSnapshot", "SessionRequest",
    "DeviceSelection", "backend_options", "run_session", "run_subject_session",
    "segment_message", "parse_segment_message",
]

MODES = ("aan", "passive", "assist", "safety", "pd")
#: Key of ``run_session``'s ``attrs`` holding what the profiles asked for (recorded in the
#: log's ``limits`` attribute beside the effective limits; not a root attribute itself).
LIMITS_REQUESTED = "limits_requested"
FLUSH_EVERY_S = 0.25  # well inside the 0.5 s the log format promises
UPDATE_EVERY_S = 0.1  # live view refresh


#: Dead sessions named by PID in a ``stale-shm`` event; the rest are counted.
STALE_PIDS_LISTED = 12


def stale_shm_message(names: list[str]) -> str:
    """The ``stale-shm`` event: how many shared-memory blocks of how many dead sessions were
    removed, by session PID, e.g. ``removed 8 shared-memory blocks of 2 dead sessions: PID
    4121 (4 blocks), PID 977 (4 blocks)``. At most :data:`STALE_PIDS_LISTED` PIDs are
    named (then ``and N more sessions``), so the message stays whole within an event's
    512 bytes however many sessions were killed."""
    from collections import Counter

    from kneeaan.control.ring import block_pid

    per_pid = Counter(block_pid(name) for name in names)
    sessions = "session" if len(per_pid) == 1 else "sessions"
    listed = [f"PID {pid} ({n} block{'s' if n != 1 else ''})"
              for pid, n in list(per_pid.items())[:STALE_PIDS_LISTED]]
    rest = len(per_pid) - len(listed)
    tail = f" and {rest} more session{'s' if rest != 1 else ''}" if rest else ""
    return (f"removed {len(names)} shared-memory block{'s' if len(names) != 1 else ''} of "
            f"{len(per_pid)} dead {sessions}: {', '.join(listed)}{tail}")


@dataclass(frozen=True)
class LiveSnapshot:
    """What the live view shows, about 10 times a second.

    Attributes
    ----------
    record : numpy.void or None
        The newest tick record (``RECORD_DTYPE``), None before the first.
    elapsed_s, total_s : float
        Session time run and planned, s.
    mode : str
        The configured mode (``aan``...).
    counters : dict
        The controller's counters (ticks, late/overrun ticks, drops...).
    recent_events : tuple
        The last few (t_s, kind, message).
    stopping : bool
        A safe stop has been requested.
    compile_estimate_s : float
        Before the first tick: the controller is compiling its MPC (a first build, not
        cached), which should take about this long, s; 0 otherwise.
    """

    record: Any
    elapsed_s: float
    total_s: float
    mode: str
    counters: dict
    recent_events: tuple
    stopping: bool
    compile_estimate_s: float = 0.0


@dataclass(frozen=True)
class SessionResult:
    """The outcome of one session.

    Attributes
    ----------
    log_path : Path
        The closed HDF5 session log.
    summary : dict
        Summary metrics (see :func:`kneeaan.workflows.session_summary.summarize_log`).
    end_reason : str
        Why the loop ended (``end of plan``, ``e-stop``, a fault...).
    completed : bool
        True when the plan ran to its end (no fault, no interruption).
    ticks, rows : int
        Ticks the controller ran and rows the log holds.
    events : list
        The session's events ``(t_s, kind, message)``.
    interrupted : str or None
        The signal (``"SIGINT"``, ``"SIGTERM"``) that stopped the session, else None (the
        command then exits 130).
    """

    log_path: Path
    summary: dict
    end_reason: str
    completed: bool
    ticks: int
    rows: int
    events: list = field(default_factory=list)
    interrupted: str | None = None


class _SignalForwarder:
    """Turn SIGINT/SIGTERM into a flag while a session runs (main thread only)."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.received: str | None = None
        self._previous = {}

    def __enter__(self):
        if self.enabled:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame):
        self.received = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def law_config_payload(obj) -> dict:
    """A law configuration (``LawConfig`` or plain data) as the JSON data a controller gets."""
    if hasattr(obj, "model_dump"):
        return obj.model_dump(mode="json")
    return json.loads(json.dumps(obj))


def run_session(
    plan: SessionPlan,
    *,
    law_config,
    log_path: Path,
    attrs: dict[str, Any],
    backend: BackendSpec = BackendSpec(),
    loop: LoopSettings = LoopSettings(),
    sim_attrs: dict[str, Any] | None = None,
    on_update: Callable[[LiveSnapshot], None] | None = None,
    handle_signals: bool = True,
    lsl_outlet: dict[str, Any] | None = None,
) -> SessionResult:
    """Run ``plan`` in a controller process and log it.

    Parameters
    ----------
    plan : SessionPlan
        Trial segments to run.
    law_config : LawConfig or dict
        The control law's configuration (sent to the controller as JSON).
    log_path : Path
        Where the HDF5 log goes (must not exist).
    attrs : dict
        Root attributes of the log (subject, mode, preset, config, profile...); ``device``
        names the device (:func:`kneeaan.storage.locks.device_identity`), which is locked
        for the controller's whole life (default: the simulator of the log's directory, or
        the HEBI actuator of ``backend``).
    backend : BackendSpec
        Which backend the controller builds.
    loop : LoopSettings
        Rate, pacing (paced / ``--fast``), heartbeats, overrun policy.
    sim_attrs : dict, optional
        The virtual subject's parameters (``/sim`` attributes) on the simulator.
    on_update : callable, optional
        Called with a :class:`LiveSnapshot` about every 0.1 s (the live view).
    handle_signals : bool
        Turn Ctrl-C / SIGTERM into a safe stop while running (main thread only).
    lsl_outlet : dict, optional
        Publish the controller's state and events on LSL while the session runs: the
        arguments of :class:`kneeaan.hardware.lsl.state_outlet.StateOutlet` (``subject_id``,
        ``rate_hz``, ``source_id``, ``meta``). The outlets open before the controller
        starts (so LabRecorder can pick them up) and the supervisor pushes what it drains.

    Returns
    -------
    SessionResult

    Raises
    ------
    ConfigError, NotCalibratedError
        The controller refused the configuration (nothing is logged).
    DeviceBusyError
        Another live session holds the device (nothing was started).
    SafetyFault
        The controller process was lost mid-session (the log is closed with the event).
    StorageFull
        The log could not be written (disk full): the controller was safe-stopped, a
        ``storage-full`` event logged where the disk allowed, the log left incomplete.
    """
    from kneeaan.hardware.watchdog import make_watchdog
    from kneeaan.storage import SessionLogWriter
    from kneeaan.storage.locks import DeviceLock, device_identity
    from kneeaan.workflows.session_summary import summarize_log

    log_path = Path(log_path)
    if log_path.exists():
        raise ConfigError(f"session log {log_path} already exists; refusing to overwrite it")
    spec = ControllerSpec(law=law_config_payload(law_config), backend=backend, plan=plan,
                          loop=loop)
    attrs = dict(attrs)
    limits = law_limits(spec.law, backend, attrs.pop(LIMITS_REQUESTED, None))
    with_sim = backend.kind == "sim"
    identity = attrs.get("device") or device_identity(backend.kind, backend.options,
                                                      log_path.parent)
    lock = DeviceLock(identity, purpose=str(log_path)).acquire()
    if lock.stale:
        print(f"kneeaan: {lock.stale}", file=sys.stderr)
    controller = ControllerProcess(spec)
    watchdog = make_watchdog(backend)
    events: list[tuple[float, str, str]] = []
    rows = 0
    lost: str | None = None
    failure: KneeaanError | None = None
    started = False
    sink = None

    compiling = False

    def interrupted_before_start() -> None:
        nonlocal compiling
        if signals.received:  # while the controller was being built: nothing moved
            raise KeyboardInterrupt(signals.received)
        estimate = controller.compile_estimate_s
        if on_update is not None and estimate > 0 and not compiling:
            compiling = True  # a first build of the MPC: tens of seconds before a tick
            on_update(LiveSnapshot(record=None, elapsed_s=0.0, total_s=plan.duration_s,
                                   mode=str(attrs.get("mode", "")), counters={},
                                   recent_events=(), stopping=False,
                                   compile_estimate_s=estimate))

    outlet = None
    if lsl_outlet is not None:
        from kneeaan.hardware.lsl.state_outlet import StateOutlet

        outlet = StateOutlet(**lsl_outlet)
    try:
        with _SignalForwarder(handle_signals) as signals:
            controller.start()
            try:
                try:
                    controller.wait_ready(poll=interrupted_before_start)
                except KneeaanError:
                    interrupted_before_start()  # a SIGTERM to the group also ended the child
                    raise
                interrupted_before_start()
                watchdog.arm()
                all_attrs = {**attrs, "device": identity, "rate_hz": loop.rate_hz,
                             "pacing": "realtime" if loop.paced else "fast",
                             "plan": plan.model_dump(mode="json"),
                             "loop": loop.model_dump(mode="json"),
                             "controller_pid": controller.pid,
                             "limits": limits.as_dict()}
                with SessionLogWriter(log_path, attrs=all_attrs, with_sim=with_sim) as writer:
                    sink = _LogSink(writer, controller)
                    if lock.stale:
                        sink.event(0.0, "lock-cleared", lock.stale)
                    if with_sim and sim_attrs:
                        writer.set_sim_attrs(sim_attrs)
                    if controller.channel.stale_removed:
                        sink.event(0.0, "stale-shm",
                                   stale_shm_message(controller.channel.stale_removed))
                    controller.go()
                    started = True
                    rows, lost, failure = _supervise(controller, sink, plan, attrs, events,
                                                     signals, on_update, watchdog, outlet)
                    counters = controller.counters()
                    t_end = events[-1][0] if events else 0.0
                    sink.event(t_end, "supervisor",
                               f"rows={rows} ticks={counters['ticks']} "
                               f"late_ticks={counters['late_ticks']} "
                               f"overrun_ticks={counters['overrun_ticks']} "
                               f"skipped_deadlines={counters['skipped_deadlines']} "
                               f"records_dropped={counters['records_dropped']} "
                               f"events_dropped={counters['events_dropped']}")
                    writer.note_lost_rows(counters["records_dropped"])
            finally:
                if not started and controller.pid is not None and controller.join(0) is None:
                    os.kill(controller.pid, signal.SIGTERM)  # still building: stop it now
                if controller.join(10.0) is None:
                    controller.kill()
                    watchdog.zero()
                watchdog.close()
                controller.close()
                if outlet is not None:
                    outlet.close()
    finally:
        lock.release()
    if sink is not None and sink.fault is not None:
        raise type(sink.fault)(f"{sink.fault}; the controller was safe-stopped and the log "
                               "left incomplete (complete = false)")
    if failure is not None:
        raise failure
    if lost is not None:
        raise SafetyFault(f"{lost}; log closed at {log_path}")
    end_reason = next((m for _, k, m in reversed(events) if k == "session-end"), "")
    summary = summarize_log(log_path)
    summary["counters"] = counters
    return SessionResult(log_path=log_path, summary=summary, end_reason=end_reason,
                         completed=end_reason == "end of plan" and signals.received is None,
                         ticks=counters["ticks"], rows=rows, events=events,
                         interrupted=signals.received)


class _LogSink:
    """The supervisor's side of the log: a storage fault safe-stops the controller once,
    is logged as a ``storage-full`` event (written at the close, where the disk allows)
    and is never raised mid-session, so the ring keeps being drained while it stops."""

    def __init__(self, writer, controller: ControllerProcess):
        self.writer = writer
        self.controller = controller
        self.fault = None
        self.t_last = 0.0

    def _guard(self, write, *args) -> None:
        from kneeaan.storage.session_log import StorageFull

        try:
            write(*args)
        except StorageFull as exc:
            if self.fault is None:
                self.fault = exc
                self.controller.send(Command.ESTOP)
                self.writer.add_event(self.t_last, "storage-full",
                                      f"{exc}; safe stop requested")

    def records(self, records) -> None:
        """Append tick records (discarded after a storage fault)."""
        self.t_last = float(records["t"][-1])
        self._guard(self.writer.append_records, records)

    def event(self, t_s: float, kind: str, message: str) -> None:
        """Log an event."""
        self._guard(self.writer.add_event, t_s, kind, message)

    def flush(self) -> None:
        """Write and flush what is buffered."""
        self._guard(self.writer.flush)


def _supervise(controller: ControllerProcess, sink: _LogSink, plan: SessionPlan, attrs: dict,
               events: list, signals: _SignalForwarder, on_update, watchdog, outlet=None):
    """The drain loop; returns (rows written, controller-lost reason, controller error).

    A controller that died, froze (paced: a stale heartbeat) or does not end its safe stop
    after an interrupt is killed, and ``watchdog`` then commands zero torque. With an LSL
    ``outlet`` every drained record and event is also pushed to it (here, on the
    supervisor's side: the control loop never waits for LSL).
    """
    rows = 0
    last_record = None
    stop_sent = False
    stop_deadline = float("inf")
    loop = controller.spec.loop
    stop_grace_s = loop.stop_timeout_s + loop.heartbeat_timeout_s + 1.0
    paced = controller.spec.loop.paced
    idle_sleep = 0.01 if paced else 0.001
    last_flush = last_update = time.monotonic()
    lost: str | None = None
    failure: KneeaanError | None = None

    def drain():
        """Move the controller's new records and events into the log (and the outlet);
        returns the records."""
        records = controller.drain_records()
        if len(records):
            sink.records(records)
            if outlet is not None:
                outlet.push_records(records)
        for event in controller.drain_events():
            sink.event(*event)
            events.append(event)
            if outlet is not None:
                outlet.push_event(*event)
        return records

    while True:
        controller.beat()
        records = drain()
        if len(records):
            rows += len(records)
            last_record = records[-1]
        if signals.received and not stop_sent:
            t_s = float(last_record["t"]) if last_record is not None else 0.0
            sink.event(t_s, "signal", f"{signals.received} received: safe stop")
            controller.send(Command.ESTOP)
            stop_sent = True
            stop_deadline = time.monotonic() + stop_grace_s
        state = controller.state
        if state in (State.DONE, State.FAILED):
            if controller.join(5.0) is not None or state == State.DONE:
                rows += len(drain())
                if state == State.FAILED:
                    failure = _controller_failure(controller)
                    t_s = float(last_record["t"]) if last_record is not None else 0.0
                    sink.event(t_s, "fault", f"controller failed: {failure}")
                break
        overdue = time.monotonic() > stop_deadline
        if overdue or not controller.alive:
            code = controller.join(0.5)
            if code is not None:
                lost = f"controller process died (exit code {code})"
            elif overdue:
                lost = (f"controller did not end its safe stop within {stop_grace_s:g} s of "
                        f"{signals.received}")
            else:
                lost = "controller heartbeat lost"
            t_s = float(last_record["t"]) if last_record is not None else 0.0
            sink.event(t_s, "fault", lost)
            controller.kill()
            sink.event(t_s, "safe-command", watchdog.zero())
            break
        now = time.monotonic()
        if now - last_flush >= FLUSH_EVERY_S:
            sink.flush()
            last_flush = now
        if on_update is not None and now - last_update >= UPDATE_EVERY_S:
            last_update = now
            on_update(LiveSnapshot(
                record=last_record,
                elapsed_s=float(last_record["t"]) if last_record is not None else 0.0,
                total_s=plan.duration_s, mode=str(attrs.get("mode", "")),
                counters=controller.counters(), recent_events=tuple(events[-4:]),
                stopping=stop_sent or (last_record is not None
                                       and bool(int(last_record["flags"]) & Flag.SAFE_STOP))))
        if not len(records):
            time.sleep(idle_sleep)
    sink.flush()
    return rows, lost, failure


def _controller_failure(controller: ControllerProcess) -> KneeaanError:
    from kneeaan.control.realtime import _error_from_status

    return _error_from_status(controller.channel.get("error_type"),
                              controller.channel.get("error"))


# --------------------------------------------------------------------------------------------
# a session for a subject, from the profile (what `kneeaan session` runs)


class DeviceSelection(FrozenModel):
    """Which HEBI actuator and LSL stream to use, overriding the device profile per session.

    Attributes
    ----------
    hebi_family, hebi_name : str or None
        The actuator as named in HEBI Scope (``--hebi-family``, ``--hebi-name``); each
        replaces the profile's ``[hebi]`` value.
    lsl_name, lsl_type, lsl_source_id : str or None
        The EMG stream (``--lsl-name``, ``--lsl-type``, ``--lsl-source-id``). Giving any of
        them replaces the profile's whole selection (the ones not given do not select);
        channels, unit and scale still come from the profile's ``[emg_stream]``.
    """

    hebi_family: str | None = Field(None, min_length=1)
    hebi_name: str | None = Field(None, min_length=1)
    lsl_name: str | None = Field(None, min_length=1)
    lsl_type: str | None = Field(None, min_length=1)
    lsl_source_id: str | None = Field(None, min_length=1)

    @property
    def selects_lsl(self) -> bool:
        """True if any LSL selector is given."""
        return any(v is not None for v in (self.lsl_name, self.lsl_type, self.lsl_source_id))

    def check(self, backend: str, emg: str) -> None:
        """Refuse selectors for a device the session does not use (``ConfigError``)."""
        if backend != "hebi" and (self.hebi_family or self.hebi_name):
            raise ConfigError(f"--hebi-family/--hebi-name need --backend hebi, got backend "
                              f"{backend!r}")
        if emg != "lsl" and self.selects_lsl:
            raise ConfigError(f"--lsl-name/--lsl-type/--lsl-source-id need --emg lsl, got emg "
                              f"{emg!r}")


def backend_options(backend: str, emg: str, device, law_config,
                    devices: DeviceSelection = DeviceSelection()) -> dict[str, Any]:
    """``BackendSpec.options`` of a session or calibration trial (see ``make_backend``).

    Joint and torque limits and the rate come from the law configuration; on ``hebi`` the
    actuator (family, name, command lifetime, lookup timeout) and the joint's zero
    calibration from the device profile, on ``lsl`` the stream (selection, channels,
    unit/scale, stale timeout) from the device profile, ``devices`` overriding both.

    Parameters
    ----------
    backend, emg : str
        ``sim``/``hebi`` and ``sim``/``lsl``.
    device : kneeaan.storage.DeviceProfile or None
    law_config : LawConfig
    devices : DeviceSelection

    Raises
    ------
    ConfigError
        ``hebi`` without the actuator's family and name, or selectors for an unused device.
    NotCalibratedError
        ``hebi`` without a zero-angle calibration of the joint.
    """
    from kneeaan.storage import DeviceProfile, EmgStreamProfile

    devices.check(backend, emg)
    device = device if device is not None else DeviceProfile()
    options: dict[str, Any] = {
        "theta_limits_rad": list(law_config.safety.theta_limits_rad),
        "torque_limit_nm": law_config.safety.tau_limit_nm,
        "control_rate_hz": law_config.rate_hz,
    }
    if backend == "hebi":
        hebi = device.hebi.backend_settings() if device.hebi is not None else {}
        for key, given in (("family", devices.hebi_family), ("name", devices.hebi_name)):
            if given is not None:
                hebi[key] = given
        if not hebi.get("family") or not hebi.get("name"):
            raise ConfigError(
                "--backend hebi needs the actuator's HEBI family and name: set family and "
                "name in the [hebi] table of the device profile (`kneeaan devices zero "
                "--family F --name N` stores them) or, for one session, pass --hebi-family "
                "and --hebi-name")
        options["hebi"] = hebi
        options["joint"] = device.joint_calibration()
        check_torque(device.torque_limit_nm, "device profile torque_limit_nm",
                     ceiling_for("hebi", hebi.get("model")))
    if emg == "lsl":
        stream = device.emg_stream.model_dump() if device.emg_stream is not None else \
            {"type": "EMG"}
        if devices.selects_lsl:
            stream.update(name=devices.lsl_name, type=devices.lsl_type,
                          source_id=devices.lsl_source_id)
        options["lsl"] = validate(EmgStreamProfile, stream, "EMG stream").backend_settings()
    return options


class SessionRequest(FrozenModel):
    """One ``kneeaan session`` call, validated.

    Attributes
    ----------
    subject_id : str
    mode : str or None
        None: the profile's mode.
    condition : str
    duration_s : float or None
        Session length, s; None: the exercise's (repetitions, the profile's, else 24 s).
    exercise : ExercisePrescription
        Range of motion, period, shape, holds, repetitions given for this session; they
        override the subject's default exercise field by field.
    preset : str or None
        None: the profile's preset.
    backend, emg : str
    paced : bool
        Real time (True) or unpaced ``--fast`` (False; simulator only).
    virtual_subject : str or None
        Name or TOML file; None: the profile's.
    faults : tuple of SimFault
    p_a, p_s, r_th : float or None
    adaptation : bool or None
    seed : int
    devices : DeviceSelection
        HEBI actuator / LSL stream overriding the device profile.
    on_emg_fault : {"passive", "stop"} or None
        Answer to an EMG fault (``SafetySettings.on_emg_fault``); None: ``passive``.
    lsl_outlet : bool or None
        Publish the controller's state and events on LSL; None: the device profile's
        ``lsl_outlet``.
    """

    subject_id: str
    mode: str | None = None
    condition: str = "R"
    duration_s: float | None = None
    exercise: ExercisePrescription = ExercisePrescription()
    preset: str | None = None
    backend: str = "sim"
    emg: str = "sim"
    paced: bool = True
    virtual_subject: str | None = None
    faults: tuple[SimFault, ...] = ()
    p_a: float | None = Field(None, ge=0, le=1)
    p_s: float | None = Field(None, ge=0, le=1)
    r_th: float | None = Field(None, ge=0, le=1)
    adaptation: bool | None = None
    seed: int = 0
    devices: DeviceSelection = DeviceSelection()
    on_emg_fault: Literal["passive", "stop"] | None = None
    lsl_outlet: bool | None = None

    def model_post_init(self, __context) -> None:
        if self.mode is not None:
            check_option("mode", self.mode, MODES)
        check_option("condition", self.condition, CONDITIONS)
        if self.preset is not None:
            check_option("preset", self.preset, ("safe", "paper"))
        check_option("backend", self.backend, ("sim", "hebi"))
        check_option("emg", self.emg, ("sim", "lsl"))
        if self.duration_s is not None and not 0 < self.duration_s <= MAX_SESSION_S:
            raise ConfigError(f"--duration must be a number of seconds in (0, "
                              f"{MAX_SESSION_S:g}], got {self.duration_s!r}")
        if self.seed < 0:
            raise ConfigError(f"--seed must be an integer >= 0, got {self.seed}")
        if self.duration_s is not None and self.exercise.repetitions is not None:
            raise ConfigError("give the session's length as --repetitions or --duration, "
                              "not both")
        if not self.paced and self.emg != "sim":
            raise ConfigError("--fast (unpaced) needs the simulated EMG 'sim': a live LSL "
                              f"stream runs in real time, got --emg {self.emg!r}")
        if not self.paced and self.backend != "sim":
            raise ConfigError("--fast (unpaced) runs only on the simulator backend 'sim', "
                              f"got backend {self.backend!r}")
        self.devices.check(self.backend, self.emg)


def _overrides(request: SessionRequest) -> dict[str, Any]:
    overrides: dict[str, Any] = {}
    for name in ("p_a", "p_s", "r_th", "adaptation"):
        value = getattr(request, name)
        if value is not None:
            overrides[name] = value
    law_faults = [str(f) for f in request.faults if f.kind in LAW_FAULTS]
    if law_faults:
        overrides["faults"] = law_faults
    if request.on_emg_fault is not None:
        overrides["safety"] = {"on_emg_fault": request.on_emg_fault}
    return overrides


def run_subject_session(
    home: Path,
    request: SessionRequest,
    *,
    loop: LoopSettings | None = None,
    on_update: Callable[[LiveSnapshot], None] | None = None,
    handle_signals: bool = True,
    session_runner: Callable | None = None,
) -> SessionResult:
    """Run one session for a subject from their profile (``kneeaan session``).

    Mode, preset, p_a, p_s, R_th and adaptation come from the subject's profile unless
    ``request`` overrides them; the mode's calibrations must be present.
    ``session_runner`` (same signature as :func:`run_session`, default that function) runs
    the session, e.g. :func:`kneeaan.workflows.inprocess.run_session_in_process` for studies.

    Raises
    ------
    ProfileError
        The subject has no profile.
    NotCalibratedError
        The mode needs a calibration the profile lacks.
    ConfigError
        Bad option (no virtual subject on the simulator, ...).
    """
    from kneeaan.control.law import law_config_from_profiles
    from kneeaan.control.presets import describe_differences
    from kneeaan.exercise import check_exercise, limits_from_law_config
    from kneeaan.storage import ProfileStore
    from kneeaan.storage.locks import device_identity
    from kneeaan.workflows.virtual_subject import virtual_subject_for

    store = ProfileStore(home)
    profile = store.load_subject(request.subject_id)
    device = store.load_device(missing_ok=True)
    mode = request.mode or profile.controller.mode
    preset = request.preset or profile.controller.preset
    profile.require_calibrations(mode, device)
    given = request.exercise
    if request.duration_s is not None:
        given = given.model_copy(update={"duration_s": request.duration_s})
    exercise = subject_exercise(store, profile, given)
    if not 0 < exercise.duration_s <= MAX_SESSION_S:  # e.g. many --repetitions
        raise ConfigError(f"the session would last {exercise.duration_s:g} s; at most "
                          f"{MAX_SESSION_S:g} s (fewer --repetitions or a shorter --duration)")
    from kneeaan.hardware.sim.faults import check_faults_within

    check_faults_within(request.faults, exercise.duration_s)
    overrides = {**_overrides(request),
                 "reference": exercise.reference.model_dump(mode="json")}
    law_config = law_config_from_profiles(profile, device, mode=mode, preset=preset,
                                          overrides=overrides)
    check_exercise(exercise, limits_from_law_config(
        law_config, profile.rom.rom_rad if profile.rom is not None else None))

    sim_attrs: dict[str, Any] | None = None
    virtual: dict[str, Any] | None = None
    profile, subject = virtual_subject_for(store, profile, request.virtual_subject,
                                           request.backend)
    virtual_name = profile.virtual_subject
    if subject is not None:
        virtual = subject.model_dump(mode="json")
        sim_attrs = {"virtual_subject": virtual, "name": subject.name}
    elif request.faults:
        raise ConfigError("--sim-fault needs the simulator backend 'sim', "
                          f"got backend {request.backend!r}")
    options = backend_options(request.backend, request.emg, device, law_config,
                              request.devices)
    backend = BackendSpec(
        kind=request.backend, emg=request.emg, condition=request.condition, seed=request.seed,
        virtual_subject=virtual, options=options,
        faults=tuple(f for f in request.faults if f.kind in BACKEND_FAULTS))

    rate_hz = getattr(law_config, "rate_hz", 500.0)
    loop = (loop or LoopSettings()).model_copy(update={"paced": request.paced,
                                                         "rate_hz": rate_hz})
    plan = SessionPlan.single(request.condition, exercise.duration_s,
                              reference=exercise.reference)
    differences = describe_differences(law_config)
    attrs = {
        "subject_id": request.subject_id,
        "mode": mode,
        "condition": request.condition,
        "backend": request.backend,
        "emg": request.emg,
        "preset": preset,
        "preset_differences": differences,
        "config": law_config.model_dump(mode="json"),
        "profile": profile.model_dump(mode="json"),
        "ground_truth": bool(profile.ground_truth),
        "virtual_subject": virtual_name or "",
        "seed": request.seed,
        "exercise": exercise.attrs(),
        "exercise_shape": exercise.shape,
        "sim_faults": [str(f) for f in request.faults],
        "backend_options": options,
        LIMITS_REQUESTED: requested_limits(profile, device),
        "device_id": device.device_id,
        "device": device_identity(request.backend, options, home),
    }
    log_path = store.new_session_path(request.subject_id, f"{mode}-{request.condition}")
    runner = session_runner or run_session
    extra: dict[str, Any] = {}
    publish = request.lsl_outlet if request.lsl_outlet is not None else device.lsl_outlet
    if publish:
        if session_runner is not None:
            raise ConfigError("--lsl-outlet needs a session in its own controller process "
                              "(kneeaan session), not an in-process run")
        from kneeaan.hardware.lsl.state_outlet import stream_names

        extra["lsl_outlet"] = {"subject_id": request.subject_id, "rate_hz": rate_hz,
                               "source_id": f"kneeaan-{log_path.stem}",
                               "meta": {"log": log_path.name, "mode": mode,
                                        "preset": preset, "condition": request.condition}}
        attrs["lsl_outlet"] = list(stream_names(request.subject_id))
    return runner(plan, law_config=law_config, log_path=log_path, attrs=attrs,
                  backend=backend, loop=loop, sim_attrs=sim_attrs, on_update=on_update,
                  handle_signals=handle_signals, **extra)


def requested_limits(subject_profile, device_profile) -> dict:
    """What the profiles ask for (``run_session``'s ``attrs[LIMITS_REQUESTED]``)."""
    out: dict[str, Any] = {}
    if device_profile is not None:
        out["device profile"] = {"torque_limit_nm": device_profile.torque_limit_nm,
                                 "theta_bounds": list(device_profile.theta_bounds)}
    if subject_profile is not None:
        out["subject profile"] = {
            "controller.torque_limit_nm": subject_profile.controller.torque_limit_nm}
    return out


def subject_exercise(store, profile, given: ExercisePrescription | None = None):
    """The exercise of a session: ``given`` (the session's or protocol step's prescription)
    over the subject's default (a relative CSV path in the profile is taken from the
    subject's folder), resolved (:func:`kneeaan.exercise.resolve_exercise`) within the
    measured range of motion."""
    from kneeaan.exercise import resolve_exercise

    base = profile.exercise
    if base.shape is not None and base.shape.lower().endswith(".csv") \
            and not Path(base.shape).is_absolute():
        folder = store.subject_profile_path(profile.subject_id).parent
        base = base.model_copy(update={"shape": str(folder / base.shape)})
    measured = profile.rom.rom_rad if profile.rom is not None else None
    prescription = base if given is None else given.over(base)
    return resolve_exercise(prescription, measured_rom_rad=measured)


def dominant_mode(record) -> str:
    """Name of the mode a tick record is in: ``safe-stop``, ``passive``, ``assist``, ``safety``."""
    flags = int(record["flags"])
    if flags & Flag.SAFE_STOP:
        return "safe-stop"
    if flags & Flag.SOFT_START:
        return "soft-start"
    mu_a, mu_s = float(record["mu_a"]), float(record["mu_s"])
    passive = 1.0 - mu_a - mu_s
    return ("passive", "assist", "safety")[int(np.argmax([passive, mu_a, mu_s]))]
