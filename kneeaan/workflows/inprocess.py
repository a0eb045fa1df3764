"""Unpaced sessions in the calling process, with the controller's own loop code.

:func:`kneeaan.workflows.session.run_session` spawns a controller process per session; on a loaded
2-core machine that costs about 1.8 s of CPU (interpreter, imports, solver load) before the
first tick, which dominates a virtual study of many short sessions. Unpaced on the
simulator there is no real time to protect, so :func:`run_session_in_process` runs the very
same :class:`kneeaan.control.realtime.RealtimeLoop` (built by the same ``build_law`` /
``build_backend``, fed the same ``ControllerSpec``) in the calling process and writes the
same HDF5 log, so the ``/control``, ``/emg``, ``/sim`` data and the events are identical to
``run_session`` with ``--fast`` (``tests/test_runner_inprocess.py`` checks it value by value).

Differences from the process version, all outside the numbers: the records are written to
the log whenever the ring fills (instead of by a draining supervisor), events go straight
to the log (none can be dropped), no supervisor heartbeat can be lost (a loaded machine
cannot stop the session), there is no live view, and Ctrl-C is not turned into a
safe stop (a ``KeyboardInterrupt`` closes the log where it is: there is no person attached).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from kneeaan.control.plan import SessionPlan
from kneeaan.control.realtime import (
    BackendSpec,
    Channel,
    ControllerSpec,
    LoopSettings,
    RealtimeLoop,
    backend_ceiling,
    build_backend,
    build_law,
    law_limits,
)
from kneeaan.errors import ConfigError

__all__ = ["run_session_in_process"]

#: Supervisor heartbeat of an in-process session: far in the future, never stale.
_NEVER_STALE_NS = 2**62

#: Capacity of the in-process record ring, s of ticks (drained into the log when full).
RING_SECONDS = 4.0


class _InProcessLoop(RealtimeLoop):
    """``RealtimeLoop`` whose supervisor side is the same process.

    Only the channel plumbing is replaced: events go straight to a list (and the log), and
    a full record ring is written to the log instead of waiting for another process to
    drain it. The supervisor is this very process and cannot be lost: its heartbeat is set
    in the far future (:data:`_NEVER_STALE_NS`), so no check can find it stale.
    """

    def __init__(self, spec: ControllerSpec, law, backend, channel: Channel, writer,
                 events: list):
        super().__init__(spec, law, backend, channel)
        self._writer = writer
        self._events = events
        self.rows = 0

    def _event(self, t_s: float, kind: str, message: str) -> None:
        event = (float(t_s), kind, message)
        self._events.append(event)
        self._writer.add_event(*event)

    def _wait_for_ring_space(self) -> None:
        self.drain_to_log()

    def drain_to_log(self) -> None:
        """Write every record waiting in the ring to the log."""
        records = self.channel.records.drain()
        if len(records):
            self._writer.append_records(records)
            self.rows += len(records)


def run_session_in_process(
    plan: SessionPlan,
    *,
    law_config,
    log_path: Path,
    attrs: dict[str, Any],
    backend: BackendSpec = BackendSpec(),
    loop: LoopSettings = LoopSettings(paced=False),
    sim_attrs: dict[str, Any] | None = None,
    on_update=None,
    handle_signals: bool = False,
):
    """Run ``plan`` unpaced in this process; same signature and result as ``run_session``.

    Parameters
    ----------
    plan, law_config, log_path, attrs, backend, sim_attrs
        As :func:`kneeaan.workflows.session.run_session`.
    loop : LoopSettings
        Must be unpaced (``paced=False``).
    on_update, handle_signals
        Accepted for signature compatibility and ignored (no live view, no signal handling).

    Returns
    -------
    kneeaan.workflows.session.SessionResult

    Raises
    ------
    ConfigError
        A paced loop was asked for, the log exists, or the configuration is invalid.
    NotCalibratedError
        The mode needs a calibration the law configuration lacks (nothing is logged).
    """
    from kneeaan.storage import SessionLogWriter
    from kneeaan.workflows.session import LIMITS_REQUESTED, SessionResult, law_config_payload
    from kneeaan.workflows.session_summary import summarize_log

    del on_update, handle_signals
    if loop.paced:
        raise ConfigError("in-process sessions run unpaced only (loop.paced = false); use "
                          "kneeaan.session.run_session for real time")
    log_path = Path(log_path)
    if log_path.exists():
        raise ConfigError(f"session log {log_path} already exists; refusing to overwrite it")
    spec = ControllerSpec(law=law_config_payload(law_config), backend=backend, plan=plan,
                          loop=loop)
    attrs = dict(attrs)
    limits = law_limits(spec.law, backend, attrs.pop(LIMITS_REQUESTED, None))
    law = build_law(spec.law, paced=False, ceiling=backend_ceiling(backend))
    device = build_backend(spec.backend)
    with_sim = backend.kind == "sim"
    events: list[tuple[float, str, str]] = []
    capacity = max(64, round(RING_SECONDS * loop.rate_hz))
    channel = Channel.create(capacity)
    device.open()
    try:
        all_attrs = {**attrs, "rate_hz": loop.rate_hz, "pacing": "fast",
                     "plan": plan.model_dump(mode="json"), "loop": loop.model_dump(mode="json"),
                     "controller_pid": os.getpid(), "controller": "in-process",
                     "limits": limits.as_dict()}
        with SessionLogWriter(log_path, attrs=all_attrs, with_sim=with_sim) as writer:
            if with_sim and sim_attrs:
                writer.set_sim_attrs(sim_attrs)
            realtime = _InProcessLoop(spec, law, device, channel, writer, events)
            channel.status["supervisor_beat_ns"] = _NEVER_STALE_NS
            ticks = realtime.run()
            realtime.drain_to_log()
            channel.status["ticks"] = ticks
            counters = {"ticks": int(ticks), "late_ticks": int(channel.get("late_ticks")),
                        "overrun_ticks": int(channel.get("overrun_ticks")),
                        "skipped_deadlines": int(channel.get("skipped_deadlines")),
                        "max_lateness_s": int(channel.get("max_lateness_ns")) * 1e-9,
                        "records_dropped": channel.records.dropped, "events_dropped": 0}
            t_end = events[-1][0] if events else 0.0
            writer.add_event(t_end, "supervisor",
                             f"rows={realtime.rows} ticks={ticks} late_ticks=0 "
                             f"overrun_ticks={counters['overrun_ticks']} skipped_deadlines=0 "
                             f"records_dropped={counters['records_dropped']} events_dropped=0")
            rows = realtime.rows
    finally:
        try:
            device.close()
        finally:
            channel.close()
    end_reason = next((m for _, k, m in reversed(events) if k == "session-end"), "")
    summary = summarize_log(log_path)
    summary["counters"] = counters
    return SessionResult(log_path=log_path, summary=summary, end_reason=end_reason,
                         completed=end_reason == "end of plan", ticks=counters["ticks"],
                         rows=rows, events=events)
