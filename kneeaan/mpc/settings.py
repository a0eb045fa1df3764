"""Settings of the MPC (DESIGN §5): horizon, discretisation, weights, bounds, solver."""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from kneeaan.config import FrozenModel

TorqueReference = Literal["zero", "gravity", "need"]

#: Headers of the DAQP the condensed step's glue is written against (DAQP 0.5.0, as
#: casadi 3.8.2 ships it) and their SHA-256 over the concatenation in this order. The glue
#: fills DAQP's workspace buffers (the factor Rinv, v, scaling, d, M) itself, so another
#: DAQP, even one with the same API, may lay them out or read them differently.
DAQP_HEADERS = ("api.h", "constants.h", "daqp.h", "factorization.h", "types.h", "utils.h")
DAQP_HEADERS_SHA256 = "966c1929c89622e888d454bdbfd5eec62d81968a06892b939d539e7cc90b300d"


@functools.cache
def casadi_daqp_files() -> tuple[Path, Path] | None:
    """``(include directory, libdaqpstat.a)`` of the DAQP the installed casadi ships (the
    condensed step compiles against and links them), None when it ships none or a DAQP
    whose headers differ from :data:`DAQP_HEADERS_SHA256`: ``auto`` then takes the sparse
    qrqp QP."""
    import casadi

    root = Path(casadi.__file__).resolve().parent
    include, archive = root / "include", root / "libdaqpstat.a"
    headers = [include / "daqp" / name for name in DAQP_HEADERS]
    if not (archive.is_file() and all(path.is_file() for path in headers)):
        return None
    digest = hashlib.sha256()
    for path in headers:
        digest.update(path.read_bytes())
    return (include, archive) if digest.hexdigest() == DAQP_HEADERS_SHA256 else None


