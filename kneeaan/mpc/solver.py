"""The real-time MPC: build once (compiled and cached), then a cheap ``step`` per tick.

``MpcSolver.build(settings, params)`` generates the SQP step of ``kneeaan.mpc.sqp`` to C,
compiles and caches it (``kneeaan.mpc.codegen``) and binds it with ctypes
(``kneeaan.mpc.binding``); without a C compiler it falls back, with a warning, to the
interpreted casadi Function (same numbers, ~100× slower). ``step`` warm-starts from the
previous primal and dual solution shifted by one control period; the first step after
``build``/``reset`` is converged from a cold start (DESIGN §5). Every solve is checked: the
QP's return code, non-finite outputs and the QP's bound and constraint residuals.
"""

from __future__ import annotations

import math
import time
import warnings
from enum import StrEnum
from pathlib import Path
from typing import NamedTuple

import casadi as ca
import numpy as np

from kneeaan.errors import SolverError
from kneeaan.model import KneeParams
from kneeaan.mpc import codegen
from kneeaan.mpc.binding import CompiledFunction
from kneeaan.mpc.ocp import (
    OcpStructure,
    build_ocp,
    constants_vector,
    initial_guess,
    param_layout,
)
from kneeaan.mpc.settings import MpcSettings
from kneeaan.mpc.sqp import (
    INFO_COST,
    INFO_MAX_SLACK,
    INFO_PROBE,
    INFO_QP_VIOLATION,
    INFO_STEP,
    N_INFO,
    build_sqp_step,
)

FUNCTION_NAME = "kneeaan_mpc_sqp"


class MpcStatus(StrEnum):
    """Outcome of one ``MpcSolver.step``."""

    OK = "ok"
    MAX_ITERATIONS = "max-iterations"  #: converged mode: iteration limit before convergence
    QP_FAILURE = "qp-failure"  #: the QP solver returned an error
    NONFINITE = "nonfinite"  #: NaN or inf in the solution (e.g. a non-finite measurement)
    BOUND_VIOLATION = "bound-violation"  #: the QP's solution violates its bounds


class MpcResult(NamedTuple):
    """Result of one MPC step (immutable).

    ``tau_e`` is the first move to apply (N·m) when ``ok``; it is NaN otherwise, and the
    caller (the safety supervisor) decides: ``planned_torque(plan_age_s)`` gives the last
    good plan's torque for now. ``u_plan`` (N,), ``predicted_theta``/``predicted_theta_dot``
    (N+1,) are the plan of this solve when ``ok``, else of the last good solve (age
    ``plan_age_s``). ``cost`` is the paper's (unscaled) cost of the plan.
    """

    tau_e: float
    status: MpcStatus
    iterations: int
    solve_time_s: float
    cost: float
    predicted_theta: np.ndarray
    predicted_theta_dot: np.ndarray
    u_plan: np.ndarray
    plan_age_s: float
    interval_s: float
    max_state_slack: float
    qp_violation: float

    @property
    def ok(self) -> bool:
        """True when ``tau_e`` may be applied (status ``ok`` or ``max-iterations``)."""
        return self.status is MpcStatus.OK or self.status is MpcStatus.MAX_ITERATIONS

    def planned_torque(self, elapsed_s: float) -> float:
        """Torque of the plan ``elapsed_s`` after it was computed (last value held), N·m."""
        if self.u_plan.size == 0:
            return math.nan
        k = min(int(max(elapsed_s, 0.0) / self.interval_s), self.u_plan.size - 1)
        return float(self.u_plan[k])


class _Buffers(NamedTuple):
    w_new: np.ndarray
    lam_w_new: np.ndarray
    lam_g_new: np.ndarray
    w_shift: np.ndarray
    lam_w_shift: np.ndarray
    lam_g_shift: np.ndarray
    info: np.ndarray


def _new_buffers(structure: OcpStructure) -> _Buffers:
    n_w, n_g = structure.n_w, structure.n_g
    return _Buffers(*(np.zeros(n) for n in (n_w, n_w, n_g, n_w, n_w, n_g, N_INFO)))


class _CompiledEngine:
    backend = "compiled"

    def __init__(self, function: CompiledFunction) -> None:
        self._function = function

    def prepare(self, inputs, outputs):
        return (self._function.pointer_array(inputs, outputs=False),
                self._function.pointer_array(outputs, outputs=True))

    def run(self, handle) -> int:
        return self._function.call(handle[0], handle[1])


