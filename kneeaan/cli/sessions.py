"""``kneeaan sessions list|show|archive``: the session logs under the data root."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from kneeaan.cli.common import app_state, emit_json, examples

_STATUS_STYLE = {"completed": "green", "ended early": "yellow", "incomplete": "red",
                 "unreadable": "red"}


def list_logs(
    subject: str = typer.Option(None, "--subject", help="Only this subject's sessions."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """List sessions: date, subject, mode, condition, exercise, preset, duration, status,
    safety events and path (crashed logs are listed, marked incomplete)."""
    from kneeaan.workflows.sessions import list_sessions

    entries = list_sessions(app_state.home, subject)
    if json_out:
        emit_json({"home": app_state.home, "sessions": [e.as_dict() for e in entries]})
        return
    if not entries:
        print(f"no sessions under {app_state.home}" + (f" for {subject}" if subject else ""))
        return
    table = Table("date (UTC)", "subject", "mode", "cond.", "exercise", "preset",
                  "duration s", "status", "safety events", "path")
    table.columns[-1].no_wrap = True  # a path is copied from here: never broken
    for e in entries:
        style = _STATUS_STYLE.get(e.status, "")
        status = f"[{style}]{e.status}[/{style}]" if style else e.status
        table.add_row(e.date[:19].replace("T", " "), e.subject_id, e.mode, e.condition,
                      e.exercise, e.preset, f"{e.duration_s:.1f}", status,
                      str(e.safety_events), e.path if e.error is None else
                      f"{e.path} [red]{e.error}[/red]")
    Console(width=220).print(table)


def show(
    log: Path = typer.Argument(..., metavar="LOG", help="A session log (.h5)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Show one session: its catalogue entry, settings, summary metrics and events."""
    from kneeaan.storage import read_session_log
    from kneeaan.workflows.session_summary import summarize
    from kneeaan.workflows.sessions import describe

    data = read_session_log(log)
    entry = describe(log, data)
    summary = summarize(data.control, data.events) if data.n_ticks else None
    config = data.attrs.get("config") or {}
    settings = {k: config.get(k) for k in ("mode", "preset", "p_a", "p_s", "r_th",
                                           "adaptation", "rate_hz", "emg_rate_hz")}
    if json_out:
        emit_json({"session": entry.as_dict(), "settings": settings,
                   "preset_differences": data.attrs.get("preset_differences"),
                   "virtual_subject": data.attrs.get("virtual_subject"),
                   "summary": summary,
                   "events": [{"t_s": t, "kind": k, "message": m} for t, k, m in data.events]})
        return
    print(f"session {entry.path}")
    for name in ("date", "subject_id", "mode", "condition", "exercise", "preset", "backend",
                 "status", "end_reason", "safety_events", "ticks"):
        print(f"  {name}: {getattr(entry, name)}")
    print(f"  duration: {entry.duration_s:.2f} s")
    print("  settings: " + " ".join(f"{k}={v}" for k, v in settings.items()))
    if summary and summary.get("overall"):
        overall = summary["overall"]
        print(f"  tracking error median {overall['tracking_error_rad']['median']:.4f} rad; "
              f"R_h {overall['r_h']:.3g}; deadline misses {summary['deadline_misses']}")
    print(f"  events ({len(data.events)}):")
    for t_s, kind, message in data.events:
        print(f"    {t_s:9.3f} s  {kind:16s} {message}")


def archive(
    logs: list[Path] = typer.Argument(..., metavar="LOG...", help="Session logs to move."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Move session logs to <home>/archive/ (same relative path); nothing is deleted."""
    from kneeaan.workflows.sessions import archive as archive_logs

    moves = archive_logs(app_state.home, list(logs))
    if json_out:
        emit_json({"archived": [{"from": a, "to": b} for a, b in moves]})
        return
    for source, target in moves:
        print(f"{source} -> {target}")


def register(app: typer.Typer) -> None:
    """Add ``kneeaan sessions`` to the root app."""
    sessions_app = typer.Typer(help="Session logs: list, show, archive.", no_args_is_help=True)
    sessions_app.command("list", epilog=examples(
        "kneeaan sessions list", "kneeaan sessions list --subject S1 --json"))(list_logs)
    sessions_app.command("show", epilog=examples(
        "kneeaan sessions show subjects/S1/sessions/aan-EA-20261218T101500.h5"))(show)
    sessions_app.command("archive", epilog=examples(
        "kneeaan sessions archive subjects/S1/sessions/pd-R-20261201T090000.h5"))(archive)
    app.add_typer(sessions_app, name="sessions")
