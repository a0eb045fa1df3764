"""The dedicated real-time controller process and its shared-memory channel (DESIGN §4).

The supervisor (``kneeaan.workflows.session``) starts the controller with
:class:`ControllerProcess`; the child (:func:`controller_main`, ``multiprocessing`` spawn)
receives only plain configuration (:class:`ControllerSpec`: the law's configuration as
JSON, the backend options, the plan and the loop settings), builds the backend and the law
itself, signals ready, waits for "go", then runs :class:`RealtimeLoop` on absolute
deadlines. Everything the two sides exchange lives in one :class:`Channel` of shared
memory: a ring of per-tick records (``RECORD_DTYPE``), a ring of events, a ring of commands
(stop, e-stop, p_a/p_s/r_th) and a status block with the heartbeats of both sides. No pipe,
lock or thread is involved, so a side that dies cannot block the other.

Heartbeats: the supervisor stamps ``supervisor_beat_ns`` every drain; the controller checks
it every tick and safe-stops when it is older than ``heartbeat_timeout_s``. The controller
stamps ``controller_beat_ns`` every tick; the supervisor reports a fault when it goes stale.
"""

from __future__ import annotations

import gc
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from enum import IntEnum
from typing import Any

import numpy as np
from pydantic import Field

from kneeaan import errors
from kneeaan.config import CONDITIONS, FrozenModel
from kneeaan.control.flags import Flag
from kneeaan.control.pacing import Pacer, configure_realtime
from kneeaan.control.plan import SessionPlan, segment_message
from kneeaan.control.record import RECORD_DTYPE
from kneeaan.control.ring import SharedRecord, SharedRing, clear_stale_blocks, pid_exists
from kneeaan.errors import ConfigError, KneeaanError
from kneeaan.limits import Ceiling, EffectiveLimits, ceiling_for, effective_limits

# --------------------------------------------------------------------------------------------
# configuration sent to the child


class LoopSettings(FrozenModel):
    """How the controller process runs its loop.

    Attributes
    ----------
    rate_hz : float
        Control rate, Hz.
    paced : bool
        True: real time on absolute deadlines; False: unpaced (``--fast``, simulator only).
    spin_margin_s : float
        Busy-wait this long before each deadline instead of sleeping, s.
    prepare_margin_s : float
        Paced, the next tick's preparation (``ControlLaw.prepare_next``: reference, FLA,
        the MPC step's linearisation and factors) runs this long before the spin, then the
        loop spins to the deadline, s. 0, or when the two margins reach the period: right
        after the command.
    realtime_priority : int
        SCHED_FIFO priority asked for in paced mode (0 = do not ask).
    cpu : int or None
        CPU to pin the controller to in paced mode (-1 = last allowed CPU, None = no pinning).
    heartbeat_timeout_s : float
        Either side's heartbeat older than this is "gone", s.
    supervisor_stall_s : float
        How long the supervisor's drain loop may be held up (log I/O on a loaded machine)
        while a thread of the supervisor goes on stamping its heartbeat, s (0: only the
        drain loop beats). A supervisor stuck for longer, or stopped, is lost.
    late_tolerance_s : float
        A tick starting later than this after its deadline is flagged LATE, s.
    overrun_fraction : float
        A tick whose compute time exceeds this fraction of the period is flagged OVERRUN.
    burst_window_ticks, burst_count : int
        ``burst_count`` LATE/OVERRUN ticks within the last ``burst_window_ticks`` are a
        burst → safe stop; fewer are ridden out.
    stop_timeout_s : float
        A safe stop that has not completed after this long is cut short (actuator relaxed).
    ready_timeout_s : float
        How long the supervisor waits for the controller to build and signal ready, s.
    ring_seconds : float
        Capacity of the record ring, in seconds of ticks.
    """

    rate_hz: float = Field(500.0, gt=0, le=5000)
    paced: bool = True
    spin_margin_s: float = Field(2e-4, ge=0, le=0.01)
    prepare_margin_s: float = Field(2e-4, ge=0, le=0.01)
    realtime_priority: int = Field(80, ge=0, le=99)
    cpu: int | None = -1
    heartbeat_timeout_s: float = Field(0.5, gt=0)
    supervisor_stall_s: float = Field(2.0, ge=0, le=10)
    late_tolerance_s: float = Field(1e-3, gt=0)
    overrun_fraction: float = Field(0.9, gt=0)
    burst_window_ticks: int = Field(25, ge=1)
    burst_count: int = Field(5, ge=1)
    stop_timeout_s: float = Field(5.0, gt=0)
    ready_timeout_s: float = Field(300.0, gt=0)
    ring_seconds: float = Field(4.0, gt=0)


