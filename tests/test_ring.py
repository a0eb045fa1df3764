"""The shared-memory SPSC ring: order, wrap-around, drops, and a real second process."""

import multiprocessing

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
