"""The sessions under a data root as data: list, describe, archive (``kneeaan sessions``).

Every entry is read from the log itself (``kneeaan.storage.read_session_log``), so a log
whose writer crashed (``complete = false``) is listed too, marked ``incomplete``. Archiving
moves a log to ``<home>/archive/`` under the same relative path; nothing is ever deleted and
an existing file is never replaced.
"""

from __future__ import annotations

import errno
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

from kneeaan.errors import DataError
from kneeaan.storage import DataRoot, ProfileStore, read_session_log
from kneeaan.workflows.session_summary import ROUTINE_EVENTS

ARCHIVE_DIR = "archive"


@dataclass(frozen=True)
class SessionEntry:
    """One session log, summarised.

    Attributes
    ----------
    path : str
    date : str
        ``started_at`` (ISO 8601, UTC).
    subject_id, mode, condition, preset, backend : str
    exercise : str
        The exercise the reference described (the log's ``exercise`` attribute where
        present, else the sinusoid of its configuration).
    duration_s : float
        Session time logged, s.
    status : {"completed", "ended early", "incomplete"}
        ``completed``: closed cleanly at the end of its plan; ``ended early``: closed
        cleanly after a safety stop, an e-stop or an interruption; ``incomplete``: never
        closed (the writer crashed or is still writing).
    completed : bool
        ``status == "completed"``.
    complete : bool
        The writer closed the file.
    end_reason : str
    safety_events : int
        Events that are faults (not routine: see ``kneeaan.workflows.session_summary``).
    ticks : int
    error : str or None
        Why the log could not be read (the other fields are then empty).
    """

    path: str
    date: str = ""
    subject_id: str = ""
    mode: str = ""
    condition: str = ""
    exercise: str = ""
    preset: str = ""
    backend: str = ""
    duration_s: float = 0.0
    status: str = ""
    completed: bool = False
    complete: bool = False
    end_reason: str = ""
    safety_events: int = 0
    ticks: int = 0
    error: str | None = None

    def as_dict(self) -> dict:
        """The entry as plain data."""
        return asdict(self)


def _exercise(attrs: dict) -> str:
    """The exercise in the report's words (``sine 11°–69°, 4 s``), also for logs made
    before exercises could be prescribed (their sinusoid)."""
    from kneeaan.report.digest import exercise_of

    return exercise_of(attrs).label


def describe(path: str | Path, log=None) -> SessionEntry:
    """The catalogue entry of one log (an unreadable log gives an entry with ``error``)."""
    path = Path(path)
    try:
        log = log if log is not None else read_session_log(path)
    except DataError as err:
        return SessionEntry(path=str(path), status="unreadable", error=str(err))
    attrs = log.attrs
    t = log.control.get("t")
    ends = log.events_of("session-end")
    end_reason = ends[-1][2] if ends else ""
    if not log.complete:
        status = "incomplete"
    elif end_reason == "end of plan":
        status = "completed"
    else:
        status = "ended early"
    faults = [e for e in log.events if e[1] not in ROUTINE_EVENTS]
    return SessionEntry(
        path=str(path), date=str(attrs.get("started_at", "")),
        subject_id=str(attrs.get("subject_id", "")), mode=str(attrs.get("mode", "")),
        condition=str(attrs.get("condition", "")), exercise=_exercise(attrs),
        preset=str(attrs.get("preset", "")), backend=str(attrs.get("backend", "")),
        duration_s=float(t[-1] - t[0]) if t is not None and len(t) > 1 else 0.0,
        status=status, completed=status == "completed", complete=log.complete,
        end_reason=end_reason or ("" if log.complete else "log not closed"),
        safety_events=len(faults), ticks=log.n_ticks)


def list_sessions(home: str | Path, subject_id: str | None = None) -> list[SessionEntry]:
    """Entries of every subject's session logs (or one subject's), oldest first by name.

    Raises
    ------
    ProfileError
        An invalid subject ID.
    """
    store = ProfileStore(home)
    if subject_id is not None:
        subjects = [subject_id]
        store.sessions_dir(subject_id)  # validates the ID
    else:
        root = DataRoot(home).subjects_dir
        subjects = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() \
            else []
    entries = []
    for sid in subjects:
        try:
            paths = store.list_sessions(sid)
        except ValueError:  # a directory whose name is not a subject ID
            continue
        entries.extend(describe(p) for p in paths)
    return entries


def archive_path(home: str | Path, log: str | Path) -> Path:
    """Where :func:`archive` moves ``log``: ``<home>/archive/<its path under home>``.

    Raises
    ------
    DataError
        ``log`` is not a file under ``home`` (or already in the archive).
    """
    home = Path(home).resolve()
    log = Path(log).resolve()
    try:
        relative = log.relative_to(home)
    except ValueError:
        raise DataError(f"{log}: not under the data root {home}; only logs of the data "
                        "root are archived") from None
    if relative.parts and relative.parts[0] == ARCHIVE_DIR:
        raise DataError(f"{log}: already in the archive")
    return home / ARCHIVE_DIR / relative


def _move_no_clobber(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(source, target)  # fails if target exists: never replaces a file
    except OSError as err:
        if err.errno == errno.EEXIST:
            raise DataError(f"{target}: already exists; nothing was moved") from None
        if err.errno not in (errno.EXDEV, errno.EPERM, errno.ENOTSUP):
            raise DataError(f"{source}: cannot archive ({err.strerror})") from None
        with source.open("rb") as src, open(target, "xb") as dst:
            shutil.copyfileobj(src, dst)
            dst.flush()
            os.fsync(dst.fileno())
    source.unlink()


def archive(home: str | Path, logs: list[str | Path]) -> list[tuple[Path, Path]]:
    """Move session logs to ``<home>/archive/`` (same relative path); never delete.

    Every log is checked first (a file, a kneeaan log — a crashed one too —, under the
    data root, not yet archived, nothing at its target); if any fails, nothing moves.

    Returns
    -------
    list of (from, to)

    Raises
    ------
    DataError
        A log that is missing, unreadable, outside the data root or whose target exists.
    """
    moves = []
    for log in logs:
        path = Path(log)
        if not path.is_file():
            raise DataError(f"{path}: no such session log; nothing was moved")
        read_session_log(path)  # a kneeaan log, complete or not
        target = archive_path(home, path)
        if target.exists():
            raise DataError(f"{target}: already exists; nothing was moved")
        moves.append((path.resolve(), target))
    if len({target for _, target in moves}) < len(moves):
        raise DataError("the same log was given twice; nothing was moved")
    for source, target in moves:
        _move_no_clobber(source, target)
    return moves