class SimFault(FrozenModel):
    """A fault injected at a time of the session (``--sim-fault KIND@SECONDS[+DURATION]``).

    ``duration_s`` None: from ``at_s`` to the end of the session.
    """

    kind: str
    at_s: float = Field(ge=0)
    duration_s: float | None = Field(None, gt=0)

    def __str__(self) -> str:
        tail = "" if self.duration_s is None else f"+{self.duration_s:g}"
        return f"{self.kind}@{self.at_s:g}{tail}"


#: Faults the simulator backend injects; the others are controller-side (the law's config).
BACKEND_FAULTS = ("emg-dropout", "emg-saturation", "encoder-nan", "joint-limit")
LAW_FAULTS = ("solver-failure", "overrun")
FAULT_KINDS = BACKEND_FAULTS + LAW_FAULTS

#: Environment variable that caps OpenBLAS's threads in the spawned controller process.
_BLAS_THREADS_ENV = "OPENBLAS_NUM_THREADS"


def parse_sim_fault(text: str) -> SimFault:
    """Parse ``KIND@SECONDS[+DURATION]`` (e.g. ``encoder-nan@3.5``) of any ``FAULT_KINDS``.

    Raises
    ------
    ConfigError
        See :func:`kneeaan.hardware.sim.parse_fault_spec`, which does the parsing.
    """
    from kneeaan.hardware.sim.faults import parse_fault_spec

    fault = parse_fault_spec(text, FAULT_KINDS)
    return SimFault(kind=fault.kind, at_s=fault.at_s,
                    duration_s=None if math.isinf(fault.duration_s) else fault.duration_s)


class BackendSpec(FrozenModel):
    """Which backend the controller builds, as plain data.

    Attributes
    ----------
    kind : str
        ``"sim"`` or ``"hebi"``.
    emg : str
        ``"sim"`` or ``"lsl"``.
    condition : str
        Initial condition of the simulated person.
    seed : int
        Simulator seed.
    virtual_subject : dict or None
        ``VirtualSubject`` as JSON data (simulator; None = exoskeleton alone).
    simulator : dict
        ``SimulatorSettings`` overrides as JSON data.
    options : dict
        Backend-specific options passed on to the backend factory (hardware).
    faults : tuple of SimFault
        Backend-side faults to schedule (simulator).
    """

    kind: str = "sim"
    emg: str = "sim"
    condition: str = "R"
    seed: int = 0
    virtual_subject: dict[str, Any] | None = None
    simulator: dict[str, Any] = Field(default_factory=dict)
    options: dict[str, Any] = Field(default_factory=dict)
    faults: tuple[SimFault, ...] = ()

    def model_post_init(self, __context) -> None:
        errors.check_option("backend", self.kind, ("sim", "hebi"))
        errors.check_option("emg", self.emg, ("sim", "lsl"))
        errors.check_option("condition", self.condition, CONDITIONS)
        for fault in self.faults:
            errors.check_option("backend fault kind", fault.kind, BACKEND_FAULTS)


class ControllerSpec(FrozenModel):
    """Everything the controller process needs, as plain JSON-serialisable data.

    Attributes
    ----------
    law : dict
        ``LawConfig`` as JSON data (``LawConfig.model_dump(mode="json")``).
    backend : BackendSpec
    plan : SessionPlan
    loop : LoopSettings
    """

    law: dict[str, Any]
    backend: BackendSpec = BackendSpec()
    plan: SessionPlan
    loop: LoopSettings = LoopSettings()


# --------------------------------------------------------------------------------------------
# the shared channel

EVENT_DTYPE = np.dtype([("t", "f8"), ("kind", "S32"), ("message", "S472")])
COMMAND_DTYPE = np.dtype([("code", "u4"), ("value", "f8")])
STATUS_DTYPE = np.dtype([
    ("supervisor_beat_ns", "i8"),
    ("controller_beat_ns", "i8"),
    ("state", "i4"),
    ("go", "i4"),
    ("pid", "i8"),
    ("supervisor_pid", "i8"),
    ("ticks", "u8"),
    ("late_ticks", "u8"),
    ("overrun_ticks", "u8"),
    ("skipped_deadlines", "u8"),
    ("max_lateness_ns", "i8"),
    ("events_dropped", "u8"),
    ("compile_estimate_s", "f8"),  # > 0 while the controller compiles its MPC (a first build)
    ("error_type", "S64"),
    ("error", "S1024"),
    ("end_reason", "S480"),
])


class Command(IntEnum):
    """Commands the supervisor sends to the controller."""

    STOP = 1  # safe stop (end the session early)
    ESTOP = 2  # emergency safe stop (e-stop button, Ctrl-C, SIGTERM)
    SET_P_A = 3
    SET_P_S = 4
    SET_R_TH = 5


_PARAMETER_OF = {Command.SET_P_A: "p_a", Command.SET_P_S: "p_s", Command.SET_R_TH: "r_th"}


