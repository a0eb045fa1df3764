"""Run the installed ``kneeaan`` console script in a subprocess, as a user's shell does.

``run_kneeaan(home, *args)`` returns a :class:`Completed` with the exit code, stdout and
stderr, and checks nothing; the helpers ``assert_no_traceback`` and ``assert_one_line_error``
state the CLI contract (DESIGN §7: bad input exits 2 with one line on stderr, no traceback).

``busy_cores()`` is a context manager that keeps one spinning process on each core, for
the tests that must pass on a loaded machine.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

#: The console script that ``pip install`` put beside the interpreter running the tests.
KNEEAAN = Path(sys.executable).with_name("kneeaan")


@dataclass(frozen=True)
class Completed:
    """What one run of the console script gave."""

    code: int
    stdout: str
    stderr: str


def kneeaan_command(home, *args) -> list[str]:
    """The argv of ``kneeaan --home HOME ARGS`` (``home`` None: no ``--home``)."""
    head = [str(KNEEAAN)] if home is None else [str(KNEEAAN), "--home", str(home)]
    return [*head, *map(str, args)]


def run_kneeaan(home, *args, timeout: float = 300.0, stdin: str | None = None,
                env: dict[str, str] | None = None) -> Completed:
    """Run ``kneeaan --home HOME ARGS`` to its end; the exit code and output."""
    full_env = {**os.environ, **(env or {})}
    done = subprocess.run(kneeaan_command(home, *args), capture_output=True, text=True,
                          timeout=timeout, input=stdin, env=full_env)
    return Completed(done.returncode, done.stdout, done.stderr)


def run_protocol_text(home, folder, text: str, *args, timeout: float = 300.0,
                      env: dict[str, str] | None = None) -> Completed:
    """``kneeaan run`` of the protocol ``text`` (written to ``folder``) for subject S1, made
    from the virtual subject paper-S1 first; further ``args`` after ``--subject S1``."""
    made = run_kneeaan(home, "subject", "new", "S1", "--from-virtual", "paper-S1")
    assert made.code == 0, made.stderr
    protocol = Path(folder) / "protocol.toml"
    protocol.write_text(text)
    return run_kneeaan(home, "run", protocol, "--subject", "S1", *args, timeout=timeout,
                       env=env)


def start_kneeaan(home, *args, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start ``kneeaan --home HOME ARGS`` in its own process group (for signal tests)."""
    return subprocess.Popen(kneeaan_command(home, *args), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, **(env or {})})


def assert_no_traceback(result: Completed) -> None:
    """No Python traceback reached the user."""
    for stream in (result.stdout, result.stderr):
        assert "Traceback (most recent call last)" not in stream, stream


def assert_one_line_error(result: Completed, *, code: int = 2, mentions: str = "") -> None:
    """A bad-input answer: exit ``code``, one non-empty line on stderr naming ``mentions``."""
    assert result.code == code, (result.code, result.stdout, result.stderr)
    assert_no_traceback(result)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert mentions.lower() in lines[0].lower(), lines[0]


def _spin() -> None:  # pragma: no cover - runs in the busy child processes
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    while True:
        pass


@contextlib.contextmanager
def busy_cores(n: int | None = None):
    """Keep ``n`` (default: every core) processes spinning while the block runs."""
    count = n if n is not None else (os.cpu_count() or 2)
    ctx = multiprocessing.get_context("spawn")
    workers = [ctx.Process(target=_spin, daemon=True) for _ in range(count)]
    for worker in workers:
        worker.start()
    time.sleep(0.2)
    try:
        yield count
    finally:
        for worker in workers:
            worker.terminate()
        for worker in workers:
            worker.join(5)


@contextlib.contextmanager
def tmpfs(mount_point: Path, options: str, why: str):
    """Mount a tmpfs with ``options`` on ``mount_point`` (created) for the block; skips the
    test, naming ``why`` and the reason, where mounting is not allowed (it needs root)."""
    import pytest

    mount_point.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(mount_point)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount {why} here (needs root): {done.stderr.strip()}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)
