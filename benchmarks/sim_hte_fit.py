"""What a simple offline HTE regression finds on the virtual subjects, vs. the paper.

For each paper subject: six 4 s cycles in each of R, EA, ER, FA, FR under a stiff PD
controller; envelope = the paper's processing (band-pass 10–500 Hz, rectify, 2 Hz
low-pass), zero-phase and causal, sampled at the control ticks; least squares of
``τ = b0 + a1·ch1 + a2·ch2`` with the best lead in ±0.2 s, against

- the true human torque (``/sim`` ground truth), and
- the paper's reference torque ``τhr = τe,R − τe,C`` (same phase of the cycle).

Also prints the EMG median frequency and the simulator's real-time factor.

    .venv/bin/python benchmarks/sim_hte_fit.py [--subjects paper-S1 ...] [--cycles 6]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import signal

from kneeaan.hardware.sim import SimBackend, SimulatorSettings, load_virtual_subject
from kneeaan.hte import fit_hte
from kneeaan.workflows.simulate import PdGains, simulate_records

FS_EMG = 2048.0
RATE = 500.0


def envelope(raw: np.ndarray, causal: bool) -> np.ndarray:
    band = signal.butter(2, [10.0, 500.0], btype="bandpass", fs=FS_EMG, output="sos")
    low = signal.butter(2, 2.0, fs=FS_EMG, output="sos")
    if causal:
        return signal.sosfilt(low, np.abs(signal.sosfilt(band, raw, axis=0)), axis=0)
    return signal.sosfiltfilt(low, np.abs(signal.sosfiltfilt(band, raw, axis=0)), axis=0)


def trial(subject, condition: str, seconds: float, seed: int):
    backend = SimBackend(SimulatorSettings(), subject, condition, seed=seed)
    backend.open()
    t0 = time.perf_counter()
    recs = simulate_records(backend, seconds, gains=PdGains(kp_nm_per_rad=300.0,
                                                            kd_nm_s_per_rad=6.0))
    elapsed = time.perf_counter() - t0
    valid = np.arange(recs["emg_t"].shape[1]) < recs["emg_count"][:, None]
    emg_t, emg_raw = recs["emg_t"][valid], recs["emg_raw"][valid].astype(float)
    return recs, emg_t, emg_raw, elapsed


def fit(envs: list[np.ndarray], taus: list[np.ndarray], max_lead_s: float
        ) -> tuple[tuple[float, float, float], float, float]:
    """``kneeaan.hte.fit_hte`` over trials (pairs never cross one): (b0, a1, a2), lead in
    s, rmse in N·m, best lead in ±max_lead_s."""
    trials = np.concatenate([np.full(len(tau), i) for i, tau in enumerate(taus)])
    model = fit_hte(np.concatenate(envs), np.concatenate(taus), RATE, max_lead_s=max_lead_s,
                    trial_ids=trials)
    return (model.b0, model.a1, model.a2), model.lead_s, model.rmse_nm


def median_frequency(x: np.ndarray) -> float:
    f, p = signal.welch(x, fs=FS_EMG, nperseg=1024)
    c = np.cumsum(p)
    return float(f[np.searchsorted(c, c[-1] / 2)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", nargs="+", default=["paper-S1", "paper-S2", "paper-S3"])
    parser.add_argument("--cycles", type=int, default=6)
    args = parser.parse_args()
    seconds = 4.0 * args.cycles
    ticks_total, elapsed_total = 0, 0.0
    for name in args.subjects:
        subject = load_virtual_subject(name)
        envs = {True: [], False: []}
        tau_true, tau_e, tau_hr = [], {}, []
        medians = []
        for i, cond in enumerate(("R", "EA", "ER", "FA", "FR")):
            recs, emg_t, raw, elapsed = trial(subject, cond, seconds, seed=10 + i)
            ticks_total += len(recs)
            elapsed_total += elapsed
            for causal in (True, False):
                env = envelope(raw, causal)
                envs[causal].append(np.column_stack(
                    [np.interp(recs["t"], emg_t, env[:, c]) for c in range(2)]))
            tau_true.append(recs["sim_tau_h"])
            tau_e[cond] = recs["tau_e_measured"]
            active = raw[:, 0 if cond in ("EA", "FR") else 1]
            if cond != "R":
                medians.append(median_frequency(active))
        for cond in ("EA", "ER", "FA", "FR"):
            tau_hr.append(tau_e["R"] - tau_e[cond])
        print(f"{name}: paper b0={subject.hte.b0:.3f} a1={subject.hte.a1:.1f} "
              f"a2={subject.hte.a2:.1f}; EMG median frequency of the active muscle "
              f"{np.mean(medians):.1f} Hz; true tau_h range "
              f"{np.ptp(np.concatenate(tau_true)):.1f} N*m")
        for causal in (False, True):
            for against, envs_used, taus in (("true tau_h ", envs[causal], tau_true),
                                             ("tau_hr     ", envs[causal][1:], tau_hr)):
                coef, lead_s, rmse = fit(envs_used, taus, max_lead_s=0.2)
                print(f"  {'causal    ' if causal else 'zero-phase'} vs {against}: "
                      f"b0={coef[0]:+.3f} a1={coef[1]:6.1f} a2={coef[2]:7.1f} "
                      f"lead={lead_s * 1e3:+5.0f} ms rmse={rmse:.2f} N*m")
    print(f"simulator alone (PD loop incl.): {ticks_total / elapsed_total:.0f} ticks/s = "
          f"{ticks_total / elapsed_total / RATE:.1f}x real time")


if __name__ == "__main__":
    main()
