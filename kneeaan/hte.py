"""Human torque estimation (HTE) from the EMG envelope (paper §"Human Torque Estimation").

The paper's linear agonist–antagonist model ``τ̂h(t + k1) = b0 + a1·ch1(t) + a2·ch2(t)``
with ch1 the extensor (vastus medialis) and ch2 the flexor (biceps femoris) envelope, mV.

- :func:`fit_hte` regresses the coefficients and searches the lead ``k1`` over a range that
  includes zero and negative values: with a causal 2 Hz envelope the estimate usually lags
  the torque, so the paper's positive lead does not exist (DESIGN §1.3). The lead found is
  reported as it is.
- :class:`HorizonPredictor` gives τ̂h over the MPC horizon each control tick without
  allocating, with a selectable strategy (hold, lead, extrapolate, compensate).

Units: torque N·m, envelope mV, coefficients N·m/mV, times s.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Literal

import casadi as ca
import numpy as np
from pydantic import Field

from kneeaan.compiled import codegen
from kneeaan.compiled.binding import check_buffer
from kneeaan.config import FrozenModel
from kneeaan.errors import DataError, check_option

HorizonStrategy = Literal["hold", "lead", "extrapolate", "compensate"]
HORIZON_STRATEGIES = ("hold", "lead", "extrapolate", "compensate")


class HteModel(FrozenModel):
    """A fitted HTE model with its fit statistics (stored in the subject profile).

    Attributes
    ----------
    b0 : float
        Offset, N·m.
    a1, a2 : float
        Gains of the extensor and flexor envelopes, N·m/mV (a1 > 0, a2 < 0 expected).
    lead_s : float
        k1, s: the envelope at t estimates the torque at t + lead_s. Negative when the
        estimate lags the torque.
    rmse_nm : float
        Root-mean-square error of the fit, N·m.
    nrmse : float
        RMSE divided by the range (max − min) of the reference torque, 1.
    accuracy : float
        1 − NRMSE, 1.
    r2 : float
        Coefficient of determination of the fit, 1.
    cv_rmse_nm : float or None
        k-fold cross-validated RMSE (contiguous folds, coefficients refitted per fold at
        the chosen lead), N·m; None when not computed.
    tau_range_nm : float
        Range of the reference torque used, N·m.
    n_samples : int
        Sample pairs used at the chosen lead.
    fs_hz : float
        Rate of the envelope and torque the model was fitted on, Hz.
    """

    b0: float
    a1: float
    a2: float
    lead_s: float = 0.0
    rmse_nm: float = Field(0.0, ge=0)
    nrmse: float = Field(0.0, ge=0)
    accuracy: float = 1.0
    r2: float = 0.0
    cv_rmse_nm: float | None = None
    tau_range_nm: float = Field(0.0, ge=0)
    n_samples: int = Field(0, ge=0)
    fs_hz: float = Field(500.0, gt=0)

    @property
    def gains(self) -> np.ndarray:
        """``[a1, a2]``, N·m/mV."""
        return np.array([self.a1, self.a2])

    def predict(self, envelope) -> np.ndarray:
        """τ̂h (N·m) from the envelope: ``b0 + a1·ch1 + a2·ch2``.

        Parameters
        ----------
        envelope : array_like, shape (2,) or (n, 2)
            Envelope, mV.

        Returns
        -------
        ndarray, shape () or (n,)
            Torque estimate for ``lead_s`` after each envelope sample, N·m.
        """
        env = np.asarray(envelope, dtype=float)
        if env.shape[-1] != 2:
            raise DataError(f"HTE envelope must have 2 channels in its last axis, "
                            f"got shape {env.shape}")
        return self.b0 + env @ self.gains


def _design(envelope: np.ndarray) -> np.ndarray:
    return np.column_stack([np.ones(envelope.shape[0]), envelope])


def _solve(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return coef


def fit_hte(envelope, tau_ref, fs_hz: float, *, max_lead_s: float = 0.2,
            min_lead_s: float | None = None, cv_folds: int = 0,
            trial_ids=None) -> HteModel:
    """Fit the HTE model and its lead by least squares over a lag search.

    For every lag ``L`` (samples) in ``[min_lead_s, max_lead_s]·fs_hz`` the coefficients
    are fitted to the pairs ``(envelope[i], tau_ref[i + L])`` over the same envelope
    samples for every lag; the lag with the smallest RMSE is the lead.

    Parameters
    ----------
    envelope : array_like, shape (n, 2)
        Extensor and flexor envelopes, mV (at the control rate, causal, as the loop sees
        them).
    tau_ref : array_like, shape (n,)
        Reference human torque, N·m (e.g. τe,R − τe,C by superposition).
    fs_hz : float
        Rate of both signals, Hz.
    max_lead_s : float
        Largest lead searched, s.
    min_lead_s : float, optional
        Smallest lead searched, s (default ``-max_lead_s``: the estimate may lag).
    cv_folds : int
        Number of contiguous folds for a cross-validated RMSE (0: none; else ≥ 2).
    trial_ids : array_like, shape (n,), optional
        Trial label per sample when several trials are concatenated; pairs never cross a
        trial boundary.

    Returns
    -------
    HteModel
    """
    env = np.asarray(envelope, dtype=float)
    tau = np.asarray(tau_ref, dtype=float)
    if env.ndim != 2 or env.shape[1] != 2:
        raise DataError(f"HTE envelope must have shape (n, 2), got {env.shape}")
    if tau.shape != (env.shape[0],):
        raise DataError(f"tau_ref must have shape ({env.shape[0]},) to match the envelope, "
                        f"got {tau.shape}")
    if not (np.isfinite(env).all() and np.isfinite(tau).all()):
        raise DataError("HTE data hold non-finite values")
    if not fs_hz > 0:
        raise DataError(f"fs_hz must be positive, got {fs_hz!r}")
    lo_s = -max_lead_s if min_lead_s is None else min_lead_s
    if lo_s > max_lead_s:
        raise DataError(f"min_lead_s ({lo_s}) must not exceed max_lead_s ({max_lead_s})")
    if cv_folds == 1 or cv_folds < 0:
        raise DataError(f"cv_folds must be 0 (none) or at least 2, got {cv_folds}")
    lo, hi = int(round(lo_s * fs_hz)), int(round(max_lead_s * fs_hz))
    n = env.shape[0]
    first, last = max(0, -lo), n - max(0, hi)  # envelope indices valid for every lag
    if last - first < 10:
        raise DataError(f"HTE fit needs more samples than the lead range: {n} samples for "
                        f"leads {lo_s}..{max_lead_s} s at {fs_hz} Hz")
    ids = None if trial_ids is None else np.asarray(trial_ids)
    if ids is not None and ids.shape != (n,):
        raise DataError(f"trial_ids must have shape ({n},), got {ids.shape}")
    idx = np.arange(first, last)
    x_all = _design(env[idx])

    def pairs(lag: int) -> tuple[np.ndarray, np.ndarray]:
        if ids is None:
            return x_all, tau[idx + lag]
        keep = ids[idx] == ids[idx + lag]
        return x_all[keep], tau[idx + lag][keep]

    best = None
    if ids is None:  # one factorisation for every lag
        q, r = np.linalg.qr(x_all)
    for lag in range(lo, hi + 1):
        x, y = pairs(lag)
        if x.shape[0] < 10:
            continue
        if ids is None:
            qty = q.T @ y
            sse = float(y @ y - qty @ qty)
        else:
            coef = _solve(x, y)
            res = y - x @ coef
            sse = float(res @ res)
        rmse = np.sqrt(max(sse, 0.0) / x.shape[0])
        if best is None or rmse < best[0] - 1e-12:
            best = (rmse, lag)
    if best is None:
        raise DataError("HTE fit: no lag leaves enough samples inside the trials")
    lag = best[1]
    x, y = pairs(lag)
    coef = _solve(x, y)
    res = y - x @ coef
    rmse = float(np.sqrt(np.mean(res * res)))
    tau_range = float(y.max() - y.min())
    nrmse = rmse / tau_range if tau_range > 0 else float("inf")
    var = float(np.var(y))
    r2 = 1.0 - float(np.mean(res * res)) / var if var > 0 else 0.0
    cv = _cv_rmse(x, y, cv_folds) if cv_folds else None
    return HteModel(b0=float(coef[0]), a1=float(coef[1]), a2=float(coef[2]),
                    lead_s=lag / fs_hz, rmse_nm=rmse, nrmse=nrmse, accuracy=1.0 - nrmse,
                    r2=r2, cv_rmse_nm=cv, tau_range_nm=tau_range, n_samples=int(x.shape[0]),
                    fs_hz=float(fs_hz))


def _cv_rmse(x: np.ndarray, y: np.ndarray, folds: int) -> float:
    """RMSE of held-out predictions over ``folds`` contiguous folds."""
    n = x.shape[0]
    if n < 2 * folds:
        raise DataError(f"{folds}-fold cross-validation needs at least {2 * folds} samples, "
                        f"got {n}")
    edges = np.linspace(0, n, folds + 1).astype(int)
    sse = 0.0
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        train = np.r_[0:a, b:n]
        coef = _solve(x[train], y[train])
        res = y[a:b] - x[a:b] @ coef
        sse += float(res @ res)
    return float(np.sqrt(sse / n))


class HorizonSettings(FrozenModel):
    """How τ̂h is predicted over the MPC horizon (DESIGN §1.3).

    Attributes
    ----------
    strategy : {"hold", "lead", "extrapolate", "compensate"}
        - ``hold``: every step gets the newest estimate (the paper's, and the fallback);
        - ``lead``: with a positive lead, step j uses the estimate made at tick
          ``t + j − k1`` where it exists, the newest estimate beyond;
        - ``extrapolate``: as ``lead`` where history exists, beyond a straight line from the
          newest estimate (which refers to ``t + k1``) with the recent slope;
        - ``compensate``: as ``extrapolate`` but only up to the present (compensates a
          negative lead), then held over the horizon.
    slope_window_s : float
        Window of the least-squares slope of recent estimates, s.
    clip_nm : float or None
        Symmetric limit on predicted torques, N·m (None: no limit).
    """

    strategy: HorizonStrategy = "extrapolate"
    slope_window_s: float = Field(0.02, gt=0, description="slope window, s")
    clip_nm: float | None = Field(None, gt=0, description="prediction limit, N·m")


def predictor_function(horizon_steps: int, known: int, lead_ticks: int,
                       slope_weights: np.ndarray | None, ramp_s: np.ndarray,
                       cap: int, sample_ticks: tuple[int, ...] | None = None) -> ca.Function:
    """One :meth:`HorizonPredictor.update` as a casadi Function (generated to C for the loop).

    ``hte_horizon(history[cap], now[3]) -> (history_next[cap], tau_h_hat[N])``: ``history``
    holds the last ``cap`` estimates, oldest first; ``now = (τ̂h of this tick, lower clip,
    upper clip)`` in N·m (±inf: no clip). ``slope_weights`` (1/s, over the newest estimates)
    is None for the strategies that hold the newest estimate; ``ramp_s`` is the time each
    unknown step lies beyond the newest estimate, s. ``sample_ticks``: only these steps are
    output (default all N).
    """
    history = ca.SX.sym("history", cap)
    now = ca.SX.sym("now", 3)
    value, lo, hi = now[0], now[1], now[2]
    nxt = ca.vertcat(history[1:], value)
    steps = [nxt[cap - 1 - lead_ticks + j] for j in range(known)]
    if known < horizon_steps:
        if slope_weights is not None:
            window = len(slope_weights)
            slope = ca.dot(ca.DM(slope_weights), nxt[cap - window:])
            steps += [ramp_s[j] * slope + value for j in range(horizon_steps - known)]
        else:
            steps += [value] * (horizon_steps - known)
    if sample_ticks is not None:
        steps = [steps[j] for j in sample_ticks]
    tau = ca.vertcat(*steps)
    tau = ca.if_else(tau < lo, lo, tau)
    tau = ca.if_else(tau > hi, hi, tau)
    return ca.Function("hte_horizon", [history, now], [nxt, tau], ["history", "now"],
                       ["history_next", "tau_h_hat"])


@functools.lru_cache(maxsize=16)
def _predictor_kernel(horizon_steps: int, known: int, lead_ticks: int,
                      slope_weights: tuple[float, ...] | None, ramp_s: tuple[float, ...],
                      cap: int, sample_ticks: tuple[int, ...] | None,
                      cache_dir: Path | str | None):
    """The compiled :func:`predictor_function`, built once per process and shape, or None
    without a C compiler."""
    fn = predictor_function(horizon_steps, known, lead_ticks,
                            None if slope_weights is None else np.array(slope_weights),
                            np.array(ramp_s), cap, sample_ticks)
    return codegen.build_kernel(fn, "kneeaan_hte", cache_dir)


class HorizonPredictor:
    """τ̂h over the MPC horizon, one call per control tick, no allocation in steady state.

    Parameters
    ----------
    model : HteModel
    horizon_steps : int
        N: predictions for ticks ``t + j·dt_s``, j = 0..N−1.
    dt_s : float
        Control period, s.
    settings : HorizonSettings, optional
    sample_ticks : sequence of int, optional
        Output only these steps of the horizon (e.g. the ticks at the MPC's interval
        starts), in this order; default all N.
    out : ndarray, optional
        Contiguous float64 buffer to hold :attr:`tau_h_hat` (e.g. the MPC's parameter
        vector, filled in place); default a new array.
    compiled : bool
        Run each update as one call of :func:`predictor_function` generated to C (compiled
        once and cached like the MPC) instead of ~6 numpy calls, for the control loop.
        Falls back to numpy when no C compiler is found.
    cache_dir : path, optional
        Library cache of the compiled kernel (default: the MPC's).

    Attributes
    ----------
    tau_h_hat : ndarray, shape (N,) or (len(sample_ticks),)
        The newest horizon prediction, N·m (overwritten by every :meth:`update`).
    """

    def __init__(self, model: HteModel, horizon_steps: int, dt_s: float,
                 settings: HorizonSettings | None = None, *,
                 sample_ticks=None, out: np.ndarray | None = None, compiled: bool = False,
                 cache_dir: Path | str | None = None):
        self.settings = settings or HorizonSettings()
        check_option("strategy", self.settings.strategy, HORIZON_STRATEGIES)
        if int(horizon_steps) != horizon_steps or horizon_steps < 1:
            raise DataError(f"horizon_steps must be a positive integer, got {horizon_steps!r}")
        if not dt_s > 0:
            raise DataError(f"dt_s must be positive, got {dt_s!r}")
        self.model = model
        self.horizon_steps = n = int(horizon_steps)
        self.dt_s = float(dt_s)
        self._b0, self._a1, self._a2 = model.b0, model.a1, model.a2
        lead_ticks = int(round(model.lead_s / self.dt_s))
        strategy = self.settings.strategy
        # steps 0..known-1 come from the history of estimates (positive lead only)
        self._known = 0 if strategy == "hold" else min(n, max(0, lead_ticks + 1))
        self._lead_ticks = lead_ticks
        self._window = max(2, int(round(self.settings.slope_window_s / self.dt_s)) + 1)
        self._cap = cap = max(self._window, lead_ticks + 1, 1)
        self._ring = np.zeros(2 * cap)
        self._w = 0
        self._primed = False
        centred = np.arange(self._window) - (self._window - 1) / 2.0
        self._slope_w = centred / (centred @ centred) / self.dt_s  # LS slope weights, 1/s
        # time after t + k1 of each unknown step, s (extrapolate); compensate: lag only
        j = np.arange(self._known, n)
        if strategy == "extrapolate":
            self._ramp = j * self.dt_s - model.lead_s
        else:
            self._ramp = np.full(j.shape, max(0.0, -model.lead_s))
        self._extrapolates = strategy in ("extrapolate", "compensate")
        self._sample_ticks = None
        if sample_ticks is not None:
            ticks = np.asarray(sample_ticks)
            if (ticks.ndim != 1 or ticks.size == 0 or ticks.dtype.kind not in "iu"
                    or ticks.min() < 0 or ticks.max() >= n):
                raise DataError(f"sample_ticks must be integers in [0, {n - 1}], "
                                f"got {sample_ticks!r}")
            self._sample_ticks = ticks.astype(np.intp)
        self._full = np.zeros(n)  # every step (the numpy path computes all, then samples)
        self._tail = self._full[self._known:]
        size = n if self._sample_ticks is None else self._sample_ticks.size
        if out is None:
            self.tau_h_hat = self._full if self._sample_ticks is None else np.zeros(size)
        else:
            self.tau_h_hat = check_buffer(out, (size,), "out")
            out.fill(0.0)
        self._clip = self.settings.clip_nm
        if self._clip is not None:
            self._clip_lo, self._clip_hi = np.float64(-self._clip), np.float64(self._clip)
        self._kernel_calls = None
        if compiled:
            kernel = _predictor_kernel(
                n, self._known, lead_ticks,
                tuple(self._slope_w.tolist()) if self._extrapolates else None,
                tuple(self._ramp.tolist()), cap,
                None if self._sample_ticks is None else tuple(self._sample_ticks.tolist()),
                cache_dir)
            if kernel is not None:
                # double-buffered history: each call reads one buffer and writes the other
                self._history = (np.zeros(cap), np.zeros(cap))
                limit = np.inf if self._clip is None else self._clip
                self._now = np.array([0.0, -limit, limit])
                self._kernel_calls = tuple(
                    kernel.bind([self._history[i], self._now],
                                [self._history[1 - i], self.tau_h_hat]) for i in (0, 1))
                self._parity = 0

    @property
    def backend(self) -> str:
        """``"compiled"`` (the generated C kernel) or ``"numpy"``."""
        return "numpy" if self._kernel_calls is None else "compiled"

    def reset(self) -> None:
        """Forget the history (e.g. after an EMG fault)."""
        self._ring.fill(0.0)
        self._primed = False
        self._full.fill(0.0)
        self.tau_h_hat.fill(0.0)  # may be the caller's buffer (``out``)

    def update(self, envelope_now) -> np.ndarray:
        """Add this tick's envelope and predict the horizon.

        Parameters
        ----------
        envelope_now : sequence of 2 float
            Extensor and flexor envelope at this tick, mV.

        Returns
        -------
        ndarray, shape (N,)
            :attr:`tau_h_hat`, N·m; entry 0 is τ̂h for this tick.
        """
        value = self._b0 + self._a1 * envelope_now[0] + self._a2 * envelope_now[1]
        if self._kernel_calls is not None:
            history = self._history[self._parity]
            if not self._primed:
                history.fill(value)
                self._primed = True
            self._now[0] = value
            self._kernel_calls[self._parity]()
            self._parity = 1 - self._parity
            return self.tau_h_hat
        cap, ring = self._cap, self._ring
        if not self._primed:
            ring.fill(value)
            self._primed = True
        w = self._w = (self._w + 1) % cap
        ring[w] = value
        ring[w + cap] = value
        end = w + cap + 1  # ring[end - m:end] = the m newest estimates, oldest first
        out = self._full
        known = self._known
        if known:
            # step j uses the estimate made j - L ticks ago... i.e. L - j ticks back
            lead = self._lead_ticks
            out[:known] = ring[end - 1 - lead:end - 1 - lead + known]
        if self._extrapolates and known < self.horizon_steps:
            slope = float(self._slope_w @ ring[end - self._window:end])
            np.multiply(self._ramp, slope, out=self._tail)
            self._tail += value
        elif known < self.horizon_steps:
            self._tail.fill(value)
        if self._clip is not None:
            # np.clip's Python wrapper costs ~3 µs here; the two ufuncs give the same values
            np.maximum(out, self._clip_lo, out=out)
            np.minimum(out, self._clip_hi, out=out)
        if self._sample_ticks is not None:
            np.take(out, self._sample_ticks, out=self.tau_h_hat)
        elif self.tau_h_hat is not out:
            self.tau_h_hat[:] = out
        return self.tau_h_hat


def predict_horizon(model: HteModel, envelope, horizon_steps: int, dt_s: float,
                    settings: HorizonSettings | None = None) -> np.ndarray:
    """Run a :class:`HorizonPredictor` over a recorded control-rate envelope.

    Parameters
    ----------
    model : HteModel
    envelope : array_like, shape (T, 2)
        Envelope at the control ticks, mV.
    horizon_steps : int
    dt_s : float
        Control period, s.
    settings : HorizonSettings, optional

    Returns
    -------
    ndarray, shape (T, N)
        Row t: the horizon the loop would have predicted at tick t, N·m.
    """
    env = np.asarray(envelope, dtype=float)
    predictor = HorizonPredictor(model, horizon_steps, dt_s, settings)
    out = np.empty((env.shape[0], predictor.horizon_steps))
    for t in range(env.shape[0]):
        out[t] = predictor.update(env[t])
    return out


def horizon_rmse(predictions, tau_true) -> np.ndarray:
    """RMSE of each horizon step against the torque it predicts.

    Parameters
    ----------
    predictions : array_like, shape (T, N)
        From :func:`predict_horizon`.
    tau_true : array_like, shape (T,)
        True torque at the ticks, N·m.

    Returns
    -------
    ndarray, shape (N,)
        Step j: RMSE of ``predictions[t, j]`` against ``tau_true[t + j]``, N·m.
    """
    pred = np.asarray(predictions, dtype=float)
    tau = np.asarray(tau_true, dtype=float)
    t_count, n = pred.shape
    if tau.shape != (t_count,):
        raise DataError(f"tau_true must have shape ({t_count},), got {tau.shape}")
    out = np.empty(n)
    for j in range(n):
        err = pred[: t_count - j, j] - tau[j:]
        out[j] = np.sqrt(np.mean(err * err))
    return out
