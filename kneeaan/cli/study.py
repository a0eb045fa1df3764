"""``kneeaan study [PROTOCOL]``: a protocol on a virtual cohort, reported beside the paper."""

from __future__ import annotations

from pathlib import Path

import typer

from kneeaan.cli.common import app_state, choice_option, emit_json, examples, stderr_console

DEFAULT_PROTOCOL = Path(__file__).resolve().parents[2] / "protocols" / "paper-study.toml"
DEFAULT_SUBJECTS = "paper-S1,paper-S2,paper-S3"


def study(
    protocol: str = typer.Argument(None, metavar="[PROTOCOL.toml]",
                                   help="Protocol file (default protocols/paper-study.toml)."),
    preset: str = choice_option("both", "--preset", allowed=("paper", "safe", "both"),
                                help="Presets of the sessions (calibration is shared)."),
    workers: int = typer.Option(2, "--workers", min=1, help="Processes of the local pool."),
    scheduler: str = typer.Option(None, "--scheduler", metavar="ADDRESS",
                                  help="Dask distributed scheduler (tcp://host:8786) instead "
                                  "of the local pool."),
    subjects: str = typer.Option(DEFAULT_SUBJECTS, "--subjects", metavar="NAME|FILE,...",
                                 help="Virtual subjects: built-in names or TOML files, comma "
                                 "separated."),
    draw: int = typer.Option(0, "--draw", help="Further subjects drawn around those given."),
    seed: int = typer.Option(0, "--seed", min=0,
                             help="Seed of the draws and of the simulator (>= 0)."),
    sweep: str = typer.Option(None, "--sweep", metavar="NAME=V1,V2,...",
                              help="Run the sessions per value of one controller parameter "
                              "(p_a, p_s, r_th), e.g. p_a=0,0.25,0.5,0.75,1, and report "
                              "whether it is a monotonic dial."),
    repeats: int = typer.Option(1, "--repeats", min=1, max=100,
                                help="Runs of every session (per preset and sweep value) "
                                "with different simulator seeds: the spread over seeds."),
    out: str = typer.Option(None, "--out", help="Report directory (default "
                            "<home>/studies/<stamp>-<protocol>/)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object (report "
                                  "paths, cohort numbers, claims, the dial's numbers)."),
    resume: str = typer.Option(None, "--resume", metavar="DIR",
                               help="Finish the study in DIR (its output folder) that was "
                               "stopped: its own settings, the finished tasks reused."),
) -> None:
    """Run a protocol on a virtual cohort (unpaced, in parallel) and report it.

    The output folder keeps the session logs (logs/<subject>/<preset>/) and every finished
    task, so a stopped study can be finished with --resume DIR.
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    from kneeaan.errors import ConfigError, check_option
    from kneeaan.report.study import build_study_report
    from kneeaan.storage.paths import unique_stamped_path
    from kneeaan.workflows.protocol import load_protocol
    from kneeaan.workflows.study import (
        StudySpec,
        draw_subjects,
        load_cohort,
        parse_sweep,
        run_study,
    )
    from kneeaan.workflows.study_state import StudyFolder

    check_option("--preset", preset, ("paper", "safe", "both"))
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    if resume is not None:
        given = [name for name, value, default in (
            ("PROTOCOL", protocol, None), ("--out", out, None), ("--preset", preset, "both"),
            ("--subjects", subjects, DEFAULT_SUBJECTS), ("--draw", draw, 0),
            ("--seed", seed, 0), ("--sweep", sweep, None), ("--repeats", repeats, 1))
            if value != default]
        if given:
            raise ConfigError(f"--resume takes the study's own settings; drop "
                              f"{', '.join(given)}")
        out_dir = Path(resume)
        spec = StudyFolder(out_dir).load_spec(StudySpec)
        loaded = spec.protocol
    else:
        loaded = load_protocol(protocol or DEFAULT_PROTOCOL)
        cohort = load_cohort(subjects.split(","))
        cohort += draw_subjects(cohort, draw, seed)
        spec = StudySpec(protocol=loaded,
                         subjects=tuple(s.model_dump(mode="json") for s in cohort),
                         presets=("paper", "safe") if preset == "both" else (preset,),
                         seed=seed, sweep=parse_sweep(sweep) if sweep else None,
                         repeats=repeats)
        if out is None:
            studies = app_state.home / "studies"
            studies.mkdir(parents=True, exist_ok=True)
            out_dir = unique_stamped_path(studies, lambda s: f"{s}-{loaded.name}")
        else:
            out_dir = Path(out)
            if out_dir.exists() and any(out_dir.iterdir()):
                raise ConfigError(f"--out {out_dir}: directory exists and is not empty; "
                                  "nothing was run (finish a stopped study with --resume)")

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=stderr_console, transient=json_out) as bar:
        task = bar.add_task(f"study {loaded.name}", total=None)

        def progress(done: int, total: int, label: str) -> None:
            bar.update(task, completed=done, total=total, description=label)

        try:
            result = run_study(spec, workers=workers, scheduler=scheduler, progress=progress,
                               out_dir=out_dir)
        except KeyboardInterrupt:
            bar.stop()
            stderr_console.print(f"study interrupted; the finished tasks and their logs "
                                 f"are kept: kneeaan study --resume {out_dir}")
            raise
    report = build_study_report(result, out_dir)
    payload = {"html_path": str(report.html_path), "json_path": str(report.json_path),
               "png_paths": [str(p) for p in report.png_paths],
               "wall_s": result["wall_s"], "sim_s": report.numbers["sim_s"],
               "claims": report.numbers["claims"], "cohort": report.numbers["cohort"],
               "dial": report.numbers["dial"]}
    if json_out:
        emit_json(payload)
        return
    for p, claims in report.numbers["claims"].items():
        held = sum(c["holds"] is True for c in claims)
        judged = sum(c["holds"] is not None for c in claims)
        unjudged = f" ({len(claims) - judged} not judged)" if judged < len(claims) else ""
        stderr_console.print(f"{p} preset: {held}/{judged} of the paper's claims "
                             f"hold{unjudged}")
    if report.numbers["dial"] is not None:
        stderr_console.print(report.numbers["dial"]["sentence"], markup=False)
    stderr_console.print(f"{report.numbers['sim_s']:.0f} s simulated in "
                         f"{result['wall_s']:.1f} s")
    print(report.html_path)


def register(app: typer.Typer) -> None:
    """Add ``kneeaan study`` to the root app."""
    app.command("study", epilog=examples(
        "kneeaan study",
        "kneeaan study protocols/paper-study.toml --preset paper --workers 2 --json",
        "kneeaan study protocols/dial-assist.toml --sweep p_a=0,0.25,0.5,0.75,1",
        "kneeaan study protocols/dial-resist.toml --repeats 4 --sweep p_s=0,0.5,1",
    ))(study)
