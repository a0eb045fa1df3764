"""Running live calibration trials: sessions, repeats, the operator's accept, provenance."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kneeaan import __version__
from kneeaan.control.plan import SessionPlan
from kneeaan.errors import (
    ConfigError,
    NotCalibratedError,
    SafetyFault,
    check_option,
)
from kneeaan.model import KneeParams
from kneeaan.workflows.calibration.settings import (
    BACKENDS,
    INCOMPLETE_KINDS,
    CalibrationIncomplete,
    CalibrationInterrupted,
    CalibrationSettings,
)
from kneeaan.workflows.calibration.trials import LogOrigin, StepResult


def _no(_question: str) -> bool:
    return False


def _quiet(_message: str) -> None:
    return None


def _accept_all(_result: StepResult) -> bool:
    return True


#: Units of the values and fit statistics a step shows (the names of ``StepResult``).
RESULT_UNITS = {"inertia": "kg·m²", "damping": "N·m·s/rad", "gravity_torque": "N·m",
                "b0": "N·m", "a1": "N·m/mV", "a2": "N·m/mV", "lead_s": "s",
                "rmse_nm": "N·m", "cv_rmse_nm": "N·m", "margin_deg": "°"}

#: The fit statistics a step shows, in this order, when it has them.
SHOWN_FIT = ("rmse_nm", "condition_number", "nrmse", "accuracy", "cv_rmse_nm")


def _with_unit(name: str, value: Any, digits: int) -> str:
    """``value`` as text with its unit (a two-element ``*_deg`` value as a range)."""
    if isinstance(value, list | tuple) and len(value) == 2 and name.endswith("_deg"):
        return f"{value[0]:g}°–{value[1]:g}°"
    number = isinstance(value, float | int) and not isinstance(value, bool)
    text = f"{value:.{digits}g}" if number else str(value)
    unit = RESULT_UNITS.get(name)
    if unit is None:
        return text
    return f"{text}{unit}" if unit == "°" else f"{text} {unit}"


def result_rows(result: StepResult) -> list[tuple[str, str]]:
    """The values and fit statistics of a step as (name, value with its unit) rows.

    A dictionary value (the limb step's ``combined`` and ``exoskeleton`` parameters) is one
    row of ``name=value unit`` pairs; a two-element ``*_deg`` value is a range.
    """
    rows = []
    for name, value in result.values.items():
        if isinstance(value, dict):
            text = ", ".join(f"{k}={_with_unit(k, v, 4)}" for k, v in value.items())
        else:
            text = _with_unit(name, value, 5)
        rows.append((name, text))
    rows.extend((name, _with_unit(name, result.fit[name], 4)) for name in SHOWN_FIT
                if result.fit.get(name) is not None)
    return rows


def describe_result(result: StepResult) -> str:
    """The values, fit statistics and issues of a step, as lines of plain text."""
    lines = [f"calibrate {result.step}:"]
    lines.extend(f"  {name} = {text}" for name, text in result_rows(result))
    lines.extend(f"  issue ({i['kind']}): {i['message']}" for i in result.issues)
    return "\n".join(lines)


@dataclass
class CalibrationRun:
    """Where and how live calibration trials run.

    Attributes
    ----------
    home : Path
        Data root (profiles, logs).
    backend, emg : str
        ``sim`` or ``hebi``; ``sim`` or ``lsl``.
    paced : bool or None
        Real time (True) or unpaced (False, simulator only); None: unpaced on the
        simulator, real time on hardware.
    seed : int
        Simulator seed (each further session of a step uses the next seed).
    settings : CalibrationSettings
    ask : callable(str) -> bool
        Yes/no question to the operator (``--yes``: always yes).
    notify : callable(str)
        Instruction or message for the operator.
    accept : callable(StepResult) -> bool
        Shown the result of a live step before it is saved: True saves it, False repeats
        the step's trials (``--yes``: always True). Not asked for ``--from-log``.
    allow_other_subject, allow_other_device : bool
        Accept ``--from-log`` logs of another subject or device (recorded in the
        calibration's provenance).
    on_update : callable or None
        Live-view callback of :func:`kneeaan.workflows.session.run_session`.
    loop : kneeaan.control.realtime.LoopSettings or None
        Loop settings of the sessions (None: the defaults); ``paced`` and ``rate_hz`` are
        always set from ``paced`` and the law configuration.
    handle_signals : bool
        Let Ctrl-C / SIGTERM stop a session safely (main thread only).
    session_runner : callable or None
        Runs one session, with :func:`kneeaan.workflows.session.run_session`'s signature
        (None: that function; the virtual study passes
        :func:`kneeaan.workflows.inprocess.run_session_in_process`).
    devices : kneeaan.workflows.session.DeviceSelection or None
        HEBI actuator / LSL stream overriding the device profile's ``[hebi]`` and
        ``[emg_stream]`` (None: the profile's).
    """

    home: Path
    backend: str = "sim"
    emg: str = "sim"
    paced: bool | None = None
    seed: int = 0
    settings: CalibrationSettings = field(default_factory=CalibrationSettings)
    ask: Callable[[str], bool] = _no
    notify: Callable[[str], None] = _quiet
    accept: Callable[[StepResult], bool] = _accept_all
    allow_other_subject: bool = False
    allow_other_device: bool = False
    on_update: Callable | None = None
    loop: Any = None
    handle_signals: bool = True
    session_runner: Callable | None = None
    devices: Any = None
    _sessions: int = 0

    def __post_init__(self) -> None:
        check_option("backend", self.backend, BACKENDS)
        check_option("emg", self.emg, ("sim", "lsl"))
        if self.paced is False and self.backend != "sim":
            raise ConfigError(f"unpaced (--fast) runs only on the simulator backend 'sim', "
                              f"got backend {self.backend!r}")
        self.home = Path(self.home)

    @property
    def store(self):
        from kneeaan.storage import ProfileStore

        return ProfileStore(self.home)

    def origin(self, subject_id: str | None, device) -> LogOrigin:
        """The :class:`LogOrigin` of a step for this run's data root and permissions."""
        return LogOrigin(subject_id=subject_id, device=device, home=self.home,
                         allow_other_subject=self.allow_other_subject,
                         allow_other_device=self.allow_other_device)

    def run(self, plan: SessionPlan, law_config, log_path: Path, *, step: str,
            subject_id: str, profile=None, virtual_subject=None,
            simulator: dict | None = None) -> Path:
        """Run ``plan`` as one session; return its log (kept even if the session faulted).

        ``simulator``: ``SimulatorSettings`` overrides (e.g. the ROM step's therapist hand).

        Raises
        ------
        CalibrationInterrupted
            The operator interrupted the session (Ctrl-C, SIGTERM); its log is kept.
        """
        from kneeaan.control.realtime import BackendSpec, LoopSettings
        from kneeaan.storage.locks import device_identity
        from kneeaan.workflows.session import DeviceSelection, backend_options, run_session

        seed = self.seed + self._sessions
        self._sessions += 1
        virtual = None if virtual_subject is None else virtual_subject.model_dump(mode="json")
        device = self.store.load_device(missing_ok=True)
        options = backend_options(self.backend, self.emg, device, law_config,
                                  self.devices or DeviceSelection())
        backend = BackendSpec(kind=self.backend, emg=self.emg,
                              condition=plan.segments[0].condition, seed=seed,
                              virtual_subject=virtual, options=options,
                              simulator=simulator or {})
        paced = (self.backend != "sim") if self.paced is None else self.paced
        loop = (self.loop or LoopSettings()).model_copy(
            update={"paced": paced, "rate_hz": law_config.rate_hz})
        attrs: dict[str, Any] = {
            "subject_id": subject_id, "mode": law_config.mode,
            "condition": plan.segments[0].condition, "backend": self.backend,
            "emg": self.emg, "preset": law_config.preset, "calibration": step,
            "calibration_settings": self.settings.model_dump(mode="json"),
            "config": law_config.model_dump(mode="json"), "seed": seed,
            "device_id": device.device_id,
            "device": device_identity(self.backend, options, self.home),
        }
        if profile is not None:
            attrs["profile"] = profile.model_dump(mode="json")
        sim_attrs = None
        if virtual is not None and self.backend == "sim":
            sim_attrs = {"virtual_subject": json.dumps(virtual), "name": virtual_subject.name}
        try:
            runner = self.session_runner or run_session
            result = runner(plan, law_config=law_config, log_path=log_path, attrs=attrs,
                            backend=backend, loop=loop, sim_attrs=sim_attrs,
                            on_update=self.on_update, handle_signals=self.handle_signals)
        except SafetyFault as exc:
            if not log_path.exists():
                raise
            self.notify(f"the session stopped early: {exc}")
            return log_path
        if getattr(result, "interrupted", None):
            raise CalibrationInterrupted(
                f"calibrate {step}: {result.interrupted} during the trials; nothing was "
                f"saved to the profile (the log is kept: {log_path})")
        if not result.completed:
            self.notify(f"the session ended early: {result.end_reason}")
        return log_path


def identified_provenance(logs: Sequence[str], extra: dict):
    from kneeaan.storage import Provenance

    return Provenance(source="identified", logs=tuple(logs), software_version=__version__,
                      extra=extra)


def run_with_repeats(run: CalibrationRun, make_plan, analyse_selection,
                      new_log, run_kwargs: dict, what: str) -> list[Path]:
    """Run the plan, then re-run what needs it (up to ``max_repeats`` times, if agreed).

    Raises
    ------
    CalibrationIncomplete
        Trials are still truncated, too short or missing after the repeats: nothing may
        be saved from them.
    """
    step = run_kwargs["step"]
    logs = [new_log()]
    run.run(make_plan(None), log_path=logs[0], **run_kwargs)
    for attempt in range(run.settings.max_repeats + 1):
        selection = analyse_selection(logs)
        if not selection.rerun:
            return logs
        kinds: dict[str, list[str]] = {}
        for issue in selection.issues:
            if issue["trial"] is not None:
                kinds.setdefault(issue["kind"], [])
                if issue["trial"] not in kinds[issue["kind"]]:
                    kinds[issue["kind"]].append(issue["trial"])
        reasons = "; ".join(f"{kind}: {', '.join(names)}" for kind, names in kinds.items())
        names = ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in selection.rerun)
        for issue in selection.issues:
            run.notify(issue["message"])
        if attempt == run.settings.max_repeats or not run.ask(
                f"{what} {names} need repeating ({reasons}). Repeat them now?"):
            break
        log = new_log()
        logs.append(log)
        run.run(make_plan(selection.rerun), log_path=log, **run_kwargs)
    incomplete = [i["message"] for i in selection.issues if i["kind"] in INCOMPLETE_KINDS]
    if incomplete:
        raise CalibrationIncomplete(
            f"calibrate {step}: the live trials are incomplete ({'; '.join(incomplete)}); "
            "nothing was saved to the profile (repeat the step)")
    return logs


def accepted_or_measured(run: CalibrationRun, from_logs, measure, analyse):
    """Measure (or take ``from_logs``) and analyse until the operator accepts the result.

    ``measure()`` runs the live trials and returns their logs; ``analyse(logs)`` returns
    ``(StepResult, calibration)``. A live result goes to ``run.accept`` before anything is
    saved: declined, the step's trials run again.
    """
    while True:
        logs = [Path(p) for p in from_logs] if from_logs is not None else measure()
        result, calibration = analyse(logs)
        if from_logs is not None or run.accept(result):
            return result, calibration
        run.notify(f"calibrate {result.step}: result not accepted; repeating the step")


def step_virtual_subject(run: CalibrationRun, profile, name: str | None):
    """(profile, virtual subject or None): the simulator's person, remembered in the
    profile when ``name`` is new to it (``kneeaan.workflows.virtual_subject``)."""
    from kneeaan.workflows.virtual_subject import virtual_subject_for

    return virtual_subject_for(run.store, profile, name, run.backend)


def saved_exo_params(store, step: str) -> KneeParams:
    device = store.load_device(missing_ok=True)
    if device.exo is None:
        raise NotCalibratedError(
            f"calibrate {step} needs the exoskeleton's parameters, which the device profile "
            f"{store.device_profile_path} lacks (run `kneeaan calibrate exo` first)")
    return device.exo.knee_params()
