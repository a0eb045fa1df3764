"""``kneeaan session``: one controlled session for a subject (DESIGN §7)."""

from __future__ import annotations

import sys

import typer

from kneeaan.cli.common import (
    app_state,
    choice_option,
    emit_json,
    examples,
    show_path,
    stderr_console,
)
from kneeaan.config import CONDITIONS, MAX_SESSION_S
from kneeaan.control.modes import MODES
from kneeaan.control.realtime import parse_sim_fault
from kneeaan.errors import ConfigError

EXAMPLES = examples(
    "kneeaan session --subject S1 --mode aan --condition EA --duration 60",
    "kneeaan session --subject S1 --fast --json --sim-fault emg-dropout@2+1",
    "kneeaan session --subject S1 --backend hebi --emg lsl --preset safe",
)


def session(
    subject: str = typer.Option(..., "--subject", help="Subject ID (needs a profile)."),
    mode: str = choice_option(None, "--mode", allowed=MODES,
                              help="Controller mode, any case (default: the profile's)."),
    condition: str = choice_option("R", "--condition", allowed=CONDITIONS,
                                   help="The simulated person's behaviour, or the "
                                   "instruction on hardware (any case)."),
    duration: float = typer.Option(None, "--duration", help="Session length, s: more than "
                                   f"0, at most {MAX_SESSION_S:g} (default: the profile's "
                                   "exercise, else 24)."),
    rom_deg: str = typer.Option(None, "--rom-deg", metavar="MIN:MAX", help="Range of motion "
                                "of the exercise, degrees (default: the profile's, else "
                                "the paper's 11.5:68.8)."),
    period_s: float = typer.Option(None, "--period-s", help="Cycle period, s (default 4)."),
    shape: str = typer.Option(None, "--shape", metavar="sine|min-jerk|FILE.csv",
                              help="Reference shape: the paper's sine, minimum-jerk moves "
                              "between the ROM ends, or one cycle from a CSV file (time s, "
                              "angle deg)."),
    hold_s: float = typer.Option(None, "--hold-s", help="Hold at each end of a min-jerk "
                                 "cycle, s."),
    repetitions: int = typer.Option(None, "--repetitions", help="Number of cycles (instead "
                                    "of --duration)."),
    preset: str = choice_option(None, "--preset", allowed=("safe", "paper"),
                                help="Controller preset (default: the profile's)."),
    backend: str = choice_option("sim", "--backend", allowed=("sim", "hebi"),
                                 help="Actuator: the simulator or a HEBI module."),
    emg: str = choice_option("sim", "--emg", allowed=("sim", "lsl"),
                             help="EMG: simulated or a Lab Streaming Layer stream."),
    realtime: bool = typer.Option(True, "--realtime/--fast",
                                  help="Paced in real time (the default, also on the "
                                  "simulator: the live view then shows what a person would "
                                  "feel), or unpaced --fast (simulator only, for scripts)."),
    virtual_subject: str = typer.Option(None, "--virtual-subject",
                                        help="Simulated person: paper-S1|paper-S2|paper-S3 "
                                        "or a TOML file (default: the profile's)."),
    sim_fault: list[str] = typer.Option(None, "--sim-fault", help="KIND@SECONDS (to the end) "
                                        "or KIND@SECONDS+DURATION, repeatable, before the "
                                        "session's end: emg-dropout, emg-saturation, "
                                        "encoder-nan, joint-limit, solver-failure, overrun."),
    p_a: float = typer.Option(None, "--p-a", help="Assistance level pA in [0, 1]."),
    p_s: float = typer.Option(None, "--p-s", help="Safety level pS in [0, 1]."),
    r_th: float = typer.Option(None, "--r-th", help="Halting threshold R_th in [0, 1]."),
    adaptation: bool = typer.Option(None, "--adaptation/--no-adaptation",
                                    help="Trajectory halting on/off (default: profile)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Simulator seed (>= 0)."),
    hebi_family: str = typer.Option(None, "--hebi-family", help="HEBI family of the knee "
                                    "actuator (default: the device profile's [hebi])."),
    hebi_name: str = typer.Option(None, "--hebi-name", help="HEBI name of the knee actuator "
                                  "(default: the device profile's [hebi])."),
    lsl_name: str = typer.Option(None, "--lsl-name", help="LSL EMG stream name; any --lsl-* "
                                 "replaces the profile's [emg_stream] selection."),
    lsl_type: str = typer.Option(None, "--lsl-type", help="LSL EMG stream type (TMSi: EEG)."),
    lsl_source_id: str = typer.Option(None, "--lsl-source-id", help="LSL EMG source id."),
    on_emg_fault: str = choice_option(None, "--on-emg-fault", allowed=("passive", "stop"),
                                      help="On an EMG fault go on with the HTE off "
                                      "(passive, the default) or safe-stop."),
    lsl_outlet: bool = typer.Option(None, "--lsl-outlet/--no-lsl-outlet",
                                    help="Publish the controller's state and events on LSL "
                                    "(default: the device profile's lsl_outlet)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object (log path "
                                  "and summary metrics) and no live view."),
) -> None:
    """Run one controlled session and log it under subjects/<ID>/sessions/.

    Exit 0 when the plan ran to its end, 1 when the safety supervisor ended it (the JSON
    object is still printed), 130 on Ctrl-C or SIGTERM (safe stop, the log is closed).
    """
    from pydantic import ValidationError

    from kneeaan.config import format_validation_error
    from kneeaan.workflows.session import DeviceSelection, SessionRequest, run_subject_session

    faults = tuple(parse_sim_fault(text) for text in (sim_fault or ()))
    exercise = exercise_prescription(rom_deg, period_s, shape, hold_s, repetitions)
    try:
        devices = DeviceSelection(hebi_family=hebi_family, hebi_name=hebi_name,
                                  lsl_name=lsl_name, lsl_type=lsl_type,
                                  lsl_source_id=lsl_source_id)
        request = SessionRequest(
            subject_id=subject, mode=mode, condition=condition, duration_s=duration,
            exercise=exercise,
            preset=preset, backend=backend, emg=emg, paced=realtime,
            virtual_subject=virtual_subject, faults=faults, p_a=p_a, p_s=p_s, r_th=r_th,
            adaptation=adaptation, seed=seed, devices=devices, on_emg_fault=on_emg_fault,
            lsl_outlet=lsl_outlet)
    except ValidationError as err:
        message = format_validation_error(err, "kneeaan session")
        for field, option in (("duration_s", "--duration"), ("p_a", "--p-a"),
                              ("p_s", "--p-s"), ("r_th", "--r-th"),
                              ("hebi_family", "--hebi-family"), ("hebi_name", "--hebi-name"),
                              ("lsl_name", "--lsl-name"), ("lsl_type", "--lsl-type"),
                              ("lsl_source_id", "--lsl-source-id")):
            message = message.replace(f"{field}:", f"{option}:")
        raise ConfigError(message) from None

    show_live = not json_out and sys.stderr.isatty()
    title = f"{subject} · {request.mode or 'profile mode'} · {condition}"
    if show_live:
        from kneeaan.cli.live import LiveView

        with LiveView(stderr_console, title) as view:
            result = run_subject_session(app_state.home, request, on_update=view.update)
    else:  # no live view: still say when a first build of the MPC holds up the start
        from kneeaan.cli.live import CompileNotice

        notice = None if json_out else CompileNotice(
            lambda line: stderr_console.print(line, highlight=False))
        result = run_subject_session(app_state.home, request, on_update=notice)

    payload = {"log_path": str(result.log_path), "completed": result.completed,
               "end_reason": result.end_reason, "ticks": result.ticks, "rows": result.rows,
               "summary": result.summary}
    if json_out:
        emit_json(payload)
    else:
        s = result.summary
        show_path("log", result.log_path)
        stderr_console.print(f"ended: {result.end_reason}; {result.rows} rows; deadline "
                             f"misses {s['deadline_misses']}; faults {len(s['faults'])}")
        print(result.log_path)
    if result.interrupted:
        stderr_console.print(f"kneeaan: interrupted ({result.interrupted}): safe stop, log "
                             f"closed at {result.log_path}", highlight=False)
        raise typer.Exit(130)
    if not result.completed:
        raise typer.Exit(1)


