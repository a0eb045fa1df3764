"""The virtual study: a protocol run on a cohort of simulated people, in parallel.

Every subject's protocol run is a chain of tasks, one per step, each in its own temporary
data root: a calibration step starts from the profiles the previous calibration step left
(passed on as plain JSON), and every session step starts from the profiles of the last
calibration before it, so the sessions of one subject (and their presets and sweep values)
run in parallel. A task is a plain function of JSON data (:func:`run_step_task`), so the
same tasks go to a local process pool or, with ``scheduler``, to a Dask distributed
cluster. Seeds depend only on the subject's position in the cohort and the step's position
in the protocol: the numbers do not depend on the executor, the number of workers or the
order tasks finish in.

Sessions run unpaced in the worker with the controller's own loop
(:func:`kneeaan.workflows.inprocess.run_session_in_process`), identical to ``run_session --fast``.
"""

from __future__ import annotations

import math
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from kneeaan.config import CONDITIONS, FrozenModel
from kneeaan.errors import ConfigError, KneeaanError, check_option
from kneeaan.workflows.protocol import (
    HteCalibrationStep,
    PauseStep,
    Protocol,
    SessionStep,
    step_label,
)
from kneeaan.workflows.study_state import (
    StudyFolder,
    keep_logs,
    safe_name,
    sigterm_as_interrupt,
    stop_workers,
    task_stem,
    worker_initializer,
)

__all__ = [
    "PRESET_CHOICES", "SWEEP_PARAMETERS", "Sweep", "StudySpec", "StudyTask", "parse_sweep",
    "load_cohort", "draw_subjects", "plan_tasks", "run_step_task", "run_study",
    "cohort_metrics", "PHASES", "ACTIVE_PHASE", "DialSpec", "DIALS", "DIAL_QUANTITIES",
    "dial_numbers",
]

PRESET_CHOICES = ("paper", "safe", "both")
SWEEP_PARAMETERS = ("p_a", "p_s", "r_th")
PHASES = ("extension", "flexion")
#: The phase in which each condition's person acts (R: none).
ACTIVE_PHASE = {"EA": "extension", "ER": "extension", "FA": "flexion", "FR": "flexion"}
#: Seeds of consecutive subjects are this far apart (steps are 100 apart within a subject).
SUBJECT_SEED_STRIDE = 10_000
#: Seeds of a session's repeats (``--repeats``) are this far apart.
REPEAT_SEED_STRIDE = 100_000_000

#: One task at a time per process: a Dask worker with several threads (or
#: ``LocalCluster(processes=False)``) must not run two sessions at once, because the loop
#: switches the garbage collector off process-wide and the compiled MPC and the simulator
#: are not written for concurrent use from threads.
_TASK_LOCK = threading.Lock()

#: Relative half-widths of the uniform perturbations of a drawn subject.
LIMB_SPREAD = 0.15
STRENGTH_SPREAD = 0.20
BEHAVIOUR_SPREAD = 0.20


class Sweep(FrozenModel):
    """One controller parameter swept over values (``--sweep p_a=0.2,0.5,0.8``)."""

    parameter: str
    values: tuple[float, ...] = Field(min_length=1)

    def model_post_init(self, __context) -> None:
        check_option("sweep parameter", self.parameter, SWEEP_PARAMETERS)
        for value in self.values:
            if not (0.0 <= value <= 1.0):
                raise ConfigError(f"--sweep {self.parameter}: values must be in [0, 1], got "
                                  f"{value!r}")


def parse_sweep(text: str) -> Sweep:
    """Parse ``NAME=V1,V2,...`` (e.g. ``p_a=0.2,0.5,0.8``)."""
    name, sep, values = text.partition("=")
    if not sep or not values.strip():
        raise ConfigError(f"--sweep {text!r}: expected NAME=V1,V2,... with NAME one of "
                          f"{', '.join(SWEEP_PARAMETERS)}, e.g. p_a=0.2,0.5,0.8")
    try:
        numbers = tuple(float(v) for v in values.split(","))
    except ValueError:
        raise ConfigError(f"--sweep {text!r}: the values must be numbers") from None
    check_option("--sweep parameter", name.strip(), SWEEP_PARAMETERS)
    for value in numbers:
        if not (0.0 <= value <= 1.0) or math.isnan(value):
            raise ConfigError(f"--sweep {text!r}: values must be in [0, 1], got {value!r}")
    return Sweep(parameter=name.strip(), values=numbers)


