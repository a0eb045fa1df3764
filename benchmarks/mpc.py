"""MPC benchmark: ``python benchmarks/mpc.py [--ticks N] [--intervals 10,20,40,100] [--json]``.

Same as ``kneeaan bench mpc``: for each N, min/median/p99/max solve time (µs, measured around
the Python call) over warm-started closed-loop ticks, RMS tracking error, sub-optimality
against converged IPOPT and IPOPT's own solve times.
"""

import sys

from kneeaan.cli import main

if __name__ == "__main__":
    main(["bench", "mpc", *sys.argv[1:]])
