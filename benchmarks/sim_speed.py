"""Real-time factor of the simulator backend (ticks per second of wall time).

    .venv/bin/python benchmarks/sim_speed.py [--seconds 20]

Prints, for the exoskeleton alone and a virtual subject in EA: backend-only ticks/s
(read, command, show reference, advance) and the same with ``kneeaan simulate``'s PD loop
filling records. Real time is 500 ticks/s.
"""

from __future__ import annotations

import argparse
import time

from kneeaan.hardware.sim import SimBackend, SimulatorSettings, load_virtual_subject
from kneeaan.trajectory import SinusoidReference
from kneeaan.workflows.simulate import simulate_records


def backend_only(subject, seconds: float) -> float:
    backend = SimBackend(SimulatorSettings(), subject, "EA", seed=0)
    backend.open()
    ref = SinusoidReference()
    dt = backend.settings.dt_s
    n = int(seconds / dt)
    thetas = [float(ref.theta(i * dt)) for i in range(n)]
    start = time.perf_counter()
    for i in range(n):
        fb = backend.actuator.read()
        backend.emg.read()
        backend.actuator.command_torque(100.0 * (thetas[i] - fb.theta))
        backend.show_reference(thetas[i], 0.0)
        backend.ground_truth()
        backend.advance(dt)
    return n / (time.perf_counter() - start)


def with_records(subject, seconds: float) -> float:
    backend = SimBackend(SimulatorSettings(), subject, "EA", seed=0)
    backend.open()
    start = time.perf_counter()
    recs = simulate_records(backend, seconds)
    return len(recs) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    for label, subject in (("exoskeleton alone", None),
                           ("paper-S1 in EA", load_virtual_subject("paper-S1"))):
        rate = backend_only(subject, args.seconds)
        print(f"{label:18s} backend only : {rate:7.0f} ticks/s = {rate / 500:5.1f}x real time")
        rate = with_records(subject, args.seconds)
        print(f"{label:18s} + PD records : {rate:7.0f} ticks/s = {rate / 500:5.1f}x real time")


if __name__ == "__main__":
    main()