# ------------------------------------------------------------------------------- the cohort


def load_cohort(entries: Sequence[str]) -> list:
    """Virtual subjects from names (``paper-S1``...) or TOML files, in order.

    Raises
    ------
    ConfigError
        Unknown name, bad file or two subjects with the same name.
    """
    from kneeaan.hardware.sim import load_virtual_subject

    subjects = [load_virtual_subject(e.strip()) for e in entries if e.strip()]
    if not subjects:
        raise ConfigError("--subjects: no virtual subject given")
    names = [s.name for s in subjects]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ConfigError(f"--subjects: virtual subject names must be unique, got "
                          f"{', '.join(duplicates)} twice")
    return subjects


def draw_subjects(base: Sequence, n: int, seed: int) -> list:
    """``n`` virtual subjects drawn around ``base`` (cycled), reproducibly from ``seed``.

    Each draw scales the base subject's limb inertia, damping and gravity torque by
    independent factors in 1 ± 0.15, both muscles' maximal torques by one factor in 1 ± 0.2
    (with the HTE gains, which map the EMG to torque), and the assist/resist peak torques by
    factors in 1 ± 0.2: plausible spreads between adults of similar build.
    """
    if n < 0:
        raise ConfigError(f"--draw must be >= 0, got {n}")
    rng = np.random.default_rng(seed)
    drawn = []
    for i in range(n):
        b = base[i % len(base)]
        limb_f = 1.0 + LIMB_SPREAD * rng.uniform(-1.0, 1.0, 3)
        strength_f = 1.0 + STRENGTH_SPREAD * rng.uniform(-1.0, 1.0)
        behaviour_f = 1.0 + BEHAVIOUR_SPREAD * rng.uniform(-1.0, 1.0, 2)
        limb = b.limb.model_copy(update={
            "inertia": b.limb.inertia * limb_f[0], "damping": b.limb.damping * limb_f[1],
            "gravity_torque": b.limb.gravity_torque * limb_f[2]})
        muscles = b.muscles.model_copy(update={
            "extensor_max_torque_nm": b.muscles.extensor_max_torque_nm * strength_f,
            "flexor_max_torque_nm": b.muscles.flexor_max_torque_nm * strength_f})
        hte = b.hte.model_copy(update={"a1": b.hte.a1 * strength_f,
                                       "a2": b.hte.a2 * strength_f})
        behaviour = b.behaviour.model_copy(update={
            "assist_peak_torque_nm": b.behaviour.assist_peak_torque_nm * behaviour_f[0],
            "resist_peak_torque_nm": b.behaviour.resist_peak_torque_nm * behaviour_f[1]})
        drawn.append(b.model_copy(update={
            "name": f"{b.name}-d{seed}-{i + 1}", "limb": limb, "muscles": muscles, "hte": hte,
            "behaviour": behaviour}))
    return drawn


# ------------------------------------------------------------------------------- the tasks


class StudySpec(FrozenModel):
    """What a study runs.

    Attributes
    ----------
    protocol : Protocol
    subjects : tuple of dict
        ``VirtualSubject`` JSON data.
    presets : tuple of str
        ``paper``, ``safe`` or both.
    seed : int
        Seed of the first subject (subject k: ``seed + 10000·k``).
    sweep : Sweep or None
    repeats : int
        Runs of every session per preset and sweep value, with different simulator seeds
        (repeat r: ``+ 10⁸·r``), for the spread over seeds; calibration runs once.
    """

    protocol: Protocol
    subjects: tuple[dict[str, Any], ...] = Field(min_length=1)
    presets: tuple[str, ...] = ("paper", "safe")
    seed: int = Field(0, ge=0)
    sweep: Sweep | None = None
    repeats: int = Field(1, ge=1, le=100)


