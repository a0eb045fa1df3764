"""Run the kneeaan CLI in-process against a given data root.

For module-scoped homes and helpers (the function-scoped ``cli`` fixture of conftest also
captures the output).
"""

from kneeaan.cli import main


def run_cli(home, *args) -> int:
    """``kneeaan --home HOME ARGS`` in-process; the exit code (0 on success)."""
    try:
        main(["--home", str(home), *args])
    except SystemExit as done:
        return done.code or 0
    return 0
