"""The HDF5 session log of DESIGN §9: a crash-safe writer and a reader.

``SessionLogWriter`` takes arrays of per-tick records (``kneeaan.control.record.RECORD_DTYPE``)
as the supervisor drains them from the ring buffer and writes::

    /            attrs: format, format_version, kneeaan_version, subject_id, mode, condition,
                        backend, started_at, rate_hz, config (JSON), profile (JSON), ...
    /control/<name>   one row per tick for each name in CONTROL_FIELDS
    /emg/raw, /emg/t  raw EMG at the EMG rate (the valid samples each tick carried)
    /events           compound table (t, kind, message)
    /sim/tau_h, /sim/activation   simulator ground truth per tick (with_sim only)

Every dataset has a ``units`` attribute from :mod:`kneeaan.units`. The file is opened in
SWMR mode right after its layout is created, so a reader can open it while it is written;
records are buffered and written + flushed whenever ≥ ``flush_interval_s`` (0.5 s) of
session time has accumulated, so a crash loses less than that. The on-disk format is
described in ``docs/files.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import h5py
import numpy as np

from kneeaan import __version__
from kneeaan.control.record import CONTROL_FIELDS, MAX_EMG_PER_TICK, RECORD_DTYPE
from kneeaan.errors import ConfigError, DataError
from kneeaan.units import unit_of

FORMAT = "kneeaan.session"
FORMAT_VERSION = 1

#: Root attributes the caller must give (the writer adds format, versions and started_at).
REQUIRED_ATTRS = ("subject_id", "mode", "condition", "backend", "rate_hz")
_WRITER_ATTRS = ("format", "format_version", "kneeaan_version", "complete", "json_attrs")

KIND_BYTES = 32
MESSAGE_BYTES = 512
EVENT_DTYPE = np.dtype([("t", "f8"), ("kind", f"S{KIND_BYTES}"), ("message", f"S{MESSAGE_BYTES}")])

CONTROL_CHUNK_ROWS = 2048
EMG_CHUNK_ROWS = 8192
EVENT_CHUNK_ROWS = 64
_TIME_EPS_S = 1e-9


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, datetime):
        return obj.isoformat()
    if hasattr(obj, "model_dump"):
        return obj.model_dump(mode="json")
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    raise TypeError(f"cannot store a {type(obj).__name__} in a session log attribute")


def _to_json(value) -> str:
    return json.dumps(value, default=_json_default)


def _encode_attrs(attrs: dict, where: str) -> tuple[dict, list[str]]:
    """HDF5-storable attribute values; dicts, lists, None and models become JSON text."""
    encoded, json_names = {}, []
    for name, value in attrs.items():
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{where}: attribute names must be non-empty strings, got {name!r}")
        if isinstance(value, bool | int | float | str | np.generic):
            encoded[name] = value
        elif isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
            encoded[name] = value
        elif isinstance(value, datetime):
            encoded[name] = value.isoformat()
        elif isinstance(value, Path):
            encoded[name] = str(value)
        else:
            try:
                encoded[name] = _to_json(value)
            except TypeError as err:
                raise ConfigError(f"{where}: attribute {name!r}: {err}") from None
            json_names.append(name)
    return encoded, json_names


def _write_attrs(node, attrs: dict, where: str) -> None:
    encoded, json_names = _encode_attrs(attrs, where)
    previous = [str(n) for n in node.attrs.get("json_attrs", [])]
    for name, value in encoded.items():
        node.attrs[name] = value
    names = sorted((set(previous) - set(encoded)) | set(json_names))
    node.attrs["json_attrs"] = np.array(names, dtype=h5py.string_dtype())


def _root_attrs(attrs: dict) -> dict:
    missing = [name for name in REQUIRED_ATTRS if name not in attrs]
    if missing:
        raise ConfigError(
            f"SessionLogWriter attrs: missing {', '.join(missing)} "
            f"(required are {', '.join(REQUIRED_ATTRS)})"
        )
    reserved = [name for name in _WRITER_ATTRS if name in attrs]
    if reserved:
        raise ConfigError(f"SessionLogWriter attrs: {', '.join(reserved)} are set by the writer")
    rate_hz = attrs["rate_hz"]
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, int | float) or not rate_hz > 0:
        raise ConfigError(f"SessionLogWriter attrs: rate_hz must be a number > 0, got {rate_hz!r}")
    profile = attrs.get("profile")
    profile_dict = json.loads(_to_json(profile)) if profile is not None else None
    root = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kneeaan_version": __version__,
        "started_at": datetime.now(UTC).isoformat(),
        "config": {},
        "profile": None,
        "profile_ground_truth": bool(profile_dict and profile_dict.get("ground_truth")),
        "virtual_subject": (profile_dict or {}).get("virtual_subject") or "",
    }
    root.update(attrs)
    root["rate_hz"] = float(rate_hz)
    return root


def _create(group, name: str, dtype, unit: str, tail: tuple = (), chunk_rows=CONTROL_CHUNK_ROWS):
    dataset = group.create_dataset(
        name,
        shape=(0, *tail),
        maxshape=(None, *tail),
        chunks=(chunk_rows, *tail),
        dtype=dtype,
    )
    dataset.attrs["units"] = unit
    return dataset


def _append(dataset, values: np.ndarray) -> None:
    if len(values) == 0:
        return
    start = dataset.shape[0]
    dataset.resize(start + len(values), axis=0)
    dataset[start:] = values


def _utf8_prefix(text: str, max_bytes: int) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) <= max_bytes:
        return raw
    return raw[:max_bytes].decode("utf-8", errors="ignore").encode("utf-8")


class SessionLogWriter:
    """Write one session's HDF5 log (DESIGN §9), readable while written (SWMR).

    Parameters
    ----------
    path : str or Path
        The new log file. An existing file is never truncated: it is refused.
    attrs : dict
        Root attributes: ``subject_id``, ``mode``, ``condition``, ``backend``, ``rate_hz``
        (Hz) are required; ``config`` and ``profile`` (dicts or pydantic models) are stored
        as JSON; ``started_at`` defaults to now (UTC, ISO 8601); anything else given is
        stored too (dicts/lists/None as JSON, listed in the ``json_attrs`` attribute).
    n_emg_channels : int
        Columns of ``/emg/raw`` (must match the records' ``emg_raw``).
    with_sim : bool
        Also write the simulator's ground truth to ``/sim``.
    sim_attrs : dict or None
        Attributes of ``/sim`` (e.g. the virtual subject's parameters); see
        :meth:`set_sim_attrs`.
    flush_interval_s : float
        Write and flush at least this often in session time, s.

    Raises
    ------
    DataError
        ``path`` exists or cannot be created.
    ConfigError
        Missing or unstorable attributes, or invalid arguments.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        attrs: dict,
        n_emg_channels: int = 2,
        with_sim: bool = False,
        sim_attrs: dict | None = None,
        flush_interval_s: float = 0.5,
    ) -> None:
        self._path = Path(path)
        if isinstance(n_emg_channels, bool) or not isinstance(n_emg_channels, int) \
                or n_emg_channels < 1:
            raise ConfigError(f"n_emg_channels must be an integer >= 1, got {n_emg_channels!r}")
        if not (isinstance(flush_interval_s, int | float) and 0 < flush_interval_s <= 0.5):
            raise ConfigError(
                f"flush_interval_s must be in (0, 0.5] s (DESIGN §9), got {flush_interval_s!r}"
            )
        if with_sim is False and sim_attrs:
            raise ConfigError("sim_attrs given but with_sim=False")
        root = _root_attrs(attrs)
        _encode_attrs(root, str(self._path))  # fail on unstorable values before touching disk
        if sim_attrs:
            _encode_attrs(sim_attrs, f"{self._path}:/sim")
        if self._path.exists():
            raise DataError(f"{self._path}: already exists; a session log is never overwritten")
        self._path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = h5py.File(self._path, "x", libver="latest")
        except (FileExistsError, OSError) as err:
            raise DataError(f"{self._path}: cannot create session log ({err})") from None

        self._n_emg_channels = n_emg_channels
        self._with_sim = with_sim
        self._flush_interval_s = float(flush_interval_s)
        self._dt_s = 1.0 / root["rate_hz"]
        self._pending_records: list[np.ndarray] = []
        self._pending_events: list[tuple[float, bytes, bytes]] = []
        self._t_flushed: float | None = None
        self._t_last: float = -math.inf
        self._rows = 0
        self._closed = False
        try:
            self._build_layout(root, sim_attrs or {})
            self._file.swmr_mode = True
        except BaseException:
            self._file.close()
            self._path.unlink(missing_ok=True)
            raise

    def _build_layout(self, root: dict, sim_attrs: dict) -> None:
        f = self._file
        _write_attrs(f, root, str(self._path))
        f.attrs["complete"] = False
        control = f.create_group("control")
        self._control = {}
        for name in CONTROL_FIELDS:
            field = RECORD_DTYPE.fields[name][0]
            tail = field.shape
            self._control[name] = _create(control, name, field.base, unit_of(name), tail)
        emg = f.create_group("emg")
        self._emg_raw = _create(
            emg, "raw", np.float32, unit_of("emg_raw"), (self._n_emg_channels,), EMG_CHUNK_ROWS
        )
        self._emg_t = _create(emg, "t", np.float64, unit_of("t"), (), EMG_CHUNK_ROWS)
        self._events = _create(f, "events", EVENT_DTYPE, unit_of("t"), (), EVENT_CHUNK_ROWS)
        self._events.attrs["columns"] = "t: session time (s); kind, message: UTF-8 text"
        if self._with_sim:
            sim = f.create_group("sim")
            self._sim_tau_h = _create(sim, "tau_h", np.float64, unit_of("tau_h"))
            self._sim_activation = _create(
                sim, "activation", np.float64, unit_of("activation"), (2,)
            )
            _write_attrs(sim, sim_attrs, f"{self._path}:/sim")

    # ---- properties --------------------------------------------------------------------
    @property
    def path(self) -> Path:
        """The log file."""
        return self._path

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    @property
    def rows(self) -> int:
        """Control rows appended so far (written or still buffered)."""
        return self._rows + sum(len(r) for r in self._pending_records)

    # ---- writing -----------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise DataError(f"{self._path}: session log is closed")

    def _check_records(self, records: np.ndarray) -> None:
        if not isinstance(records, np.ndarray) or records.dtype != RECORD_DTYPE:
            got = getattr(records, "dtype", type(records).__name__)
            raise DataError(f"append_records: expected an array of RECORD_DTYPE, got {got}")
        if records.ndim != 1:
            raise DataError(f"append_records: expected a 1-D array, got shape {records.shape}")
        if self._n_emg_channels != RECORD_DTYPE.fields["emg_raw"][0].shape[1]:
            raise DataError(
                f"append_records: records carry "
                f"{RECORD_DTYPE.fields['emg_raw'][0].shape[1]} EMG channels but the log was "
                f"created with n_emg_channels={self._n_emg_channels}"
            )
        t = records["t"]
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0) or t[0] < self._t_last:
            raise DataError("append_records: record times must be finite and non-decreasing")
        if np.any(records["emg_count"] > MAX_EMG_PER_TICK):
            raise DataError(
                f"append_records: emg_count exceeds MAX_EMG_PER_TICK = {MAX_EMG_PER_TICK}"
            )

    def append_records(self, records: np.ndarray) -> None:
        """Append tick records (copied: the caller may reuse its buffer).

        Parameters
        ----------
        records : ndarray of RECORD_DTYPE, shape (n,)
            Consecutive ticks, ``t`` non-decreasing across calls.

        Raises
        ------
        DataError
            Wrong dtype or shape, decreasing or non-finite times, or a closed log.
        """
        self._check_open()
        if isinstance(records, np.ndarray) and records.ndim == 1 and len(records) == 0:
            return
        self._check_records(records)
        self._pending_records.append(records.copy())
        if self._t_flushed is None:
            self._t_flushed = float(records["t"][0]) - self._dt_s
        self._t_last = float(records["t"][-1])
        self._flush_if_due(self._t_last)

    def add_event(self, t_s: float, kind: str, message: str = "") -> None:
        """Log an event (mode change, fault, trial boundary).

        Parameters
        ----------
        t_s : float
            Session time, s.
        kind : str
            Short machine-readable kind, e.g. ``"trial-start"`` (ASCII, ≤ 32 bytes).
        message : str
            Free text (UTF-8; cut to 512 bytes).
        """
        self._check_open()
        if not isinstance(kind, str) or not kind or not kind.isascii() \
                or len(kind) > KIND_BYTES:
            raise ConfigError(
                f"add_event: kind must be 1-{KIND_BYTES} ASCII characters, got {kind!r}"
            )
        if not isinstance(t_s, int | float) or not math.isfinite(t_s):
            raise DataError(f"add_event: t_s must be a finite number of seconds, got {t_s!r}")
        self._pending_events.append(
            (float(t_s), kind.encode("ascii"), _utf8_prefix(str(message), MESSAGE_BYTES))
        )
        if self._t_flushed is None:
            self._t_flushed = float(t_s) - self._dt_s
        self._flush_if_due(float(t_s))

    def set_sim_attrs(self, attrs: dict) -> None:
        """Set attributes of ``/sim`` (e.g. the virtual subject's parameters).

        Values as for the root attributes; dicts and models are stored as JSON.
        """
        self._check_open()
        if not self._with_sim:
            raise ConfigError("set_sim_attrs: the log was created with with_sim=False")
        _write_attrs(self._file["sim"], attrs, f"{self._path}:/sim")

    def _flush_if_due(self, t_now: float) -> None:
        if t_now - self._t_flushed >= self._flush_interval_s - _TIME_EPS_S:
            self.flush()

    def _write_pending(self) -> None:
        if self._pending_records:
            records = np.concatenate(self._pending_records)
            self._pending_records.clear()
            for name in CONTROL_FIELDS:
                _append(self._control[name], records[name])
            emg_valid = np.arange(MAX_EMG_PER_TICK) < records["emg_count"][:, None]
            _append(self._emg_t, records["emg_t"][emg_valid])
            _append(self._emg_raw, records["emg_raw"][emg_valid])
            if self._with_sim:
                _append(self._sim_tau_h, records["sim_tau_h"])
                _append(self._sim_activation, records["sim_activation"])
            self._rows += len(records)
            self._t_flushed = float(records["t"][-1])
        if self._pending_events:
            events = np.array(self._pending_events, dtype=EVENT_DTYPE)
            self._pending_events.clear()
            _append(self._events, events)
            if self._t_flushed is not None:
                self._t_flushed = max(self._t_flushed, float(events["t"].max()))

    def flush(self) -> None:
        """Write everything buffered and flush the file to disk (visible to SWMR readers)."""
        self._check_open()
        self._write_pending()
        self._file.flush()

    def close(self) -> None:
        """Flush, mark the log complete and close it. Closing twice is harmless."""
        if self._closed:
            return
        try:
            self._write_pending()
            self._file.attrs["complete"] = True
            self._file.flush()
        finally:
            self._closed = True
            self._file.close()

    def __enter__(self) -> SessionLogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---- reading --------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionLog:
    """A session log read into memory.

    Attributes
    ----------
    path : Path
    attrs : dict
        Root attributes; ``config`` and ``profile`` (and other JSON attributes) parsed.
    control : dict of str to ndarray
        ``/control`` datasets, all of the same length (rows per tick).
    emg_t : ndarray, shape (k,)
        EMG sample times, s.
    emg_raw : ndarray, shape (k, n_channels)
        Raw EMG, mV.
    events : list of (float, str, str)
        ``(t, kind, message)`` in the order logged.
    sim : dict of str to ndarray or None
        ``/sim`` datasets (row-aligned with ``control``), None without a simulator.
    sim_attrs : dict
        Attributes of ``/sim`` (empty without a simulator).
    units : dict of str to str
        ``units`` attribute of every dataset, keyed by its path (``"control/theta"``).
    """

    path: Path
    attrs: dict
    control: dict
    emg_t: np.ndarray
    emg_raw: np.ndarray
    events: list
    sim: dict | None
    sim_attrs: dict
    units: dict

    @property
    def complete(self) -> bool:
        """True if the writer closed the log (False: still being written, or it crashed)."""
        return bool(self.attrs.get("complete", False))

    @property
    def n_ticks(self) -> int:
        """Number of control rows."""
        return len(self.control["t"]) if "t" in self.control else 0

    def events_of(self, kind: str) -> list:
        """The events of one kind, ``(t, kind, message)``."""
        return [event for event in self.events if event[1] == kind]