@dataclass(frozen=True)
class StudyTask:
    """One step of one subject (for sessions: under one preset and sweep value, one
    repeat)."""

    key: tuple
    subject: int
    position: int
    depends_on: tuple | None
    preset: str | None = None
    value: float | None = None
    repeat: int = 0


def plan_tasks(spec: StudySpec) -> list[StudyTask]:
    """The tasks of a study and what each depends on, in submission order.

    Calibration steps form a chain per subject; a session step depends on the last
    calibration step before it (and runs once per preset, sweep value and repeat); pauses
    are no task.
    """
    values = spec.sweep.values if spec.sweep is not None else (None,)
    tasks: list[StudyTask] = []
    for s in range(len(spec.subjects)):
        last_cal: tuple | None = None
        for position, step in enumerate(spec.protocol.steps):
            if isinstance(step, PauseStep):
                continue
            if isinstance(step, SessionStep):
                for preset in spec.presets:
                    for value in values:
                        for repeat in range(spec.repeats):
                            tasks.append(StudyTask((s, position, preset, value, repeat), s,
                                                   position, last_cal, preset, value, repeat))
            else:
                key = (s, position, None, None, 0)
                tasks.append(StudyTask(key, s, position, last_cal))
                last_cal = key
    return tasks


def _virtual_reference(root: Path, subject: dict) -> str:
    """The name of a built-in subject, else a TOML file of it written under ``root``."""
    import tomli_w

    from kneeaan.hardware.sim import load_virtual_subject
    from kneeaan.hardware.sim.subjects import VIRTUAL_SUBJECTS

    name = subject["name"]
    if name in VIRTUAL_SUBJECTS and \
            load_virtual_subject(name).model_dump(mode="json") == subject:
        return name
    path = root / "virtual" / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(tomli_w.dumps(subject), encoding="utf-8")
    return str(path)


def run_step_task(payload: dict) -> dict:
    """Run one study task in a fresh temporary data root; plain JSON in and out.

    Parameters
    ----------
    payload : dict
        ``protocol`` (Protocol JSON), ``position`` (0-based step), ``subject`` (VirtualSubject
        JSON), ``subject_id``, ``seed``, ``preset``, ``overrides``, ``profiles``
        (``{"subject": ..., "device": ...}`` JSON from the task it depends on, or None) and
        ``logs`` (None, or ``{"root", "dir", "prefix"}``: keep the step's session logs in
        ``dir``, a folder under the study folder ``root``, named ``<prefix>-<log name>``).

    Returns
    -------
    dict
        ``status``, ``result`` (calibration values/fit or session metrics), ``profiles``
        after the step, ``sim_s`` (simulated seconds), ``cpu_s``, ``logs`` (the kept logs'
        paths relative to the study folder).
    """
    with _TASK_LOCK:
        return _run_step_task(payload)


