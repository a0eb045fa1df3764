"""Pacing of the real-time loop and the full tick's compute time (issue 5, DESIGN §4).

Runs a paced AAN session on the simulator (virtual subject paper-S1 with its ground-truth
calibration, N = 20 MPC intervals, condition EA) through the real controller process and
supervisor, then reads the log and prints:

- lateness (tick start − its deadline): p50, p99, p99.9, max, and ticks late by > 1 ms;
- compute time of the tick: wake-up → commands and heartbeat → joint reading → law.control →
  torque command (the EMG half of the cycle, the record and the ground truth follow the
  command), p50/p99/p99.9/max;
- the MPC's own solve time (with daqp, the step's feedback phase: its preparation runs
  after the command, docs/mpc.md); records dropped; deadlines skipped; the machine's load.

``--busy`` runs a second process spinning on a CPU during the session. ``--solvers
qrqp,daqp`` (the default) runs one session per MPC QP solver (``MpcSettings.qp_solver``)
one after the other in the same run, so that they are compared under the same load.
Usage::

    .venv/bin/python benchmarks/loop.py [--duration 60] [--busy] [--no-rt]
                                        [--solvers qrqp,daqp] [--json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _spin(stop_at: float) -> None:
    x = 0
    while time.time() < stop_at:
        x += 1


def _stats_us(values: np.ndarray) -> dict:
    p50, p99, p999 = np.percentile(values, [50, 99, 99.9])
    return {"p50_us": p50 * 1e6, "p99_us": p99 * 1e6, "p99.9_us": p999 * 1e6,
            "max_us": float(values.max()) * 1e6}


def run(duration_s: float, busy: bool, realtime: bool, mode: str = "aan",
        condition: str = "EA", spin_margin_s: float = 2e-4,
        lsl_outlet: dict | None = None, qp_solver: str = "qrqp",
        prepare_margin_s: float = 2e-4) -> dict:
    from kneeaan.control.law import LawConfig
    from kneeaan.control.plan import SessionPlan
    from kneeaan.control.realtime import BackendSpec, LoopSettings
    from kneeaan.hardware.sim import PAPER_EXO, load_virtual_subject
    from kneeaan.hte import HteModel
    from kneeaan.storage import read_session_log
    from kneeaan.workflows.session import run_session

    subject = load_virtual_subject("paper-S1")
    hte = HteModel(b0=subject.hte.b0, a1=subject.hte.a1, a2=subject.hte.a2)
    # Measure, do not stop: a slow solve or a burst would end the session early and hide
    # the tail, so the solve budget and the burst rule are opened wide here.
    cfg = LawConfig(mode=mode, preset="safe", knee=PAPER_EXO + subject.limb_params(),
                    hte=hte, safety={"solve_budget_s": 10.0}, mpc={"qp_solver": qp_solver})
    loop = LoopSettings(paced=True, realtime_priority=80 if realtime else 0,
                        cpu=-1 if realtime else None, burst_count=10**6,
                        spin_margin_s=spin_margin_s, prepare_margin_s=prepare_margin_s,
                        burst_window_ticks=10**6)
    load_before = os.getloadavg()
    spinner = None
    with tempfile.TemporaryDirectory() as tmp:
        if busy:
            spinner = multiprocessing.get_context("spawn").Process(
                target=_spin, args=(time.time() + duration_s + 30,))
            spinner.start()
        try:
            result = run_session(
                SessionPlan.single(condition, duration_s), law_config=cfg,
                log_path=Path(tmp) / "bench.h5",
                attrs={"subject_id": "bench", "mode": mode, "condition": condition,
                       "backend": "sim"},
                backend=BackendSpec(virtual_subject=subject.model_dump(mode="json"),
                                    condition=condition),
                loop=loop, handle_signals=True, lsl_outlet=lsl_outlet)
        finally:
            if spinner is not None:
                spinner.kill()
                spinner.join()
        log = read_session_log(result.log_path)
    lateness = log.control["lateness"]
    compute = log.control["compute_time"]
    solve = log.control["solve_time"]
    realtime_notes = [m for _, k, m in log.events if k == "realtime"]
    return {
        "mode": mode, "condition": condition, "qp_solver": qp_solver,
        "spin_margin_s": spin_margin_s, "prepare_margin_s": prepare_margin_s,
        "duration_s": duration_s, "busy_process": busy, "ticks": int(lateness.size),
        "realtime": realtime_notes,
        "lateness": {**_stats_us(lateness),
                     "late_gt_1ms": int(np.sum(lateness > 1e-3)),
                     "late_gt_1ms_pct": 100.0 * float(np.mean(lateness > 1e-3))},
        "compute_time": _stats_us(compute),
        "solve_time": _stats_us(solve[solve > 0]) if np.any(solve > 0) else None,
        "end_reason": result.end_reason,
        "faults": [(f["t_s"], f["kind"], f["message"]) for f in result.summary["faults"]][:10],
        "records_dropped": result.summary["counters"]["records_dropped"],
        "skipped_deadlines": result.summary["counters"]["skipped_deadlines"],
        "load_avg_before": load_before, "load_avg_after": os.getloadavg(),
        "cpus": os.cpu_count(),
    }


def _print(res: dict) -> None:
    late, comp = res["lateness"], res["compute_time"]
    print(f"mode {res['mode']} {res['condition']}, QP {res['qp_solver']}, paced "
          f"{res['duration_s']:g} s, prepare margin {res['prepare_margin_s'] * 1e6:g} µs, "
          f"{res['ticks']} ticks, second busy process: {res['busy_process']}; "
          f"load avg before {res['load_avg_before'][0]:.2f}, after "
          f"{res['load_avg_after'][0]:.2f} ({res['cpus']} CPUs)")
    for note in res["realtime"]:
        print(f"  realtime: {note}")
    print(f"  lateness  p50 {late['p50_us']:8.1f} µs  p99 {late['p99_us']:8.1f} µs  "
          f"p99.9 {late['p99.9_us']:8.1f} µs  max {late['max_us']:9.1f} µs  "
          f"> 1 ms: {late['late_gt_1ms']} ({late['late_gt_1ms_pct']:.3f} %)")
    print(f"  tick compute p50 {comp['p50_us']:6.1f} µs  p99 {comp['p99_us']:8.1f} µs  "
          f"p99.9 {comp['p99.9_us']:8.1f} µs  max {comp['max_us']:9.1f} µs")
    if res["solve_time"]:
        s = res["solve_time"]
        print(f"  MPC solve    p50 {s['p50_us']:6.1f} µs  p99 {s['p99_us']:8.1f} µs  "
              f"max {s['max_us']:9.1f} µs")
    print(f"  records dropped {res['records_dropped']}, deadlines skipped "
          f"{res['skipped_deadlines']}; ended: {res['end_reason']}")
    for fault in res["faults"]:
        print(f"  fault at {fault[0]:.3f} s: {fault[1]}: {fault[2]}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="session length, s")
    parser.add_argument("--busy", action="store_true", help="run a second busy process")
    parser.add_argument("--both", action="store_true", help="run without, then with --busy")
    parser.add_argument("--no-rt", action="store_true", help="do not ask for SCHED_FIFO")
    parser.add_argument("--mode", default="aan", choices=("aan", "passive", "pd"),
                        help="law mode (pd: the loop without the MPC)")
    parser.add_argument("--condition", default="EA", help="R|EA|ER|FA|FR")
    parser.add_argument("--spin-margin", type=float, default=2e-4,
                        help="busy-wait before each deadline, s")
    parser.add_argument("--prepare-margin", type=float, default=2e-4,
                        help="the next tick's preparation runs this long before the spin, "
                        "s (0: right after the command)")
    parser.add_argument("--solvers", default="qrqp,daqp",
                        help="MPC QP solvers to run one after the other (qrqp, daqp)")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args()
    cases = (False, True) if args.both else (args.busy,)
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    results = [run(args.duration, busy, not args.no_rt, args.mode, args.condition,
                   args.spin_margin, qp_solver=solver, prepare_margin_s=args.prepare_margin)
               for busy in cases for solver in solvers]
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        for res in results:
            _print(res)


if __name__ == "__main__":
    main()