class _InterpretedEngine:
    backend = "interpreted"

    def __init__(self, function: ca.Function) -> None:
        self._function = function

    def prepare(self, inputs, outputs):
        return inputs, outputs

    def run(self, handle) -> int:
        inputs, outputs = handle
        try:
            values = self._function(*inputs)
        except RuntimeError:
            return 1
        for out, value in zip(outputs, values, strict=True):
            out[:] = np.asarray(value, dtype=float).ravel()
        return 0


class MpcSolver:
    """Compiled, warm-started MPC of DESIGN §5. Create with ``MpcSolver.build``."""

    def __init__(self, settings: MpcSettings, params: KneeParams, engine, *,
                 library: Path | None) -> None:
        self.settings = settings
        self.params = params
        self.structure = OcpStructure.from_settings(settings)
        self.library = library
        self._engine = engine
        n = settings.intervals
        self._n = n
        self._layout = param_layout(n)
        self._p = np.zeros(self.structure.n_p)
        self._p[self._layout.constants] = constants_vector(settings, params)
        self._cold = _Buffers(*(np.zeros(b.size) for b in _new_buffers(self.structure)))
        self._sets = (_new_buffers(self.structure), _new_buffers(self.structure))
        cold_in = (self._cold.w_new, self._cold.lam_w_new, self._cold.lam_g_new, self._p)
        # handles[(source, target)] with source "cold" or (set, "shift"|"same")
        self._from_cold = engine.prepare(cold_in, self._sets[0])
        self._from = {}
        for j in (0, 1):
            src = self._sets[j]
            same = (src.w_new, src.lam_w_new, src.lam_g_new, self._p)
            shift = (src.w_shift, src.lam_w_shift, src.lam_g_shift, self._p)
            self._from[(j, "same")] = engine.prepare(same, self._sets[1 - j])
            self._from[(j, "shift")] = engine.prepare(shift, self._sets[1 - j])
        self._empty = np.zeros(0)
        self.reset()

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, settings: MpcSettings, params: KneeParams, *,
              cache_dir: Path | str | None = None) -> MpcSolver:
        """Build (or load from the cache) the solver for ``settings`` and ``params``.

        Parameters
        ----------
        settings : MpcSettings
            Problem and solver settings.
        params : KneeParams
            Model of the knee (exoskeleton + limb), used as runtime constants: one compiled
            library serves every subject with the same problem structure.
        cache_dir : path, optional
            Where compiled libraries are cached (default ``codegen.default_cache_dir()``).
        """
        structure = OcpStructure.from_settings(settings)
        function = build_sqp_step(build_ocp(structure), settings, FUNCTION_NAME)
        compiler = codegen.find_compiler()
        if compiler is None:
            warnings.warn(
                "kneeaan.mpc: no C compiler found ($CC, cc, gcc, clang); using the "
                "interpreted casadi solver, about 100x slower than the compiled one and "
                "not fit for a 500 Hz loop", RuntimeWarning, stacklevel=2)
            return cls(settings, params, _InterpretedEngine(function), library=None)
        source = codegen.generate_source(function)
        flags = tuple(settings.compile_flags)
        key = codegen.cache_key(source, structure, compiler, flags)
        directory = Path(cache_dir) if cache_dir is not None else codegen.default_cache_dir()
        library = codegen.compile_library(source, FUNCTION_NAME, key, directory, compiler,
                                          flags)
        engine = _CompiledEngine(CompiledFunction(library, FUNCTION_NAME))
        return cls(settings, params, engine, library=library)

    @property
    def backend(self) -> str:
        """``"compiled"`` or ``"interpreted"``."""
        return self._engine.backend

    def reset(self) -> None:
        """Forget the warm start: the next step is converged from a cold start."""
        self._current: int | None = None
        self._good: MpcResult | None = None
        self._good_time = 0.0
        self._ticks_since_good = 0

    # ------------------------------------------------------------------ per tick
    def step(self, theta: float, theta_dot: float, theta_ref: np.ndarray,
             tau_h_hat: np.ndarray, mode_weight: np.ndarray, *,
             shift: bool = True) -> MpcResult:
        """Solve the MPC for the current measurement.

        Parameters
        ----------
        theta, theta_dot : float
            Measured knee angle, rad, and velocity, rad/s.
        theta_ref : ndarray, shape (N+1,)
            θr now ([0]) and at the end of each interval, rad.
        tau_h_hat : ndarray, shape (N,)
            Estimated human torque per interval, N·m (ignored when
            ``settings.human_torque_in_model`` is False).
        mode_weight : ndarray, shape (N,)
            m per interval, 1 (clipped to [0, 1]).
        shift : bool
            Warm start from the previous solution shifted by ``settings.tick_s`` (the
            normal case); False re-solves from it unshifted (the same instance again).

        Returns
        -------
        MpcResult
        """
        p, lay = self._p, self._layout
        p[0] = theta
        p[1] = theta_dot
        p[lay.theta_ref] = theta_ref
        p[lay.tau_h_hat] = tau_h_hat
        p[lay.mode_weight] = mode_weight
        settings = self.settings
        run = self._engine.run
        t0 = time.perf_counter()
        if self._current is None:
            self._cold.w_new[:] = initial_guess(self.structure, theta, theta_dot, self.params,
                                                settings)
            self._cold.lam_w_new[:] = 0.0
            self._cold.lam_g_new[:] = 0.0
            rc = run(self._from_cold)
            target = 0
            limit = settings.first_solve_iterations
        else:
            source = self._current
            rc = run(self._from[(source, "shift" if shift else "same")])
            target = 1 - source
            limit = settings.max_iterations
        iterations = 1
        if rc != 0 and self._current is not None:
            rc = self._retry_without_duals(self._current, shift)
            target = 0
        out = self._sets[target]
        info = out.info
        converged = limit == 1
        while rc == 0 and iterations < limit:
            if info[INFO_STEP] < settings.step_tolerance:
                converged = True
                break
            rc = run(self._from[(target, "same")])
            if rc != 0:
                rc = self._retry_without_duals(target, False)
                target = 1
            target = 1 - target
            out = self._sets[target]
            info = out.info
            iterations += 1
        else:
            converged = converged or (rc == 0 and info[INFO_STEP] < settings.step_tolerance)
        solve_time = time.perf_counter() - t0

        if rc != 0:
            status = MpcStatus.QP_FAILURE
        elif not math.isfinite(info[INFO_PROBE]):
            status = MpcStatus.NONFINITE
        elif info[INFO_QP_VIOLATION] > settings.qp_violation_tol:
            status = MpcStatus.BOUND_VIOLATION
        elif not converged:
            status = MpcStatus.MAX_ITERATIONS
        else:
            status = MpcStatus.OK
        if status is MpcStatus.OK or status is MpcStatus.MAX_ITERATIONS:
            self._current = target
            w = out.w_new.copy()
            n = self._n
            result = MpcResult(
                float(w[2]), status, iterations, solve_time, float(info[INFO_COST]),
                w[0::5], w[1::5], w[2:5 * n:5], 0.0, settings.dt_s,
                float(info[INFO_MAX_SLACK]), float(info[INFO_QP_VIOLATION]))
            self._good = result
            self._ticks_since_good = 0
            return result
        return self._failed(status, iterations, solve_time, info)

    def _retry_without_duals(self, source: int, shift: bool) -> int:
        """Re-solve a failed QP from the same primal point with zero multipliers.

        qrqp can cycle on a degenerate warm-started active set (an exact-penalty corner:
        a state bound, its slack and a torque bound active together); a cold dual start
        usually resolves it. The result lands in set 0.
        """
        src = self._sets[source]
        self._cold.w_new[:] = src.w_shift if shift else src.w_new
        self._cold.lam_w_new[:] = 0.0
        self._cold.lam_g_new[:] = 0.0
        return self._engine.run(self._from_cold)

    def _failed(self, status: MpcStatus, iterations: int, solve_time: float,
                info: np.ndarray) -> MpcResult:
        """A failed step: NaN torque, the last good plan and its age (never silent)."""
        self._ticks_since_good += 1
        qp_violation = float(info[INFO_QP_VIOLATION]) if status is not MpcStatus.QP_FAILURE \
            else math.nan
        good = self._good
        if good is None:
            empty = self._empty
            return MpcResult(math.nan, status, iterations, solve_time, math.nan, empty, empty,
                             empty, math.inf, self.settings.dt_s, math.nan, qp_violation)
        return MpcResult(math.nan, status, iterations, solve_time, math.nan,
                         good.predicted_theta, good.predicted_theta_dot, good.u_plan,
                         self._ticks_since_good * self.settings.tick_s, good.interval_s,
                         math.nan, qp_violation)

    def set_params(self, params: KneeParams) -> None:
        """Change the model parameters (runtime constants; no rebuild, warm start kept)."""
        if not isinstance(params, KneeParams):
            raise SolverError(f"set_params expects KneeParams, got {type(params).__name__}")
        self.params = params
        self._p[self._layout.constants] = constants_vector(self.settings, params)
