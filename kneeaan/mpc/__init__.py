"""Model predictive control of the knee (DESIGN §5).

``MpcSettings`` describes the problem, ``MpcSolver.build(settings, params)`` compiles (and
caches) the solver, ``.step(theta, theta_dot, theta_ref, tau_h_hat, mode_weight)`` returns
an ``MpcResult``; ``reference_solve`` / ``ReferenceSolver`` solve the same problem with IPOPT.
"""

from kneeaan.mpc.reference import ReferenceSolution, ReferenceSolver, reference_solve
from kneeaan.mpc.settings import MpcSettings
from kneeaan.mpc.solver import MpcResult, MpcSolver, MpcStatus

__all__ = [
    "MpcResult",
    "MpcSettings",
    "MpcSolver",
    "MpcStatus",
    "ReferenceSolution",
    "ReferenceSolver",
    "reference_solve",
]