class MpcSettings(FrozenModel):
    """Everything that defines the MPC problem and how it is solved.

    The cost over the horizon is (DESIGN §5, the paper's eq. 2 with the sign fix of §1.1)
    ``Σ_{k=0}^{N-1} m_k·w_theta·(θr_{k+1} − θ_{k+1})² + w_tau·(u_k − r_k)²`` with
    ``r_k = 0`` (``torque_reference="zero"``, the paper) or ``r_k = τg·sin θ_k``
    (``"gravity"``: safety mode then means "compliant, leg carried").
    """

    horizon_s: float = Field(0.2, gt=0, le=5.0, description="prediction horizon, s")
    intervals: int = Field(20, ge=2, le=400, description="shooting intervals N")
    rk4_steps: int = Field(
        1, ge=1, le=20, description="RK4 steps per shooting interval (1 at the default "
        "10 ms interval: ≤ 4e-7 rad, rad/s from the exact flow per interval, docs/mpc.md)")
    w_theta: float = Field(1e4, gt=0, description="tracking weight, 1/rad²")
    w_tau: float = Field(0.1, gt=0, description="torque weight, 1/(N·m)²")
    tracking_weight_decades: float = Field(
        0.0, ge=0.0, le=8.0,
        description="D of the tracking weight m·10^(−D·(1−m))·w_theta: how many decades "
        "beyond the paper's linear m (D = 0) the tracking weight falls as m goes 1 → 0 "
        "(docs/control.md, 'The compliance dial')")
    human_torque_tracking_exponent: float = Field(
        0.0, ge=0.0, le=4.0,
        description="k of the person's torque in the MPC's prediction, φ(m)^k·τ̂h with φ(m) "
        "the tracking factor, for a torque pushing the way the reference goes (a resisting "
        "one stays whole): 0 is the paper's full τ̂h; with k > 0 the MPC counteracts an "
        "assisting person only as far as it is asked to track (docs/control.md, 'The compliance "
        "dial')")
    terminal_weight: float = Field(
        0.0,
        ge=0,
        description="extra weight on the tracking of θ and θ̇ at the horizon's end, as a "
        "multiple of m_{N-1}·w_theta (0 = the paper: no terminal cost)",
    )
    theta_bounds: tuple[float, float] = Field((0.0, 1.4), description="θ bounds, rad")
    theta_dot_bounds: tuple[float, float] = Field((-2.0, 2.0), description="θ̇ bounds, rad/s")
    tau_bounds: tuple[float, float] = Field((-25.0, 25.0), description="τe bounds, N·m")
    tick_s: float = Field(
        0.002,
        gt=0,
        description="time between successive steps (the control period), s; the warm start "
        "is the previous solution shifted by this much (interpolated between intervals)",
    )
    torque_reference: TorqueReference = "zero"
    human_torque_in_model: bool = True
    slack_penalty: float = Field(
        1e3,
        gt=0,
        description="exact L1 penalty on state-bound violation, per rad (or rad/s) and per "
        "interval, in units of w_theta (the objective is divided by w_theta)",
    )
    max_iterations: int = Field(
        1, ge=1, le=1000, description="SQP iterations per tick (1 = real-time iteration)"
    )
    first_solve_iterations: int = Field(
        100, ge=1, le=10000, description="SQP iterations allowed for the first (cold) solve"
    )
    step_tolerance: float = Field(
        1e-9, gt=0, description="converged when the SQP step's max-norm falls below this"
    )
    qp_solver: Literal["auto", "qrqp", "daqp"] = Field(
        "auto", description="QP of a tick's hard-bounded SQP iteration: 'daqp' condenses "
        "it to the N inputs and solves it with DAQP, a dual active-set solver for embedded "
        "MPC, through its C API (kneeaan.mpc.condensed); 'qrqp' (the solver before issue "
        "16) solves the sparse multiple-shooting QP with casadi's qrqp (kneeaan.mpc.sqp); "
        "'auto': daqp when casadi ships DAQP (measured faster at every N tried, 20 to 200: "
        "its condensed Hessian is factored by a Riccati recursion, docs/performance.md), "
        "else qrqp. Same QP; the soft-bounded fallback is qrqp's with both (docs/mpc.md)")
    qp_dual_inf_tol: float = Field(1e-6, gt=0, description="qrqp dual_inf_tol")
    qp_constr_viol_tol: float = Field(
        1e-12, gt=0, description="qrqp constr_viol_tol; its ratio to qp_dual_inf_tol is how "
        "much dual infeasibility qrqp's line search may trade for primal feasibility: at "
        "1e-8 (ratio 100) steps onto a state bound with m → 0 were cut short and qrqp "
        "'converged' 1e-4–1e-3 outside the bound (docs/mpc.md)")
    qp_max_iter: int = Field(
        1000, ge=1, description="QP iteration limit of cold solves (after build/reset: "
        "they need hundreds)")
    qp_max_iter_tick: int = Field(
        50, ge=1, description="QP iteration limit of the warm-started QPs of a tick: bounds "
        "a tick's worst case (a cycling QP fails fast and the caller falls back)")
    cold_restart_after: int = Field(
        3, ge=1, description="consecutive failed steps after which the next step is converged "
        "from a cold start (first_solve_iterations, qp_max_iter) instead of warm-started from "
        "the last good solution: a warm start that keeps failing (a QP needing more than "
        "qp_max_iter_tick active-set changes) is left, a single failure costs no cold solve")
    qp_violation_tol: float = Field(
        1e-6, gt=0, description="largest QP bound/constraint residual accepted after a solve"
    )
    compile_flags: tuple[str, ...] = Field(
        ("-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-fno-signed-zeros",
         "-fassociative-math", "-freciprocal-math", "-fno-semantic-interposition", "-fPIC",
         "-shared"),
        description="C compiler flags (NaN and inf keep their IEEE semantics: no "
        "-ffast-math, the solver's finiteness checks rely on them)")

    @field_validator("theta_bounds", "theta_dot_bounds", "tau_bounds")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        lo, hi = value
        if not lo < hi:
            raise ValueError(f"lower bound must be below upper bound, got {value!r}")
        return value

    @model_validator(mode="after")
    def _zero_torque_allowed(self) -> MpcSettings:
        lo, hi = self.tau_bounds
        if lo > 0 or hi < 0:
            raise ValueError(f"tau_bounds must contain 0 N·m, got {self.tau_bounds!r}")
        return self

    @property
    def hard_qp_solver(self) -> str:
        """The QP solver of the hard-bounded iteration, ``"qrqp"`` or ``"daqp"`` (``auto``:
        daqp when the installed casadi ships DAQP)."""
        if self.qp_solver != "auto":
            return self.qp_solver
        return "daqp" if casadi_daqp_files() is not None else "qrqp"

    @property
    def dt_s(self) -> float:
        """Length of one shooting interval, s."""
        return self.horizon_s / self.intervals