class State(IntEnum):
    """Lifecycle of the controller process, as published in the status block."""

    STARTING = 0
    READY = 1
    RUNNING = 2
    DONE = 3
    FAILED = 4


def _text(value: str, size: int) -> bytes:
    data = value.encode("utf-8")
    if len(data) > size:
        data = data[: size - 3] + b"..."
    return data


class Channel:
    """The shared memory one session's two processes communicate through.

    Create it on the supervisor side (:meth:`create`), pass :attr:`names` to the child,
    which attaches with :meth:`attach`. The creator unlinks it at the end.
    """

    def __init__(self, records: SharedRing, events: SharedRing, commands: SharedRing,
                 status: SharedRecord, owner: bool):
        self.records = records
        self.events = events
        self.commands = commands
        self._status_block = status
        self.status = status.view  # a 1-element structured view into the shared block
        self.owner = owner
        #: Names of dead sessions' blocks removed when this channel was created.
        self.stale_removed: list[str] = []

    @classmethod
    def create(cls, record_capacity: int, event_capacity: int = 512,
               command_capacity: int = 64) -> Channel:
        """Allocate a new channel (supervisor side). The blocks of dead sessions (killed
        as a whole, so that nobody unlinked them) are removed first."""
        removed = clear_stale_blocks()
        status = SharedRecord(STATUS_DTYPE)
        channel = cls(SharedRing(RECORD_DTYPE, record_capacity), SharedRing(EVENT_DTYPE,
                      event_capacity), SharedRing(COMMAND_DTYPE, command_capacity), status,
                      True)
        channel.stale_removed = removed
        return channel

    @classmethod
    def attach(cls, names: dict[str, str]) -> Channel:
        """Attach to a channel by the names of its blocks (controller side)."""
        return cls(SharedRing(RECORD_DTYPE, name=names["records"]),
                   SharedRing(EVENT_DTYPE, name=names["events"]),
                   SharedRing(COMMAND_DTYPE, name=names["commands"]),
                   SharedRecord(STATUS_DTYPE, name=names["status"]), False)

    @property
    def names(self) -> dict[str, str]:
        """Names of the shared blocks (plain data for the child)."""
        return {"records": self.records.name, "events": self.events.name,
                "commands": self.commands.name, "status": self._status_block.name}

    def word(self, field: str) -> memoryview:
        """The 8-byte integer status ``field`` as a one-element view (item 0 is the field as
        a Python int; see ``SharedRecord.word``): the per-tick heartbeats and counters."""
        return self._status_block.word(field)

    def get(self, field: str):
        """Read one status field."""
        value = self.status[field][0]
        return value.decode("utf-8", "replace") if isinstance(value, bytes) else value

    def set(self, field: str, value) -> None:
        """Write one status field (text is UTF-8 encoded and truncated to fit)."""
        if isinstance(value, str):
            value = _text(value, STATUS_DTYPE[field].itemsize)
        self.status[field] = value

    def push_event(self, t_s: float, kind: str, message: str) -> bool:
        """Publish one event (controller side); False if the event ring was full."""
        event = np.zeros((), EVENT_DTYPE)
        event["t"] = t_s
        event["kind"] = _text(kind, 32)
        event["message"] = _text(message, EVENT_DTYPE["message"].itemsize)
        if self.events.push(event):
            return True
        self.status["events_dropped"] += 1
        return False

    def drain_events(self) -> list[tuple[float, str, str]]:
        """Take the published events out as (t_s, kind, message) (supervisor side)."""
        return [(float(e["t"]), e["kind"].decode("utf-8", "replace"),
                 e["message"].decode("utf-8", "replace")) for e in self.events.drain()]

    def close(self) -> None:
        """Release this side's mappings and, on the creating side, destroy the blocks."""
        self.status = None
        for ring in (self.records, self.events, self.commands, self._status_block):
            ring.close()
            if self.owner:
                ring.unlink()


# --------------------------------------------------------------------------------------------
# building the law and the backend inside the child


def backend_ceiling(spec: BackendSpec) -> Ceiling:
    """The built-in ceiling of the actuator ``spec`` drives (``kneeaan.limits``)."""
    hebi = spec.options.get("hebi") or {}
    return ceiling_for(spec.kind, hebi.get("model") if isinstance(hebi, dict) else None)