def _run_step_task(payload: dict) -> dict:
    from kneeaan.storage import DeviceProfile, ProfileStore, SubjectProfile
    from kneeaan.workflows.inprocess import run_session_in_process
    from kneeaan.workflows.runner import RunOptions, ScriptedOperator, execute_step

    cpu0 = time.process_time()
    protocol = Protocol.model_validate(payload["protocol"])
    position = payload["position"]
    step = protocol.steps[position]
    if isinstance(step, HteCalibrationStep) and step.pause_s is None:
        # The pause between HTE conditions briefs a person; a virtual one needs none (a
        # protocol's explicit pause_s is kept). 20 s of simulation per calibration saved.
        step = step.model_copy(update={"pause_s": 0.0})
    subject_id = payload["subject_id"]
    ticks = [0.0]

    def runner(plan, **kwargs):
        result = run_session_in_process(plan, **kwargs)
        ticks[0] += result.ticks / kwargs["loop"].rate_hz
        return result

    with tempfile.TemporaryDirectory(prefix="kneeaan-study-") as tmp:
        root = Path(tmp)
        reference = _virtual_reference(root, payload["subject"])
        store = ProfileStore(root)
        profiles = payload.get("profiles")
        if profiles is None:
            store.save_subject(SubjectProfile(subject_id=subject_id,
                                              virtual_subject=reference))
        else:
            subject = SubjectProfile.model_validate(profiles["subject"])
            store.save_subject(subject.model_copy(update={"virtual_subject": reference}))
            store.save_device(DeviceProfile.model_validate(profiles["device"]))
        options = RunOptions(seed=payload["seed"], preset=payload.get("preset"),
                             overrides=payload.get("overrides") or {}, wait_pauses=False,
                             handle_signals=False)
        outcome = execute_step(root, subject_id, position + 1, step, options,
                               ScriptedOperator(answer=True), session_runner=runner)
        after = {"subject": store.load_subject(subject_id).model_dump(mode="json"),
                 "device": store.load_device(missing_ok=True).model_dump(mode="json")}
        where = payload.get("logs")
        logs = [] if where is None else keep_logs(outcome.logs, Path(where["dir"]),
                                                  Path(where["root"]), where["prefix"])
    return {"status": outcome.status, "message": outcome.message, "result": outcome.result,
            "profiles": after, "sim_s": ticks[0], "cpu_s": time.process_time() - cpu0,
            "logs": logs}


# ------------------------------------------------------------------------------- executors


class _Executor:
    """``submit`` / ``wait_any`` over a process pool or a Dask client."""

    def __init__(self, workers: int, scheduler: str | None):
        self.scheduler = scheduler
        if scheduler is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(max_workers=workers,
                                             mp_context=multiprocessing.get_context("spawn"),
                                             initializer=worker_initializer)
            self._client = None
        else:
            try:
                from dask.distributed import Client
            except ImportError:  # pragma: no cover - dask[distributed] is a dependency
                raise ConfigError("--scheduler needs dask[distributed] installed") from None
            try:
                self._client = Client(scheduler, timeout=30)
            except (OSError, TimeoutError, ValueError) as exc:
                raise ConfigError(f"--scheduler {scheduler!r}: cannot connect to the Dask "
                                  f"scheduler ({exc})") from None
            self._pool = None

    def submit(self, fn, payload):
        if self._client is not None:
            return self._client.submit(fn, payload, pure=False)
        return self._pool.submit(fn, payload)

    def wait_any(self, futures):
        if self._client is not None:
            from dask.distributed import wait

            return wait(list(futures), return_when="FIRST_COMPLETED")
        from concurrent.futures import FIRST_COMPLETED, wait

        return wait(list(futures), return_when=FIRST_COMPLETED)

    def close(self):
        if self._client is not None:
            self._client.close()
        else:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def abort(self, futures):
        """Stop at once (an interrupt): cancel ``futures``; local workers are stopped by
        SIGTERM so that their sessions release their shared memory (the pool's own
        semaphores go with the pool)."""
        if self._client is not None:
            self._client.cancel(list(futures))
            self._client.close()
            return
        # ProcessPoolExecutor has no public way to stop running tasks before Python 3.14
        processes = list((self._pool._processes or {}).values())
        stop_workers(processes)
        self._pool.shutdown(wait=True, cancel_futures=True)


def _subject_id(subject: dict) -> str:
    return "V-" + safe_name(subject["name"])


def _stem(task: StudyTask) -> str:
    return task_stem(task.subject, task.position, task.preset, task.value, task.repeat)


