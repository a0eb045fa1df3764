"""Truth recovery of the full calibration on the simulator, with the default settings.

Runs ``kneeaan calibrate exo`` once, then ``limb`` and ``hte`` for each paper subject, live
through real (unpaced) sessions in a temporary data root, and prints identified versus true
values, the fit statistics and the wall time of each step.

    .venv/bin/python benchmarks/calibration.py [--subjects paper-S1,paper-S2,paper-S3]
                                               [--trial-duration 20] [--repetitions 6]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    from kneeaan.emg import EnvelopeSettings, causal_delay
    from kneeaan.hardware.sim import PAPER_EXO, load_virtual_subject
    from kneeaan.storage import ProfileStore, SubjectProfile
    from kneeaan.workflows.calibration import (
        CalibrationRun,
        CalibrationSettings,
        calibrate_exo,
        calibrate_hte,
        calibrate_limb,
    )

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", default="paper-S1,paper-S2,paper-S3")
    parser.add_argument("--trial-duration", type=float, default=20.0)
    parser.add_argument("--repetitions", type=int, default=6)
    args = parser.parse_args()
    settings = CalibrationSettings(trial_min_s=args.trial_duration,
                                   hte_repetitions=args.repetitions)

    def pct(value, truth):
        return f"{value:.4g} ({100 * (value / truth - 1):+.2f} %)"

    with tempfile.TemporaryDirectory() as tmp:
        home = Path(tmp)
        run = CalibrationRun(home=home, settings=settings)
        t0 = time.perf_counter()
        exo = calibrate_exo(run)
        print(f"exo  ({time.perf_counter() - t0:.1f} s wall): "
              + ", ".join(f"{k} {pct(exo.values[k], v)}" for k, v in PAPER_EXO.as_dict().items())
              + f"; RMSE {exo.fit['rmse_nm']:.4f} N*m, cond {exo.fit['condition_number']:.3f}")
        store = ProfileStore(home)
        for name in args.subjects.split(","):
            subject = load_virtual_subject(name)
            store.save_subject(SubjectProfile(subject_id=name, virtual_subject=name))
            t0 = time.perf_counter()
            limb = calibrate_limb(run, name)
            truth = subject.limb_params().as_dict()
            print(f"{name} limb ({time.perf_counter() - t0:.1f} s wall): "
                  + ", ".join(f"{k} {pct(limb.values[k], v)}" for k, v in truth.items())
                  + f"; tau_e RMSE {limb.fit['rmse_nm']:.4f} N*m")
            t0 = time.perf_counter()
            hte = calibrate_hte(run, name)
            v, f = hte.values, hte.fit
            delay = causal_delay(EnvelopeSettings(lowpass_hz=f["envelope_lowpass_hz"]), 2048.0)
            expected = subject.muscles.electromechanical_delay_s - delay.total_s
            tracking = max(c["tracking_rms_rad"] for c in f["conditions"].values())
            print(f"{name} hte  ({time.perf_counter() - t0:.1f} s wall): b0 {v['b0']:.3f} "
                  f"a1 {v['a1']:.1f} (truth {subject.hte.a1:g}) a2 {v['a2']:.1f} "
                  f"(truth {subject.hte.a2:g}) lead {1e3 * v['lead_s']:.0f} ms (expected "
                  f"{1e3 * expected:.0f} ms); RMSE {f['rmse_nm']:.2f} N*m, NRMSE "
                  f"{f['nrmse']:.4f}, accuracy {100 * f['accuracy']:.2f} %, CV RMSE "
                  f"{f['cv_rmse_nm']:.2f} N*m, tau_hr range {f['tau_range_nm']:.1f} N*m, "
                  f"max tracking RMS {tracking:.4f} rad")


if __name__ == "__main__":
    main()