def law_limits(law_config: dict[str, Any], backend: BackendSpec,
               requested: dict | None = None) -> EffectiveLimits:
    """Check a law configuration's limits against the backend's ceiling.

    Parameters
    ----------
    law_config : dict
        ``LawConfig`` as JSON data.
    backend : BackendSpec
    requested : dict, optional
        What the profiles asked for, recorded beside the configuration's own values.

    Returns
    -------
    EffectiveLimits
        The limits the session runs with (for the log's ``limits`` attribute).

    Raises
    ------
    ConfigError
        A torque, speed or joint bound of the configuration asks for more than the ceiling
        (the message names the configuration field and the ceiling).
    """
    from kneeaan.control.law import LawConfig

    cfg = LawConfig.model_validate(law_config)
    ceiling = backend_ceiling(backend)
    lo, hi = cfg.mpc.tau_bounds
    v_lo, v_hi = cfg.mpc.theta_dot_bounds
    taus = {"safety.tau_limit_nm": cfg.safety.tau_limit_nm,
            "mpc.tau_bounds": max(abs(lo), abs(hi))}
    speeds = {"safety.theta_dot_limit_rad_s": cfg.safety.theta_dot_limit_rad_s,
              "mpc.theta_dot_bounds": max(abs(v_lo), abs(v_hi))}
    thetas = {"safety.theta_limits_rad": cfg.safety.theta_limits_rad,
              "mpc.theta_bounds": cfg.mpc.theta_bounds}
    given = {"controller configuration": {**taus, **speeds,
                                          **{k: list(v) for k, v in thetas.items()}}}
    return effective_limits(ceiling, tau_limits_nm=taus, theta_bounds=thetas,
                            theta_dot_limits=speeds, requested={**(requested or {}), **given})


def build_law(law_config: dict[str, Any], *, paced: bool = True,
              ceiling: Ceiling | None = None, on_compile=None):
    """Build the control law from its JSON configuration (``ControlLaw.from_config``).

    Unpaced (``paced=False``) there is no real time to overrun: the MPC's wall-clock solve
    budget is not enforced, so that results do not depend on how loaded the machine is
    (injected ``overrun`` faults still act).

    With ``ceiling`` (the actuator's, ``kneeaan.limits``) the safety supervisor's torque
    clamp is the smaller of the configured limit and the ceiling, whatever the
    configuration says: the independent clamp holds even when a file is wrong.

    ``on_compile(estimate_s)`` is called before the MPC is compiled (a first build).
    """
    from kneeaan.control.law import ControlLaw, LawConfig

    cfg = LawConfig.model_validate(law_config)
    update: dict[str, Any] = {}
    if not paced:
        update["solve_budget_s"] = float("inf")
    if ceiling is not None and cfg.safety.tau_limit_nm > ceiling.torque_nm:
        update["tau_limit_nm"] = ceiling.torque_nm
    if update:
        cfg = cfg.model_copy(update={"safety": cfg.safety.model_copy(update=update)})
    return ControlLaw.from_config(cfg, on_compile=on_compile)


def build_backend(spec: BackendSpec):
    """Build (not open) the backend described by ``spec``, with its faults scheduled."""
    from kneeaan.hardware.factory import make_backend

    backend = make_backend(spec)
    if spec.faults:
        schedule = getattr(backend, "schedule_fault", None)
        if schedule is None:
            raise ConfigError(f"backend {spec.kind!r}/{spec.emg!r} cannot inject faults; "
                              "--sim-fault needs the simulator ('sim'/'sim')")
        for fault in spec.faults:
            schedule(fault.kind, fault.at_s, fault.duration_s)
    return backend


# --------------------------------------------------------------------------------------------
# the loop


