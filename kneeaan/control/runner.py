"""An in-process closed loop: a ``ControlLaw`` driving a ``Backend`` tick by tick, unpaced.

For tests and studies: no process, no ring buffer, no files. The tick order is the real-time
loop's (DESIGN §3, ``kneeaan.hardware.base``): read the actuator and the EMG, run the law,
command the torque, show the reference, take the simulator's truth, advance one period.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from kneeaan.control.law import ControlLaw
from kneeaan.control.record import RECORD_DTYPE
from kneeaan.errors import ConfigError
from kneeaan.hardware.base import Backend


def run_closed_loop(
    law: ControlLaw,
    backend: Backend,
    duration_s: float,
    *,
    before_tick: Callable[[int, float], None] | None = None,
    start: bool = True,
) -> np.ndarray:
    """Run ``law`` on ``backend`` for ``duration_s`` of backend time.

    Parameters
    ----------
    law : ControlLaw
        The law; its configuration's ``rate_hz`` sets the period.
    backend : Backend
        An opened backend (the caller opens and closes it).
    duration_s : float
        Length of the run, s (> 0); ``round(duration_s·rate_hz)`` ticks are run.
    before_tick : callable, optional
        ``before_tick(tick_index, t_s)`` is called before each tick with the tick's backend
        time, e.g. to change the condition or the reference or to request a stop.
    start : bool
        Call ``law.start`` on the first reading (False to continue a previous run).

    Returns
    -------
    ndarray of RECORD_DTYPE, shape (n_ticks,)
        One record per tick; ``tick`` counts from 0, ``compute_time`` is the time of
        ``law.control`` (s: readings to torque, as in the real-time loop), ``lateness`` is
        0 (unpaced), ``sim_*`` hold the backend's truth (NaN without one). Events stay in
        the law (``law.pop_events()``).
    """
    if not duration_s > 0:
        raise ConfigError(f"run_closed_loop: duration_s must be > 0 s, got {duration_s!r}")
    rate_hz = law.cfg.rate_hz
    dt_s = 1.0 / rate_hz
    n_ticks = int(round(duration_s * rate_hz))
    records = np.zeros(n_ticks, dtype=RECORD_DTYPE)
    actuator, emg = backend.actuator, backend.emg
    clock = time.perf_counter
    for i in range(n_ticks):
        feedback = actuator.read()
        if i == 0 and start:
            law.start(feedback)
        if before_tick is not None:
            before_tick(i, feedback.t_s)
        rec = records[i:i + 1].reshape(())  # a 0-d view, as the real-time loop passes
        t0 = clock()
        tau_e = law.control(feedback, rec)
        compute = clock() - t0
        actuator.command_torque(tau_e)
        law.complete_tick(emg.read())  # the EMG half of the cycle, for the next tick
        backend.show_reference(float(rec["theta_ref"]), float(rec["theta_dot_ref"]))
        rec["tick"] = i
        rec["compute_time"] = compute
        truth = backend.ground_truth()
        if truth is None:
            rec["sim_tau_h"] = math.nan
            rec["sim_activation"] = math.nan
        else:
            rec["sim_tau_h"] = truth["tau_h"]
            rec["sim_activation"] = truth["activation"]
        backend.advance(dt_s)
    return records


def control_arrays(records: np.ndarray) -> dict[str, np.ndarray]:
    """The records as the ``/control`` dict a session log holds (name → array)."""
    return {name: records[name] for name in records.dtype.names}
