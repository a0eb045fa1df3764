"""The HDF5 session log: layout of DESIGN §9, value-by-value round trip, SWMR, crash safety."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from kneeaan.control.record import CONTROL_FIELDS, RECORD_DTYPE
from kneeaan.errors import ConfigError, DataError
from kneeaan.storage import (
    FORMAT,
    SessionLogWriter,
    SubjectProfile,
    read_session_log,
)
from kneeaan.units import unit_of

RATE_HZ = 500.0
EMG_HZ = 2048.0
ATTRS = {"subject_id": "S1", "mode": "aan", "condition": "EA", "backend": "sim",
         "rate_hz": RATE_HZ}


def emg_index(tick):
    """Index of the first EMG sample a tick carries (2048 Hz samples over 500 Hz ticks)."""
    return np.floor(np.asarray(tick) * EMG_HZ / RATE_HZ).astype(np.int64)


def expected_emg(n_samples):
    k = np.arange(n_samples)
    raw = np.stack([np.sin(0.1 * k), np.cos(0.07 * k)], axis=1).astype(np.float32)
    return k / EMG_HZ, raw


def make_records(start, n):
    """Ticks ``start .. start+n-1`` with every field a known function of the tick."""
    tick = np.arange(start, start + n)
    rec = np.zeros(n, RECORD_DTYPE)
    rec["tick"] = tick
    rec["t"] = tick / RATE_HZ
    for i, name in enumerate(CONTROL_FIELDS):
        if name in ("t", "flags", "emg_envelope"):
            continue
        rec[name] = np.sin(0.01 * tick + i)
    rec["flags"] = tick % 7
    rec["emg_envelope"] = np.stack([0.01 * tick, -0.02 * tick], axis=1)
    first, last = emg_index(tick), emg_index(tick + 1)
    rec["emg_count"] = last - first
    for j in range(int(rec["emg_count"].max())):
        valid = j < rec["emg_count"]
        t_emg, raw = expected_emg(int(last[-1]) + 1)
        rec["emg_t"][valid, j] = t_emg[first[valid] + j]
        rec["emg_raw"][valid, j] = raw[first[valid] + j]
    rec["sim_tau_h"] = 3.0 * np.cos(0.02 * tick)
    rec["sim_activation"] = np.stack([0.1 + 0.0 * tick, 0.001 * tick], axis=1)
    return rec


def check_prefix(log, n_ticks):
    """Assert the log holds exactly ticks 0 .. n_ticks-1 of ``make_records``, value by value."""
    expected = make_records(0, n_ticks)
    assert log.n_ticks == n_ticks
    for name in CONTROL_FIELDS:
        np.testing.assert_array_equal(log.control[name], expected[name], err_msg=name)
    n_emg = int(emg_index(n_ticks))
    t_emg, raw = expected_emg(n_emg)
    np.testing.assert_array_equal(log.emg_t, t_emg)
    np.testing.assert_array_equal(log.emg_raw, raw)
    if log.sim is not None:
        np.testing.assert_array_equal(log.sim["tau_h"], expected["sim_tau_h"])
        np.testing.assert_array_equal(log.sim["activation"], expected["sim_activation"])


def test_round_trip_value_by_value(tmp_path):
    path = tmp_path / "s.h5"
    profile = SubjectProfile(subject_id="S1", weight_kg=70.0)
    with SessionLogWriter(path, attrs={**ATTRS, "config": {"mpc": {"intervals": 20}},
                                       "profile": profile, "preset": "paper",
                                       "segments": ["a", "b"], "note": None},
                          with_sim=True, sim_attrs={"virtual_subject": "paper-S1"}) as log:
        for start in range(0, 1500, 37):
            log.append_records(make_records(start, min(37, 1500 - start)))
        log.add_event(0.0, "trial-start", "label=R1 condition=EA f=0.25Hz")
        log.add_event(2.5, "fault", "EMG stale on channel 1 — HTE off")
        log.set_sim_attrs({"limb": {"inertia": 0.4315}, "seed": 3})
        assert log.rows == 1500
    assert log.closed
    log.close()  # closing twice is harmless

    read = read_session_log(path)
    check_prefix(read, 1500)
    assert read.complete
    assert read.events == [(0.0, "trial-start", "label=R1 condition=EA f=0.25Hz"),
                           (2.5, "fault", "EMG stale on channel 1 — HTE off")]
    assert read.events_of("fault")[0][0] == 2.5
    a = read.attrs
    assert (a["format"], a["format_version"], a["subject_id"], a["mode"]) == (FORMAT, 1, "S1",
                                                                            "aan")
    assert (a["condition"], a["backend"], a["rate_hz"], a["preset"]) == ("EA", "sim", 500.0,
                                                                       "paper")
    assert a["config"] == {"mpc": {"intervals": 20}}
    assert SubjectProfile.model_validate(a["profile"]) == profile
    assert a["segments"] == ["a", "b"] and a["note"] is None
    assert a["profile_ground_truth"] is False and a["kneeaan_version"]
    assert a["started_at"][:2] == "20" and "T" in a["started_at"]
    assert read.sim_attrs == {"virtual_subject": "paper-S1", "limb": {"inertia": 0.4315},
                              "seed": 3}


def test_every_dataset_has_its_units_and_plain_h5py_reads_it(tmp_path):
    path = tmp_path / "s.h5"
    with SessionLogWriter(path, attrs=ATTRS, with_sim=True) as log:
        log.append_records(make_records(0, 10))
        log.add_event(0.01, "mode", "aan")
    found = {}
    with h5py.File(path, "r") as f:  # a closed log opens without SWMR
        f.visititems(lambda name, obj: found.update({name: obj.attrs.get("units")})
                     if isinstance(obj, h5py.Dataset) else None)
        assert f["control/flags"].dtype == np.uint32
        assert f["emg/raw"].dtype == np.float32 and f["emg/raw"].shape == (int(emg_index(10)), 2)
        assert f["control/emg_envelope"].shape == (10, 2)
        assert f["control/t"].chunks is not None and f["control/t"].maxshape == (None,)
    expected = {f"control/{n}": unit_of(n) for n in CONTROL_FIELDS}
    expected.update({"emg/raw": "mV", "emg/t": "s", "events": "s", "sim/tau_h": "N*m",
                     "sim/activation": "1"})
    assert found == expected
    assert read_session_log(path).units == expected


def test_ground_truth_profile_is_stated_in_the_log(tmp_path):
    profile = SubjectProfile(subject_id="S1", virtual_subject="paper-S1", ground_truth=True)
    with SessionLogWriter(tmp_path / "s.h5", attrs={**ATTRS, "profile": profile}):
        pass
    attrs = read_session_log(tmp_path / "s.h5").attrs
    assert attrs["profile_ground_truth"] is True and attrs["virtual_subject"] == "paper-S1"


def test_writer_never_truncates_an_existing_file(tmp_path):
    path = tmp_path / "s.h5"
    path.write_bytes(b"precious")
    with pytest.raises(DataError, match="already exists"):
        SessionLogWriter(path, attrs=ATTRS)
    assert path.read_bytes() == b"precious"


def test_bad_arguments_are_refused_before_a_file_exists(tmp_path):
    path = tmp_path / "s.h5"
    with pytest.raises(ConfigError, match="missing backend, rate_hz"):
        SessionLogWriter(path, attrs={"subject_id": "S1", "mode": "aan", "condition": "R"})
    with pytest.raises(ConfigError, match="set by the writer"):
        SessionLogWriter(path, attrs={**ATTRS, "format": "x"})
    with pytest.raises(ConfigError, match="rate_hz"):
        SessionLogWriter(path, attrs={**ATTRS, "rate_hz": 0})
    with pytest.raises(ConfigError, match="object"):
        SessionLogWriter(path, attrs={**ATTRS, "thing": object()})
    with pytest.raises(ConfigError, match="flush_interval_s"):
        SessionLogWriter(path, attrs=ATTRS, flush_interval_s=2.0)
    assert not path.exists()


def test_bad_records_and_events(tmp_path):
    with SessionLogWriter(tmp_path / "s.h5", attrs=ATTRS) as log:
        with pytest.raises(DataError, match="RECORD_DTYPE"):
            log.append_records(np.zeros(3))
        log.append_records(make_records(10, 5))
        with pytest.raises(DataError, match="non-decreasing"):
            log.append_records(make_records(0, 5))
        with pytest.raises(ConfigError, match="kind"):
            log.add_event(0.1, "", "x")
        with pytest.raises(DataError, match="finite"):
            log.add_event(float("nan"), "fault", "x")
        log.add_event(0.03, "note", "é" * 400)  # 800 bytes: cut to 512 on a character
    read = read_session_log(tmp_path / "s.h5")
    assert read.n_ticks == 5 and read.events == [(0.03, "note", "é" * 256)]
    with pytest.raises(DataError, match="closed"):
        log.append_records(make_records(15, 1))


def test_reader_errors(tmp_path):
    with pytest.raises(DataError, match="no such session log"):
        read_session_log(tmp_path / "none.h5")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(DataError, match="cannot open"):
        read_session_log(tmp_path / "junk.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format"] = "something.else"
    with pytest.raises(DataError, match="not a kneeaan session log"):
        read_session_log(tmp_path / "other.h5")


_READER = textwrap.dedent("""
    import json, sys
    from kneeaan.storage import read_session_log
    for line in sys.stdin:
        log = read_session_log(line.strip())
        lengths = sorted({len(v) for v in log.control.values()})
        print(json.dumps({"ticks": log.n_ticks, "lengths": lengths, "complete": log.complete,
                          "last_t": float(log.control["t"][-1]) if log.n_ticks else None,
                          "emg": len(log.emg_t), "events": len(log.events)}), flush=True)
