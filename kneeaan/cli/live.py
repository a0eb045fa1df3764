"""What the therapist watches while the leg moves (rich, on stderr).

:class:`LiveView` redraws about ten times a second from
:class:`kneeaan.workflows.session.LiveSnapshot`:
θ vs θr (degrees, the unit of the user interface), τe, τ̂h, μA/μS/m, the mode, deadline
misses, elapsed/remaining time with a progress bar and, when the session runs several trials
(calibrations), a panel announcing the current one ("Extension assist: push up with the
robot") with the time left in it; during a pause between trials the panel announces the
next one with a countdown ("Next: Extension assist — push up with the robot, in 3 s").
:class:`ProgressLines` is the same information as plain lines for a log file or an
unattended run (a line per trial and per pause, and at least every ``every_s`` seconds).
Both learn of a new trial or pause from its ``trial-start`` event
(:func:`kneeaan.control.plan.parse_segment_message`). Before the first tick, a controller
compiling its MPC (a cold cache: tens of seconds) is announced by all three, as ``kneeaan
bench`` does: "compiling the MPC (once, ≈ 40 s)" (:class:`CompileNotice` alone when there
is no live view).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from kneeaan.control.plan import parse_segment_message
from kneeaan.report.digest import CONDITION_INSTRUCTIONS, next_condition_announcement
from kneeaan.workflows.session import LiveSnapshot, dominant_mode


def _fmt(value: float, unit: str, width: int = 7, digits: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "—".rjust(width) + f" {unit}"
    return f"{value:{width}.{digits}f} {unit}"


def _deg(value) -> float:
    return math.degrees(float(value))


def compile_notice(estimate_s: float) -> str:
    """The line announcing a first build of the MPC (its estimated time, s)."""
    return f"compiling the MPC (once, ≈ {max(estimate_s, 1):.0f} s)"


class CompileNotice:
    """An ``on_update`` callback that only announces a first build of the MPC (a line per
    session that compiles), for runs without a live view.

    Parameters
    ----------
    write : callable(str)
        Prints one line.
    """

    def __init__(self, write: Callable[[str], None]):
        self.write = write

    def __call__(self, snap: LiveSnapshot) -> None:
        if snap.compile_estimate_s > 0:
            self.write(compile_notice(snap.compile_estimate_s))


class Trial:
    """The trial (or pause) a session is in, as its ``trial-start`` event told.

    Attributes
    ----------
    number : int
        1-based count of the trials seen in this session (a pause: the number of the
        trial it leads to).
    t0_s : float
        Session time of its start, s.
    label, condition : str
    next_condition : str or None
        A pause: the condition of the trial after it; None for a trial.
    duration_s : float
        Planned length, s (NaN when the event does not say).
    """

    def __init__(self, number: int, t0_s: float, fields: dict):
        self.number = number
        self.t0_s = t0_s
        self.label = str(fields.get("label", ""))
        self.condition = str(fields.get("condition", ""))
        self.next_condition = str(fields["next"]) if "next" in fields else None
        duration = fields.get("duration_s")
        self.duration_s = float(duration) if isinstance(duration, float) else math.nan
        frequency = fields.get("frequency_hz")
        self.frequency_hz = float(frequency) if isinstance(frequency, float) else math.nan

    @property
    def is_pause(self) -> bool:
        """True for a pause between trials (its event names the next condition)."""
        return self.next_condition is not None

    def announcement(self, elapsed_s: float) -> str:
        """What to show at session time ``elapsed_s``: a pause's countdown to the next
        condition, else :attr:`instruction`."""
        if self.is_pause:
            return next_condition_announcement(self.next_condition, self.left_s(elapsed_s))
        return self.instruction

    @property
    def instruction(self) -> str:
        """The announcement: the condition's instruction (HTE, sessions), or the trial's
        name and frequency (identification trials, e.g. ``exo-0.25Hz``)."""
        if self.label in ("", self.condition, f"hte-{self.condition}"):
            return CONDITION_INSTRUCTIONS.get(self.condition, self.condition)
        if math.isfinite(self.frequency_hz):
            return f"{self.label}: the knee follows a {self.frequency_hz:g} Hz sine"
        return self.label

    def left_s(self, elapsed_s: float) -> float:
        """Time left in this trial at session time ``elapsed_s``, s."""
        return max(self.t0_s + self.duration_s - elapsed_s, 0.0)


class TrialTracker:
    """Follows the trials and pauses of one session from its snapshots' recent events."""

    def __init__(self) -> None:
        self.current: Trial | None = None
        self._seen: set[float] = set()
        self._trials = 0

    def update(self, snap: LiveSnapshot) -> list[Trial]:
        """The trials and pauses that started since the last snapshot, in order (a short
        pause may start and end between two snapshots of an unpaced run)."""
        new = []
        for t_s, kind, message in snap.recent_events:
            if kind == "trial-start" and t_s not in self._seen:
                self._seen.add(t_s)
                fields = parse_segment_message(message)
                if "next" not in fields:
                    self._trials += 1
                new.append(Trial(self._trials + ("next" in fields), t_s, fields))
        if new:
            self.current = new[-1]
        return new

    def several(self, snap: LiveSnapshot) -> bool:
        """True when the plan holds more than the current trial (worth announcing)."""
        trial = self.current
        return trial is not None and (trial.number > 1 or trial.is_pause or (
            math.isfinite(trial.duration_s) and snap.total_s > trial.duration_s + 1e-6))


