"""Single-producer/single-consumer ring buffer of fixed-size numpy records in shared memory.

The real-time controller process publishes one ``RECORD_DTYPE`` record per tick; the
supervisor process drains them into the HDF5 log and the live view (DESIGN §4). The same
class carries the (rare) events from the controller and the commands to it.

Protocol: the header holds two monotonically increasing counters, ``written`` (only the
producer stores it) and ``read`` (only the consumer stores it). The producer copies a record
into slot ``written % capacity`` and only then publishes ``written + 1``; the consumer copies
slots ``read .. written-1`` out and only then publishes the new ``read``. Each counter is an
aligned 8-byte word written by one side, which is atomic and ordered on x86-64 and AArch64
for these plain stores (Python issues each store as its own instruction sequence after the
previous one completes). The producer never waits: when the ring is full the record is
dropped and ``dropped`` is counted.
"""

from __future__ import annotations

import os
import re
import secrets
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from kneeaan.errors import ConfigError

_HEADER_BYTES = 192  # three counters, each on its own 64-byte cache line
#: Blocks are named ``kneeaan_<creator pid>_<random>``, so that a later session can tell
#: the blocks of a dead session (its creator gone) from those of a running one.
_PREFIX = "kneeaan_"
_NAME = re.compile(rf"^{_PREFIX}(\d+)_[0-9a-f]+$")
_SHM_DIR = Path("/dev/shm")
_WRITTEN, _READ, _DROPPED = 0, 8, 16  # uint64 indices into the header viewed as u8 words


class SharedRing:
    """A lock-free SPSC ring of ``dtype`` records in a ``SharedMemory`` block.

    Parameters
    ----------
    dtype : numpy.dtype
        Record layout (fixed size).
    capacity : int
        Number of record slots (create only).
    name : str or None
        Attach to an existing block of this name; None creates a new one.

    Notes
    -----
    The creating side owns the block: call ``unlink()`` there when both sides are done.
    """

    def __init__(self, dtype: np.dtype, capacity: int | None = None, name: str | None = None):
        self.dtype = np.dtype(dtype)
        if name is None:
            if capacity is None or capacity < 2:
                raise ConfigError(f"ring capacity must be an integer >= 2, got {capacity!r}")
            size = _HEADER_BYTES + capacity * self.dtype.itemsize
            self._shm = _create_block(size)
            self._owner = True
            self._header = _words(self._shm, 0, _HEADER_BYTES, "Q")
            self._shm.buf[:_HEADER_BYTES] = bytes(_HEADER_BYTES)
            self._header[1] = capacity  # stored once so the attaching side can size its view
        else:
            self._shm = shared_memory.SharedMemory(name=name)
            self._owner = False
            self._header = _words(self._shm, 0, _HEADER_BYTES, "Q")
            capacity = self._header[1]
        self.capacity = int(capacity)
        self._slots = np.ndarray((self.capacity,), self.dtype, self._shm.buf, _HEADER_BYTES)

    @property
    def name(self) -> str:
        """Name of the shared-memory block (pass it to the other process)."""
        return self._shm.name

    @property
    def written(self) -> int:
        """Records published so far (including none of the dropped ones)."""
        return self._header[_WRITTEN]

    @property
    def read_count(self) -> int:
        """Records consumed so far."""
        return self._header[_READ]

    @property
    def dropped(self) -> int:
        """Records the producer dropped because the ring was full."""
        return self._header[_DROPPED]

    def __len__(self) -> int:
        header = self._header
        return header[_WRITTEN] - header[_READ]

    def free(self) -> int:
        """Slots the producer can fill before it starts dropping."""
        return self.capacity - len(self)

    # -- producer ---------------------------------------------------------------------------
    def push(self, record) -> bool:
        """Copy one record in; return False (and count a drop) if the ring is full.

        Parameters
        ----------
        record : numpy.void or 0-d structured ndarray of ``dtype``
            The record to publish. Never blocks.
        """
        header = self._header
        written = header[_WRITTEN]
        if written - header[_READ] >= self.capacity:
            header[_DROPPED] += 1
            return False
        self._slots[written % self.capacity] = record
        header[_WRITTEN] = written + 1
        return True

    # -- consumer ---------------------------------------------------------------------------
    def drain(self, max_records: int | None = None) -> np.ndarray:
        """Take every published record (at most ``max_records``) out, oldest first.

        Returns
        -------
        ndarray of ``dtype``, shape (k,)
            A copy; k may be 0.
        """
        header = self._header
        start = header[_READ]
        count = header[_WRITTEN] - start
        if max_records is not None:
            count = min(count, max_records)
        if count <= 0:
            return np.empty(0, self.dtype)
        first = start % self.capacity
        if first + count <= self.capacity:
            out = self._slots[first:first + count].copy()
        else:
            head = self.capacity - first
            out = np.concatenate((self._slots[first:], self._slots[:count - head]))
        header[_READ] = start + count
        return out

    # -- lifetime -----------------------------------------------------------------------------
    def close(self) -> None:
        """Release this side's mapping (views into it become invalid)."""
        self._slots = None
        self._header.release()
        self._shm.close()

    def unlink(self) -> None:
        """Destroy the block (creating side only, after both sides closed or died)."""
        _unlink_owned(self._shm, self._owner)