def _plain(value):
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray) and value.dtype.kind in "OSU":
        return [_plain(v) for v in value.tolist()]
    return value


def _read_attrs(node, where: str) -> dict:
    attrs = {name: _plain(value) for name, value in node.attrs.items()}
    json_names = attrs.pop("json_attrs", [])
    for name in [json_names] if isinstance(json_names, str) else json_names:
        if name in attrs:
            try:
                attrs[name] = json.loads(attrs[name])
            except (TypeError, ValueError):
                raise DataError(f"{where}: attribute {name!r} is not valid JSON") from None
    return attrs


def _open(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r", libver="latest", swmr=True)
    except OSError:
        pass
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise DataError(f"{path}: cannot open as an HDF5 session log ({err})") from None


def _read_group(group, prefix: str, units: dict) -> dict:
    data = {}
    for name, dataset in group.items():
        if isinstance(dataset, h5py.Dataset):
            data[name] = dataset[()]
            units[f"{prefix}/{name}"] = _plain(dataset.attrs.get("units", ""))
    return data


def _equal_length(data: dict) -> dict:
    if not data:
        return data
    n = min(len(v) for v in data.values())
    return {name: values[:n] for name, values in data.items()}


def read_session_log(path: str | Path) -> SessionLog:
    """Read a session log, also one that is still being written or whose writer crashed.

    A log still being written (or left by a crash) is opened in SWMR read mode; datasets a
    writer was extending at that instant are cut to the shortest common length, so
    ``control`` (and ``sim``) columns always align and ``emg_t``/``emg_raw`` too.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    SessionLog

    Raises
    ------
    DataError
        Missing file, not HDF5, not a ``kneeaan.session`` log, or a newer format version.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such session log")
    with _open(path) as f:
        attrs = _read_attrs(f, str(path))
        if attrs.get("format") != FORMAT:
            raise DataError(
                f"{path}: not a kneeaan session log (format attribute is "
                f"{attrs.get('format')!r}, expected {FORMAT!r})"
            )
        version = attrs.get("format_version")
        if not isinstance(version, int) or version > FORMAT_VERSION:
            raise DataError(
                f"{path}: format_version {version!r} is not supported (this kneeaan reads "
                f"up to {FORMAT_VERSION})"
            )
        units: dict[str, str] = {}
        control = _read_group(f["control"], "control", units) if "control" in f else {}
        emg = _read_group(f["emg"], "emg", units) if "emg" in f else {}
        sim = None
        sim_attrs: dict = {}
        if "sim" in f:
            sim = _read_group(f["sim"], "sim", units)
            sim_attrs = _read_attrs(f["sim"], f"{path}:/sim")
        events = []
        if "events" in f:
            table = f["events"][()]
            units["events"] = _plain(f["events"].attrs.get("units", ""))
            events = [
                (float(row["t"]), _plain(row["kind"]), _plain(row["message"])) for row in table
            ]
    if sim is not None:
        joined = _equal_length({**control, **{f"sim/{k}": v for k, v in sim.items()}})
        control = {k: v for k, v in joined.items() if not k.startswith("sim/")}
        sim = {k[4:]: v for k, v in joined.items() if k.startswith("sim/")}
    else:
        control = _equal_length(control)
    emg = _equal_length(emg)
    return SessionLog(
        path=path,
        attrs=attrs,
        control=control,
        emg_t=emg.get("t", np.zeros(0)),
        emg_raw=emg.get("raw", np.zeros((0, 2), dtype=np.float32)),
        events=events,
        sim=sim,
        sim_attrs=sim_attrs,
        units=units,
    )