def run_study(spec: StudySpec, *, workers: int = 2, scheduler: str | None = None,
              progress: Callable[[int, int, str], None] | None = None,
              out_dir: Path | str | None = None) -> dict:
    """Run every task of the study; return the per-subject results (JSON-able).

    Parameters
    ----------
    spec : StudySpec
    workers : int
        Processes of the local pool (ignored with ``scheduler``).
    scheduler : str or None
        Address of a Dask distributed scheduler (``tcp://host:8786``), or a
        ``dask.distributed`` cluster object's ``scheduler_address``.
    progress : callable, optional
        ``progress(done, total, label)`` at the start (``done``: the tasks resumed) and
        after every task.
    out_dir : path, optional
        The study's output folder (``kneeaan.workflows.study_state``): the spec, every finished
        task's output and the session logs are kept there, and the tasks already finished
        there are not run again (resume). None: nothing is kept.

    Returns
    -------
    dict
        ``subjects``: per subject its name, ``steps`` (label → result, sessions keyed by
        preset and sweep value), ``sim_s``, ``cpu_s``; plus ``wall_s``, ``tasks``,
        ``resumed`` (tasks taken from ``out_dir``), ``executor`` and ``logs`` (per kept
        log: subject, step, preset, value and path relative to ``out_dir``).

    Raises
    ------
    KneeaanError
        A task failed (its subject, step and error are named).
    """
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    tasks = plan_tasks(spec)
    protocol_json = spec.protocol.model_dump(mode="json")
    folder = None if out_dir is None else StudyFolder(Path(out_dir).resolve())
    outputs: dict[tuple, dict] = {}
    if folder is not None:
        folder.save_spec(spec.model_dump_json())
        saved = folder.load_outputs([_stem(t) for t in tasks])
        outputs = {t.key: saved[_stem(t)] for t in tasks if _stem(t) in saved}
    resumed = len(outputs)
    waiting = [t for t in tasks if t.key not in outputs]
    running: dict[Any, StudyTask] = {}
    if progress is not None:
        progress(resumed, len(tasks), "starting the workers")
    t0 = time.perf_counter()

    def payload(task: StudyTask) -> dict:
        subject = spec.subjects[task.subject]
        overrides = {} if task.value is None else {spec.sweep.parameter: task.value}
        logs = None
        if folder is not None:
            prefix = f"step{task.position + 1:02d}"
            if task.value is not None:
                prefix += f"-{spec.sweep.parameter}={task.value!r}"
            if task.repeat:
                prefix += f"-repeat{task.repeat + 1}"
            logs = {"root": str(folder.root), "prefix": prefix,
                    "dir": str(folder.log_dir(subject["name"], task.preset))}
        return {"protocol": protocol_json, "position": task.position, "subject": subject,
                "logs": logs,
                "subject_id": _subject_id(subject),
                "seed": (spec.seed + SUBJECT_SEED_STRIDE * task.subject
                         + REPEAT_SEED_STRIDE * task.repeat),
                "preset": task.preset, "overrides": overrides,
                "profiles": (None if task.depends_on is None
                             else outputs[task.depends_on]["profiles"])}

    executor = _Executor(workers, scheduler) if waiting else None
    finished = False
    try:
        with sigterm_as_interrupt():
            while waiting or running:
                ready = [t for t in waiting
                         if t.depends_on is None or t.depends_on in outputs]
                for task in ready:
                    waiting.remove(task)
                    running[executor.submit(run_step_task, payload(task))] = task
                done, _ = executor.wait_any(running)
                for future in done:
                    task = running.pop(future)
                    _finish(spec, task, future, outputs, folder)
                    if progress is not None:
                        name = spec.subjects[task.subject]["name"]
                        label = step_label(task.position + 1,
                                           spec.protocol.steps[task.position])
                        progress(len(outputs), len(tasks), f"{name} {label}")
            finished = True
    finally:
        if executor is not None:
            if finished:
                executor.close()
            else:  # an error or an interrupt: stop the running tasks, release their memory
                executor.abort(running)
    wall_s = time.perf_counter() - t0
    subjects: list[dict] = []
    logs: list[dict] = []
    for s, subject in enumerate(spec.subjects):
        steps: dict[str, Any] = {}
        sim_s = cpu_s = 0.0
        for task in (t for t in tasks if t.subject == s):
            out = outputs[task.key]
            sim_s += out["sim_s"]
            cpu_s += out["cpu_s"]
            step = spec.protocol.steps[task.position]
            label = step_label(task.position + 1, step)
            if isinstance(step, SessionStep):
                entry = steps.setdefault(label, {"kind": "session",
                                                 "condition": step.condition, "runs": []})
                entry["runs"].append({"preset": task.preset, "value": task.value,
                                      "repeat": task.repeat,
                                      "completed": out["status"] == "done",
                                      "metrics": out["result"], "logs": out.get("logs", [])})
            else:
                steps[label] = {"kind": step.kind, **out["result"],
                                "logs": out.get("logs", [])}
            logs += [{"subject": subject["name"], "step": label, "preset": task.preset,
                      "value": task.value, "repeat": task.repeat, "path": path}
                     for path in out.get("logs", [])]
        subjects.append({"name": subject["name"], "subject": subject, "steps": steps,
                         "sim_s": sim_s, "cpu_s": cpu_s})
    return {"protocol": spec.protocol.name, "presets": list(spec.presets),
            "sweep": None if spec.sweep is None else spec.sweep.model_dump(mode="json"),
            "seed": spec.seed, "repeats": spec.repeats, "subjects": subjects,
            "wall_s": wall_s, "tasks": len(tasks),
            "resumed": resumed, "logs": logs,
            "executor": "dask" if scheduler else f"process-pool({workers})"}