class RealtimeLoop:
    """Run a :class:`SessionPlan` tick by tick (controller side).

    Parameters
    ----------
    spec : ControllerSpec
    law
        The control law (``ControlLaw``): ``start``, ``tick``, ``set_reference``,
        ``set_parameter``, ``request_stop``, ``stopped``, ``pop_events``.
    backend
        An opened ``Backend``.
    channel : Channel
        Where records, events and heartbeats go.
    """

    def __init__(self, spec: ControllerSpec, law, backend, channel: Channel):
        self.spec = spec
        self.settings = spec.loop
        self.law = law
        self.backend = backend
        self.channel = channel
        self.period_s = 1.0 / self.settings.rate_hz
        self.pacer = Pacer(self.period_s, paced=self.settings.paced,
                           spin_margin_s=self.settings.spin_margin_s,
                           prepare_margin_s=self.settings.prepare_margin_s)
        self.stop_reason: str | None = None
        self.end_reason = ""
        self._terminate = False  # set from a signal handler
        self.heartbeat_lost_tick: int | None = None

    # --- helpers called rarely --------------------------------------------------------------
    def _event(self, t_s: float, kind: str, message: str) -> None:
        self.channel.push_event(t_s, kind, message)

    def _forward_law_events(self) -> None:
        for t_s, kind, message in self.law.pop_events():
            self._event(t_s, kind, message)

    def _request_stop(self, t_s: float, reason: str, *, emergency: bool = False) -> None:
        if self.stop_reason is not None:
            return
        self.stop_reason = reason
        self.law.request_stop(reason, emergency=emergency)  # the law logs the event

    def _handle_commands(self, t_s: float) -> None:
        for cmd in self.channel.commands.drain():
            code = int(cmd["code"])
            value = float(cmd["value"])
            if code == Command.STOP:
                self._request_stop(t_s, "stop requested by the supervisor")
            elif code == Command.ESTOP:
                self._request_stop(t_s, "e-stop", emergency=True)
            elif code in _PARAMETER_OF:
                name = _PARAMETER_OF[Command(code)]
                try:
                    self.law.set_parameter(name, value)  # the law logs the event
                except (KneeaanError, ValueError) as exc:
                    self._event(t_s, "command-rejected", f"{name}={value:g}: {exc}")
            else:
                self._event(t_s, "command-rejected", f"unknown command code {code}")

    def _wait_for_ring_space(self) -> None:
        """Unpaced mode only: wait for the supervisor to drain, however slow a loaded
        machine makes it, for as long as its process exists (nothing is dropped)."""
        channel = self.channel
        while channel.records.free() == 0:
            if not self.supervisor_alive():
                return  # the supervisor is gone: drop (the loop's check stops it)
            time.sleep(1e-4)

    def supervisor_alive(self) -> bool:
        """Whether the supervisor process still exists (its pid in the status block; 0 =
        the supervisor is this process, which cannot be lost)."""
        return _pid_alive(int(self.channel.status["supervisor_pid"][0]))

    def _start_segment(self, index: int, t_s: float) -> None:
        segment = self.spec.plan.segments[index]
        self.law.set_reference(segment.reference, t_s)
        set_condition = getattr(self.backend, "set_condition", None)
        if set_condition is not None:
            set_condition(segment.condition)
        self._event(t_s, "trial-start", segment_message(segment))

    # --- the loop ---------------------------------------------------------------------------
    def run(self) -> int:
        """Run the plan to its end (or a safe stop); return the number of ticks run."""
        settings = self.settings
        channel = self.channel
        status = channel.status
        records = channel.records
        commands = channel.commands
        law = self.law
        backend = self.backend
        actuator = backend.actuator
        emg_source = backend.emg
        period_s = self.period_s
        paced = settings.paced
        heartbeat_timeout_ns = round(settings.heartbeat_timeout_s * 1e9)
        late_ns = round(settings.late_tolerance_s * 1e9)
        # Unpaced there is no real time to be late for: compute time is recorded, never a fault.
        overrun_s = settings.overrun_fraction * period_s if paced else float("inf")
        window = [0] * settings.burst_window_ticks
        window_sum = 0
        burst_count = settings.burst_count
        boundaries = self.spec.plan.boundary_ticks(settings.rate_hz)
        segments = self.spec.plan.segments
        stop_timeout_ticks = max(1, round(settings.stop_timeout_s * settings.rate_hz))
        late_flag = int(Flag.LATE)
        overrun_flag = int(Flag.OVERRUN)
        heartbeat_flag = int(Flag.HEARTBEAT_LOST)
        nan = float("nan")

        record = np.zeros((), RECORD_DTYPE)
        # the per-tick status fields as plain-int views (a numpy field access costs more)
        supervisor_beat = channel.word("supervisor_beat_ns")
        controller_beat = channel.word("controller_beat_ns")
        ticks_word = channel.word("ticks")
        late_word = channel.word("late_ticks")
        overrun_word = channel.word("overrun_ticks")
        feedback = actuator.read()
        t_s = feedback.t_s
        law.start(feedback)
        if paced:
            for note in configure_realtime(settings.realtime_priority, settings.cpu):
                self._event(t_s, "realtime", note)
        else:
            self._event(t_s, "realtime", "unpaced (fast) mode: no deadlines; MPC solve-time "
                        "budget not enforced")
        self._forward_law_events()

        segment_index = 0
        next_boundary = boundaries[1]
        stop_tick = -1
        heartbeat_lost = False
        late_ticks = overrun_ticks = 0
        max_lateness_ns = 0
        tick = 0
        self._start_segment(0, t_s)

        gc.collect()
        gc.disable()
        # a fresh heartbeat with the state change: the warm-up above (the first converged
        # MPC solve) may take long on a loaded machine and is not a lost controller
        status["controller_beat_ns"] = time.monotonic_ns()
        channel.set("state", int(State.RUNNING))
        # paced: the next tick's preparation runs shortly before its deadline (warm in the
        # caches when the tick starts), else right after the command
        ahead = (paced and settings.prepare_margin_s > 0
                 and settings.spin_margin_s + settings.prepare_margin_s < self.period_s)
        prepare_next = law.prepare_next if ahead else None
        self.pacer.start()
        try:
            while True:
                lateness_ns = self.pacer.wait(prepare_next)
                start_ns = time.monotonic_ns()
                if len(commands):
                    self._handle_commands(t_s)
                    self._forward_law_events()  # stamped at the previous tick: before this one's
                # paced: a stale supervisor heartbeat is a fault. Unpaced (--fast, simulator
                # only) a loaded machine may starve the supervisor for any time: only its
                # process going away ends the session (checked every 256 ticks)
                if paced:
                    lost = start_ns - supervisor_beat[0] > heartbeat_timeout_ns
                else:
                    lost = not (tick & 255 or self.supervisor_alive())
                if lost and not heartbeat_lost:
                    heartbeat_lost = True
                    self.heartbeat_lost_tick = tick
                    self._request_stop(t_s, "supervisor heartbeat lost" if paced else
                                       "supervisor process gone", emergency=True)
                if self._terminate:
                    self._terminate = False
                    self._request_stop(t_s, "SIGTERM received by the controller",
                                       emergency=True)

                feedback = actuator.read()
                t_s = feedback.t_s
                if tick == next_boundary and stop_tick < 0:
                    self._event(t_s, "trial-end", segment_message(segments[segment_index]))
                    segment_index += 1
                    if segment_index < len(segments):
                        next_boundary = boundaries[segment_index + 1]
                        self._start_segment(segment_index, t_s)
                    else:
                        self._request_stop(t_s, "end of plan")
                if self.stop_reason is not None and stop_tick < 0:
                    stop_tick = tick
                tau_e = law.control(feedback, record)
                if stop_tick < 0 and law.stopping:
                    # the law's own safe stop (a fault): no later boundary may relabel it
                    stop_tick = tick
                    self.stop_reason = "safe stop by the safety supervisor"
                actuator.command_torque(tau_e)
                # compute time: wake-up to torque command. Then the EMG half of the cycle
                # for the next tick (read, checks, envelope, HTE horizon), the record and
                # the simulator's ground truth
                end_ns = time.monotonic_ns()
                law.complete_tick(emg_source.read(), prepare=not ahead)
                backend.show_reference(float(record["theta_ref"]),
                                       float(record["theta_dot_ref"]))
                truth = backend.ground_truth()
                if truth is None:
                    record["sim_tau_h"] = nan
                    record["sim_activation"] = nan
                else:
                    record["sim_tau_h"] = truth["tau_h"]
                    record["sim_activation"] = truth["activation"]

                compute_s = (end_ns - start_ns) * 1e-9
                flags = int(record["flags"])
                bad = 0
                if lateness_ns > late_ns:
                    flags |= late_flag
                    late_ticks += 1
                    bad = 1
                if compute_s > overrun_s:
                    flags |= overrun_flag
                    overrun_ticks += 1
                    bad = 1
                if heartbeat_lost:
                    flags |= heartbeat_flag
                if lateness_ns > max_lateness_ns:
                    max_lateness_ns = lateness_ns
                record["flags"] = flags
                record["tick"] = tick
                record["compute_time"] = compute_s
                record["lateness"] = lateness_ns * 1e-9
                if not paced and records.free() == 0:
                    self._wait_for_ring_space()
                records.push(record)
                self._forward_law_events()
                controller_beat[0] = end_ns
                ticks_word[0] = tick + 1
                late_word[0] = late_ticks
                overrun_word[0] = overrun_ticks

                slot = tick % len(window)
                window_sum += bad - window[slot]
                window[slot] = bad
                if window_sum >= burst_count and self.stop_reason is None:
                    self._request_stop(
                        t_s, f"overrun burst: {window_sum} late/overrun ticks in the last "
                        f"{len(window)}", emergency=True)
                    self._event(t_s, "fault", f"overrun burst at tick {tick}")

                backend.advance(period_s)
                tick += 1
                if law.stopped:
                    self.end_reason = self.stop_reason or "safe stop by the safety supervisor"
                    break
                if stop_tick >= 0 and tick - stop_tick > stop_timeout_ticks:
                    actuator.relax()
                    self.end_reason = (f"{self.stop_reason}; safe stop not complete after "
                                       f"{settings.stop_timeout_s:g} s: actuator relaxed")
                    self._event(t_s, "fault", self.end_reason)
                    break
        finally:
            gc.enable()
            status["late_ticks"] = late_ticks
            status["overrun_ticks"] = overrun_ticks
            status["skipped_deadlines"] = self.pacer.skipped
            status["max_lateness_ns"] = max_lateness_ns
        if segment_index < len(segments):
            self._event(t_s, "trial-end", segment_message(segments[segment_index]) +
                        " interrupted=1")
        self._event(t_s, "session-end", self.end_reason)
        return tick