class SharedRecord:
    """One structured record in shared memory, read and written field by field by both sides.

    Each side writes only its own fields (e.g. its heartbeat); aligned 8-byte fields are
    written atomically.

    Parameters
    ----------
    dtype : numpy.dtype
        Record layout.
    name : str or None
        Attach to an existing block of this name; None creates a zeroed one.
    """

    def __init__(self, dtype: np.dtype, name: str | None = None):
        self.dtype = np.dtype(dtype)
        self._owner = name is None
        if name is None:
            self._shm = _create_block(self.dtype.itemsize)
        else:
            self._shm = shared_memory.SharedMemory(name=name)
        self.view = np.ndarray((1,), self.dtype, self._shm.buf, 0)
        if self._owner:
            self.view[:] = np.zeros(1, self.dtype)
        self._words: list[memoryview] = []

    def word(self, field: str) -> memoryview:
        """A one-element view of the 8-byte integer ``field`` whose item 0 reads and writes
        it as a Python int (no numpy scalar on the way: for the controller's per-tick
        heartbeat and counters). Valid until :meth:`close`."""
        dtype, offset = self.dtype.fields[field][:2]
        if dtype.kind not in "iu" or dtype.itemsize != 8 or offset % 8:
            raise ConfigError(f"SharedRecord.word: {field!r} is not an aligned 8-byte "
                              f"integer field ({dtype})")
        view = _words(self._shm, offset, 8, "q" if dtype.kind == "i" else "Q")
        self._words.append(view)
        return view

    @property
    def name(self) -> str:
        """Name of the shared-memory block."""
        return self._shm.name

    def close(self) -> None:
        """Release this side's mapping."""
        self.view = None
        for view in self._words:
            view.release()
        self._words = []
        self._shm.close()

    def unlink(self) -> None:
        """Destroy the block (creating side only)."""
        _unlink_owned(self._shm, self._owner)


def _words(shm: shared_memory.SharedMemory, offset: int, size: int, fmt: str) -> memoryview:
    """``size`` bytes of ``shm`` from ``offset`` as native 8-byte words (``fmt`` "q" or "Q"):
    each item an aligned 8-byte load or store, read as a Python int."""
    return shm.buf[offset:offset + size].cast(fmt)


def _unlink_owned(shm: shared_memory.SharedMemory, owner: bool) -> None:
    """Destroy ``shm`` if this side created it; a block already gone is not an error."""
    if owner:
        try:
            shm.unlink()
        except FileNotFoundError:
            pass


def _create_block(size: int) -> shared_memory.SharedMemory:
    """A new block named after this process (see :func:`clear_stale_blocks`)."""
    while True:
        name = f"{_PREFIX}{os.getpid()}_{secrets.token_hex(6)}"
        try:
            return shared_memory.SharedMemory(name=name, create=True, size=size)
        except FileExistsError:  # pragma: no cover - 48 random bits
            continue


def pid_exists(pid: int) -> bool:
    """Whether process ``pid`` exists (one another user owns counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def block_pid(name: str) -> int | None:
    """The PID of the session that created the block ``name`` (None: not a kneeaan block)."""
    match = _NAME.match(name)
    return None if match is None else int(match.group(1))


def clear_stale_blocks(shm_dir: Path = _SHM_DIR) -> list[str]:
    """Unlink the shared-memory blocks of sessions whose creating process is dead.

    A session killed as a whole (SIGKILL of its process group) cannot unlink its blocks:
    the next session start calls this. Blocks of running sessions are left alone.

    Returns
    -------
    list of str
        Names of the blocks removed (empty where ``shm_dir`` does not exist).
    """
    removed = []
    try:
        entries = list(shm_dir.iterdir())
    except OSError:
        return removed
    for path in entries:
        pid = block_pid(path.name)
        if pid is None or pid_exists(pid):
            continue
        try:
            path.unlink()
        except OSError:
            continue
        removed.append(path.name)
    return removed
