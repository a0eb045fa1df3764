"""The real-time MPC: build once (compiled and cached), then a cheap ``step`` per tick.

``MpcSolver.build(settings, params)`` generates the SQP steps of ``kneeaan.mpc.sqp`` to C
(one library), compiles and caches it (``kneeaan.compiled.codegen``) and binds it with ctypes
(``kneeaan.compiled.binding``); without a C compiler it falls back, with a warning, to the
interpreted casadi Functions (same numbers, ~100× slower). ``step`` warm-starts from the
previous primal solution shifted by one control period and its multipliers as they are
(``kneeaan.mpc.sqp``); the first step after ``build``/``reset``, and the step after
``cold_restart_after`` failed ones in a row, is converged from a cold start (DESIGN §5).
A failed step leaves the last good solution as the next step's warm start.

A tick first solves the hard-bounded QP (half the KKT system); it keeps that solution only
when it is provably the soft-bounded QP's (every state-bound multiplier within the exact
penalty ρ), else it solves the soft QP with slacks, and, if that fails, once more with
cold multipliers (qrqp can cycle on a degenerate warm-started active set). While the plan
uses slacks, ticks go to the soft QP directly. Every solve is checked: the QP's return
code, non-finite outputs and the QP's bound and constraint residuals.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import asdict
from enum import StrEnum
from pathlib import Path
from time import perf_counter
from typing import NamedTuple

import casadi as ca
import numpy as np

from kneeaan.compiled import codegen
from kneeaan.compiled.binding import CompiledFunction
from kneeaan.errors import SolverError
from kneeaan.model import KneeParams
from kneeaan.mpc.condensed import build_condensed_hard_step, daqp_build_args
from kneeaan.mpc.ocp import (
    STAGE,
    OcpStructure,
    build_ocp,
    constants_vector,
    initial_guess,
    param_layout,
)
from kneeaan.mpc.settings import MpcSettings
from kneeaan.mpc.sqp import (
    INFO_COST,
    INFO_DUAL_RATIO,
    INFO_MAX_SLACK,
    INFO_PROBE,
    INFO_QP_VIOLATION,
    INFO_STEP,
    N_INFO,
    build_hard_step,
    build_soft_step,
)

#: The generated functions, in two libraries compiled concurrently: the tick's hard- and
#: soft-bounded SQP steps (qrqp limit ``qp_max_iter_tick``) and the same two for cold
#: solves after build/reset (``qp_max_iter``).
TICK_LIBRARY, COLD_LIBRARY = "kneeaan_mpc_tick", "kneeaan_mpc_cold"
HARD, SOFT = "kneeaan_mpc_hard", "kneeaan_mpc_soft"
HARD_COLD, SOFT_COLD = "kneeaan_mpc_hard_cold", "kneeaan_mpc_soft_cold"
#: Index of the cold input buffers as a source (sets 0 and 1 are the ping-pong outputs).
COLD_SOURCE = 2
#: A plan whose largest slack is at most this uses no slack: the next tick tries the hard QP.
NO_SLACK = 1e-12
#: The condensed hard step's entry points, one phase each (``condensed_daqp.c``).
PHASES = ("prepare", "feedback", "complete")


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


#: builds an MpcResult from a tuple of its fields without the Python-level ``__new__`` of
#: a NamedTuple (a tick builds one; the same object as ``MpcResult(*fields)``)
_new_result = tuple.__new__


class _Buffers(NamedTuple):
    w_new: np.ndarray
    lam_w_new: np.ndarray
    lam_g_new: np.ndarray
    w_shift: np.ndarray
    info: np.ndarray


def _new_buffers(structure: OcpStructure) -> _Buffers:
    n_w, n_g = structure.n_w, structure.n_g
    return _Buffers(*(np.zeros(n) for n in (n_w, n_w, n_g, n_w, N_INFO)))


class _CompiledEngine:
    """The generated functions of one library, called through raw ctypes."""

    backend = "compiled"

    def __init__(self, functions: dict[str, CompiledFunction]) -> None:
        self._functions = functions

    def prepare(self, name: str, inputs, outputs, *, entry: str | None = None):
        """A zero-argument callable evaluating ``name`` (or its entry point ``entry``)
        on these buffers (→ status)."""
        return self._functions[name].bind(inputs, outputs, entry=entry)


class _InterpretedEngine:
    """The same functions run by casadi's virtual machine (no compiler)."""

    backend = "interpreted"

    def __init__(self, functions: dict[str, ca.Function]) -> None:
        self._functions = functions

    def prepare(self, name: str, inputs, outputs):
        function = self._functions[name]

        def run() -> int:
            try:
                values = function(*inputs)
            except RuntimeError:
                return 1
            for out, value in zip(outputs, values, strict=True):
                out[:] = np.asarray(value, dtype=float).ravel()
            return 0

        return run