# --------------------------------------------------------------------------------------------
# the child process


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (0: not checked, True)."""
    return pid <= 0 or pid_exists(pid)


def controller_main(spec_json: str, names: dict[str, str]) -> None:
    """Entry point of the controller process (spawned; arguments are plain data)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the supervisor's to handle
    channel = Channel.attach(names)
    channel.set("pid", os.getpid())
    loop: RealtimeLoop | None = None

    def on_sigterm(signum, frame):  # SIGTERM sent to the controller itself
        if loop is not None:
            loop._terminate = True
        else:
            raise SystemExit(143)

    signal.signal(signal.SIGTERM, on_sigterm)
    backend = None
    try:
        spec = ControllerSpec.model_validate_json(spec_json)
        law = build_law(spec.law, paced=spec.loop.paced, ceiling=backend_ceiling(spec.backend),
                        on_compile=lambda s: channel.set("compile_estimate_s", float(s)))
        backend = build_backend(spec.backend)
        backend.open()
        loop = RealtimeLoop(spec, law, backend, channel)
        channel.set("controller_beat_ns", time.monotonic_ns())
        channel.set("state", int(State.READY))
        # before "go" nothing is commanded: a slow supervisor (opening the log on a loaded
        # machine) is waited for; only its process going away aborts
        while not int(channel.get("go")):
            channel.set("controller_beat_ns", time.monotonic_ns())
            if not loop.supervisor_alive():
                raise errors.SafetyFault("supervisor gone before the session started")
            time.sleep(0.005)
        loop.run()
        channel.set("end_reason", loop.end_reason)
        channel.set("state", int(State.DONE))
        if loop.heartbeat_lost_tick is not None:
            # Nobody may be reading the log any more: say on stderr what the controller did.
            print(f"kneeaan controller: supervisor heartbeat lost at tick "
                  f"{loop.heartbeat_lost_tick}; {loop.end_reason}; "
                  f"{int(channel.get('ticks'))} ticks run; safe stop complete={law.stopped}",
                  file=sys.stderr, flush=True)
    except BaseException as exc:  # noqa: BLE001 - reported to the supervisor, then re-raised
        channel.set("error_type", type(exc).__name__)
        channel.set("error", str(exc) or type(exc).__name__)
        channel.set("state", int(State.FAILED))
        if not isinstance(exc, KneeaanError | SystemExit):
            raise
    finally:
        if backend is not None:
            try:
                backend.close()
            except Exception as exc:  # noqa: BLE001 - the device must still be released
                print(f"kneeaan controller: closing the backend failed: {exc}",
                      file=sys.stderr, flush=True)
        channel.close()


