"""The live view of a running session on stderr (rich): what the therapist watches.

θ vs θr, τe, τ̂h, μA/μS/m, the mode, deadline misses and elapsed/remaining time with a
progress bar, refreshed about ten times a second from :class:`kneeaan.session.LiveSnapshot`.
"""

from __future__ import annotations

import math

from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from kneeaan.session import LiveSnapshot, dominant_mode


def _fmt(value: float, unit: str, width: int = 7, digits: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "—".rjust(width) + f" {unit}"
    return f"{value:{width}.{digits}f} {unit}"


class LiveView:
    """Context manager rendering session snapshots on a stderr console.

    Parameters
    ----------
    console : rich.console.Console
        Where to draw (stderr).
    title : str
        Shown above the table (subject, mode, condition).
    """

    def __init__(self, console: Console, title: str):
        self.console = console
        self.title = title
        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                 TextColumn("{task.fields[elapsed]} / {task.fields[planned]}"),
                                 TimeRemainingColumn(), console=console)
        self.task = self.progress.add_task("session", total=1.0, elapsed="0.0 s",
                                           planned="")
        self.live = Live(self._render(None), console=console, refresh_per_second=10,
                         transient=False)

    def __enter__(self) -> LiveView:
        self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.live.__exit__(*exc)

    def update(self, snap: LiveSnapshot) -> None:
        """Redraw from one snapshot (the ``on_update`` callback of ``run_session``)."""
        self.progress.update(self.task, total=max(snap.total_s, 1e-9),
                             completed=min(snap.elapsed_s, snap.total_s),
                             elapsed=f"{snap.elapsed_s:.1f} s",
                             planned=f"{snap.total_s:.1f} s",
                             description="stopping" if snap.stopping else "session")
        self.live.update(self._render(snap))

    def _render(self, snap: LiveSnapshot | None):
        table = Table(title=self.title, show_header=False, box=None, pad_edge=False)
        table.add_column(justify="right", style="bold")
        table.add_column()
        table.add_column(justify="right", style="bold")
        table.add_column()
        if snap is None or snap.record is None:
            table.add_row("status", "starting the controller…", "", "")
            return Group(table, self.progress)
        r = snap.record
        c = snap.counters
        err = float(r["theta"]) - float(r["theta_ref"])
        table.add_row("θ", _fmt(float(r["theta"]), "rad"), "θr", _fmt(float(r["theta_ref"]),
                      "rad"))
        table.add_row("error θ−θr", _fmt(err, "rad"), "θ̇", _fmt(float(r["theta_dot"]),
                      "rad/s"))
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
        return Group(table, self.progress)