#: The step builders by ``MpcSettings.hard_qp_solver``: (hard-bounded, soft-bounded).
STEP_BUILDERS = {
    "daqp": (build_condensed_hard_step, build_soft_step),
    "qrqp": (build_hard_step, build_soft_step),
}


def _functions(settings: MpcSettings) -> dict[str, list]:
    """The generated functions (and C parts, ``codegen.CSource``) by library."""
    ocp = build_ocp(OcpStructure.from_settings(settings))
    tick, cold = settings.qp_max_iter_tick, settings.qp_max_iter
    hard, soft = STEP_BUILDERS[settings.hard_qp_solver]

    def parts(built) -> list:  # the condensed step is several parts of its library
        return list(built) if isinstance(built, list) else [built]

    return {
        TICK_LIBRARY: [*parts(hard(ocp, settings, HARD, max_iter=tick)),
                       soft(ocp, settings, SOFT, max_iter=tick)],
        COLD_LIBRARY: [*parts(hard(ocp, settings, HARD_COLD, max_iter=cold)),
                       soft(ocp, settings, SOFT_COLD, max_iter=cold)],
    }


def build_description(settings: MpcSettings) -> tuple[dict, tuple[str, ...], tuple[str, ...]]:
    """``(cache description, compiler flags, link inputs)`` of the MPC's libraries."""
    description = {**asdict(OcpStructure.from_settings(settings)),
                   "qp_solver": settings.hard_qp_solver}
    flags, link = tuple(settings.compile_flags), ()
    if settings.hard_qp_solver == "daqp":
        include, link = daqp_build_args()
        flags += include
    return description, flags, link


