"""Executing a protocol (``kneeaan run``): its steps in order, with a run manifest.

:func:`run_protocol` runs the steps of a :class:`kneeaan.workflows.protocol.Protocol` for one
subject:
calibration steps call the calibration layer (:mod:`kneeaan.workflows.calibration`), session steps
:func:`kneeaan.workflows.session.run_subject_session`, pauses wait (or ask). Before every step the
operator sees its instruction and, unless ``--yes``, confirms. Which step produced which
session log is recorded in a run manifest, JSON at
``<home>/subjects/<ID>/runs/<UTC stamp>-<protocol>.json``, rewritten atomically after every
step; an interrupted run (Ctrl-C, a declined prompt, a fault) is continued at its first
unfinished step by ``resume=True`` (``kneeaan run --resume``).

:func:`execute_step` runs one step and is also what the virtual study's tasks call.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal, Protocol

from pydantic import Field

from kneeaan.config import FrozenModel
from kneeaan.errors import ConfigError, KneeaanError, ProfileError
from kneeaan.exercise import DEFAULT_DURATION_S
from kneeaan.workflows.calibration import CalibrationIncomplete, CalibrationInterrupted
from kneeaan.workflows.protocol import (
    ExoIdentificationStep,
    HteCalibrationStep,
    LimbIdentificationStep,
    PauseStep,
    SessionStep,
    step_label,
)
from kneeaan.workflows.protocol import Protocol as ProtocolModel

__all__ = [
    "RUN_FORMAT", "StepRecord", "RunManifest", "RunOptions", "Operator", "ScriptedOperator",
    "StepOutcome", "RunResult", "RunStopped", "execute_step", "run_protocol",
    "protocol_digest", "latest_manifest", "session_metrics_json", "DEFAULT_SESSION_S",
]

RUN_FORMAT = "kneeaan.run"
#: Length of a session step that gives none (nor its protocol's defaults, nor the subject's
#: exercise), s (paper: 24 s).
DEFAULT_SESSION_S = DEFAULT_DURATION_S
#: Seeds of consecutive steps are this far apart (calibration repeats use the seeds between).
SEED_STRIDE = 100

StepStatus = Literal["pending", "done", "skipped", "interrupted", "failed"]
FINISHED = ("done", "skipped")


class RunStopped(KneeaanError):
    """The run stopped before its end (declined prompt, interrupted session); resumable."""

    exit_code = 130


# --------------------------------------------------------------------------------- manifest


class StepRecord(FrozenModel):
    """What one protocol step did.

    Attributes
    ----------
    index : int
        1-based position in the protocol.
    label, kind : str
        ``step_label`` and the step kind.
    status : {"pending", "done", "skipped", "interrupted", "failed"}
    started_at, finished_at : datetime or None
    logs : tuple of str
        The session logs the step produced (calibration: those its fit used).
    result : dict
        Calibration values and fit statistics, or the session's summary metrics.
    message : str
        Why a step was skipped, interrupted or failed.
    """

    index: int = Field(ge=1)
    label: str
    kind: str
    status: StepStatus = "pending"
    started_at: datetime | None = None
    finished_at: datetime | None = None
    logs: tuple[str, ...] = ()
    result: dict[str, Any] = Field(default_factory=dict)
    message: str = ""


class RunManifest(FrozenModel):
    """The record of one protocol run (``subjects/<ID>/runs/*.json``).

    Attributes
    ----------
    format, format_version
        ``"kneeaan.run"``, 1.
    protocol, protocol_path, protocol_digest : str
        Name, file and SHA-256 of the resolved steps (a resume refuses a changed protocol).
    subject_id : str
    created_at, updated_at : datetime
    options : dict
        The run's options (backend, pacing, virtual subject, seed...).
    steps : tuple of StepRecord
    """

    format: Literal["kneeaan.run"] = RUN_FORMAT
    format_version: Literal[1] = 1
    protocol: str
    protocol_path: str
    protocol_digest: str
    subject_id: str
    created_at: datetime
    updated_at: datetime
    options: dict[str, Any] = Field(default_factory=dict)
    steps: tuple[StepRecord, ...]

    @property
    def first_unfinished(self) -> int | None:
        """0-based position of the first step neither done nor skipped (None: complete)."""
        return next((i for i, s in enumerate(self.steps) if s.status not in FINISHED), None)

    @property
    def complete(self) -> bool:
        """True when every step is done or skipped."""
        return self.first_unfinished is None

    def with_step(self, position: int, record: StepRecord) -> RunManifest:
        """A copy with step ``position`` (0-based) replaced and ``updated_at`` now."""
        steps = list(self.steps)
        steps[position] = record
        return self.model_copy(update={"steps": tuple(steps), "updated_at": _now()})


def _now() -> datetime:
    return datetime.now(UTC)


def protocol_digest(protocol: ProtocolModel) -> str:
    """SHA-256 of the protocol's resolved steps (instructions included)."""
    steps = [s.model_dump(mode="json") for s in protocol.steps]
    text = json.dumps({"name": protocol.name, "steps": steps}, sort_keys=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _runs_dir(home: Path, subject_id: str) -> Path:
    from kneeaan.storage import ProfileStore

    return ProfileStore(home).subject_dir(subject_id) / "runs"


def write_manifest(path: Path, manifest: RunManifest) -> None:
    """Write the manifest atomically (temp file + rename)."""
    from kneeaan.storage import atomic_write_bytes

    atomic_write_bytes(path, (manifest.model_dump_json(indent=2) + "\n").encode("utf-8"))


def read_manifest(path: Path) -> RunManifest:
    """Load and validate a run manifest (``ConfigError`` naming the file otherwise)."""
    from pydantic import ValidationError

    from kneeaan.config import format_validation_error

    try:
        return RunManifest.model_validate_json(Path(path).read_bytes())
    except OSError as err:
        raise ConfigError(f"{path}: cannot read run manifest ({err.strerror})") from None
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, str(path))) from None


def latest_manifest(home: Path, subject_id: str, protocol_name: str) -> Path | None:
    """The newest manifest of ``protocol_name`` for the subject (None if there is none)."""
    runs = _runs_dir(home, subject_id)
    if not runs.is_dir():
        return None
    found = sorted(runs.glob(f"*-{protocol_name}.json"))
    return found[-1] if found else None


# --------------------------------------------------------------------------------- options


class RunOptions(FrozenModel):
    """How the steps run.

    Attributes
    ----------
    backend, emg : str
        ``sim``/``hebi``, ``sim``/``lsl``.
    paced : bool
        Real time (``--realtime``) or unpaced (default on the simulator).
    virtual_subject : str or None
        Name or TOML file of the simulated person (None: the profile's).
    seed : int
        Simulator seed of the first step; step i uses ``seed + 100·(i − 1)`` (its
        calibration repeats the seeds after it).
    preset : str or None
        Preset of every session step (None: the step's, else the profile's).
    overrides : dict
        ``p_a``/``p_s``/``r_th``/``adaptation`` set on every session step (sweeps).
    wait_pauses : bool
        Wait out timed pauses (False in studies: nobody needs the rest).
    handle_signals : bool
        Ctrl-C / SIGTERM stop a session safely (main thread only).
    """

    backend: Literal["sim", "hebi"] = "sim"
    emg: Literal["sim", "lsl"] = "sim"
    paced: bool = False
    virtual_subject: str | None = None
    seed: int = Field(0, ge=0)
    preset: Literal["paper", "safe"] | None = None
    overrides: dict[str, float | bool] = Field(default_factory=dict)
    wait_pauses: bool = True
    handle_signals: bool = True


class Operator(Protocol):
    """Who runs the protocol: sees instructions, answers prompts."""

    def instruct(self, index: int, total: int, label: str, step) -> None:
        """Show step ``index`` of ``total`` and its instruction."""

    def ask(self, question: str) -> bool:
        """A yes/no question (``--yes``: always yes)."""

    def notify(self, message: str) -> None:
        """A message for the operator."""

    def wait(self, seconds: float, reason: str) -> None:
        """Wait ``seconds`` (a timed pause)."""

    # Optional, looked up with getattr: ``on_update(snapshot)`` receives the live snapshots
    # of every session a step runs (``kneeaan.workflows.session.LiveSnapshot``), and
    # ``before_motion(index, total, label, step)`` is called right before a step that moves
    # the leg starts (after its prompt), e.g. for a countdown.


@dataclass
class ScriptedOperator:
    """An operator that answers every question with ``answer`` and collects messages.

    Attributes
    ----------
    answer : bool or callable(str) -> bool
        The answer to every question, or a function of the question.
    messages : list of str
        Instructions and notifications received, in order.
    sleep : bool
        Really wait out timed pauses (False: return at once).
    """

    answer: bool | Callable[[str], bool] = True
    messages: list[str] = field(default_factory=list)
    sleep: bool = False

    def instruct(self, index: int, total: int, label: str, step) -> None:
        self.messages.append(f"[{index}/{total}] {label}: {step.instruction}")

    def ask(self, question: str) -> bool:
        self.messages.append(f"? {question}")
        return self.answer(question) if callable(self.answer) else bool(self.answer)

    def notify(self, message: str) -> None:
        self.messages.append(message)

    def wait(self, seconds: float, reason: str) -> None:
        self.messages.append(f"wait {seconds:g} s: {reason}")
        if self.sleep:
            time.sleep(seconds)


# --------------------------------------------------------------------------------- one step


@dataclass(frozen=True)
class StepOutcome:
    """What :func:`execute_step` returns.

    Attributes
    ----------
    status : {"done", "skipped", "interrupted"}
    logs : tuple of str
    result : dict
        Calibration values and fit, or the session's summary (JSON-able).
    message : str
    """

    status: StepStatus
    logs: tuple[str, ...] = ()
    result: dict = field(default_factory=dict)
    message: str = ""


def session_metrics_json(summary: dict) -> dict:
    """The numbers of a session summary that do not depend on where or when it ran."""
    keep = ("phases", "overall", "mode_occupancy", "ticks", "duration_s", "max_abs_tau_e_nm",
            "faults")
    return {k: summary.get(k) for k in keep}


def _calibration_settings(step):
    from kneeaan.workflows.calibration import CalibrationSettings

    if isinstance(step, ExoIdentificationStep | LimbIdentificationStep):
        # ``cycles`` of the lowest frequency set the trial length every frequency gets
        # (whole cycles), as CalibrationSettings.trial_min_s does
        return CalibrationSettings(frequencies_hz=step.frequencies_hz,
                                   trial_min_s=step.cycles / min(step.frequencies_hz))
    return CalibrationSettings(hte_conditions=step.conditions, hte_repetitions=step.repetitions,
                               hte_pause_s=step.resolved_pause_s)


def execute_step(home: Path, subject_id: str, index: int, step, options: RunOptions,
                 operator: Operator, *, session_runner: Callable | None = None) -> StepOutcome:
    """Run protocol step ``index`` (1-based) for the subject.

    Parameters
    ----------
    home : Path
        Data root.
    subject_id : str
    index : int
        The step's position, 1-based (sets its seed).
    step
        An ``ExoIdentificationStep``, ``LimbIdentificationStep``, ``HteCalibrationStep``,
        ``SessionStep`` or ``PauseStep``.
    options : RunOptions
    operator : Operator
    session_runner : callable, optional
        Runs each session (``run_session``'s signature; default ``run_session``).

    Returns
    -------
    StepOutcome
    """
    home = Path(home)
    seed = options.seed + SEED_STRIDE * (index - 1)
    if isinstance(step, PauseStep):
        if step.duration_s is None:
            if operator.ask("Paused. Continue with the next step?"):
                return StepOutcome("done", message="continued by the operator")
            return StepOutcome("interrupted", message="the operator did not continue")
        if not options.wait_pauses:
            return StepOutcome("skipped", message=f"{step.duration_s:g} s pause not waited")
        operator.wait(step.duration_s, step.instruction or "pause")
        return StepOutcome("done", message=f"waited {step.duration_s:g} s")
    # an operator with a live view (``kneeaan run``) watches every session of the step
    on_update = getattr(operator, "on_update", None)
    if isinstance(step, SessionStep):
        return _session_step(home, subject_id, step, options, seed, session_runner, on_update)
    from kneeaan.workflows import calibration as cal

    def accept(result) -> bool:  # show the result before it is saved; no: repeat or stop
        operator.notify(cal.describe_result(result))
        if operator.ask(f"Accept the {result.step} calibration?"):
            return True
        if operator.ask(f"Repeat the {result.step} step now (no: stop the run)?"):
            return False
        raise cal.CalibrationInterrupted(f"calibrate {result.step}: the result was not "
                                         "accepted; nothing was saved to the profile")

    run = cal.CalibrationRun(home=home, backend=options.backend, emg=options.emg,
                             paced=options.paced, seed=seed,
                             settings=_calibration_settings(step), ask=operator.ask,
                             notify=operator.notify, accept=accept,
                             handle_signals=options.handle_signals,
                             session_runner=session_runner, on_update=on_update)
    if isinstance(step, ExoIdentificationStep):
        result = cal.calibrate_exo(run)
    elif isinstance(step, LimbIdentificationStep):
        result = cal.calibrate_limb(run, subject_id, virtual_subject=options.virtual_subject)
    elif isinstance(step, HteCalibrationStep):
        result = cal.calibrate_hte(run, subject_id, virtual_subject=options.virtual_subject)
    else:  # the protocol models admit no other kind
        raise ConfigError(f"step {index}: unknown step kind {getattr(step, 'kind', step)!r}")
    data = result.to_json()
    return StepOutcome("done", logs=tuple(data["logs"]),
                       result={"values": data["values"], "fit": data["fit"],
                               "issues": data["issues"]})


def _session_step(home: Path, subject_id: str, step: SessionStep, options: RunOptions,
                  seed: int, session_runner, on_update=None) -> StepOutcome:
    from kneeaan.workflows.session import SessionRequest, run_subject_session

    given = {name: getattr(step, name) for name in ("p_a", "p_s", "r_th", "adaptation")
             if getattr(step, name) is not None}
    given.update(options.overrides)
    exercise = step.prescription(None).model_copy(update={"duration_s": None})
    request = SessionRequest(
        subject_id=subject_id, mode=step.mode, condition=step.condition,
        duration_s=step.duration_s, exercise=exercise,
        preset=options.preset or step.preset, backend=options.backend, emg=options.emg,
        paced=options.paced, virtual_subject=options.virtual_subject, seed=seed, **given)
    result = run_subject_session(home, request, handle_signals=options.handle_signals,
                                 session_runner=session_runner, on_update=on_update)
    metrics = {**session_metrics_json(result.summary), "end_reason": result.end_reason,
               "preset": request.preset, "condition": step.condition, "mode": step.mode}
    status: StepStatus = "done" if result.completed else "interrupted"
    message = "" if result.completed else f"the session ended early: {result.end_reason}"
    return StepOutcome(status, logs=(str(result.log_path),), result=metrics, message=message)


# --------------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class RunResult:
    """The outcome of :func:`run_protocol`.

    Attributes
    ----------
    manifest_path : Path
    manifest : RunManifest
    resumed_at : int or None
        1-based step a resumed run continued at (None: a new run).
    """

    manifest_path: Path
    manifest: RunManifest
    resumed_at: int | None = None

    def to_json(self) -> dict:
        """Plain data for ``--json``."""
        return {"manifest_path": str(self.manifest_path), "resumed_at": self.resumed_at,
                "complete": self.manifest.complete,
                **json.loads(self.manifest.model_dump_json())}


def _ensure_subject(home: Path, subject_id: str, virtual_subject: str | None,
                    backend: str) -> None:
    """Refuse a missing profile, or create one for a virtual subject on the simulator."""
    from kneeaan.storage import ProfileStore, SubjectProfile, validate_name

    validate_name(subject_id, "subject ID")
    store = ProfileStore(home)
    if store.subject_exists(subject_id):
        return
    if virtual_subject is None or backend != "sim":
        raise ProfileError(
            f"{store.subject_profile_path(subject_id)}: no profile for subject {subject_id!r}; "
            "create it with `kneeaan subject new` (or pass --virtual-subject on the "
            "simulator); nothing was run")
    path = Path(virtual_subject)
    reference = str(path.resolve()) if path.suffix.lower() == ".toml" else virtual_subject
    store.save_subject(SubjectProfile(subject_id=subject_id, virtual_subject=reference))


def _check_virtual_subject(home: Path, subject_id: str, protocol: ProtocolModel,
                           options: RunOptions) -> None:
    """Before the first step: a simulator run with the subject attached needs a virtual
    subject (``--virtual-subject`` is remembered in the profile)."""
    from kneeaan.storage import ProfileStore
    from kneeaan.workflows.virtual_subject import virtual_subject_for

    needs = any(not isinstance(s, ExoIdentificationStep | PauseStep) for s in protocol.steps)
    if options.backend != "sim" or not (needs or options.virtual_subject):
        return
    store = ProfileStore(home)
    virtual_subject_for(store, store.load_subject(subject_id), options.virtual_subject,
                        options.backend)


def run_protocol(home: Path, protocol: ProtocolModel, subject_id: str, *,
                 options: RunOptions = RunOptions(), operator: Operator | None = None,
                 yes: bool = False, resume: bool = False,
                 session_runner: Callable | None = None,
                 on_step: Callable[[int, StepRecord], None] | None = None) -> RunResult:
    """Run ``protocol`` for ``subject_id``, recording a manifest after every step.

    Parameters
    ----------
    home : Path
        Data root.
    protocol : Protocol
        A validated protocol (``kneeaan.workflows.protocol.load_protocol``).
    subject_id : str
    options : RunOptions
    operator : Operator, optional
        Default: a :class:`ScriptedOperator` answering ``yes``.
    yes : bool
        Do not ask before each step (``--yes``); pauses without a duration are skipped.
    resume : bool
        Continue the newest manifest of this protocol at its first unfinished step.
    session_runner : callable, optional
        Runs each session (default ``kneeaan.workflows.session.run_session``).
    on_step : callable, optional
        ``on_step(index, record)`` after every step.

    Returns
    -------
    RunResult

    Raises
    ------
    ConfigError
        ``resume`` without a manifest, or the protocol changed since that run.
    ProfileError
        No profile for the subject (and no virtual subject to create one from).
    RunStopped
        A prompt was declined or a session was interrupted (resumable).
    KneeaanError
        A step failed (it is marked ``failed`` in the manifest; resumable).
    """
    home = Path(home)
    operator = operator or ScriptedOperator(answer=True)
    if options.virtual_subject is not None and options.backend == "sim":
        from kneeaan.hardware.sim import load_virtual_subject

        load_virtual_subject(options.virtual_subject)  # bad name or file: nothing written
    digest = protocol_digest(protocol)
    resumed_at = None
    if resume:
        path = latest_manifest(home, subject_id, protocol.name)
        if path is None:
            raise ConfigError(f"--resume: no run of protocol {protocol.name!r} for subject "
                              f"{subject_id!r} under {_runs_dir(home, subject_id)}")
        manifest = read_manifest(path)
        if manifest.protocol_digest != digest:
            raise ConfigError(f"--resume: {protocol.source} changed since the run recorded in "
                              f"{path}; run it anew without --resume")
        first = manifest.first_unfinished
        resumed_at = None if first is None else first + 1
    else:
        _ensure_subject(home, subject_id, options.virtual_subject, options.backend)
    _check_virtual_subject(home, subject_id, protocol, options)
    if not resume:
        from kneeaan.storage.paths import unique_stamped_path

        runs = _runs_dir(home, subject_id)
        runs.mkdir(parents=True, exist_ok=True)
        path = unique_stamped_path(runs, lambda s: f"{s}-{protocol.name}.json")
        now = _now()
        manifest = RunManifest(
            protocol=protocol.name, protocol_path=str(protocol.source), protocol_digest=digest,
            subject_id=subject_id, created_at=now, updated_at=now,
            options=options.model_dump(mode="json"),
            steps=tuple(StepRecord(index=i, label=step_label(i, s), kind=s.kind)
                        for i, s in enumerate(protocol.steps, start=1)))
        write_manifest(path, manifest)
        first = 0
    total = len(protocol.steps)
    if first is None:
        operator.notify(f"{path}: every step of {protocol.name!r} is already done")
        return RunResult(path, manifest, resumed_at)
    for position in range(first, total):
        step = protocol.steps[position]
        index = position + 1
        record = manifest.steps[position]
        operator.instruct(index, total, record.label, step)
        if isinstance(step, PauseStep) and step.duration_s is None and yes:
            outcome = StepOutcome("skipped", message="pause without a duration, --yes")
        elif not yes and not isinstance(step, PauseStep) and not operator.ask(
                f"Start step {index}/{total} ({record.label})?"):
            raise RunStopped(f"stopped by the operator before step {index} ({record.label}); "
                             + _resume_hint(protocol, subject_id, path))
        else:
            started = _now()
            manifest = manifest.with_step(position, record.model_copy(
                update={"status": "interrupted", "started_at": started,
                        "message": "started, not finished"}))
            write_manifest(path, manifest)
            before_motion = getattr(operator, "before_motion", None)  # e.g. a countdown
            if before_motion is not None and not isinstance(step, PauseStep):
                before_motion(index, total, record.label, step)
            try:
                outcome = execute_step(home, subject_id, index, step, options, operator,
                                       session_runner=session_runner)
            except (KeyboardInterrupt, CalibrationInterrupted, CalibrationIncomplete) as exc:
                reason = str(exc) if isinstance(exc, KneeaanError) else \
                    "interrupted by the operator"
                manifest = manifest.with_step(position, manifest.steps[position].model_copy(
                    update={"status": "interrupted", "finished_at": _now(),
                            "message": reason}))
                write_manifest(path, manifest)
                raise RunStopped(f"step {index} ({record.label}) did not finish: {reason}; "
                                 + _resume_hint(protocol, subject_id, path)) from None
            except KneeaanError as exc:
                manifest = manifest.with_step(position, manifest.steps[position].model_copy(
                    update={"status": "failed", "finished_at": _now(),
                            "message": str(exc)}))
                write_manifest(path, manifest)
                raise
        done = manifest.steps[position].model_copy(update={
            "status": outcome.status, "finished_at": _now(), "logs": outcome.logs,
            "result": outcome.result, "message": outcome.message})
        manifest = manifest.with_step(position, done)
        write_manifest(path, manifest)
        if on_step is not None:
            on_step(index, done)
        if outcome.status == "interrupted":
            raise RunStopped(f"step {index} ({record.label}) did not finish: "
                             f"{outcome.message}; " + _resume_hint(protocol, subject_id, path))
    return RunResult(path, manifest, resumed_at)


def _resume_hint(protocol: ProtocolModel, subject_id: str, path: Path) -> str:
    return (f"`kneeaan run {protocol.source} --subject {subject_id} --resume` continues there "
            f"(manifest {path})")
