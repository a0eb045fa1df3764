"""A study's output folder as its state: the spec, the finished tasks, the session logs.

Layout (``kneeaan study --out DIR``)::

    DIR/study-spec.json                  what the study runs (StudySpec JSON)
    DIR/tasks/<task>.json                the output of every finished task
    DIR/logs/<subject>/<preset>/...h5    its session logs ("calibration" for calibration
                                         steps), named step<NN>[-<sweep>]-<log name>

Every finished task is saved as it finishes (written to a temporary file and renamed), so
a study stopped by Ctrl-C, a timeout or a crash keeps what it did and ``kneeaan study
--resume DIR`` runs only the rest. Also here: how an interrupted study stops its local
worker processes so that every shared-memory block and semaphore is released.
"""

from __future__ import annotations

import _thread
import contextlib
import json
import os
import shutil
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path

from pydantic import ValidationError

from kneeaan.errors import ConfigError

SPEC_FILE = "study-spec.json"
TASKS_DIR = "tasks"
LOGS_DIR = "logs"
#: Folder of the logs of calibration steps (sessions use their preset's name).
CALIBRATION_FOLDER = "calibration"
#: Seconds a worker gets to clean up after SIGTERM before it is killed.
WORKER_EXIT_S = 10.0


def safe_name(name: str) -> str:
    """``name`` with every character other than letters, digits, ``-`` and ``_`` as ``_``."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def task_stem(subject: int, position: int, preset: str | None, value: float | None,
              repeat: int = 0) -> str:
    """File stem of one task's saved output (its key, readable)."""
    stem = f"s{subject:03d}-step{position + 1:02d}-{preset or CALIBRATION_FOLDER}"
    stem = stem if value is None else f"{stem}-{value!r}"
    return stem if not repeat else f"{stem}-repeat{repeat + 1}"


class StudyFolder:
    """The state kept in a study's output folder ``root`` (see the module docstring)."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)

    @property
    def spec_path(self) -> Path:
        return self.root / SPEC_FILE

    def save_spec(self, spec_json: str) -> None:
        """Write the study's spec (``StudySpec.model_dump_json()``) once, at its start."""
        self.root.mkdir(parents=True, exist_ok=True)
        _write_atomic(self.spec_path, spec_json)

    def load_spec(self, spec_type):
        """The spec a study in this folder was started with.

        Raises
        ------
        ConfigError
            No study was started here, or its spec cannot be read.
        """
        if not self.spec_path.is_file():
            raise ConfigError(f"--resume {self.root}: no {SPEC_FILE} there; it is not the "
                              "output folder of a study")
        try:
            return spec_type.model_validate_json(self.spec_path.read_text(encoding="utf-8"))
        except (OSError, ValidationError, ValueError) as exc:
            first = str(exc).splitlines()[0]
            raise ConfigError(f"--resume {self.root}: cannot read {SPEC_FILE} ({first})"
                              ) from None

    def task_path(self, stem: str) -> Path:
        return self.root / TASKS_DIR / f"{stem}.json"

    def save_output(self, stem: str, output: dict) -> None:
        """Keep one finished task's output."""
        path = self.task_path(stem)
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_atomic(path, json.dumps(output))

    def load_outputs(self, stems: Sequence[str]) -> dict[str, dict]:
        """The saved outputs of those of ``stems`` that finished, by stem (a file that
        cannot be read counts as not finished: the task runs again)."""
        found = {}
        for stem in stems:
            path = self.task_path(stem)
            try:
                found[stem] = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
        return found

    def log_dir(self, subject_name: str, preset: str | None) -> Path:
        """``<root>/logs/<subject>/<preset or "calibration">``."""
        return self.root / LOGS_DIR / safe_name(subject_name) / (preset or CALIBRATION_FOLDER)


def keep_logs(logs: Sequence[str], log_dir: Path, root: Path, prefix: str) -> list[str]:
    """Move a task's session logs out of its temporary data root into ``log_dir``.

    Returns
    -------
    list of str
        Their paths relative to the study folder ``root`` (POSIX form).
    """
    log_dir.mkdir(parents=True, exist_ok=True)
    kept = []
    for log in logs:
        source = Path(log)
        if not source.is_file():
            continue
        target = log_dir / f"{prefix}-{source.name}"
        shutil.move(source, target)
        kept.append(target.relative_to(root).as_posix())
    return kept


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


# ------------------------------------------------------------------ interruption


#: Delay before a stop that Python swallowed in a finaliser is delivered again, s.
REDELIVER_S = 0.01


class WorkerStopped(SystemExit):
    """Raised in a local worker by the SIGTERM of the main process stopping the study."""


def _exit_on_sigterm(signum, frame) -> None:  # pragma: no cover - runs in workers
    raise WorkerStopped(128 + signum)


def redeliver_swallowed_stop(unraisable) -> None:
    """``sys.unraisablehook`` of a study's processes while they run it.

    A signal handler's exception is raised wherever the main thread happens to be. Inside
    a finaliser (a ``__del__`` run by the garbage collector, such as ``SharedMemory``'s)
    Python cannot propagate it: it prints "Exception ignored in ..." with a traceback and
    goes on, so a worker would run its session on until it is killed (leaking the
    session's shared memory) and the main process would not stop the study. A stop
    swallowed that way (:class:`WorkerStopped`, ``KeyboardInterrupt``) is delivered again
    as its signal :data:`REDELIVER_S` later instead, outside the finaliser, and nothing is
    printed. Anything else goes to the default hook.
    """
    exc = unraisable.exc_value
    if isinstance(exc, WorkerStopped | TerminatedInterrupt):
        signum = signal.SIGTERM
    elif isinstance(exc, KeyboardInterrupt):
        signum = signal.SIGINT
    else:
        sys.__unraisablehook__(unraisable)
        return
    timer = threading.Timer(REDELIVER_S, _thread.interrupt_main, (signum,))
    timer.daemon = True
    timer.start()


def worker_initializer() -> None:
    """Signals of a local worker: Ctrl-C (sent to the whole process group) is the main
    process's to handle; SIGTERM, which the main process sends when it stops the study,
    raises :class:`WorkerStopped` (even when it lands in a finaliser:
    :func:`redeliver_swallowed_stop`) so that the running session's ``finally`` blocks
    close its log and unlink its shared memory."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    sys.unraisablehook = redeliver_swallowed_stop


def stop_workers(processes: Sequence) -> None:
    """SIGTERM every live worker process, wait for it to clean up and exit (SIGKILL after
    :data:`WORKER_EXIT_S`)."""
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(WORKER_EXIT_S)
        if process.is_alive():
            process.kill()
            process.join()


class TerminatedInterrupt(KeyboardInterrupt):
    """SIGTERM to the main process while it runs a study: a stop like Ctrl-C."""


def _raise_interrupt(signum, frame) -> None:
    raise TerminatedInterrupt(f"signal {signum}")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While the block runs, SIGTERM (``timeout``, a batch system) stops the study like
    Ctrl-C: as ``KeyboardInterrupt`` in the main thread, and either stop still arrives when
    it lands in a finaliser (:func:`redeliver_swallowed_stop`). Elsewhere a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    previous_hook, sys.unraisablehook = sys.unraisablehook, redeliver_swallowed_stop
    try:
        yield
    finally:
        sys.unraisablehook = previous_hook
        signal.signal(signal.SIGTERM, previous)