_EXERCISE_OPTIONS = {"rom_deg": "--rom-deg", "period_s": "--period-s", "shape": "--shape",
                     "hold_s": "--hold-s", "repetitions": "--repetitions"}


def parse_rom_deg(text: str | None) -> tuple[float, float] | None:
    """``--rom-deg MIN:MAX`` as two floats, degrees (``ConfigError`` when malformed)."""
    if text is None:
        return None
    low, sep, high = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return float(low), float(high)
    except ValueError:
        raise ConfigError(f"--rom-deg must be MIN:MAX in degrees (e.g. 15:80), got "
                          f"{text!r}") from None


def exercise_prescription(rom_deg: str | None, period_s: float | None, shape: str | None,
                          hold_s: float | None, repetitions: int | None):
    """The exercise options as an ``ExercisePrescription`` (a CSV path made absolute from
    the current directory); errors name the option."""
    from pathlib import Path

    from kneeaan.config import validate
    from kneeaan.exercise import ExercisePrescription

    if shape is not None and shape.lower().endswith(".csv"):
        shape = str(Path(shape).resolve())
    data = {"rom_deg": parse_rom_deg(rom_deg), "period_s": period_s, "shape": shape,
            "hold_s": hold_s, "repetitions": repetitions}
    try:
        return validate(ExercisePrescription, data, "kneeaan session")
    except ConfigError as err:
        message = str(err).replace("Value error, ", "")
        for field, option in _EXERCISE_OPTIONS.items():
            message = message.replace(f"{field}:", f"{option}:")
        raise ConfigError(message) from None


def register(app: typer.Typer) -> None:
    """Add ``kneeaan session`` to the root app."""
    app.command("session", epilog=EXAMPLES)(session)
