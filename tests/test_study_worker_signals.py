"""A study stops on its signals even when one lands in a finaliser
(``kneeaan.workflows.study_state``: ``worker_initializer`` in a local worker,
``sigterm_as_interrupt`` in the main process).

Seen once in a full run of tests/test_study_resume.py: the main process's SIGTERM reached a
worker while the garbage collector ran ``SharedMemory.__del__``; Python swallowed the
``SystemExit``, printed "Exception ignored in ..." with a traceback to the terminal, and
the worker ran on.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap

import pytest

#: A process whose stop arrives while an object's finaliser runs. argv: the role (worker,
#: main), the signal, and "default-hook" to put Python's own unraisable hook back.
SCRIPT = textwrap.dedent("""
    import contextlib, signal, sys, time
    from kneeaan.workflows.study_state import sigterm_as_interrupt, worker_initializer

    role, signum, hook = sys.argv[1], getattr(signal, sys.argv[2]), sys.argv[3]
    if role == "worker":
        worker_initializer()
        block = contextlib.nullcontext()
    else:
        block = sigterm_as_interrupt()

    class Finalised:
        def __del__(self):
            signal.raise_signal(signum)
            for _ in range(10000):  # the handler runs here, inside the finaliser
                pass

    try:
        with block:
            if hook == "default-hook":
                sys.unraisablehook = sys.__unraisablehook__
            Finalised()  # dropped at once: its finaliser runs now
            print("past-the-finaliser", flush=True)
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                time.sleep(0.001)
            print("ran-on", flush=True)
    except KeyboardInterrupt as exc:
        print("interrupted", type(exc).__name__, flush=True)
    finally:
        print("unwound", flush=True)
""")


def _run(role: str, signame: str, hook: str = "study-hook") -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", SCRIPT, role, signame, hook],
                          capture_output=True, text=True, timeout=60)


def _quiet(proc: subprocess.CompletedProcess) -> None:
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr, (
        proc.stderr)


def test_a_worker_stop_swallowed_in_a_finaliser_is_delivered_again():
    proc = _run("worker", "SIGTERM")
    assert proc.returncode == 128 + signal.SIGTERM, (proc.returncode, proc.stderr)
    assert proc.stdout.split() == ["past-the-finaliser", "unwound"], proc.stdout
    _quiet(proc)


@pytest.mark.parametrize(("signame", "kind"), [("SIGINT", "KeyboardInterrupt"),
                                               ("SIGTERM", "TerminatedInterrupt")])
def test_the_main_process_stop_swallowed_in_a_finaliser_is_delivered_again(signame, kind):
    proc = _run("main", signame)
    assert proc.returncode == 0, (proc.returncode, proc.stderr)
    assert proc.stdout.split() == ["past-the-finaliser", "interrupted", kind, "unwound"], (
        proc.stdout)
    _quiet(proc)


@pytest.mark.parametrize("role", ["worker", "main"])
def test_without_the_hook_python_swallows_the_stop(role):
    """The case the hook is for: with Python's own hook the process prints a traceback and
    runs on (so the tests above can fail)."""
    proc = _run(role, "SIGTERM", "default-hook")
    assert "Exception ignored" in proc.stderr, proc.stderr
    assert proc.stdout.split() == ["past-the-finaliser", "ran-on", "unwound"], proc.stdout
