"""A paced session with ``--emg lsl`` consuming a real LSL outlet in a child process.

The child is ``kneeaan emg-stream`` (the simulator's EMG of paper-S1, seed 3), which waits
for the session's inlet and then streams a fixed stretch before it exits: the stream stops
mid-session. The session runs the simulator's plant in ``pd`` mode (the EMG path in full:
envelope, signal checks, HTE; no MPC, whose solve-time overruns on this shared machine are
not what is tested here) with a loop that rides out late ticks, so that the assertions
are about the EMG path alone:

- the logged ``/emg/raw`` is bit for bit what the outlet sent (regenerated from the seed);
- the logged envelope and τ̂h equal an offline recomputation on that raw EMG through
  ``kneeaan.emg`` and ``kneeaan.hte``;
- the stopped stream raises the EMG fault within 100 ms, and the session goes on with
  τ̂h = 0 (``on_emg_fault = "passive"``) or safe-stops (``"stop"``);
- the log's events are in time order, the trial boundary stamped at the boundary tick.
"""

from __future__ import annotations

import json
import subprocess
import sys
import uuid

import numpy as np
import pytest
from cli_run import run_cli

from kneeaan.control.flags import Flag
from kneeaan.control.law import LawConfig
from kneeaan.control.realtime import LoopSettings
from kneeaan.emg import envelope
from kneeaan.hardware.lsl.outlet import simulated_emg_chunks
from kneeaan.hardware.sim import load_virtual_subject
from kneeaan.hte import HorizonPredictor, HorizonSettings
from kneeaan.storage import EmgStreamProfile, ProfileStore, read_session_log
from kneeaan.workflows.session import DeviceSelection, SessionRequest, run_subject_session

SEED = 3
CHUNK = 32
#: A loop that never safe-stops on late/overrun ticks (the machine is shared) and tolerates
#: a supervisor stalled by the load; everything else as in a real session.
ROBUST_LOOP = LoopSettings(burst_window_ticks=25, burst_count=26, heartbeat_timeout_s=3.0)


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    root = tmp_path_factory.mktemp("home")
    assert run_cli(root, "subject", "new", "S1", "--from-virtual", "paper-S1") == 0
    store = ProfileStore(root)
    device = store.load_device(missing_ok=True)
    # the stream as a lab would configure it; the child's start-up on a loaded machine can
    # take seconds, hence the long resolve timeout
    stream = EmgStreamProfile(name="set-per-test", channels=("vastus_medialis", 1),
                              resolve_timeout_s=30.0)
    store.save_device(device.model_copy(update={"emg_stream": stream}))
    return root


def _start_outlet(name: str, stream_s: float) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "kneeaan", "emg-stream", "--virtual-subject", "paper-S1",
         "--condition", "EA", "--seed", str(SEED), "--name", name, "--chunk", str(CHUNK),
         "--duration", str(stream_s), "--wait-for-consumer", "60", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _run(home, on_emg_fault: str, stream_s: float, duration_s: float):
    name = f"kneeaan-test-{uuid.uuid4().hex[:8]}"
    outlet = _start_outlet(name, stream_s)
    try:
        request = SessionRequest(subject_id="S1", mode="pd", condition="R",
                                 duration_s=duration_s, emg="lsl", paced=True,
                                 devices=DeviceSelection(lsl_name=name),
                                 on_emg_fault=on_emg_fault)
        result = run_subject_session(home, request, loop=ROBUST_LOOP, handle_signals=False)
        out, err = outlet.communicate(timeout=30)
    finally:
        if outlet.poll() is None:
            outlet.kill()
            outlet.wait()
    assert outlet.returncode == 0, err
    sent = json.loads(out)["samples_sent"]
    return result, read_session_log(result.log_path), sent


