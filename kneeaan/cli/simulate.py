"""``kneeaan simulate``: a virtual subject on the simulator, written as a session log."""

from __future__ import annotations

from pathlib import Path

import typer

from kneeaan.cli.common import app_state, choice_option, emit_json, examples, stderr_console
from kneeaan.config import CONDITIONS, MAX_SESSION_S

EXAMPLES = examples(
    "kneeaan simulate --virtual-subject paper-S2 --condition EA --duration 24",
    "kneeaan simulate --controller none --theta0 1.0 --out swing.h5 --json",
    "kneeaan simulate --sim-fault emg-dropout@4+2 --seed 3",
)


def simulate(
    virtual_subject: str = typer.Option(
        "paper-S1", "--virtual-subject",
        help="Built-in virtual subject (paper-S1, paper-S2, paper-S3) or a TOML file.",
    ),
    condition: str = choice_option("R", "--condition", allowed=CONDITIONS,
                                   help="The person's behaviour (any case)."),
    duration: float = typer.Option(12.0, "--duration", help="Length, s: more than 0, at "
                                   f"most {MAX_SESSION_S:g}."),
    controller: str = choice_option(
        "pd", "--controller", allowed=("pd", "none"),
        help="pd: PD tracking of the paper's sinusoid; none: free swing from --theta0.",
    ),
    seed: int = typer.Option(0, "--seed", min=0,
                             help="Seed (>= 0): the same seed gives the same data."),
    theta0: float = typer.Option(
        None, "--theta0",
        help="Initial knee angle, rad (default: the reference's start with pd, 0.5 with none).",
    ),
    kp: float = typer.Option(120.0, "--kp", help="PD proportional gain, N*m/rad."),
    kd: float = typer.Option(4.0, "--kd", help="PD derivative gain, N*m*s/rad."),
    sim_fault: list[str] = typer.Option(
        [], "--sim-fault",
        help="Inject a fault, KIND@SECONDS (to the end) or KIND@SECONDS+DURATION, before "
        "the end (emg-dropout, emg-saturation, encoder-nan, joint-limit); repeatable.",
    ),
    out: Path = typer.Option(
        None, "--out",
        help="Log file (default: <home>/simulations/<subject>-<condition>-<UTC time>.h5).",
    ),
    force: bool = typer.Option(False, "--force", help="Replace an existing --out file."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Simulate a virtual subject in one condition and write its HDF5 session log.

    Unpaced: the plant and the PD loop run as fast as the machine allows.
    """
    from rich.progress import Progress

    from kneeaan.errors import ConfigError, check_option
    from kneeaan.hardware.sim import load_virtual_subject, parse_fault_spec
    from kneeaan.workflows.simulate import CONTROLLERS, PdGains, default_log_path, run_simulation

    check_option("--condition", condition, CONDITIONS)
    check_option("--controller", controller, CONTROLLERS)
    if not 0 < duration <= MAX_SESSION_S:
        raise ConfigError(f"--duration: must be in (0, {MAX_SESSION_S:g}] s, got {duration!r}")
    if kp < 0 or kd < 0:
        raise ConfigError(f"--kp/--kd: gains must be >= 0, got kp={kp!r}, kd={kd!r}")
    faults = [parse_fault_spec(spec) for spec in sim_fault]
    subject = load_virtual_subject(virtual_subject)
    if out is None:
        out = default_log_path(app_state.home, subject.name, condition)
    elif out.exists() and not force:
        raise ConfigError(f"--out {out}: already exists (use --force to replace it)")

    with Progress(console=stderr_console, transient=True) as bar:
        task = bar.add_task(f"simulating {subject.name} {condition}", total=None)

        def progress(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        result = run_simulation(
            subject, condition, duration, out_path=out, controller=controller, seed=seed,
            theta0_rad=theta0, force=force, gains=PdGains(kp_nm_per_rad=kp, kd_nm_s_per_rad=kd),
            faults=faults, progress=progress,
        )
    if json_out:
        emit_json({"log": result.log_path, "virtual_subject": subject.name,
                   "condition": condition, "controller": controller, "seed": seed,
                   "duration_s": duration, "ticks": result.n_ticks, **result.summary})
    else:
        print(f"simulation log: {result.log_path}")


def register(app: typer.Typer) -> None:
    """Add ``kneeaan simulate`` to the app."""
    app.command("simulate", epilog=EXAMPLES)(simulate)