""")


def test_another_process_reads_the_log_while_it_is_written(tmp_path):
    """SWMR: a reader in another process sees every flushed tick, columns aligned."""
    path = tmp_path / "s.h5"
    reader = subprocess.Popen([sys.executable, "-c", _READER], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)

    def ask():
        reader.stdin.write(f"{path}\n")
        reader.stdin.flush()
        return json.loads(reader.stdout.readline())

    try:
        with SessionLogWriter(path, attrs=ATTRS, with_sim=True) as log:
            assert ask()["ticks"] == 0  # readable as soon as it exists
            log.append_records(make_records(0, 100))  # 0.2 s: still buffered
            log.add_event(0.1, "trial-start", "R")
            assert ask()["ticks"] == 0
            log.append_records(make_records(100, 200))  # 0.6 s in all: automatic flush
            seen = ask()
            assert seen == {"ticks": 300, "lengths": [300], "complete": False,
                            "last_t": 299 / RATE_HZ, "emg": int(emg_index(300)), "events": 1}
            log.append_records(make_records(300, 10))
            log.flush()
            assert ask()["ticks"] == 310
        assert ask()["complete"] is True
    finally:
        reader.stdin.close()
        reader.wait(timeout=30)
    check_prefix(read_session_log(path), 310)


def test_flush_interval_is_session_time(tmp_path):
    """Data become durable once ≥ 0.5 s of session time has accumulated, never later."""
    path = tmp_path / "s.h5"
    with SessionLogWriter(path, attrs=ATTRS) as log:
        written = []
        for tick in range(0, 1000, 10):
            log.append_records(make_records(tick, 10))
            on_disk = read_session_log(path).n_ticks
            written.append(tick + 10 - on_disk)
        assert max(written) < 0.5 * RATE_HZ  # never 0.5 s or more unflushed
        assert max(written) >= 0.5 * RATE_HZ - 10  # and it does buffer (one batch short)


_KILLED_WRITER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    from test_storage_session_log import ATTRS, make_records
    from kneeaan.storage import SessionLogWriter
    log = SessionLogWriter({path!r}, attrs=ATTRS, with_sim=True)
    tick = 0
    while True:
        batch = 7 + tick % 5  # uneven batches, as a ring-buffer drain gives
        log.append_records(make_records(tick, batch))
        tick += batch
        if tick % 100 < batch:
            log.add_event(tick / 500.0, "mark", str(tick))
        print(tick, flush=True)
        time.sleep(0.001)
""")


def test_writer_killed_with_sigkill_loses_at_most_half_a_second(tmp_path):
    path = tmp_path / "s.h5"
    tests_dir = str(Path(__file__).resolve().parent)
    code = _KILLED_WRITER.format(tests=tests_dir, path=str(path))
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        appended = 0
        while appended < 1800:  # 3.6 s of session
            line = child.stdout.readline()
            assert line, "writer died early"
            appended = int(line)
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL

    log = read_session_log(path)
    assert not log.complete
    lost_s = (appended - log.n_ticks) / RATE_HZ
    assert lost_s < 0.5, f"{lost_s:.3f} s lost"
    check_prefix(log, log.n_ticks)  # every surviving row intact, columns aligned
    marks = [int(m) for _, kind, m in log.events if kind == "mark"]
    assert marks and marks == sorted(marks) and marks[-1] <= appended
    assert all(t <= (log.n_ticks + 12) / RATE_HZ for t, _, _ in log.events)
