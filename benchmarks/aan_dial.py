"""The compliance dial of issue 13: pA (and pS) against leg-ahead error, R_h and braking work.

For each preset, condition and pA, runs the ground-truth-calibrated ``aan`` law on virtual
subjects (``kneeaan.workflows.dial.measure``, in-process, unpaced) over several seeds and
prints the issue's table over the condition's phase (EA: extension, FA: flexion; ER/FR with
``--conditions ER,FR --sweep p_s``): mean m, median θ − θr (mean over seeds, and its spread
max − min), mean τe, braking work ∫min(0, τe·θ̇)dt, the person's work ∫τh·θ̇ dt and positive
work, braking share, R_h, max |θ̇|; then the number of distinguishable levels of the error.

Usage::

    .venv/bin/python benchmarks/aan_dial.py [--presets paper,safe] [--subjects paper-S1]
        [--conditions EA,FA] [--sweep p_a|p_s] [--values 0,0.25,0.5,0.75,1]
        [--seeds 1,2,3,4] [--duration 12] [--skip 4] [--workers 2] [--json]
        [--tracking-decades D] [--torque-reference zero|gravity|need] [--no-human-torque]
        [--human-torque-exponent K] [--w-theta W] [--w-tau W]

``--draw N`` adds N subjects drawn around ``--subjects`` as ``kneeaan study --draw`` does
(``--draw-seed``).

``--transparent`` instead measures the virtual people alone (issue 13, item 6): in every
assisted phase (EA: extension, FA: flexion) the robot is transparent (gravity compensation
of leg and exoskeleton only), in the other phase it tracks the reference (PD + gravity
compensation); printed over the assisted phases of ``--duration`` s from ``--skip`` s:
median θ − θr (mean and range over the seeds), max |θ̇| and the range of θ.

The options from ``--tracking-decades`` on override the preset or the MPC's weights (the
candidates of docs/control.md, "The compliance dial").
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from kneeaan.hardware.sim import load_virtual_subject  # noqa: E402
from kneeaan.report.sweep import distinguishable_levels  # noqa: E402
from kneeaan.workflows.dial import YIELD_SIGN, measure, transparent_run  # noqa: E402
from kneeaan.workflows.study import draw_subjects  # noqa: E402


def transparent(subjects: list, seeds: list[int], workers: int, as_json: bool) -> None:
    """The virtual people alone, over seeds (see the module's docstring)."""
    runs = [(s, c, seed) for s in subjects for c in ("EA", "FA") for seed in seeds]
    with ProcessPoolExecutor(workers) as pool:
        rows = list(pool.map(transparent_run, *(list(column) for column in zip(*runs,
                                                                                 strict=True))))
    if as_json:
        print(json.dumps(rows))
        return
    print(f"transparent robot in the assisted phase, seeds {seeds}")
    print("| subject | cond | median θ−θr (rad), mean [min, max] over seeds | max |θ̇| (rad/s) "
          "| θ range (rad) |")
    print("|---|---|---|---|---|")
    for subject in subjects:
        for cond in ("EA", "FA"):
            sel = [r for r in rows if (r["subject"], r["condition"]) == (subject.name, cond)]
            med = np.array([r["median_error_rad"] for r in sel])
            print(f"| {subject.name} | {cond} | {med.mean():+.3f} [{med.min():+.3f}, "
                  f"{med.max():+.3f}] | {max(r['max_abs_theta_dot'] for r in sel):.2f} | "
                  f"[{min(r['theta_min'] for r in sel):.2f}, "
                  f"{max(r['theta_max'] for r in sel):.2f}] |")


def _one(job: tuple) -> dict:
    preset, subject, cond, name, value, seed, duration, skip, fields = job
    point = measure(subject, cond, preset=preset, seed=seed,
                    duration_s=duration, skip_s=skip, **{name: value}, **fields)
    return {"preset": preset, "subject": subject.name, **point.as_dict()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="paper,safe")
    parser.add_argument("--subjects", default="paper-S1")
    parser.add_argument("--conditions", default="EA,FA")
    parser.add_argument("--sweep", default="p_a", choices=("p_a", "p_s"))
    parser.add_argument("--values", default="0,0.25,0.5,0.75,1")
    parser.add_argument("--seeds", default="1,2,3,4")
    parser.add_argument("--duration", type=float, default=12.0)
    parser.add_argument("--skip", type=float, default=4.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--tracking-decades", type=float, default=None)
    parser.add_argument("--torque-reference", default=None, choices=("zero", "gravity", "need"))
    parser.add_argument("--human-torque-exponent", type=float, default=None,
                        help="human_torque_tracking_exponent k (φ(m)^k·τ̂h in the MPC)")
    parser.add_argument("--no-human-torque", action="store_true",
                        help="human_torque_in_model = false (τ̂h for the FLA only)")
    parser.add_argument("--w-theta", type=float, default=None, help="MPC tracking weight, 1/rad²")
    parser.add_argument("--w-tau", type=float, default=None, help="MPC torque weight, 1/(N·m)²")
    parser.add_argument("--draw", type=int, default=0,
                        help="add N subjects drawn around --subjects (kneeaan study --draw)")
    parser.add_argument("--draw-seed", type=int, default=1)
    parser.add_argument("--transparent", action="store_true")
    args = parser.parse_args()
    base = [load_virtual_subject(name) for name in args.subjects.split(",")]
    subjects = base + draw_subjects(base, args.draw, args.draw_seed)
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.transparent:
        transparent(subjects, seeds, args.workers, args.json)
        return
    fields: dict = {}
    if args.tracking_decades is not None:
        fields["tracking_weight_decades"] = args.tracking_decades
    if args.torque_reference is not None:
        fields["torque_reference"] = args.torque_reference
    if args.human_torque_exponent is not None:
        fields["human_torque_tracking_exponent"] = args.human_torque_exponent
    if args.no_human_torque:
        fields["human_torque_in_model"] = False
    weights = {name: value for name, value in (("w_theta", args.w_theta), ("w_tau", args.w_tau))
               if value is not None}
    if weights:
        fields["mpc"] = weights
    values = [float(v) for v in args.values.split(",")]
    jobs = [(preset, subject, cond, args.sweep, value, seed, args.duration, args.skip, fields)
            for preset in args.presets.split(",") for subject in subjects
            for cond in args.conditions.split(",") for value in values for seed in seeds]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(_one, jobs))
    if args.json:
        print(json.dumps(rows))
        return
    names = [subject.name for subject in subjects]
    print(f"{args.sweep} dial, subjects {','.join(names)}, seeds {args.seeds}, "
          f"{args.duration:g} s runs, metrics from {args.skip:g} s; overrides {fields or 'none'}")
    print("| preset | subject | cond | " + args.sweep + " | mean m | median θ−θr (rad) | spread "
          "| mean τe (N·m) | braking (J) | human work (J) | human +work (J) | braking share "
          "| beyond support | R_h | max θ̇ |")
    print("|---" * 15 + "|")
    for preset in args.presets.split(","):
        for subject in names:
            for cond in args.conditions.split(","):
                errors = []
                for value in values:
                    sel = [r for r in rows if (r["preset"], r["subject"], r["condition"],
                                               r[args.sweep]) == (preset, subject, cond, value)]
                    med = np.array([r["median_error_rad"] for r in sel])
                    errors.append(med * YIELD_SIGN[cond])

                    def mean(key, sel=sel):
                        return float(np.mean([r[key] for r in sel]))

                    print(f"| {preset} | {subject} | {cond} | {value:g} | "
                          f"{mean('mean_mode_weight'):.2f} | {med.mean():+.3f} | "
                          f"{np.ptp(med):.3f} | {mean('mean_tau_e_nm'):+.2f} | "
                          f"{mean('braking_work_j'):.1f} | {mean('human_work_j'):.1f} | "
                          f"{mean('human_positive_work_j'):.1f} | "
                          f"{mean('braking_share'):.2f} | "
                          f"{mean('braking_beyond_support_share'):.2f} | {mean('r_h'):.3f} | "
                          f"{max(r['max_abs_theta_dot'] for r in sel):.2f} |")
                print(f"<!-- {preset} {subject} {cond}: {distinguishable_levels(errors)} "
                      f"distinguishable levels of the yielding error over {args.sweep} -->")


if __name__ == "__main__":
    main()
