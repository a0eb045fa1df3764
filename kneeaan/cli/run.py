"""``kneeaan run PROTOCOL.toml --subject ID``: execute a protocol's steps in order."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import typer
from rich.console import Group
from rich.panel import Panel
from rich.prompt import Confirm
from rich.text import Text

from kneeaan.cli.common import (
    app_state,
    choice_option,
    emit_json,
    examples,
    show_path,
    stderr_console,
)

EXAMPLES = examples(
    "kneeaan run protocols/quick-demo.toml --subject demo --virtual-subject paper-S1 --yes",
    "kneeaan run protocols/quick-demo.toml --subject demo --resume",
    "kneeaan run my-protocol.toml --subject P07 --backend hebi --emg lsl",
)


class ConsoleOperator:
    """The operator at the terminal: instructions in panels on stderr, prompts on stdin.

    Before a step that moves the leg: a prominent panel with its instruction and what will
    happen, then (after its prompt) a countdown of ``countdown_s`` seconds. While a session
    or calibration trial runs: the live view of ``kneeaan session`` when stderr is a
    terminal, else progress lines (a line per trial and at least every ``every_s`` s), so an
    unattended ``--yes`` run is never silent for long. With ``yes`` every question (also the
    calibration's "repeat these trials?") is answered yes; ``quiet`` shows nothing
    (``--json --yes``).
    """

    def __init__(self, *, yes: bool, quiet: bool, countdown_s: float = 0.0,
                 live: bool | None = None, every_s: float = 10.0):
        self.yes = yes
        self.quiet = quiet
        self.countdown_s = countdown_s
        self.live = sys.stderr.isatty() if live is None else live
        self.every_s = every_s
        self._view = None
        self._title = ""
        self._step_started = time.monotonic()

    # -- the live view of the running session
    def on_update(self, snap) -> None:
        """Show one live snapshot of the running session (``run_session``'s callback)."""
        if self.quiet:
            return
        if self._view is not None and snap.elapsed_s < self._view.last_elapsed_s - 1e-9:
            self._close_view()  # a new session of the same step (a repeat)
        if self._view is None:
            from kneeaan.cli.live import LiveView, ProgressLines

            if self.live:
                self._view = LiveView(stderr_console, self._title, on_trial=self._announce)
                self._view.__enter__()
            else:
                self._view = ProgressLines(self.notify_line, every_s=self.every_s)
        self._view.update(snap)

    def _announce(self, trial) -> None:
        if trial.is_pause:
            stderr_console.print(f"[bold yellow]⏸ {trial.announcement(trial.t0_s)}[/]")
        else:
            stderr_console.print(f"[bold cyan]▶ trial {trial.number}: {trial.instruction}[/]")

    def _close_view(self) -> None:
        view, self._view = self._view, None
        if view is not None and hasattr(view, "live"):
            view.__exit__(None, None, None)

    def close(self) -> None:
        """End the live view (the run is over)."""
        self._close_view()

    # -- the Operator protocol of kneeaan.workflows.runner
    def instruct(self, index: int, total: int, label: str, step) -> None:
        self._close_view()
        if self.quiet:
            return
        self._title = f"step {index}/{total} · {label}"
        self._step_started = time.monotonic()
        text = Text(step.instruction or "(no instruction)", style="bold")
        details = _what_happens(step)
        body = Group(text, Text(""), Text(details, style="dim")) if details else text
        stderr_console.print(Panel(body, title=f"[bold]STEP {index}/{total} · {label}[/]",
                                   title_align="left", border_style="bold magenta",
                                   padding=(1, 2)))

    def before_motion(self, index: int, total: int, label: str, step) -> None:
        """Count down before the leg moves; then mark the step's start."""
        self._close_view()
        if not self.quiet and self.countdown_s > 0:
            remaining = int(math.ceil(self.countdown_s))
            if self.live:
                with stderr_console.status("") as status:
                    for n in range(remaining, 0, -1):
                        status.update(f"[bold yellow]The leg starts moving in {n} s — "
                                      "keep clear of the exoskeleton[/]")
                        time.sleep(min(1.0, self.countdown_s - (remaining - n)))
            else:
                self.notify_line(f"the leg starts moving in {self.countdown_s:g} s")
                time.sleep(self.countdown_s)
        self._step_started = time.monotonic()
        self.notify_line(f"▶ step {index}/{total} ({label}) started")

    def step_done(self, index: int, record) -> None:
        """A line when a step ends (``run_protocol``'s ``on_step``)."""
        self._close_view()
        took = time.monotonic() - self._step_started
        self.notify_line(f"✓ step {index} ({record.label}): {record.status} in {took:.0f} s")

    def ask(self, question: str) -> bool:
        self._close_view()
        if self.yes:
            self.notify(f"{question} yes (--yes)")
            return True
        if not sys.stdin.isatty():
            answer = sys.stdin.readline().strip().lower()
            stderr_console.print(f"{question} [y/n]: {answer}")
            return answer in ("y", "yes")
        return Confirm.ask(question, console=stderr_console, default=True)

    def notify(self, message: str) -> None:
        self._close_view()
        self.notify_line(message)

    def notify_line(self, message: str) -> None:
        """One line on stderr (nothing when quiet), the live view left as it is."""
        if not self.quiet:
            stderr_console.print(message, highlight=False)

    def wait(self, seconds: float, reason: str) -> None:
        self._close_view()
        with stderr_console.status(f"{reason} ({seconds:g} s)"):
            time.sleep(seconds)


def _what_happens(step) -> str:
    """What a step will do, in a line or two (shown under its instruction)."""
    from kneeaan.report.digest import CONDITION_INSTRUCTIONS

    kind = step.kind
    if kind in ("exo-identification", "limb-identification"):
        who = "the exoskeleton alone" if kind == "exo-identification" else \
            "the relaxed subject attached"
        freqs = ", ".join(f"{f:g}" for f in step.frequencies_hz)
        return f"Identification with {who}: the knee follows a sine at {freqs} Hz."
    if kind == "hte-calibration":
        pause_s = step.resolved_pause_s
        pause = (f"a {pause_s:g} s pause before each but the first announces it" if pause_s
                 else "each announced as it starts")
        lines = [f"HTE calibration: {len(step.conditions)} conditions of {step.repetitions} "
                 f"repetitions, {pause} (its first cycle is for getting ready and is not "
                 "analysed):"]
        lines += [f"  {c}: {CONDITION_INSTRUCTIONS.get(c, c)}" for c in step.conditions]
        return "\n".join(lines)
    if kind == "session":
        duration = f"{step.duration_s:g} s" if step.duration_s else "the default length"
        return (f"Session: mode {step.mode}, condition {step.condition} "
                f"({CONDITION_INSTRUCTIONS.get(step.condition, step.condition)}), {duration}.")
    return ""


def _print_summary(result) -> None:
    from rich.table import Table

    table = Table(title=f"{result.manifest.protocol} · {result.manifest.subject_id}")
    for col in ("step", "status", "logs", "ext median e / R_h", "flex median e / R_h"):
        table.add_column(col)
    for rec in result.manifest.steps:
        phases = (rec.result or {}).get("phases") or {}
        cells = []
        for phase in ("extension", "flexion"):
            p = phases.get(phase)
            cells.append("" if not p else
                         f"{math.degrees(p['tracking_error_rad']['median']):+.1f}° / "
                         f"{p['r_h']:.2f}")
        table.add_row(rec.label, rec.status, "\n".join(rec.logs), *cells)
    stderr_console.print(table)
    show_path("manifest", result.manifest_path)
    print(result.manifest_path)


def run(
    protocol: str = typer.Argument(..., metavar="PROTOCOL.toml", help="Protocol file."),
    subject: str = typer.Option(..., "--subject", help="Subject ID."),
    yes: bool = typer.Option(False, "--yes", "-y", help="Answer every prompt with yes "
                             "(scripted use); pauses without a duration are skipped."),
    resume: bool = typer.Option(False, "--resume", help="Continue the newest run of this "
                                "protocol for the subject at its first unfinished step."),
    virtual_subject: str = typer.Option(None, "--virtual-subject", metavar="NAME|FILE",
                                        help="Simulated person (paper-S1|paper-S2|paper-S3 "
                                        "or a TOML file); creates the subject's profile if "
                                        "missing."),
    backend: str = choice_option("sim", "--backend", allowed=("sim", "hebi"),
                                 help="Actuator: the simulator or a HEBI module."),
    emg: str = choice_option("sim", "--emg", allowed=("sim", "lsl"),
                             help="EMG: simulated or a Lab Streaming Layer stream."),
    realtime: bool = typer.Option(None, "--realtime/--fast", help="Paced in real time, or "
                                  "unpaced. Default: unpaced on the simulator (a protocol's "
                                  "scripted steps take minutes; nobody is attached), always "
                                  "real time on hardware."),
    seed: int = typer.Option(0, "--seed", min=0,
                             help="Simulator seed of the first step (>= 0)."),
    report: bool = typer.Option(True, "--report/--no-report", help="After a complete run, "
                                "write the HTML report of its session steps."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object (manifest, "
                                  "every step's logs and results)."),
    countdown: float = typer.Option(None, "--countdown", metavar="S", help="Seconds counted "
                                    "down before each step moves the leg (default: 5 when "
                                    "paced, 0 unpaced)."),
) -> None:
    """Run a protocol's steps in order; record which step produced which log.

    Exit 130 when the operator stops the run (a declined prompt, Ctrl-C): --resume then
    continues at the first unfinished step.
    """
    from pydantic import ValidationError

    from kneeaan.config import format_validation_error
    from kneeaan.errors import ConfigError
    from kneeaan.workflows.protocol import load_protocol
    from kneeaan.workflows.runner import RunOptions, run_protocol

    loaded = load_protocol(protocol)
    paced = (backend != "sim") if realtime is None else realtime
    try:
        options = RunOptions(backend=backend, emg=emg, paced=paced,
                             virtual_subject=virtual_subject, seed=seed)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, "kneeaan run")) from None
    if not paced and backend != "sim":
        raise ConfigError(f"--fast (unpaced) runs only on the simulator backend 'sim', got "
                          f"backend {backend!r}")
    if countdown is not None and not (math.isfinite(countdown) and 0 <= countdown <= 60):
        raise ConfigError(f"--countdown must be between 0 and 60 s, got {countdown:g}")
    operator = ConsoleOperator(yes=yes, quiet=json_out and yes,
                               countdown_s=(5.0 if paced else 0.0) if countdown is None
                               else countdown)
    try:
        result = run_protocol(app_state.home, loaded, subject, options=options,
                              operator=operator, yes=yes, resume=resume,
                              on_step=operator.step_done)
    finally:
        operator.close()
    report_path = _write_report(result) if report else None
    if json_out:
        emit_json({**result.to_json(), "report": report_path})
    else:
        _print_summary(result)
        if report_path is not None:
            show_path("report", report_path)
            print(f"report: {report_path}")


def _write_report(result) -> Path | None:
    """Report of the session steps of a complete run, beside the run's manifest."""
    from kneeaan.report.build import build_report

    logs = [Path(log) for rec in result.manifest.steps if rec.kind == "session"
            and rec.status == "done" for log in rec.logs]
    if not result.manifest.complete or not logs:
        return None
    from kneeaan.storage import ProfileStore

    out_dir = result.manifest_path.parent.parent / "reports" / result.manifest_path.stem
    device = ProfileStore(app_state.home).load_device(missing_ok=True)
    return build_report(logs, out_dir,
                        device_profile=device.model_dump(mode="json")).html_path


def register(app: typer.Typer) -> None:
    """Add ``kneeaan run`` to the root app."""
    app.command("run", epilog=EXAMPLES)(run)
