"""``kneeaan calibrate exo|rom|limb|hte|all``: the paper's parametric identification
(DESIGN §7) and the comfortable range of motion (issue 14).

Thin: the trials, the analysis and the profile writes are ``kneeaan.workflows.calibration``'s. Here
are the options, the operator's prompts and instructions (stderr), the live view and the
output (a table on stderr, or one JSON object on stdout with ``--json``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.prompt import Confirm, Prompt
from rich.table import Table

from kneeaan.cli.common import (
    app_state,
    choice_option,
    emit_json,
    examples,
    show_path,
    stderr_console,
)
from kneeaan.config import validate
from kneeaan.errors import ConfigError, KneeaanError

_OPTION_OF_FIELD = {"hte_repetitions": "--repetitions", "trial_min_s": "--trial-duration",
                    "hte_pause_s": "--pause"}

_BACKEND = choice_option("sim", "--backend", allowed=("sim", "hebi"),
                         help="Actuator: the simulator or a HEBI module.")
_EMG = choice_option("sim", "--emg", allowed=("sim", "lsl"),
                     help="EMG: simulated or a Lab Streaming Layer stream.")
_FROM_LOG = typer.Option(None, "--from-log", help="Re-run the analysis offline on recorded "
                         "session logs (--from-log A.h5 B.h5 ... or repeated); no trial is "
                         "run.")
_MORE_LOGS = typer.Argument(None, metavar="[FILE]...", help="Further logs of --from-log.",
                            show_default=False)
_YES = typer.Option(False, "--yes", "-y", help="Answer every prompt with yes (scripted use).")
_JSON = typer.Option(False, "--json", help="Print one JSON object (values, fit statistics, "
                     "issues, profile path) on stdout.")
_VIRTUAL = typer.Option(None, "--virtual-subject", help="Simulated person: paper-S1|paper-S2|"
                        "paper-S3 or a TOML file (default: the profile's).")
_SEED = typer.Option(0, "--seed", min=0, help="Simulator seed (>= 0).")
_REALTIME = typer.Option(None, "--realtime/--fast", help="Paced in real time or unpaced. "
                         "Default: unpaced on the simulator (identification trials are "
                         "long and scripted), always real time on hardware.")
_TRIAL_S = typer.Option(None, "--trial-duration", help="Least length of each identification "
                        "trial, s (default 20; rounded up to whole cycles).")
_SUBJECT = typer.Option(..., "--subject", help="Subject ID (needs a profile).")
_REPETITIONS = typer.Option(None, "--repetitions", help="Cycles per HTE condition (default 6).")
_PAUSE = typer.Option(None, "--pause", metavar="S", help="Pause before each HTE condition "
                      "but the first, s: the leg rests while the next condition is "
                      "announced (default 5; 0: none).")
_OTHER_SUBJECT = typer.Option(False, "--allow-other-subject", help="Accept --from-log logs "
                              "recorded with another subject (recorded in the calibration's "
                              "provenance).")
_OTHER_DEVICE = typer.Option(False, "--allow-other-device", help="Accept --from-log logs "
                             "recorded with another device (recorded in the calibration's "
                             "provenance).")


def _options_model(model, given: dict, source: str, options: dict[str, str]):
    """``model`` from the options given (None: not given, the model's default); an error
    names the option (``options``: field -> option)."""
    data = {name: value for name, value in given.items() if value is not None}
    try:
        return validate(model, data, source)
    except ConfigError as err:
        message = str(err)
        for name, option in options.items():
            message = message.replace(f"{name}:", f"{option}:")
        raise ConfigError(message) from None


def _settings(trial_duration: float | None, repetitions: int | None,
              pause: float | None = None):
    from kneeaan.workflows.calibration import CalibrationSettings

    return _options_model(CalibrationSettings, {"trial_min_s": trial_duration,
                                                "hte_repetitions": repetitions,
                                                "hte_pause_s": pause},
                          "kneeaan calibrate", _OPTION_OF_FIELD)


def _ask(yes: bool):
    if yes:
        return lambda question: True
    return lambda question: Confirm.ask(question, console=stderr_console, default=True)


def _notify(message: str) -> None:
    stderr_console.print(message, highlight=False)


def _run(backend: str, emg: str, realtime: bool | None, seed: int, yes: bool, settings,
         *, other_subject: bool = False, other_device: bool = False):
    from kneeaan.workflows.calibration import CalibrationRun

    return CalibrationRun(home=app_state.home, backend=backend, emg=emg, paced=realtime,
                          seed=seed, settings=settings, ask=_ask(yes), notify=_notify,
                          allow_other_subject=other_subject, allow_other_device=other_device)


def _live(title: str):
    """A live view on stderr when it is a terminal, else None."""
    if not sys.stderr.isatty():
        return None
    from kneeaan.cli.live import LiveView

    return LiveView(stderr_console, title)


def _on_update(view):
    """The sessions' ``on_update``: the live view's, else a line when the MPC compiles."""
    if view is not None:
        return view.update
    from kneeaan.cli.live import CompileNotice

    return CompileNotice(_notify)


def _logs(from_log: list[str] | None, more: list[str] | None) -> list[Path] | None:
    if more and not from_log:
        raise ConfigError(f"unexpected argument(s) {' '.join(more)}: session logs are given "
                          "with --from-log FILE ...")
    return [Path(p) for p in (*(from_log or ()), *(more or ()))] if from_log else None


def _step(step: str, run, subject: str | None, logs: list[Path] | None,
          virtual_subject: str | None, accept=None, rom_settings=None):
    from kneeaan.workflows import calibration

    view = None if logs is not None else _live(f"calibrate {step}" +
                                                (f" · {subject}" if subject else ""))
    if logs is None:
        run.on_update = _on_update(view)
    if view is not None:
        view.__enter__()
    try:
        if step == "exo":
            return calibration.calibrate_exo(run, from_logs=logs)
        if step == "rom":
            return calibration.calibrate_rom(
                run, subject, settings=rom_settings or calibration.RomSettings(),
                from_logs=logs, virtual_subject=virtual_subject, accept=accept)
        if step == "limb":
            return calibration.calibrate_limb(run, subject, from_logs=logs,
                                              virtual_subject=virtual_subject)
        return calibration.calibrate_hte(run, subject, from_logs=logs,
                                         virtual_subject=virtual_subject)
    finally:
        if view is not None:
            view.__exit__(None, None, None)
        run.on_update = None


def _show(result) -> None:
    from kneeaan.workflows.calibration import result_rows

    table = Table(title=f"calibrate {result.step}", show_header=False, box=None)
    table.add_column(style="bold", justify="right")
    table.add_column()
    for name, text in result_rows(result):
        table.add_row(name, text)
    for label, rms in result.fit.get("rmse_by_frequency_nm", {}).items():
        table.add_row(f"residual {label}", f"{rms:.4g} N·m")
    stderr_console.print(table)
    for issue in result.issues:
        stderr_console.print(f"[yellow]issue[/] ({issue['kind']}): {issue['message']}",
                             highlight=False)
    if result.profile_path is not None:
        show_path("profile", result.profile_path)


def _accept_prompt(json_out: bool):
    """Show a live step's result and ask to accept it (no: the step is repeated)."""
    def accept(result) -> bool:
        if not json_out:
            _show(result)
        return Confirm.ask(f"Accept the {result.step} calibration (no: repeat it)?",
                           console=stderr_console, default=True)
    return accept


def _emit(result, json_out: bool) -> None:
    if json_out:
        emit_json(result.to_json())
    else:
        _show(result)


def exo(
    more_logs: list[str] = _MORE_LOGS,
    backend: str = _BACKEND, emg: str = _EMG, from_log: list[str] = _FROM_LOG,
    yes: bool = _YES, json_out: bool = _JSON, seed: int = _SEED,
    realtime: bool = _REALTIME, trial_duration: float = _TRIAL_S,
    other_device: bool = _OTHER_DEVICE,
) -> None:
    """Identify the exoskeleton alone (J, B, τg) and save them to the device profile."""
    logs = _logs(from_log, more_logs)
    run = _run(backend, emg, realtime, seed, yes, _settings(trial_duration, None),
               other_device=other_device)
    _emit(_step("exo", run, None, logs, None), json_out)


def limb(
    more_logs: list[str] = _MORE_LOGS,
    subject: str = _SUBJECT, backend: str = _BACKEND, emg: str = _EMG,
    from_log: list[str] = _FROM_LOG, yes: bool = _YES, json_out: bool = _JSON,
    virtual_subject: str = _VIRTUAL, seed: int = _SEED, realtime: bool = _REALTIME,
    trial_duration: float = _TRIAL_S, other_subject: bool = _OTHER_SUBJECT,
    other_device: bool = _OTHER_DEVICE,
) -> None:
    """Identify the relaxed subject's limb (combined − exoskeleton) into their profile."""
    logs = _logs(from_log, more_logs)
    run = _run(backend, emg, realtime, seed, yes, _settings(trial_duration, None),
               other_subject=other_subject, other_device=other_device)
    _emit(_step("limb", run, subject, logs, virtual_subject), json_out)


def hte(
    more_logs: list[str] = _MORE_LOGS,
    subject: str = _SUBJECT, backend: str = _BACKEND, emg: str = _EMG,
    from_log: list[str] = _FROM_LOG, yes: bool = _YES, json_out: bool = _JSON,
    virtual_subject: str = _VIRTUAL, seed: int = _SEED, realtime: bool = _REALTIME,
    repetitions: int = _REPETITIONS, pause: float = _PAUSE,
    other_subject: bool = _OTHER_SUBJECT,
) -> None:
    """Calibrate the subject's human torque estimation (HTE) into their profile."""
    logs = _logs(from_log, more_logs)
    run = _run(backend, emg, realtime, seed, yes, _settings(None, repetitions, pause),
               other_subject=other_subject)
    _emit(_step("hte", run, subject, logs, virtual_subject), json_out)


def _rom_settings(margin_deg: float | None, duration: float | None):
    from kneeaan.workflows.calibration.rom import RomSettings

    return _options_model(RomSettings, {"margin_deg": margin_deg, "duration_s": duration},
                          "kneeaan calibrate rom",
                          {"margin_deg": "--margin-deg", "duration_s": "--duration"})


def _accept_rom(yes: bool, json_out: bool):
    """Show the measured range and ask before it is saved (``--yes``: saved)."""
    def accept(result) -> bool:
        if not json_out:
            _show(result)
        if yes:
            return True
        lo, hi = result.values["rom_deg"]
        return Confirm.ask(f"Save the range of motion {lo:.1f}°–{hi:.1f}° to the profile?",
                           console=stderr_console, default=True)
    return accept


_MARGIN = typer.Option(None, "--margin-deg", help="Safety margin off each end of the "
                       "measured range, degrees (default 2).")
_ROM_S = typer.Option(None, "--duration", help="Length of the measurement on hardware, s "
                      "(default 40; the simulator runs its scripted hand).")


def rom(
    more_logs: list[str] = _MORE_LOGS,
    subject: str = _SUBJECT, backend: str = _BACKEND, emg: str = _EMG,
    from_log: list[str] = _FROM_LOG, yes: bool = _YES, json_out: bool = _JSON,
    virtual_subject: str = _VIRTUAL, seed: int = _SEED, realtime: bool = _REALTIME,
    margin_deg: float = _MARGIN, duration: float = _ROM_S,
) -> None:
    """Measure the comfortable range of motion (device transparent, the therapist moves
    the leg) and save it, with a safety margin, to the profile after a prompt."""
    logs = _logs(from_log, more_logs)
    settings = _rom_settings(margin_deg, duration)
    run = _run(backend, emg, realtime, seed, yes, _settings(None, None))
    result = _step("rom", run, subject, logs, virtual_subject,
                   accept=_accept_rom(yes, json_out), rom_settings=settings)
    if json_out:
        emit_json(result.to_json())
    elif result.profile_path is None:
        stderr_console.print("not saved: the profile keeps its range of motion")
    else:
        show_path("profile", result.profile_path)


_INSTRUCTIONS = {
    "exo": "Step 1 of 4, exoskeleton: remove the subject; nothing may be attached to the "
           "exoskeleton.",
    "rom": "Step 2 of 4, range of motion: attach the subject. The exoskeleton goes "
           "transparent; move the relaxed leg slowly to the ends of its comfortable range.",
    "limb": "Step 3 of 4, limb: keep the subject attached. Ask them to relax.",
    "hte": "Step 4 of 4, human torque estimation: keep the subject attached. They will be "
           "asked to relax, assist and resist in turn.",
}


def all_steps(
    subject: str = _SUBJECT, backend: str = _BACKEND, emg: str = _EMG, yes: bool = _YES,
    json_out: bool = _JSON, virtual_subject: str = _VIRTUAL, seed: int = _SEED,
    realtime: bool = _REALTIME, trial_duration: float = _TRIAL_S,
    repetitions: int = _REPETITIONS, pause: float = _PAUSE,
) -> None:
    """Walk through exo, range of motion, limb and HTE calibration in order, with prompts."""
    from kneeaan.storage import ProfileStore
    from kneeaan.workflows.calibration import CalibrationInterrupted
    from kneeaan.workflows.virtual_subject import virtual_subject_for

    store = ProfileStore(app_state.home)
    profile = store.load_subject(subject)  # refuse early: no profile, bad ID
    # and before the exo step: no virtual subject for the steps with the subject attached
    virtual_subject_for(store, profile, virtual_subject, backend)
    run = _run(backend, emg, realtime, seed, yes, _settings(trial_duration, repetitions, pause))
    if not yes:
        run.accept = _accept_prompt(json_out)
    results = {}
    for step in ("exo", "rom", "limb", "hte"):
        while True:
            _notify(f"[bold]{_INSTRUCTIONS[step]}[/]")
            if not yes:
                Prompt.ask("Press Enter to start", console=stderr_console, default="",
                           show_default=False)
            try:
                result = _step(step, run, None if step == "exo" else subject, None,
                               virtual_subject, accept=_accept_rom(yes, json_out))
            except CalibrationInterrupted:
                raise
            except KneeaanError as err:
                _notify(f"[red]calibrate {step} failed:[/] {err}")
                if not yes and Confirm.ask(f"Repeat the {step} step?", console=stderr_console,
                                           default=True):
                    continue
                raise
            if step == "rom" and result.profile_path is None:
                continue  # the range was shown and declined: measure again
            if not json_out and yes and step != "rom":  # rom: shown by its accept
                _show(result)
            results[step] = result.to_json()
            break
    if json_out:
        emit_json({"subject_id": subject, "steps": results,
                   "profile_path": results["hte"]["profile_path"],
                   "device_profile_path": results["exo"]["profile_path"]})


_EXAMPLES = {
    "exo": ("kneeaan calibrate exo --yes",
            "kneeaan calibrate exo --from-log device/sessions/A.h5 device/sessions/B.h5 --json"),
    "rom": ("kneeaan calibrate rom --subject S1",
            "kneeaan calibrate rom --subject S1 --margin-deg 3 --yes --json"),
    "limb": ("kneeaan calibrate limb --subject S1 --virtual-subject paper-S1",
             "kneeaan calibrate limb --subject S1 --from-log subjects/S1/sessions/L.h5"),
    "hte": ("kneeaan calibrate hte --subject S1 --repetitions 6 --pause 8",
            "kneeaan calibrate hte --subject S1 --from-log subjects/S1/sessions/T.h5 --json"),
    "all": ("kneeaan calibrate all --subject S1",
            "kneeaan calibrate all --subject S1 --virtual-subject paper-S2 --yes --json"),
}


def register(app: typer.Typer) -> None:
    """Add ``kneeaan calibrate exo|rom|limb|hte|all`` to the root app."""
    calibrate_app = typer.Typer(help="Calibration: exoskeleton, range of motion, limb and "
                                "HTE identification (paper, Parametric Identification).",
                                no_args_is_help=True)
    for name, command in (("exo", exo), ("rom", rom), ("limb", limb), ("hte", hte),
                          ("all", all_steps)):
        calibrate_app.command(name, epilog=examples(*_EXAMPLES[name]))(command)
    app.add_typer(calibrate_app, name="calibrate")
