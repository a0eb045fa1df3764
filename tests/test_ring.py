"""The shared-memory SPSC ring: order, wrap-around, drops, and a real second process."""

import multiprocessing
import re

import numpy as np
import pytest

from kneeaan.control.record import RECORD_DTYPE
from kneeaan.control.ring import SharedRecord, SharedRing
from kneeaan.errors import ConfigError


def _record(tick):
    rec = np.zeros((), RECORD_DTYPE)
    rec["tick"] = tick
    rec["t"] = tick * 0.002
    rec["emg_raw"][3, 1] = tick
    return rec


@pytest.fixture
def ring():
    r = SharedRing(RECORD_DTYPE, 8)
    yield r
    r.close()
    r.unlink()


def test_fifo_order_across_wraparound(ring):
    seen = []
    tick = 0
    for batch in (5, 7, 3, 8, 1):  # wraps the 8-slot ring several times
        for _ in range(batch):
            assert ring.push(_record(tick))
            tick += 1
        out = ring.drain()
        seen.extend(out["tick"].tolist())
        np.testing.assert_array_equal(out["emg_raw"][:, 3, 1], out["tick"].astype("f4"))
    assert seen == list(range(tick))
    assert ring.dropped == 0 and len(ring) == 0


def test_full_ring_drops_newest_and_counts(ring):
    for tick in range(11):
        ring.push(_record(tick))
    assert ring.dropped == 3
    assert ring.free() == 0
    out = ring.drain(max_records=5)
    assert out["tick"].tolist() == [0, 1, 2, 3, 4]
    assert ring.drain()["tick"].tolist() == [5, 6, 7]
    assert ring.drain().shape == (0,)


def test_rejects_capacity_below_two():
    with pytest.raises(ConfigError, match="capacity"):
        SharedRing(RECORD_DTYPE, 1)


def _producer(name, n):
    ring = SharedRing(RECORD_DTYPE, name=name)
    for tick in range(n):
        while not ring.push(_record(tick)):
            pass  # test producer waits instead of dropping, to check every record arrives
    ring.close()


def test_records_cross_process_boundary_intact():
    ring = SharedRing(RECORD_DTYPE, 64)
    try:
        n = 3000
        proc = multiprocessing.get_context("spawn").Process(target=_producer,
                                                            args=(ring.name, n))
        proc.start()
        got = []
        while len(got) < n:
            got.extend(ring.drain()["tick"].tolist())
            if not proc.is_alive() and len(ring) == 0 and len(got) < n:
                break
        proc.join(10)
        assert got == list(range(n))
    finally:
        ring.close()
        ring.unlink()


def test_shared_record_is_seen_by_an_attached_view():
    block = SharedRecord(np.dtype([("beat", "i8"), ("text", "S16")]))
    other = SharedRecord(block.dtype, name=block.name)
    try:
        block.view["beat"] = 42
        other.view["text"] = b"hello"
        assert int(other.view["beat"][0]) == 42
        assert block.view["text"][0] == b"hello"
    finally:
        other.close()
        block.close()
        block.unlink()


def _dead_pids(n: int) -> list[int]:
    from kneeaan.control.ring import pid_exists

    pids, pid = [], 4_000_000
    while len(pids) < n:
        pid -= 1
        if not pid_exists(pid):
            pids.append(pid)
    return pids


def test_stale_blocks_are_removed_and_reported_by_pid_in_one_short_message(tmp_path):
    """Many killed sessions' blocks: all removed, the live session's kept, and the
    ``stale-shm`` event says how many of how many sessions, whole, within 512 bytes."""
    import os

    from kneeaan.control.ring import clear_stale_blocks
    from kneeaan.workflows.session import STALE_PIDS_LISTED, stale_shm_message

    dead = _dead_pids(30)
    for pid in dead:
        for k in range(4):
            (tmp_path / f"kneeaan_{pid}_{k:012x}").touch()
    alive = [tmp_path / f"kneeaan_{os.getpid()}_{k:012x}" for k in range(4)]
    for path in alive:
        path.touch()
    (tmp_path / "other_block").touch()
    removed = clear_stale_blocks(tmp_path)
    assert len(removed) == 120
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [p.name for p in alive] + ["other_block"])
    message = stale_shm_message(removed)
    assert message.startswith("removed 120 shared-memory blocks of 30 dead sessions: PID ")
    listed = [int(pid) for pid in re.findall(r"PID (\d+) \(4 blocks\)", message)]
    assert len(listed) == STALE_PIDS_LISTED and set(listed) <= set(dead)
    assert message.endswith(f"and {30 - STALE_PIDS_LISTED} more sessions")
    assert len(message.encode()) <= 512
    one = stale_shm_message([f"kneeaan_{dead[0]}_00000000000a"])
    assert one == f"removed 1 shared-memory block of 1 dead session: PID {dead[0]} (1 block)"