def _finish(spec: StudySpec, task: StudyTask, future, outputs: dict,
            folder: StudyFolder | None) -> None:
    """Take a finished task's output (and keep it in ``folder``), or raise its failure."""
    name = spec.subjects[task.subject]["name"]
    label = step_label(task.position + 1, spec.protocol.steps[task.position])
    try:
        output = future.result()
    except KneeaanError as exc:
        raise type(exc)(f"study: {name}, step {label}: {exc}") from None
    if output["status"] != "done" and task.preset is None:
        raise KneeaanError(f"study: {name}, step {label} did not finish: "
                           f"{output['message']}")
    outputs[task.key] = output
    if folder is not None:
        folder.save_output(_stem(task), output)


# ------------------------------------------------------------------------------- metrics


def _session_runs(subject: dict, condition: str):
    """``(key, run)`` of every session run of ``subject`` in ``condition``; the key is the
    subject's name, with the step label when it has several sessions of the condition and
    ``#r`` (1-based) for the repeats after the first."""
    steps = [(label, step) for label, step in subject["steps"].items()
             if step["kind"] == "session" and step["condition"] == condition]
    for label, step in steps:
        name = subject["name"] if len(steps) == 1 else f"{subject['name']} {label}"
        for run in step["runs"]:
            repeat = run.get("repeat", 0)
            yield (name if not repeat else f"{name} #{repeat + 1}"), run


def _nanmean(values) -> float | None:
    arr = np.array([np.nan if v is None else v for v in values], dtype=float)
    return None if arr.size == 0 or np.all(np.isnan(arr)) else float(np.nanmean(arr))


def _nanmedian(values) -> float | None:
    arr = np.array([np.nan if v is None else v for v in values], dtype=float)
    return None if arr.size == 0 or np.all(np.isnan(arr)) else float(np.nanmedian(arr))