def _sent_emg(n_samples: int) -> np.ndarray:
    chunks = simulated_emg_chunks(load_virtual_subject("paper-S1"), "EA", seed=SEED,
                                  chunk_samples=CHUNK)
    raw = np.concatenate([next(chunks)[1] for _ in range(n_samples // CHUNK)])
    return raw.astype(np.float32)  # the outlet's channel format


def _check_emg_path(log, sent: int):
    """Raw EMG bit-identical; envelope and τ̂h equal to the offline recomputation."""
    assert sent > 0 and sent % CHUNK == 0
    np.testing.assert_array_equal(log.emg_raw, _sent_emg(sent))  # every sample, in order
    # timestamps: clock-synchronised and dejittered at the nominal rate, increasing
    dt = np.diff(log.emg_t)
    assert np.all(dt > 0) and np.median(dt) == pytest.approx(1 / 2048, rel=1e-3)

    cfg = LawConfig.model_validate(log.attrs["config"])
    offline = envelope(log.emg_raw.astype(float), cfg.emg_rate_hz, causal=True,
                       settings=cfg.envelope)
    logged = log.control["emg_envelope"]
    # each tick's envelope is the causal envelope at the newest sample the tick had; find
    # that sample, which only moves forward, and compare value by value
    j, used = -1, np.zeros(len(logged), dtype=np.intp)
    for i, env in enumerate(logged):
        current = offline[j] if j >= 0 else np.zeros(2)
        if not np.allclose(env, current, rtol=0, atol=1e-9):
            k = j + 1
            while k < len(offline) and not np.allclose(env, offline[k], rtol=0, atol=1e-9):
                k += 1
            assert k < len(offline) and k - j <= CHUNK, f"tick {i}: envelope {env} not found"
            j = k
        used[i] = j
    assert used[-1] == len(offline) - 1  # the last sample reached the envelope

    flags = log.control["flags"].astype(np.int64)
    emg_fault = (flags & Flag.EMG_FAULT) != 0
    predictor = HorizonPredictor(cfg.hte, cfg.mpc.intervals, 1 / cfg.rate_hz,
                                 HorizonSettings(strategy=cfg.horizon_prediction))
    expected = np.empty(len(logged))
    for i, env in enumerate(logged):
        if emg_fault[i]:  # HTE off (DESIGN §6): τ̂h = 0 and the history is forgotten
            predictor.reset()
            expected[i] = 0.0
        else:
            expected[i] = predictor.update(env)[0]
    np.testing.assert_allclose(log.control["tau_h_hat"], expected, rtol=0, atol=1e-9)
    # the assisting person's EMG gives a τ̂h that moves by N·m, not a constant
    clean = ~emg_fault & (used >= 0)
    assert np.ptp(log.control["tau_h_hat"][clean]) > 2.0
    return used, emg_fault


def _fault_after_stream_stop(log, used, emg_fault):
    """The EMG fault's event time, checked to be within 100 ms of the stream's last data."""
    t = log.control["t"]
    last_data = int(np.flatnonzero(np.diff(used, prepend=-1) > 0)[-1])  # last tick with news
    t_last = t[last_data]
    faults = [(te, m) for te, k, m in log.events if k == "emg-fault" and te <= t_last + 0.1]
    assert faults, f"no EMG fault within 100 ms of the last EMG at {t_last:.3f} s"
    t_fault = faults[-1][0]
    assert "stale" in faults[-1][1]
    assert not [te for te, k, _ in log.events if k == "emg-recovered" and te > t_fault]
    after = t > t_last + 0.1
    assert after.any() and emg_fault[after].all()
    np.testing.assert_array_equal(log.control["tau_h_hat"][after], 0.0)
    return t_fault


def _check_event_order(log):
    times = [te for te, _, _ in log.events]
    assert times == sorted(times), log.events


def test_lsl_stream_drives_the_hte_and_its_loss_falls_back_to_passive(home):
    duration = 4.0
    result, log, sent = _run(home, "passive", stream_s=2.0, duration_s=duration)
    assert result.completed and result.end_reason == "end of plan"
    assert log.attrs["backend_options"]["lsl"]["name"].startswith("kneeaan-test-")
    assert log.attrs["backend_options"]["lsl"]["channels"] == ["vastus_medialis", 1]
    used, emg_fault = _check_emg_path(log, sent)
    t_fault = _fault_after_stream_stop(log, used, emg_fault)
    # the session went on to the end of its plan after the fault, in passive mode
    assert log.control["t"][-1] >= duration and t_fault < duration - 1.0
    _check_event_order(log)
    kinds = {k: te for te, k, _ in log.events if k in ("trial-end", "stop-requested")}
    assert kinds == {"trial-end": duration, "stop-requested": duration}  # the boundary tick


def test_lsl_stream_loss_stops_the_session_when_configured(home):
    result, log, sent = _run(home, "stop", stream_s=1.0, duration_s=6.0)
    assert not result.completed
    used, emg_fault = _check_emg_path(log, sent)
    t_fault = _fault_after_stream_stop(log, used, emg_fault)
    kinds = [k for _, k, _ in log.events]
    i = kinds.index("emg-fault")
    assert kinds[i + 1] == "safe-stop" and "stopped" in kinds[i:]
    t_stopped = next(te for te, k, _ in log.events if k == "stopped")
    assert t_stopped == pytest.approx(t_fault + 0.2, abs=0.003)  # the safe-stop ramp
    assert log.control["t"][-1] < t_fault + 0.25 and log.control["tau_e"][-1] == 0.0
    _check_event_order(log)
    trial_end = [m for _, k, m in log.events if k == "trial-end"]
    assert len(trial_end) == 1 and "interrupted=1" in trial_end[0]
