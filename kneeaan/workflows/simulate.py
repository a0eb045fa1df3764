"""``kneeaan simulate``: a virtual subject on the simulated rig, logged as a session.

Runs one virtual subject in one involvement condition under a PD controller tracking the
paper's sinusoid (or under no controller: a free swing from ``theta0``) and writes the HDF5
session log of DESIGN §9 with the simulator's ground truth under ``/sim``. Synthetic data
for method development, and the foundation's end-to-end check.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from pydantic import Field

from kneeaan.config import CONDITIONS, FrozenModel
from kneeaan.control.flags import Flag
from kneeaan.control.plan import Segment, segment_message
from kneeaan.control.record import MAX_EMG_PER_TICK, RECORD_DTYPE
from kneeaan.errors import ConfigError, DataError, check_option
from kneeaan.hardware.sim import (
    PAPER_EXO,
    SimBackend,
    SimulatorSettings,
    VirtualSubject,
    check_faults_within,
)
from kneeaan.storage import SessionLogWriter
from kneeaan.trajectory import SinusoidReference

#: Controllers ``kneeaan simulate`` can run.
CONTROLLERS = ("pd", "none")

#: Ticks written to the log at a time (0.5 s at 500 Hz: the log's flush interval).
_CHUNK_TICKS = 250

#: Record fields a PD or free-swing run does not compute (logged as NaN).
_NOT_COMPUTED = ("tau_h_hat", "mu_a", "mu_s", "mode_weight", "cost", "solve_time",
                 "compute_time", "lateness", "emg_envelope")


class PdGains(FrozenModel):
    """``τe = kp·(θr − θ) + kd·(θ̇r − θ̇)``, clamped by the actuator.

    Attributes
    ----------
    kp_nm_per_rad : float
        Proportional gain, N·m/rad.
    kd_nm_s_per_rad : float
        Derivative gain, N·m·s/rad (on the device's filtered velocity).
    """

    kp_nm_per_rad: float = Field(120.0, ge=0)
    kd_nm_s_per_rad: float = Field(4.0, ge=0)


@dataclass(frozen=True)
class SimulationResult:
    """What ``run_simulation`` produced.

    Attributes
    ----------
    log_path : Path
        The HDF5 session log.
    n_ticks : int
        Control rows written.
    summary : dict
        ``rms_tracking_error_rad``, ``max_abs_tau_h_nm``, ``max_abs_tau_e_nm``,
        ``clamped_ticks``, ``theta_min_rad``, ``theta_max_rad``.
    """

    log_path: Path
    n_ticks: int
    summary: dict


def simulate_records(
    backend: SimBackend,
    duration_s: float,
    *,
    controller: str = "pd",
    reference: SinusoidReference | None = None,
    gains: PdGains | None = None,
    sink: Callable[[np.ndarray], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> np.ndarray | None:
    """Run an opened ``SimBackend`` tick by tick under a PD controller or none.

    The tick order is the control loop's: read the actuator and the EMG, compute τe,
    command it, show the reference on the monitor, take the truth, advance one period.

    Parameters
    ----------
    backend : SimBackend
        Opened backend (the caller closes it).
    duration_s : float
        Length, s (> 0); ``round(duration_s · control_rate_hz)`` ticks.
    controller : {"pd", "none"}
        ``"none"`` commands zero torque (the reference is still shown to the person).
    reference : SinusoidReference, optional
        The reference shown and tracked (the paper's sinusoid by default).
    gains : PdGains, optional
        PD gains.
    sink : callable, optional
        Called with each filled block of records (a reused buffer: copy to keep). Without
        a sink all records are returned.
    progress : callable, optional
        ``progress(ticks_done, ticks_total)`` after each block.

    Returns
    -------
    ndarray of RECORD_DTYPE or None
        All records when no ``sink`` is given, else None.
    """
    check_option("controller", controller, CONTROLLERS)
    if not (isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"--duration: must be a number of seconds > 0, got {duration_s!r}")
    reference = reference or SinusoidReference()
    gains = gains or PdGains()
    dt = backend.settings.dt_s
    n_ticks = int(round(duration_s * backend.settings.timing.control_rate_hz))
    if n_ticks < 1:
        raise ConfigError(f"--duration: {duration_s!r} s is shorter than one control tick")
    collected = [] if sink is None else None
    block = np.zeros(min(_CHUNK_TICKS, n_ticks), dtype=RECORD_DTYPE)
    actuator, emg = backend.actuator, backend.emg
    limit = actuator.torque_limit_nm
    kp, kd = gains.kp_nm_per_rad, gains.kd_nm_s_per_rad
    pd = controller == "pd"
    start = 0
    while start < n_ticks:
        n = min(len(block), n_ticks - start)
        recs = block[:n]
        for name in _NOT_COMPUTED:
            recs[name] = math.nan
        for j in range(n):
            tick = start + j
            t = tick * dt
            feedback = actuator.read()
            chunk = emg.read()
            theta_ref = float(reference.theta(t))
            theta_dot_ref = float(reference.theta_dot(t))
            flags = Flag(0)
            tau_e = 0.0
            if pd:
                tau_e = kp * (theta_ref - feedback.theta) + kd * (
                    theta_dot_ref - feedback.theta_dot
                )
                if not math.isfinite(tau_e):
                    flags |= Flag.NONFINITE_TORQUE
                    tau_e = 0.0
                elif abs(tau_e) > limit:
                    # the actuator saturates at its limit (≤ the ceiling): command and log
                    # the torque it can apply
                    flags |= Flag.TORQUE_CLAMPED
                    tau_e = limit if tau_e > 0 else -limit
            if not math.isfinite(feedback.theta):
                flags |= Flag.ENCODER_FAULT
            if chunk.stale:
                flags |= Flag.EMG_FAULT
            actuator.command_torque(tau_e)
            backend.show_reference(theta_ref, theta_dot_ref)
            truth = backend.ground_truth()
            rec = recs[j]
            rec["tick"] = tick
            rec["t"] = t
            rec["theta"] = feedback.theta
            rec["theta_dot"] = feedback.theta_dot
            rec["theta_ref"] = theta_ref
            rec["theta_dot_ref"] = theta_dot_ref
            rec["ref_phase"] = float(reference.phase(t))
            rec["tau_e"] = tau_e
            rec["tau_e_measured"] = feedback.tau_e_measured
            rec["flags"] = int(flags)
            k = len(chunk.t_s)
            if k > MAX_EMG_PER_TICK:
                raise DataError(f"simulate: {k} EMG samples in one tick exceed "
                                f"MAX_EMG_PER_TICK = {MAX_EMG_PER_TICK}")
            rec["emg_count"] = k
            rec["emg_t"][:k] = chunk.t_s
            rec["emg_t"][k:] = 0.0
            rec["emg_raw"][:k] = chunk.samples_mv
            rec["emg_raw"][k:] = 0.0
            rec["sim_tau_h"] = truth["tau_h"]
            rec["sim_activation"] = truth["activation"]
            backend.advance(dt)
        if sink is None:
            collected.append(recs.copy())
        else:
            sink(recs)
        start += n
        if progress is not None:
            progress(start, n_ticks)
    return np.concatenate(collected) if sink is None else None


def default_log_path(home: Path, subject_name: str, condition: str,
                     now: datetime | None = None) -> Path:
    """``<home>/simulations/<subject>-<condition>-<UTC timestamp>.h5``, not yet existing."""
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")
    folder = Path(home) / "simulations"
    path = folder / f"{subject_name}-{condition}-{stamp}.h5"
    n = 1
    while path.exists():
        path = folder / f"{subject_name}-{condition}-{stamp}-{n}.h5"
        n += 1
    return path


def sim_attributes(backend: SimBackend, subject: VirtualSubject | None) -> dict:
    """The ``/sim`` attributes: the virtual subject, device and plant parameters, seed."""
    attrs = {
        "seed": backend.seed,
        "condition_initial": backend.condition,
        "exo_inertia": PAPER_EXO.inertia,
        "exo_damping": PAPER_EXO.damping,
        "exo_gravity_torque": PAPER_EXO.gravity_torque,
        "plant_inertia": backend.plant_params.inertia,
        "plant_damping": backend.plant_params.damping,
        "plant_gravity_torque": backend.plant_params.gravity_torque,
        "emg_gain_mv": np.asarray(backend.emg_gains_mv, dtype=float),
        "simulator": backend.settings,
        "virtual_subject": subject.name if subject is not None else "",
    }
    if subject is not None:
        attrs.update({
            "subject": subject,
            "limb_inertia": subject.limb.inertia,
            "limb_damping": subject.limb.damping,
            "limb_gravity_torque": subject.limb.gravity_torque,
            "hte_b0": subject.hte.b0,
            "hte_a1": subject.hte.a1,
            "hte_a2": subject.hte.a2,
            "electromechanical_delay_s": subject.muscles.electromechanical_delay_s,
        })
    return attrs


class _RunStats:
    """Summary numbers accumulated block by block while the log is written."""

    def __init__(self, torque_limit_nm: float) -> None:
        self._limit = torque_limit_nm
        self._sq_err = 0.0
        self._n_err = 0
        self.n_ticks = 0
        self.summary = {"rms_tracking_error_rad": math.nan, "max_abs_tau_h_nm": 0.0,
                        "max_abs_tau_e_nm": 0.0, "clamped_ticks": 0,
                        "theta_min_rad": math.inf, "theta_max_rad": -math.inf}

    def add(self, recs: np.ndarray) -> None:
        s = self.summary
        err = recs["theta"] - recs["theta_ref"]
        ok = np.isfinite(err)
        self._sq_err += float(np.sum(err[ok] ** 2))
        self._n_err += int(np.count_nonzero(ok))
        if self._n_err:
            s["rms_tracking_error_rad"] = math.sqrt(self._sq_err / self._n_err)
        s["max_abs_tau_h_nm"] = max(s["max_abs_tau_h_nm"], float(np.max(np.abs(recs["sim_tau_h"]))))
        applied = np.clip(np.nan_to_num(recs["tau_e"]), -self._limit, self._limit)
        s["max_abs_tau_e_nm"] = max(s["max_abs_tau_e_nm"], float(np.max(np.abs(applied))))
        theta = recs["theta"][np.isfinite(recs["theta"])]
        if theta.size:
            s["theta_min_rad"] = min(s["theta_min_rad"], float(theta.min()))
            s["theta_max_rad"] = max(s["theta_max_rad"], float(theta.max()))
        s["clamped_ticks"] += int(np.count_nonzero(recs["flags"] & Flag.TORQUE_CLAMPED))
        self.n_ticks += len(recs)


def run_simulation(
    subject: VirtualSubject,
    condition: str,
    duration_s: float,
    *,
    out_path: Path,
    controller: str = "pd",
    seed: int = 0,
    theta0_rad: float | None = None,
    force: bool = False,
    settings: SimulatorSettings | None = None,
    reference: SinusoidReference | None = None,
    gains: PdGains | None = None,
    faults: Sequence[tuple[str, float]] = (),
    progress: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Simulate a virtual subject and write the session log.

    Parameters
    ----------
    subject : VirtualSubject
        The simulated person.
    condition : {"R", "EA", "ER", "FA", "FR"}
        Involvement condition.
    duration_s : float
        Length, s (> 0).
    out_path : Path
        The log to write. Written to a temporary file next to it and renamed at the end,
        so nothing is left half-written or overwritten on failure.
    controller : {"pd", "none"}
        PD tracking of the reference, or zero torque (free swing).
    seed : int
        Seed of the simulator: same seed, same data (bit-identical datasets).
    theta0_rad : float, optional
        Initial knee angle, rad (default: the reference's start with ``pd``, 0.5 rad
        with ``none``).
    force : bool
        Replace an existing ``out_path``.
    settings, reference, gains
        Simulator settings, reference shown/tracked, PD gains (defaults if None).
    faults : sequence of ScheduledFault
        Faults to inject (``SimBackend.schedule_fault``; see ``parse_fault_spec``); one
        starting at or after ``duration_s`` is refused.
    progress : callable, optional
        ``progress(ticks_done, ticks_total)``.

    Raises
    ------
    ConfigError
        Bad condition, controller, duration, initial angle, or an existing ``out_path``
        without ``force``.
    """
    check_option("condition", condition, CONDITIONS)
    check_option("controller", controller, CONTROLLERS)
    if not (isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"--duration: must be a number of seconds > 0, got {duration_s!r}")
    out_path = Path(out_path)
    if out_path.exists() and not force:
        raise ConfigError(f"--out {out_path}: already exists (use --force to replace it)")
    if out_path.exists() and out_path.is_dir():
        raise ConfigError(f"--out {out_path}: is a directory, expected a .h5 file path")
    reference = reference or SinusoidReference()
    gains = gains or PdGains()
    settings = settings or SimulatorSettings()
    if theta0_rad is None:
        theta0_rad = float(reference.theta(0.0)) if controller == "pd" else 0.5
    if not (settings.theta_min_rad < theta0_rad < settings.theta_max_rad):
        raise ConfigError(
            f"--theta0: must lie between the end stops ({settings.theta_min_rad:.4f}, "
            f"{settings.theta_max_rad:.4f}) rad, got {theta0_rad!r}"
        )
    settings = settings.model_copy(update={"initial_theta_rad": float(theta0_rad)})
    backend = SimBackend(settings, subject, condition=condition, seed=seed)
    check_faults_within(faults, duration_s)
    for fault in faults:
        backend.schedule_fault(fault.kind, fault.at_s,
                               None if math.isinf(fault.duration_s) else fault.duration_s)

    segment = Segment(label="simulate", duration_s=duration_s, reference=reference,
                      condition=condition)
    attrs = {
        "subject_id": subject.name,
        "mode": controller,
        "condition": condition,
        "backend": "sim",
        "rate_hz": settings.timing.control_rate_hz,
        "emg_rate_hz": settings.timing.emg_rate_hz,
        "virtual_subject": subject.name,
        "seed": int(seed),
        "config": {
            "command": "simulate",
            "controller": controller,
            "pd_gains": gains,
            "reference": reference,
            "theta0_rad": float(theta0_rad),
            "duration_s": float(duration_s),
            "faults": [{"kind": f.kind, "at_s": float(f.at_s),
                        "duration_s": None if math.isinf(f.duration_s) else f.duration_s}
                       for f in faults],
            "simulator": settings,
        },
        "profile": None,
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = out_path.with_name(f".{out_path.name}.{os.getpid()}.partial")
    tmp_path.unlink(missing_ok=True)
    stats = _RunStats(settings.torque_limit_nm)
    try:
        with SessionLogWriter(tmp_path, attrs=attrs, with_sim=True,
                              sim_attrs=sim_attributes(backend, subject)) as writer:

            def sink(recs: np.ndarray) -> None:
                writer.append_records(recs)
                stats.add(recs)

            backend.open()
            writer.add_event(0.0, "trial-start", segment_message(segment))
            try:
                simulate_records(backend, duration_s, controller=controller,
                                 reference=reference, gains=gains, sink=sink, progress=progress)
            finally:
                backend.close()
            writer.add_event(stats.n_ticks * settings.dt_s, "trial-end",
                             segment_message(segment))
        os.replace(tmp_path, out_path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return SimulationResult(out_path, stats.n_ticks, stats.summary)