def cohort_metrics(study: dict) -> dict:
    """The cohort's numbers per preset (and sweep value), condition and phase.

    Per (condition, phase): ``median_error_rad`` is the median over the sessions (one per
    subject and repeat) of each session's median tracking error (θ − θr); ``r_h``,
    ``rms_mu_a``, ``rms_mu_s`` are means over them; ``per_subject`` holds each session's,
    keyed as :func:`_session_runs` names them. Calibration: per subject and mean, the HTE
    RMSE (N·m), NRMSE, accuracy (%), lead (s) and the limb fit RMSE (N·m).

    Returns
    -------
    dict
        ``runs`` (list of {preset, value, conditions: {C: {phase: {...}}}}) and
        ``calibration``.
    """
    subjects = study["subjects"]
    combos: list[tuple] = []
    for subj in subjects:
        for step in subj["steps"].values():
            if step["kind"] == "session":
                for run in step["runs"]:
                    if (run["preset"], run["value"]) not in combos:
                        combos.append((run["preset"], run["value"]))
    runs = []
    for preset, value in combos:
        per_cond: dict[str, dict] = {}
        for cond in CONDITIONS:
            cells: dict[str, dict] = {}
            for phase in PHASES:
                rows = []
                for subj in subjects:
                    for key, run in _session_runs(subj, cond):
                        if run["preset"] == preset and run["value"] == value:
                            ph = (run["metrics"].get("phases") or {}).get(phase)
                            if ph:
                                rows.append((key, ph))
                if not rows:
                    continue
                cells[phase] = {
                    "median_error_rad": _nanmedian(
                        [p["tracking_error_rad"]["median"] for _, p in rows]),
                    "r_h": _nanmean([p["r_h"] for _, p in rows]),
                    "rms_mu_a": _nanmean([p["rms_mu_a"] for _, p in rows]),
                    "rms_mu_s": _nanmean([p["rms_mu_s"] for _, p in rows]),
                    "per_subject": {n: {"median_error_rad": p["tracking_error_rad"]["median"],
                                        "r_h": p["r_h"], "rms_mu_a": p["rms_mu_a"],
                                        "rms_mu_s": p["rms_mu_s"]} for n, p in rows},
                }
            if cells:
                per_cond[cond] = cells
        runs.append({"preset": preset, "value": value, "conditions": per_cond})
    calibration: dict[str, Any] = {"subjects": {}}
    for subj in subjects:
        entry: dict[str, Any] = {}
        for step in subj["steps"].values():
            if step["kind"] == "hte-calibration":
                fit = step["fit"]
                entry.update(hte_rmse_nm=fit["rmse_nm"], hte_nrmse=fit["nrmse"],
                             hte_accuracy_pct=100.0 * fit["accuracy"],
                             hte_cv_rmse_nm=fit["cv_rmse_nm"],
                             hte_lead_s=step["values"]["lead_s"],
                             hte_coefficients=step["values"])
            elif step["kind"] == "limb-identification":
                entry.update(limb_rmse_nm=step["fit"]["rmse_nm"],
                             limb=({k: step["values"][k]
                                    for k in ("inertia", "damping", "gravity_torque")}))
            elif step["kind"] == "exo-identification":
                entry.update(exo_rmse_nm=step["fit"]["rmse_nm"], exo=step["values"])
        calibration["subjects"][subj["name"]] = entry
    for name in ("hte_rmse_nm", "hte_nrmse", "hte_accuracy_pct", "hte_lead_s", "limb_rmse_nm",
                 "exo_rmse_nm"):
        calibration[name] = _nanmean([e.get(name) for e in calibration["subjects"].values()])
    return {"runs": runs, "calibration": calibration}


def metric(cohort: dict, preset: str, condition: str, phase: str, name: str,
           value: float | None = None) -> float:
    """One cohort number (NaN when absent), e.g. ``metric(c, "paper", "EA", "extension",
    "r_h")``."""
    for run in cohort["runs"]:
        if run["preset"] == preset and run["value"] == value:
            cell = run["conditions"].get(condition, {}).get(phase)
            if cell is not None and cell.get(name) is not None:
                return float(cell[name])
    return math.nan


# ------------------------------------------------------------------------------- the dial


@dataclass(frozen=True)
class DialSpec:
    """What sweeping one parameter is meant to move.

    Attributes
    ----------
    cells : tuple of (condition, phase)
        Where it is judged.
    quantity : str
        The one of :data:`DIAL_QUANTITIES` it should move.
    direction : int or None
        +1: raising the parameter should raise the quantity; −1: lower it; None: no claim.
    """

    cells: tuple[tuple[str, str], ...]
    quantity: str
    direction: int | None


_ASSISTED = (("EA", "extension"), ("FA", "flexion"))
_RESISTED = (("ER", "extension"), ("FR", "flexion"))
#: The dials of issue 13: pA opens compliance to an assisting person (the leg runs ahead of
#: the reference), pS lowers the torque a resisting person meets; r_th (the FLA threshold)
#: makes no claim and is shown on the assisted phases.
DIALS = {"p_a": DialSpec(_ASSISTED, "yield_error_rad", +1),
         "p_s": DialSpec(_RESISTED, "torque_met_nm", -1),
         "r_th": DialSpec(_ASSISTED, "yield_error_rad", None)}