class LiveView:
    """Context manager rendering session snapshots on a stderr console.

    Parameters
    ----------
    console : rich.console.Console
        Where to draw (stderr).
    title : str
        Shown above the table (subject, mode, condition).
    on_trial : callable(Trial), optional
        Called when a new trial or pause starts (``kneeaan run`` prints a line that stays).
    """

    def __init__(self, console: Console, title: str,
                 on_trial: Callable[[Trial], None] | None = None):
        self.console = console
        self.title = title
        self.on_trial = on_trial
        self.trials = TrialTracker()
        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                 TextColumn("{task.fields[elapsed]} / {task.fields[planned]}"),
                                 TimeRemainingColumn(), console=console)
        self.task = self.progress.add_task("session", total=1.0, elapsed="0.0 s",
                                           planned="")
        self.live = Live(self._render(None), console=console, refresh_per_second=10,
                         transient=False)
        self.last_elapsed_s = -math.inf

    def __enter__(self) -> LiveView:
        self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.live.__exit__(*exc)

    def update(self, snap: LiveSnapshot) -> None:
        """Redraw from one snapshot (the ``on_update`` callback of ``run_session``)."""
        self.last_elapsed_s = snap.elapsed_s
        if snap.compile_estimate_s > 0:  # a line that stays, above the live display
            self.console.print(compile_notice(snap.compile_estimate_s), highlight=False)
        for new in self.trials.update(snap):
            if self.on_trial is not None and self.trials.several(snap):
                self.on_trial(new)
        self.progress.update(self.task, total=max(snap.total_s, 1e-9),
                             completed=min(snap.elapsed_s, snap.total_s),
                             elapsed=f"{snap.elapsed_s:.1f} s",
                             planned=f"{snap.total_s:.1f} s",
                             description="stopping" if snap.stopping else "session")
        self.live.update(self._render(snap))

    def _announcement(self, snap: LiveSnapshot):
        trial = self.trials.current
        if trial is None or not self.trials.several(snap):
            return None
        if trial.is_pause:
            return Panel(f"[bold]{trial.announcement(snap.elapsed_s)}[/]\nthe leg rests; "
                         "get ready", border_style="yellow",
                         title=f"pause before trial {trial.number}", title_align="left")
        left = trial.left_s(snap.elapsed_s)
        tail = f"{left:.0f} s left in this trial" if math.isfinite(left) else ""
        return Panel(f"[bold]{trial.instruction}[/]\n{tail}", border_style="cyan",
                     title=f"trial {trial.number}", title_align="left")

    def _render(self, snap: LiveSnapshot | None):
        table = Table(title=self.title, show_header=False, box=None, pad_edge=False)
        table.add_column(justify="right", style="bold")
        table.add_column()
        table.add_column(justify="right", style="bold")
        table.add_column()
        if snap is None or snap.record is None:
            status = (compile_notice(snap.compile_estimate_s) + "…" if snap is not None
                      and snap.compile_estimate_s > 0 else "starting the controller…")
            table.add_row("status", status, "", "")
            return Group(table, self.progress)
        r = snap.record
        c = snap.counters
        err = _deg(r["theta"]) - _deg(r["theta_ref"])
        table.add_row("θ", _fmt(_deg(r["theta"]), "°", digits=1), "θr",
                      _fmt(_deg(r["theta_ref"]), "°", digits=1))
        table.add_row("error θ−θr", _fmt(err, "°", digits=2), "θ̇",
                      _fmt(_deg(r["theta_dot"]), "°/s", digits=1))
        table.add_row("τe", _fmt(float(r["tau_e"]), "N·m", digits=2), "τ̂h",
                      _fmt(float(r["tau_h_hat"]), "N·m", digits=2))
        table.add_row("μA", _fmt(float(r["mu_a"]), "", digits=2), "μS",
                      _fmt(float(r["mu_s"]), "", digits=2))
        table.add_row("m", _fmt(float(r["mode_weight"]), "", digits=2), "mode",
                      f"{snap.mode} → {dominant_mode(r)}")
        table.add_row("deadline misses", f"{c.get('late_ticks', 0)} of {c.get('ticks', 0)}",
                      "overruns", str(c.get("overrun_ticks", 0)))
        if c.get("records_dropped"):
            table.add_row("records dropped", str(c["records_dropped"]), "", "")
        for t_s, kind, message in snap.recent_events[-3:]:
            table.add_row(f"{t_s:6.2f} s", f"[yellow]{kind}[/] {message[:70]}", "", "")
        panel = self._announcement(snap)
        return Group(*(() if panel is None else (panel,)), table, self.progress)