# --------------------------------------------------------------------------------------------
# the supervisor's handle


def _error_from_status(error_type: str, message: str) -> KneeaanError:
    cls = getattr(errors, error_type, None)
    if isinstance(cls, type) and issubclass(cls, KneeaanError):
        return cls(message)
    return errors.KneeaanError(f"controller process failed: {error_type}: {message}")


class ControllerProcess:
    """Supervisor-side handle of one controller process.

    Parameters
    ----------
    spec : ControllerSpec
        What the controller runs.
    """

    def __init__(self, spec: ControllerSpec):
        self.spec = spec
        capacity = max(64, round(spec.loop.ring_seconds * spec.loop.rate_hz))
        self.channel = Channel.create(capacity)
        self.channel.set("supervisor_pid", os.getpid())
        self._process: multiprocessing.process.BaseProcess | None = None
        self._timeout_ns = round(spec.loop.heartbeat_timeout_s * 1e9)
        self._progress_ns = 0
        self._beat_stop = threading.Event()
        self._beater: threading.Thread | None = None

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Spawn the controller process (it starts building the backend and the law)."""
        ctx = multiprocessing.get_context("spawn")
        self.beat()
        self._process = ctx.Process(target=controller_main, name="kneeaan-controller",
                                    args=(self.spec.model_dump_json(), self.channel.names),
                                    daemon=False)
        # one OpenBLAS thread in the controller: its idle worker threads spin and compete
        # with the loop for the CPU (docs/performance.md). The spawned interpreter imports
        # numpy afresh and inherits this environment; a value the user set wins.
        previous = os.environ.get(_BLAS_THREADS_ENV)
        os.environ.setdefault(_BLAS_THREADS_ENV, "1")
        # SIGINT blocked while spawning: the child inherits the mask, so a Ctrl-C to the
        # process group can never raise KeyboardInterrupt in it while it imports (before
        # controller_main ignores SIGINT); the supervisor gets its own when unblocked.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            self._process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
            if previous is None:
                del os.environ[_BLAS_THREADS_ENV]

    def wait_ready(self, timeout_s: float | None = None, poll=None) -> None:
        """Wait until the controller is ready; raise its error if it failed to build.

        Parameters
        ----------
        timeout_s : float, optional
            Default: ``spec.loop.ready_timeout_s``.
        poll : callable, optional
            Called about every 10 ms while waiting (e.g. to keep a spinner alive); see
            :attr:`compile_estimate_s` for a first build of the MPC.
        """
        deadline = time.monotonic() + (timeout_s or self.spec.loop.ready_timeout_s)
        while True:
            self.beat()
            state = self.state
            if state == State.READY:
                return
            if state == State.FAILED:
                self.join(5.0)
                raise _error_from_status(self.channel.get("error_type"),
                                         self.channel.get("error"))
            if not self._process.is_alive():
                raise errors.KneeaanError(
                    f"controller process exited with code {self._process.exitcode} "
                    "before it was ready")
            if time.monotonic() > deadline:
                self.kill()
                raise errors.KneeaanError("controller process not ready in time")
            if poll is not None:
                poll()
            time.sleep(0.01)

    @property
    def compile_estimate_s(self) -> float:
        """Estimated compile time of the MPC the controller is building, s (0: none, it
        came from the cache or is not built yet)."""
        return float(self.channel.get("compile_estimate_s"))

    def go(self) -> None:
        """Let the ready controller start its loop, and keep the heartbeat going.

        From here a thread stamps the supervisor's heartbeat every 20 ms for as long as
        :meth:`beat` was called within the last ``loop.supervisor_stall_s``: a drain loop
        held up by the log's I/O on a loaded machine (0.45 s flushes measured at load 20)
        is not a lost supervisor, a drain loop stuck for longer is.
        """
        self.beat()
        self._beat_stop.clear()
        if self.spec.loop.supervisor_stall_s > 0:
            self._beater = threading.Thread(target=self._keep_beating,
                                            name="kneeaan-heartbeat", daemon=True)
            self._beater.start()
        self.channel.set("go", 1)

    def beat(self) -> None:
        """Stamp the supervisor's heartbeat (call at least every ``heartbeat_timeout_s``)."""
        now = time.monotonic_ns()
        self._progress_ns = now
        self.channel.set("supervisor_beat_ns", now)

    def _keep_beating(self) -> None:
        stall_ns = round(self.spec.loop.supervisor_stall_s * 1e9)
        status = self.channel.status
        while not self._beat_stop.wait(0.02):
            now = time.monotonic_ns()
            if now - self._progress_ns <= stall_ns:
                status["supervisor_beat_ns"] = now

    def _stop_beating(self) -> None:
        self._beat_stop.set()
        if self._beater is not None:
            self._beater.join(1.0)
            self._beater = None

    def send(self, command: Command, value: float = 0.0) -> bool:
        """Queue a command for the controller (never blocks; False if the queue is full)."""
        cmd = np.zeros((), COMMAND_DTYPE)
        cmd["code"] = int(command)
        cmd["value"] = value
        return self.channel.commands.push(cmd)

    def join(self, timeout_s: float | None = None) -> int | None:
        """Wait for the process to exit; return its exit code (None if still running)."""
        if self._process is None:
            return None
        self._process.join(timeout_s)
        return self._process.exitcode

    def kill(self) -> None:
        """Kill the controller process (last resort)."""
        if self._process is not None and self._process.is_alive():
            self._process.kill()
            self._process.join(5.0)

    def close(self) -> None:
        """Stop the heartbeat and release the shared memory (after the process exited)."""
        self._stop_beating()
        self.channel.close()

    # --- observation -------------------------------------------------------------------------
    @property
    def pid(self) -> int | None:
        """The controller process id."""
        return None if self._process is None else self._process.pid

    @property
    def state(self) -> State:
        """Lifecycle state published by the controller."""
        return State(int(self.channel.get("state")))

    @property
    def alive(self) -> bool:
        """True while the process runs and, paced and once running, its heartbeat is fresh.

        Unpaced (``--fast``, simulator only) no heartbeat is judged: a loaded machine may
        starve the controller for any time without changing its results.
        """
        if self._process is None or not self._process.is_alive():
            return False
        if self.state != State.RUNNING or not self.spec.loop.paced:
            return True
        beat = int(self.channel.get("controller_beat_ns"))
        return time.monotonic_ns() - beat <= self._timeout_ns

    def drain_records(self) -> np.ndarray:
        """Take the published tick records out (oldest first)."""
        return self.channel.records.drain()

    def drain_events(self) -> list[tuple[float, str, str]]:
        """Take the published events out as (t_s, kind, message)."""
        return self.channel.drain_events()

    def counters(self) -> dict[str, int]:
        """The controller's counters: ticks, late/overrun ticks, skips, drops."""
        ch = self.channel
        return {"ticks": int(ch.get("ticks")), "late_ticks": int(ch.get("late_ticks")),
                "overrun_ticks": int(ch.get("overrun_ticks")),
                "skipped_deadlines": int(ch.get("skipped_deadlines")),
                "max_lateness_s": int(ch.get("max_lateness_ns")) * 1e-9,
                "records_dropped": ch.records.dropped,
                "events_dropped": int(ch.get("events_dropped"))}