#: Per session and cell: θ − θr's median signed so that positive is the leg yielding to the
#: person (ahead of the reference when assisting, behind it when resisting), rad; R_h, 1;
#: mean τe, and the mean robot torque against the person's push (−sign·τe; it includes
#: the robot's share of gravity), N·m; the robot's braking work ∫min(0, τe·θ̇)dt (≤ 0) and
#: the person's positive work ∫max(0, τh·θ̇)dt (simulator truth), J; braking work as a
#: share of the person's positive work, 1.
DIAL_QUANTITIES = ("yield_error_rad", "r_h", "mean_tau_e_nm", "torque_met_nm",
                   "braking_work_j", "human_work_j", "braking_share")


def _dial_values(condition: str, phase: dict) -> dict[str, float]:
    """The :data:`DIAL_QUANTITIES` of one session's phase summary (NaN where absent)."""
    from kneeaan.report.metrics import braking_share
    from kneeaan.workflows.dial import YIELD_SIGN

    def get(name):
        value = phase.get(name)
        return math.nan if value is None else float(value)

    sign = YIELD_SIGN[condition]
    braking, human = get("braking_work_j"), get("human_work_j")
    return {"yield_error_rad": sign * _median_error(phase), "r_h": get("r_h"),
            "mean_tau_e_nm": get("mean_tau_e_nm"),
            "torque_met_nm": -sign * get("mean_tau_e_nm"),
            "braking_work_j": braking, "human_work_j": human,
            "braking_share": braking_share(braking, human)}


def _median_error(phase: dict) -> float:
    """The median tracking error θ − θr of a phase summary, rad (NaN where absent)."""
    value = (phase.get("tracking_error_rad") or {}).get("median")
    return math.nan if value is None else float(value)


def _spread(samples: dict[str, float]) -> dict:
    finite = {k: v for k, v in samples.items() if math.isfinite(v)}
    arr = np.array(list(finite.values()), dtype=float)
    n = int(arr.size)
    return {"mean": float(arr.mean()) if n else math.nan,
            "sd": float(arr.std(ddof=1)) if n > 1 else math.nan,
            "min": float(arr.min()) if n else math.nan,
            "max": float(arr.max()) if n else math.nan,
            "n": n, "per_subject": samples}


def dial_numbers(study: dict) -> dict | None:
    """The numbers behind the dial plots of a swept study (None without a sweep).

    For every preset, cell of the swept parameter's :class:`DialSpec` and quantity of
    :data:`DIAL_QUANTITIES`: per swept value the mean over the cohort's sessions, their
    standard deviation (``sd``, NaN with one), ``min``, ``max``, ``n`` and ``per_subject``
    (each session's value, keyed as :func:`_session_runs` names them).

    Returns
    -------
    dict or None
        ``parameter``, ``values``, ``quantity``, ``direction``, ``cells``
        (``"EA-extension"``...) and ``presets`` (preset → cell → quantity → list over the
        values).
    """
    sweep = study.get("sweep")
    if not sweep:
        return None
    parameter, values = sweep["parameter"], list(sweep["values"])
    dial = DIALS[parameter]
    presets: dict[str, dict] = {}
    for preset in study["presets"]:
        cells: dict[str, dict] = {}
        for condition, phase in dial.cells:
            samples = {(value, q): {} for value in values for q in DIAL_QUANTITIES}
            for subj in study["subjects"]:
                for key, run in _session_runs(subj, condition):
                    summary = (run["metrics"].get("phases") or {}).get(phase)
                    if run["preset"] != preset or run["value"] not in values or not summary:
                        continue
                    for q, v in _dial_values(condition, summary).items():
                        samples[run["value"], q][key] = v
            cells[f"{condition}-{phase}"] = {
                q: [{"value": value, **_spread(samples[value, q])} for value in values]
                for q in DIAL_QUANTITIES}
        presets[preset] = cells
    return {"parameter": parameter, "values": values, "quantity": dial.quantity,
            "direction": dial.direction,
            "cells": [f"{c}-{p}" for c, p in dial.cells], "presets": presets}
