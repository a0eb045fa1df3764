"""The MPC in closed loop with the control law, resisting people included (docs/mpc.md).

For each QP solver (``MpcSettings.qp_solver``), presets × conditions × seeds: the control
law on the simulator (paper-S1 calibrated with its ground truth, ``solve_budget_s`` off,
unpaced), ``--duration`` s per run. Prints per solver the failed MPC steps
(``mpc-failure`` events), safe stops, the RMS tracking error over all runs and the solve
time percentiles (µs, ``solve_time`` of the records), and the largest difference of the
per-run RMS errors between the solvers. The runs of the solvers alternate, so a load
change of the machine hits both.

Usage::

    .venv/bin/python benchmarks/mpc_resisting.py [--solvers qrqp,daqp] [--seeds 8]
        [--duration 8] [--presets paper,safe] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # like the controller process; before numpy

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from control_truth import run_law, truth_config  # noqa: E402

from kneeaan.control.law import ControlLaw  # noqa: E402

PRESETS = ("paper", "safe")
CONDITIONS = ("R", "EA", "ER", "FA", "FR")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solvers", default="qrqp,daqp")
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--duration", type=float, default=8.0, help="s per run")
    parser.add_argument("--presets", default=",".join(PRESETS),
                        help="comma-separated (to split the sweep over processes)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    presets = [s.strip() for s in args.presets.split(",") if s.strip()]
    laws = {(preset, solver): ControlLaw.from_config(
        truth_config(preset, mpc={"qp_solver": solver}))
        for preset in presets for solver in solvers}
    totals = {s: {"runs": 0, "mpc_failures": 0, "safe_stops": 0, "errors": [],
                  "solve": []} for s in solvers}
    per_run: dict[tuple, dict] = {}
    # seeds outermost: a sweep stopped early has covered every preset and condition
    for seed in range(1, args.seeds + 1):
        for preset in presets:
            for condition in CONDITIONS:
                for solver in solvers:
                    run = run_law(laws[preset, solver], condition, args.duration,
                                  seed=seed)
                    rec = run.records
                    error = rec["theta"] - rec["theta_ref"]
                    t = totals[solver]
                    t["runs"] += 1
                    t["mpc_failures"] += run.kinds.count("mpc-failure")
                    t["safe_stops"] += run.kinds.count("safe-stop")
                    t["errors"].append(error)
                    t["solve"].append(rec["solve_time"][rec["solve_time"] > 0])
                    per_run[preset, condition, seed, solver] = float(
                        np.sqrt(np.mean(error**2)))
                    print(f"{preset} {condition} seed {seed} {solver}: RMS "
                          f"{per_run[preset, condition, seed, solver] * 1e3:.3f} mrad, "
                          f"{run.kinds.count('mpc-failure')} failed steps, "
                          f"{run.kinds.count('safe-stop')} safe stops, solve max "
                          f"{rec['solve_time'].max() * 1e6:.0f} µs", file=sys.stderr,
                          flush=True)
    out = {"duration_s": args.duration, "seeds": args.seeds, "solvers": {}}
    for solver, t in totals.items():
        error = np.concatenate(t["errors"])
        solve = np.concatenate(t["solve"]) * 1e6
        p50, p99, p999 = np.percentile(solve, [50, 99, 99.9])
        out["solvers"][solver] = {
            "runs": t["runs"], "mpc_failures": t["mpc_failures"],
            "safe_stops": t["safe_stops"],
            "rms_error_mrad": float(np.sqrt(np.mean(error**2))) * 1e3,
            "solve_us": {"p50": p50, "p99": p99, "p99.9": p999, "max": float(solve.max())}}
    if len(solvers) > 1:
        base = solvers[0]
        out["max_run_rms_difference_mrad"] = {s: max(
            abs(per_run[key[:3] + (s,)] - per_run[key]) for key in per_run
            if key[3] == base) * 1e3 for s in solvers[1:]}
    out["load_average"] = os.getloadavg()[0]
    if args.json:
        print(json.dumps(out))
        return
    for solver, s in out["solvers"].items():
        u = s["solve_us"]
        print(f"{solver}: {s['runs']} runs, {s['mpc_failures']} failed MPC steps, "
              f"{s['safe_stops']} safe stops, RMS error {s['rms_error_mrad']:.2f} mrad, "
              f"solve p50 {u['p50']:.1f} p99 {u['p99']:.1f} p99.9 {u['p99.9']:.1f} "
              f"max {u['max']:.0f} µs")
    for solver, d in out.get("max_run_rms_difference_mrad", {}).items():
        print(f"largest per-run RMS difference {solvers[0]} vs {solver}: {d:.4f} mrad")
    print(f"load average {out['load_average']:.1f}")


if __name__ == "__main__":
    main()
