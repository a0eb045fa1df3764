"""Wall time of the full paper study, unpaced, and its speed-up over real time.

Runs protocols/paper-study.toml (exo, limb and HTE calibration, then 5 x 24 s AAN sessions)
on the three paper subjects with the process pool, and prints the wall time, the simulated
time (every tick of every session, calibration included), the speed-up and the CPU time the
tasks used. The session logs are kept as ``kneeaan study`` keeps them (in a temporary
output folder, or in ``--out DIR``), so moving them is part of the time.

    .venv/bin/python benchmarks/study.py [--preset paper|safe|both] [--workers N]
                                         [--out DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from kneeaan.hardware.sim import load_virtual_subject
from kneeaan.workflows.protocol import load_protocol
from kneeaan.workflows.study import StudySpec, run_study

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper", choices=("paper", "safe", "both"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None, help="output folder kept (default: temporary)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    protocol = load_protocol(ROOT / "protocols" / "paper-study.toml")
    subjects = tuple(load_virtual_subject(n).model_dump(mode="json")
                     for n in ("paper-S1", "paper-S2", "paper-S3"))
    presets = ("paper", "safe") if args.preset == "both" else (args.preset,)
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="kneeaan-bench-study-") as tmp:
        study = run_study(StudySpec(protocol=protocol, subjects=subjects, presets=presets),
                          workers=args.workers, out_dir=args.out or Path(tmp) / "study")
        wall_s = time.perf_counter() - t0
    sim_s = sum(s["sim_s"] for s in study["subjects"])
    cpu_s = sum(s["cpu_s"] for s in study["subjects"])
    result = {"protocol": protocol.name, "presets": list(presets), "workers": args.workers,
              "tasks": study["tasks"], "logs_kept": len(study["logs"]), "wall_s": wall_s,
              "sim_s": sim_s,
              "speedup_over_real_time": sim_s / wall_s, "task_cpu_s": cpu_s,
              "sim_s_per_cpu_s": sim_s / cpu_s, "cpu_count": os.cpu_count(),
              "load_average_at_start": load0, "load_average_at_end": os.getloadavg()[0]}
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"paper study, presets {', '.join(presets)}, {args.workers} workers, "
          f"{study['tasks']} tasks, {len(study['logs'])} session logs kept")
    print(f"  wall time          {wall_s:8.1f} s")
    print(f"  simulated time     {sim_s:8.1f} s   (speed-up over real time {sim_s / wall_s:.1f}x)")
    print(f"  task CPU time      {cpu_s:8.1f} s   ({sim_s / cpu_s:.1f} s simulated per CPU s)")
    print(f"  load average       {load0:.2f} at start, {os.getloadavg()[0]:.2f} at end "
          f"({os.cpu_count()} CPUs)")


if __name__ == "__main__":
    main()
