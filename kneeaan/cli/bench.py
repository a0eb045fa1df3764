"""``kneeaan bench``: benchmarks as subcommands (``mpc`` now; loop, intent, study later)."""

from __future__ import annotations

import os

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from kneeaan.cli.common import emit_json, examples, stderr_console
from kneeaan.errors import ConfigError, check_option

bench_app = typer.Typer(help="Measure speed and accuracy (numbers, not pass/fail).",
                        no_args_is_help=True)

#: The QP solvers ``bench mpc`` can compare (``MpcSettings.qp_solver``); the first listed
#: on the command line is the baseline of the ratio columns.
QP_SOLVERS = ("qrqp", "daqp")
PHASES = {"build": "building", "loop": "closed loop", "ipopt": "IPOPT reference solves"}


def _parse_intervals(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or any(v < 2 or v > 400 for v in values):
        raise ConfigError(f"--intervals: comma-separated integers in 2..400, got {text!r}")
    return values


def _parse_solvers(text: str) -> list[str]:
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise ConfigError(f"--solvers: comma-separated names of {', '.join(QP_SOLVERS)}, "
                          f"got {text!r}")
    for name in names:
        check_option("--solvers", name, QP_SOLVERS)
    return list(dict.fromkeys(names))


@bench_app.command("mpc", epilog=examples("kneeaan bench mpc",
                                          "kneeaan bench mpc --intervals 20 --ticks 2000 "
                                          "--json"))
def bench_mpc(
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
    ticks: int = typer.Option(10_000, "--ticks", help="Closed-loop ticks per horizon."),
    intervals: str = typer.Option("10,20,40,100", "--intervals",
                                  help="Shooting intervals N to measure, comma-separated."),
    solvers: str = typer.Option("qrqp,daqp", "--solvers",
                                help="QP solvers (MpcSettings.qp_solver) to run one after "
                                "the other in this run; the first is the ratios' baseline."),
    compare_every: int = typer.Option(500, "--compare-every",
                                      help="Re-solve with IPOPT every this many ticks."),
    phases: bool = typer.Option(False, "--phases",
                                help="Run each tick as the control law does (prepare "
                                "after the command, feedback, outputs) and time the "
                                "feedback, the tick's latency, apart."),
) -> None:
    """Warm-started closed-loop MPC solve times, tracking error, sub-optimality vs IPOPT."""
    from kneeaan.mpc import MpcSettings
    from kneeaan.mpc.benchmark import run_closed_loop

    if ticks < 100:
        raise ConfigError(f"--ticks must be >= 100, got {ticks}")
    if compare_every < 1:
        raise ConfigError(f"--compare-every must be >= 1, got {compare_every}")
    horizons = _parse_intervals(intervals)
    names = _parse_solvers(solvers)
    load_start = os.getloadavg()[0]
    results = []
    runs = [(n, name) for n in horizons for name in names]
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=stderr_console) as progress:
        overall = progress.add_task(f"MPC benchmark, {len(runs)} runs", total=len(runs))
        for n, name in runs:
            label = f"N={n} {name}"
            task = progress.add_task(label, total=ticks)
            def on_phase(phase, t=task, label=label):
                progress.update(t, description=f"{label}: {PHASES[phase]}")

            def on_compile(estimate_s, t=task, label=label):
                notice = f"compiling the MPC (once, ≈ {max(estimate_s, 1):.0f} s)"
                progress.console.print(f"{label}: {notice}")  # also without a terminal
                progress.update(t, description=f"{label}: {notice}")

            run = run_closed_loop(
                MpcSettings(intervals=n, qp_solver=name), ticks=ticks,
                compare_every=compare_every, on_phase=on_phase, on_compile=on_compile,
                progress=lambda done, t=task: progress.update(t, completed=done),
                phases=phases)
            progress.update(task, completed=ticks, visible=False)
            progress.advance(overall)
            results.append(run.summary())
    load = {"load_average_at_start": load_start, "load_average_at_end": os.getloadavg()[0],
            "cpu_count": os.cpu_count()}
    if json_out:
        emit_json({"benchmark": "mpc", "ticks": ticks, "solvers": names, **load,
                   "results": results})
        return
    base = {r["intervals"]: r for r in results if r["qp_solver"] == names[0]}
    base.update({r["intervals"]: r for r in results if r["intervals"] not in base})
    table = Table(title=f"MPC closed loop, {ticks} ticks (µs around the Python call); load "
                  f"{load_start:.1f} → {load['load_average_at_end']:.1f} on {os.cpu_count()} "
                  "CPUs")
    columns = ["N", "QP", "min", "median", "p99", "max", f"median/{names[0]}",
               f"p99/{names[0]}", "RMS err mrad", "fails", "max subopt", "IPOPT median"]
    if phases:
        columns[6:6] = ["feedback median", "feedback p99"]
    for col in columns:
        table.add_column(col, justify="right")
    for r in results:
        s, b = r["solve_us"], base[r["intervals"]]["solve_us"]
        row = [str(r["intervals"]), r["qp_solver"], f"{s['min']:.1f}",
               f"{s['median']:.1f}", f"{s['p99']:.1f}", f"{s['max']:.0f}",
               f"{s['median'] / b['median']:.2f}", f"{s['p99'] / b['p99']:.2f}",
               f"{r['rms_tracking_error_rad'] * 1e3:.2f}", str(r["failures"]),
               f"{r['suboptimality_max']:.1e}", f"{r['ipopt_us']['median']:.0f}"]
        if phases:
            f = r["feedback_us"]
            row[6:6] = [f"{f['median']:.1f}", f"{f['p99']:.1f}"]
        table.add_row(*row)
    from rich.console import Console
    Console().print(table)


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")
