"""Closed-loop picture and tick compute time of the control law (issue 5).

Runs ``ControlLaw`` on the simulator with a virtual subject calibrated with its ground truth
(HTE coefficients of the subject, lead = electromechanical delay − causal envelope delay)
in the five conditions and prints, per condition and movement phase: median tracking error,
R_h, RMS μA/μS, mean/RMS τe and safety events; then the compute time of ``law.control``
(the tick's critical path, as ``run_closed_loop`` records it; p50/p99/p99.9/max, µs) per
condition and over all ticks, and its share without the MPC.

Usage::

    .venv/bin/python benchmarks/control_law.py [--preset paper|safe] [--subject paper-S1]
        [--duration 24] [--skip 4] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # like the controller process; before numpy

import numpy as np  # noqa: E402

from kneeaan.config import CONDITIONS  # noqa: E402
from kneeaan.control.law import ControlLaw, LawConfig  # noqa: E402
from kneeaan.control.runner import control_arrays, run_closed_loop  # noqa: E402
from kneeaan.emg import EnvelopeSettings, causal_delay  # noqa: E402
from kneeaan.hardware.sim import PAPER_EXO, SimBackend, SimulatorSettings, load_virtual_subject  # noqa: E402
from kneeaan.hte import HteModel  # noqa: E402
from kneeaan.report.metrics import session_metrics  # noqa: E402


def _percentiles_us(x: np.ndarray) -> dict[str, float]:
    p50, p99, p999 = np.percentile(x, [50, 99, 99.9]) * 1e6
    return {"p50": p50, "p99": p99, "p99.9": p999, "max": float(x.max()) * 1e6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper", choices=("paper", "safe"))
    parser.add_argument("--subject", default="paper-S1")
    parser.add_argument("--duration", type=float, default=24.0, help="s per condition")
    parser.add_argument("--skip", type=float, default=4.0, help="leading s left out")
    parser.add_argument("--qp-violation-tol", type=float, default=None,
                        help="override MpcSettings.qp_violation_tol")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    subject = load_virtual_subject(args.subject)
    sim = SimulatorSettings()
    lead = (subject.muscles.electromechanical_delay_s
            - causal_delay(EnvelopeSettings(), sim.timing.emg_rate_hz).total_s)
    mpc = {} if args.qp_violation_tol is None else {"qp_violation_tol": args.qp_violation_tol}
    cfg = LawConfig(preset=args.preset, mode="aan", knee=PAPER_EXO + subject.limb_params(),
                    hte=HteModel(b0=subject.hte.b0, a1=subject.hte.a1, a2=subject.hte.a2,
                                 lead_s=lead),
                    mpc=mpc, safety={"solve_budget_s": None})
    law = ControlLaw.from_config(cfg)
    out: dict = {"preset": args.preset, "subject": args.subject, "intervals":
                 cfg.mpc.intervals, "duration_s": args.duration, "conditions": {}}
    all_compute, all_solve = [], []
    for cond in CONDITIONS:
        backend = SimBackend(sim, subject, cond, seed=1)
        backend.open()
        cpu0 = time.process_time()
        rec = run_closed_loop(law, backend, args.duration)
        cpu = time.process_time() - cpu0
        events = law.pop_events()
        metrics = session_metrics(control_arrays(rec), skip_s=args.skip)
        kinds = [k for _, k, _ in events]
        all_compute.append(rec["compute_time"])
        all_solve.append(rec["solve_time"])
        out["conditions"][cond] = {
            "cpu_s": cpu,
            "events": {k: kinds.count(k) for k in sorted(set(kinds))},
            "max_abs_theta_dot": float(np.abs(rec["theta_dot"]).max()),
            "min_theta": float(rec["theta"].min()),
            "max_abs_tau_e": float(np.abs(rec["tau_e"]).max()),
            "tick_us": _percentiles_us(rec["compute_time"]),
            "phases": {
                phase: {
                    "median_error_rad": m.tracking_error.median,
                    "rms_error_rad": m.abs_error_rms,
                    "r_h": m.r_h,
                    "rms_mu_a": m.rms_mu_a,
                    "rms_mu_s": m.rms_mu_s,
                    "rms_mode_weight": m.rms_mode_weight,
                    "mean_tau_e_nm": m.mean_tau_e,
                    "rms_tau_e_nm": m.rms_tau_e,
                } for phase, m in metrics.phases.items()
            },
        }
    compute = np.concatenate(all_compute)
    solve = np.concatenate(all_solve)
    out["tick_us"] = _percentiles_us(compute)
    out["tick_without_mpc_us"] = _percentiles_us(np.maximum(compute - solve, 0.0))
    if args.json:
        print(json.dumps(out))
        return
    print(f"preset {args.preset}, {args.subject}, N = {cfg.mpc.intervals}, "
          f"{args.duration:g} s per condition, metrics from {args.skip:g} s")
    for cond, c in out["conditions"].items():
        t = c["tick_us"]
        print(f"{cond:3s} cpu {c['cpu_s']:.1f} s  tick p50 {t['p50']:.0f} p99 {t['p99']:.0f} "
              f"max {t['max']:.0f} us  |thdot|max {c['max_abs_theta_dot']:.2f}  "
              f"theta min {c['min_theta']:.2f}  events {c['events']}")
        for phase, p in c["phases"].items():
            print(f"    {phase:9s} median err {p['median_error_rad']:+.3f} rad  "
                  f"rms err {p['rms_error_rad']:.3f}  R_h {p['r_h']:.3f}  "
                  f"RMS muA {p['rms_mu_a']:.2f}  muS {p['rms_mu_s']:.2f}  "
                  f"m {p['rms_mode_weight']:.2f}  tau_e mean {p['mean_tau_e_nm']:+.1f} "
                  f"rms {p['rms_tau_e_nm']:.1f} N*m")
    for name in ("tick_us", "tick_without_mpc_us"):
        t = out[name]
        print(f"{name}: p50 {t['p50']:.1f}  p99 {t['p99']:.1f}  p99.9 {t['p99.9']:.1f}  "
              f"max {t['max']:.1f}")


if __name__ == "__main__":
    main()