class ProgressLines:
    """The live view as plain lines (stderr not a terminal, unattended runs).

    A line when a trial of a multi-trial session starts, one when a pause between its
    trials starts (the next condition with the countdown), and one at least every ``every_s``
    seconds of wall time with the session time run, the mode and the deadline misses.

    Parameters
    ----------
    write : callable(str)
        Prints one line.
    every_s : float
        Longest wall-clock gap between two lines while a session runs, s.
    clock : callable() -> float
        Monotonic clock, s (tests pass their own).
    """

    def __init__(self, write: Callable[[str], None], every_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic):
        self.write = write
        self.every_s = every_s
        self.clock = clock
        self.trials = TrialTracker()
        self._last_line = clock()
        self.last_elapsed_s = -math.inf

    def update(self, snap: LiveSnapshot) -> None:
        """Print what is due for this snapshot (the ``on_update`` callback)."""
        self.last_elapsed_s = snap.elapsed_s
        now = self.clock()
        if snap.compile_estimate_s > 0:
            self.write(f"  {compile_notice(snap.compile_estimate_s)}")
            self._last_line = now
            return
        announced = False
        for new in self.trials.update(snap):
            if self.trials.several(snap):
                self.write(f"  {new.announcement(new.t0_s)}" if new.is_pause else
                           f"  trial {new.number}: {new.instruction}")
                announced = True
        if announced:
            self._last_line = now
        elif now - self._last_line >= self.every_s:
            share = 100.0 * snap.elapsed_s / snap.total_s if snap.total_s > 0 else 0.0
            c = snap.counters
            mode = dominant_mode(snap.record) if snap.record is not None else "starting"
            self.write(f"  {snap.elapsed_s:.1f} / {snap.total_s:.1f} s ({share:.0f} %), "
                       f"mode {snap.mode} → {mode}, deadline misses {c.get('late_ticks', 0)}")
            self._last_line = now
