"""MPC benchmark: ``python benchmarks/mpc.py [--ticks N] [--intervals 10,20,40,100] [--json]``.

Same as ``kneeaan bench mpc``: for each N, min/median/p99/max solve time (µs, measured around
the Python call) over warm-started closed-loop ticks, RMS tracking error, sub-optimality
against converged IPOPT and IPOPT's own solve times.

Like a real-time process, it keeps OpenBLAS (loaded by numpy/scipy) single-threaded: its
idle worker threads spin and compete with the loop for this machine's 2 cores
(``OPENBLAS_NUM_THREADS`` set in the environment wins).
"""

import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported

from kneeaan.cli import main  # noqa: E402

if __name__ == "__main__":
    main(["bench", "mpc", *sys.argv[1:]])