class MpcSolver:
    """Compiled, warm-started MPC of DESIGN §5. Create with ``MpcSolver.build``."""

    def __init__(self, settings: MpcSettings, params: KneeParams, engine, *,
                 libraries: tuple[Path, ...] = ()) -> None:
        self.settings = settings
        self.params = params
        self.structure = OcpStructure.from_settings(settings)
        #: compiled libraries (tick, cold); empty when interpreted
        self.libraries = libraries
        #: the tick's library (the one a loop calls), or None when interpreted
        self.library = libraries[0] if libraries else None
        self._engine = engine
        n = settings.intervals
        self._n = n
        self._layout = param_layout(n)
        self._p = np.zeros(self.structure.n_p)
        self._p[self._layout.constants] = constants_vector(settings, params)
        lay = self._layout
        self._p_theta_ref = self._p[lay.theta_ref]
        self._p_tau_h = self._p[lay.tau_h_hat]
        self._p_mode_weight = self._p[lay.mode_weight]
        self._cold = _Buffers(*(np.zeros(b.size) for b in _new_buffers(self.structure)))
        self._sets = (_new_buffers(self.structure), _new_buffers(self.structure))
        cold_in = (self._cold.w_new, self._cold.lam_w_new, self._cold.lam_g_new, self._p)
        # _run[name][source][shift]: evaluate ``name`` on source set 0 or 1 (into the other
        # set), shifted or not; _run[name][COLD_SOURCE][target]: on the cold buffers, into
        # set ``target`` (so that a retry never overwrites the last good solution)
        self._run = {}
        for name in (HARD, SOFT, HARD_COLD, SOFT_COLD):
            handles = []
            for j in (0, 1):
                src = self._sets[j]
                same = (src.w_new, src.lam_w_new, src.lam_g_new, self._p)
                # the next tick: primal shifted, multipliers as they are (kneeaan.mpc.sqp)
                shifted = (src.w_shift, src.lam_w_new, src.lam_g_new, self._p)
                handles.append((engine.prepare(name, same, self._sets[1 - j]),
                                engine.prepare(name, shifted, self._sets[1 - j])))
            handles.append(tuple(engine.prepare(name, cold_in, self._sets[t]) for t in (0, 1)))
            self._run[name] = handles
        self._hard = self._run[HARD]
        # the condensed step's phases (compiled daqp), per source set: (prepare, feedback,
        # complete) on the shifted inputs, as the hot path's _hard[source][True]
        self._phases = None
        if engine.backend == "compiled" and settings.hard_qp_solver == "daqp":
            self._phases = tuple(
                tuple(engine.prepare(HARD, (src.w_shift, src.lam_w_new, src.lam_g_new,
                                            self._p), self._sets[1 - j], entry=entry)
                      for entry in PHASES)
                for j, src in enumerate(self._sets))
        # per set: its info and primal outputs (the hot path's lookups, bound once)
        self._info = tuple(s.info for s in self._sets)
        self._w_new = tuple(s.w_new for s in self._sets)
        self._rti = settings.max_iterations == 1
        self._violation_tol = settings.qp_violation_tol
        self._cold_restart_after = settings.cold_restart_after
        self._dt_s = settings.dt_s
        self._u_end = STAGE * n
        self._empty = np.zeros(0)
        #: QP solves of the soft-bounded form (fallbacks from the hard one) since build
        self.soft_solves = 0
        self.reset()

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, settings: MpcSettings, params: KneeParams, *,
              cache_dir: Path | str | None = None,
              on_compile: Callable[[float], None] | None = None) -> MpcSolver:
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
        on_compile : callable, optional
            ``on_compile(estimate_s)`` before the libraries are compiled (a first build):
            for a "compiling the MPC (once, ≈ N s)" notice.
        """
        functions = _functions(settings)
        description, flags, link = build_description(settings)
        built = codegen.build_functions(functions, description, flags, cache_dir, link=link,
                                        on_compile=on_compile)
        if built is None:
            warnings.warn(
                "kneeaan.mpc: no C compiler found ($CC, cc, gcc, clang); using the "
                "interpreted casadi solver, about 100x slower than the compiled one and "
                "not fit for a 500 Hz loop", RuntimeWarning, stacklevel=2)
            # the condensed step is C glue: interpreted, the sparse step stands in for it
            interpreted = _functions(settings.model_copy(update={"qp_solver": "qrqp"}))
            engine = _InterpretedEngine({f.name(): f for group in interpreted.values()
                                         for f in group})
            return cls(settings, params, engine)
        compiled, paths = built
        engine = _CompiledEngine(compiled)
        return cls(settings, params, engine, libraries=paths)

    @property
    def parameter_buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Writable views ``(theta_ref (N+1,), tau_h_hat (N,), mode_weight (N,))`` of the
        solver's parameter vector. A caller that fills them in place (the control law's
        kernels write straight into them) and passes them to :meth:`step` saves the
        copies."""
        return self._p_theta_ref, self._p_tau_h, self._p_mode_weight

    @property
    def backend(self) -> str:
        """``"compiled"`` or ``"interpreted"``."""
        return self._engine.backend

    def reset(self) -> None:
        """Forget the warm start: the next step is converged from a cold start."""
        self._current: int | None = None
        self._good: MpcResult | None = None
        # (status, iterations, solve time) of the last good solve, whose result is built
        # from set _current on demand (None: _good is up to date)
        self._good_pending: tuple | None = None
        self._ticks_since_good = 0
        self._try_hard = True
        self._last: tuple | None = None  # the last solve, for result()
        self._last_result: MpcResult | None = None
        self._prepared: int | None = None  # the source set prepare() made a step ready for
        self._unfinished: int | None = None  # the source set of a step awaiting its finish

    # ------------------------------------------------------------------ per tick
    def step(self, theta: float, theta_dot: float, theta_ref: np.ndarray,
             tau_h_hat: np.ndarray, mode_weight: np.ndarray, *,
             shift: bool = True) -> MpcResult:
        """Solve the MPC for the current measurement (:meth:`solve`, then :meth:`result`).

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
        self.solve(theta, theta_dot, theta_ref, tau_h_hat, mode_weight, shift=shift)
        return self.result()

    def solve(self, theta: float, theta_dot: float, theta_ref: np.ndarray,
              tau_h_hat: np.ndarray, mode_weight: np.ndarray, *, shift: bool = True,
              prepared: bool = False) -> float:
        """The part of :meth:`step` a control tick waits for: solve, return the first move.

        Same parameters as :meth:`step`, and ``prepared``: True when the caller has not
        changed the horizon (``theta_ref``, ``tau_h_hat``, ``mode_weight``, written in
        place into :attr:`parameter_buffers`) since its last :meth:`prepare`. The step then
        runs only its feedback phase, if that preparation was made for this warm start
        (the condensed QP, compiled); its outputs are then finished by :meth:`complete`,
        and the caller must not change :attr:`parameter_buffers` before that (the plan's
        cost is computed on them). :meth:`result` packages this solve (plan, cost,
        status) afterwards — the control law asks for it after the torque command — and
        stays valid until the next solve. :attr:`last_status` and
        :attr:`last_solve_time_s` are set at once.

        Returns
        -------
        float
            τe to apply, N·m; NaN when the step failed (``result()`` says why and carries
            the last good plan).
        """
        if self._unfinished is not None:
            self.complete()
        p = self._p
        p[0] = theta
        p[1] = theta_dot
        # a caller that fills parameter_buffers in place passes them back: nothing to copy
        # (a copy changes the horizon: a preparation is then stale)
        if theta_ref is not self._p_theta_ref:
            self._p_theta_ref[:] = theta_ref
            prepared = False
        if tau_h_hat is not self._p_tau_h:
            self._p_tau_h[:] = tau_h_hat
            prepared = False
        if mode_weight is not self._p_mode_weight:
            self._p_mode_weight[:] = mode_weight
            prepared = False
        ready = self._prepared
        self._prepared = None
        t0 = perf_counter()
        source = self._current
        if (self._rti and self._try_hard and source is not None
                and self._ticks_since_good < self._cold_restart_after):
            # the hot path, inlined: the hard QP, kept when it is the exact-penalty QP's;
            # accepted and finite, it is an OK step (one iteration: converged by definition).
            # Prepared for this warm start: its feedback phase only (complete() finishes it)
            target = 1 - source
            if prepared and ready == source and shift:
                rc = self._phases[source][1]()
                unfinished = source
            else:
                rc = self._hard[source][shift]()
                unfinished = None
            info = self._info[target].tolist()  # Python floats: one conversion
            if (rc == 0 and info[INFO_DUAL_RATIO] <= 1.0
                    and info[INFO_QP_VIOLATION] <= self._violation_tol
                    and math.isfinite(info[INFO_PROBE])):
                solve_time = perf_counter() - t0
                self._last = self._good_pending = (MpcStatus.OK, 1, solve_time, info)
                self._last_result = None
                self._current = target
                self._ticks_since_good = 0
                self._unfinished = unfinished
                return self._w_new[target].item(2)
            if not (rc == 0 and info[INFO_DUAL_RATIO] <= 1.0
                    and info[INFO_QP_VIOLATION] <= self._violation_tol):
                rc, target = self._fallback(source, shift, SOFT)
            iterations, converged = 1, True  # (accepted but not finite: reported below)
        elif source is None or self._ticks_since_good >= self._cold_restart_after:
            # after build/reset, or a warm start that failed cold_restart_after times in a
            # row; the cold solve overwrites set 0: until it succeeds there is no warm start
            self._good_result()  # keep the last good plan before its set is reused
            self._current = None
            rc, target, iterations, converged = self._cold_solve(theta, theta_dot)
        elif self._rti:  # the plan uses slacks: the soft QP
            rc, target = self._fallback(source, shift, SOFT)
            iterations, converged = 1, True
        else:
            rc, target, iterations, converged = self._warm_solve(source, shift)
        solve_time = perf_counter() - t0

        info = self._info[target].tolist()
        if rc != 0:
            status = MpcStatus.QP_FAILURE
        elif not math.isfinite(info[INFO_PROBE]):
            status = MpcStatus.NONFINITE
        elif info[INFO_QP_VIOLATION] > self._violation_tol:
            status = MpcStatus.BOUND_VIOLATION
        elif not converged:
            status = MpcStatus.MAX_ITERATIONS
        else:
            status = MpcStatus.OK
        self._last = (status, iterations, solve_time, info)
        self._last_result = None
        if status is MpcStatus.OK or status is MpcStatus.MAX_ITERATIONS:
            self._current = target
            self._good_pending = self._last
            self._ticks_since_good = 0
            return self._w_new[target].item(2)
        self._ticks_since_good += 1
        return math.nan

    def prepare(self) -> None:
        """The preparation phase of the next step, ahead of its measurement.

        Real-time iteration's split (``condensed_daqp.c``): everything of the next step
        that does not depend on the measured state — the linearisation at the shifted
        plan, the condensed Hessian's Riccati factors, the warm start's working set — runs
        here, after a tick's command, on the horizon already in :attr:`parameter_buffers`;
        the next :meth:`solve` with ``prepared=True`` then runs only the feedback, from the
        reading to the first move. Its result is bit for bit the whole step's. A no-op
        without the compiled condensed QP, or when the next step will not be the hot path's
        (a cold restart due, the plan using slacks).
        """
        if self._unfinished is not None:
            self.complete()
        self._prepared = None
        source = self._current
        if (self._phases is not None and self._rti and self._try_hard and source is not None
                and self._ticks_since_good < self._cold_restart_after):
            self._phases[source][0]()  # a failed factorisation is the feedback's to report
            self._prepared = source

    def complete(self) -> None:
        """Finish a step that :meth:`solve` ran as its feedback only: the plan's outputs
        (multipliers, projection, shift, cost on the horizon in :attr:`parameter_buffers`,
        which must still be the step's). After the torque command and before the horizon
        is rewritten; :meth:`result`, :meth:`prepare` and the next :meth:`solve` call it
        first. A no-op otherwise."""
        source = self._unfinished
        if source is None:
            return
        self._unfinished = None
        # cannot fail once its feedback has (the same slot; the generated outputs have
        # no failure), and every input it reads was checked finite by the feedback's probe
        self._phases[source][2]()
        status, iterations, solve_time, _ = self._last
        self._last = self._good_pending = (status, iterations, solve_time,
                                           self._info[1 - source].tolist())

    def _last_solve(self) -> tuple:
        if self._last is None:
            raise SolverError("no MPC step has been solved yet")
        return self._last

    @property
    def last_status(self) -> MpcStatus:
        """Status of the last :meth:`solve`."""
        return self._last_solve()[0]

    @property
    def last_solve_time_s(self) -> float:
        """Wall-clock time of the last :meth:`solve`, s."""
        return self._last_solve()[2]

    def result(self) -> MpcResult:
        """The typed result of the last :meth:`solve` (built once, then the same object).

        Raises
        ------
        SolverError
            Before the first solve.
        """
        if self._unfinished is not None:
            self.complete()
        result = self._last_result
        if result is not None:
            return result
        status, iterations, solve_time, info = self._last_solve()
        if status is MpcStatus.OK or status is MpcStatus.MAX_ITERATIONS:
            result = self._good_result()
        else:
            result = self._failed(status, iterations, solve_time, info)
        self._last_result = result
        return result

    def _good_result(self) -> MpcResult | None:
        """The last good solve's result (set ``_current``), built on first demand."""
        pending = self._good_pending
        if pending is not None:
            self._good_pending = None
            status, iterations, solve_time, info = pending
            w = self._w_new[self._current].copy()  # the result's own: sets are reused
            self._good = _new_result(MpcResult, (
                w.item(2), status, iterations, solve_time, info[INFO_COST],
                w[0::STAGE], w[1::STAGE], w[2:self._u_end:STAGE], 0.0, self._dt_s,
                info[INFO_MAX_SLACK], info[INFO_QP_VIOLATION]))
        return self._good

    def _cold_solve(self, theta: float, theta_dot: float) -> tuple[int, int, int, bool]:
        """Converge from the cold guess (``first_solve_iterations``, ``qp_max_iter``)."""
        settings = self.settings
        self._try_hard = True
        self._cold.w_new[:] = initial_guess(self.structure, theta, theta_dot, self.params,
                                            settings)
        self._cold.lam_w_new.fill(0.0)
        self._cold.lam_g_new.fill(0.0)
        rc, target = self._iterate(COLD_SOURCE, False, HARD_COLD, SOFT_COLD)
        iterations = 1
        while rc == 0 and iterations < settings.first_solve_iterations:
            if self._sets[target].info[INFO_STEP] < settings.step_tolerance:
                return rc, target, iterations, True
            rc, target = self._iterate(target, False, HARD_COLD, SOFT_COLD)
            iterations += 1
        return rc, target, iterations, rc == 0 and (
            settings.first_solve_iterations == 1
            or self._sets[target].info[INFO_STEP] < settings.step_tolerance)

    def _warm_solve(self, source: int, shift: bool) -> tuple[int, int, int, bool]:
        """``max_iterations`` SQP iterations from the previous solution."""
        settings = self.settings
        rc, target = self._iterate(source, shift)
        iterations = 1
        while rc == 0 and iterations < settings.max_iterations:
            if self._sets[target].info[INFO_STEP] < settings.step_tolerance:
                return rc, target, iterations, True
            rc, target = self._iterate(target, False)
            iterations += 1
        return rc, target, iterations, (
            rc == 0 and self._sets[target].info[INFO_STEP] < settings.step_tolerance)

    def _iterate(self, source: int, shift: bool, hard: str = HARD,
                 soft: str = SOFT) -> tuple[int, int]:
        """One SQP iteration from ``source`` (set 0 or 1, or COLD_SOURCE): the hard QP
        (unless the plan uses slacks), else the soft QP, else the soft QP with cold
        multipliers. Returns (status, set holding the result)."""
        if self._try_hard:
            target = 0 if source == COLD_SOURCE else 1 - source
            rc = self._run[hard][source][shift]()
            info = self._sets[target].info
            if (rc == 0 and info[INFO_DUAL_RATIO] <= 1.0
                    and info[INFO_QP_VIOLATION] <= self._violation_tol):
                return rc, target
        return self._fallback(source, shift, soft)

    def _fallback(self, source: int, shift: bool, soft: str) -> tuple[int, int]:
        """The soft QP from ``source``, then with cold multipliers if that fails."""
        target = 0 if source == COLD_SOURCE else 1 - source
        self.soft_solves += 1
        rc = self._run[soft][source][shift]()
        if rc != 0 and source != COLD_SOURCE:
            rc = self._retry_without_duals(source, shift, soft)
        if rc == 0:
            self._try_hard = self._sets[target].info[INFO_MAX_SLACK] <= NO_SLACK
        return rc, target

    def _retry_without_duals(self, source: int, shift: bool, name: str) -> int:
        """Re-solve a failed QP from the same primal point with zero multipliers.

        qrqp can cycle on a degenerate warm-started active set (an exact-penalty corner:
        a state bound, its slack and a torque bound active together); a cold dual start
        usually resolves it. The result lands in the other set than ``source``, which keeps
        the last good solution (and the next tick's warm start) intact when this fails too.
        """
        src = self._sets[source]
        self._cold.w_new[:] = src.w_shift if shift else src.w_new
        self._cold.lam_w_new.fill(0.0)
        self._cold.lam_g_new.fill(0.0)
        return self._run[name][COLD_SOURCE][1 - source]()

    def _failed(self, status: MpcStatus, iterations: int, solve_time: float,
                info: list[float]) -> MpcResult:
        """A failed step: NaN torque, the last good plan and its age (never silent)."""
        qp_violation = info[INFO_QP_VIOLATION] if status is not MpcStatus.QP_FAILURE \
            else math.nan
        good = self._good_result()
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
        self.complete()  # the last step's outputs with the constants it was solved with
        self._prepared = None
        self.params = params
        self._p[self._layout.constants] = constants_vector(self.settings, params)
