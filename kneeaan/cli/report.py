"""``kneeaan report LOG.h5 ... [--out DIR] [--json]``."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import typer

from kneeaan.cli.common import app_state, emit_json
from kneeaan.errors import DataError


def report(
    logs: list[Path] = typer.Argument(..., help="Session logs (HDF5) to report on."),
    out: Path = typer.Option(None, "--out", help="Output folder (default: "
                             "<home>/reports/<UTC time>)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Metrics, figures and a self-contained HTML report of one or several sessions."""
    from kneeaan.report.build import build_report

    for path in logs:
        if not path.is_file():
            raise DataError(f"{path}: session log not found")
    if out is None:
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        out = app_state.home / "reports" / stamp
    from kneeaan.storage import ProfileStore

    device = ProfileStore(app_state.home).load_device(missing_ok=True)
    result = build_report(list(logs), out, device_profile=device.model_dump(mode="json"))
    if json_out:
        emit_json({"html": result.html_path, "json": result.json_path,
                   "figures": list(result.png_paths), "numbers": result.numbers})
    else:
        print(f"report: {result.html_path}")


def register(app: typer.Typer) -> None:
    app.command("report")(report)
