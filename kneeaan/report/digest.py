"""What a therapist reads first: one session in plain numbers and one paragraph.

Pure: the ``/control`` arrays, the events and the root attributes of a session log in, a
:class:`SessionDigest` out (angles in degrees, the unit of the user interface; DESIGN §1
keeps radians inside). The report's first section and ``kneeaan progress`` are built on it.

- **Repetitions**: complete reference cycles inside the trials.
- **Knee range reached**: the 2nd and 98th percentiles of θ over the steady ticks (inside
  the trials, no soft start or safe stop), °.
- **Assisted / resisted**: share of the complete cycles' extension (flexion) halves in
  which the FLA's active-assist (safety) likelihood was the dominant mode for at least half
  of the samples; the FLA's μA says "the subject pushed with the movement", μS "against
  it". Modes without the FLA (``pd``, ``none``) have none.
- **Robot torque against relaxed**: ``1 − RMS(τe)/RMS(τe,relaxed)`` where τe,relaxed is the
  torque the identified model (J, B, τg of exoskeleton + limb, the log's ``config.knee``)
  needs for the same measured motion with the subject relaxed (τh = 0); positive: the robot
  worked less than for a relaxed leg.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from datetime import datetime

import numpy as np
from scipy.signal import savgol_filter

from kneeaan.exercise import exercise_label
from kneeaan.model import KneeParams, torque_for_motion
from kneeaan.report.cycles import complete_cycles
from kneeaan.report.events import split_events, steady_mask, trial_mask
from kneeaan.report.metrics import PHASES, human_torque_ratio, phase_masks, rms

#: Plain names of the control modes (``attrs["mode"]``).
MODE_NAMES = {
    "aan": "assist-as-needed (AAN)",
    "passive": "passive (robot leads, m = 1)",
    "assist": "active assist",
    "safety": "safety (compliant)",
    "pd": "PD position control",
    "none": "no controller (free swing)",
}
#: The involvement conditions by name, and what the subject is asked to do in each.
CONDITION_NAMES = {
    "R": "Relax", "EA": "Extension assist", "ER": "Extension resist",
    "FA": "Flexion assist", "FR": "Flexion resist",
}
CONDITION_ACTIONS = {
    "R": "let the robot move your leg",
    "EA": "push up with the robot",
    "ER": "push down against the robot as it lifts",
    "FA": "pull down with the robot",
    "FR": "push up against the robot as it lowers",
}
#: The instruction of each condition, ``Name: action`` (shown by the live view, ``kneeaan
#: run`` and the report).
CONDITION_INSTRUCTIONS = {c: f"{CONDITION_NAMES[c]}: {CONDITION_ACTIONS[c]}"
                          for c in CONDITION_NAMES}


def next_condition_announcement(condition: str, in_s: float) -> str:
    """What a pause before a condition announces, e.g. ``Next: Extension assist — push up
    with the robot, in 3 s`` (``in_s`` rounded up to whole seconds)."""
    if condition in CONDITION_NAMES:
        what = f"{CONDITION_NAMES[condition]} — {CONDITION_ACTIONS[condition]}"
    else:
        what = condition
    return f"Next: {what}, in {max(math.ceil(in_s - 1e-9), 0):d} s"

#: Modes whose log holds the FLA's μA and μS.
FLA_MODES = ("aan", "passive", "assist", "safety")

#: One line per metric, for the report's "what the numbers mean".
METRIC_EXPLANATIONS = (
    ("tracking error θ − θr (°)", "how far the knee was from the target angle; negative "
     "while it lags behind during extension (the paper's sign)."),
    ("R_h (1)", "human torque ratio RMS(τ̂h) / (RMS(τ̂h) + RMS(τe)): the subject's share of "
     "the torque moving the knee, 0 = the robot did everything, 1 = the subject did."),
    ("μA (1)", "active-assist likelihood of the fuzzy logic (0–1): high when the subject "
     "pushes in the direction of the movement."),
    ("μS (1)", "safety likelihood (0–1): high when the subject pushes against the movement; "
     "the robot then becomes compliant (and the target may halt)."),
    ("m (1)", "mode weight 1 − (pA·μA + pS·μS): how stiffly the robot tracks the target "
     "(1 stiff, 0 compliant)."),
    ("RMS cost (1)", "the MPC objective Σ wθ·m·(θ − θr)² + wτ·(τe − τref)² over the "
     "horizon; dimensionless, wθ in 1/rad² and wτ in 1/(N·m)²."),
    ("τe, τ̂h (N·m)", "robot torque and the subject's torque estimated from EMG; positive "
     "extends the knee."),
)

_DEFAULT_REFERENCE = {"offset_rad": 0.7, "amplitude_rad": 0.5, "frequency_hz": 0.25}


@dataclass(frozen=True)
class Exercise:
    """The exercise a session prescribed.

    Attributes
    ----------
    shape : str
        ``sine``, ``min-jerk`` or the CSV file's name.
    rom_deg : (float, float)
        Prescribed knee range (min, max), °.
    period_s : float
        Cycle period, s.
    hold_s : float or None
        Hold time at each end (min-jerk), s.
    source : str
        ``log`` (the log's ``exercise`` attribute) or ``reference`` (the sinusoid of the
        log's plan or configuration: the fixed sine before prescriptions existed).
    """

    shape: str
    rom_deg: tuple[float, float]
    period_s: float
    hold_s: float | None = None
    source: str = "reference"

    @property
    def label(self) -> str:
        """E.g. ``sine 11.5°–68.8°, period 4 s`` (:func:`kneeaan.exercise.exercise_label`,
        the wording of the CLI too): also the key sessions are grouped by."""
        return exercise_label(self.shape, self.rom_deg, self.period_s, self.hold_s)


def _as_dict(value) -> dict | None:
    if isinstance(value, dict):
        return value
    if isinstance(value, str) and value.strip().startswith("{"):
        try:
            loaded = json.loads(value)
        except ValueError:
            return None
        return loaded if isinstance(loaded, dict) else None
    return None


def _number(value) -> float | None:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


def _rom_deg(node: dict) -> tuple[float, float] | None:
    for key, scale in (("rom_deg", 1.0), ("rom_rad", math.degrees(1.0))):
        pair = node.get(key)
        if isinstance(pair, list | tuple) and len(pair) == 2 and all(
                _number(v) is not None for v in pair):
            return float(pair[0]) * scale, float(pair[1]) * scale
    lo, hi = _number(node.get("theta_min_rad")), _number(node.get("theta_max_rad"))
    if lo is not None and hi is not None:
        return math.degrees(lo), math.degrees(hi)
    return None


def _reference(attrs: dict) -> dict:
    plan = _as_dict(attrs.get("plan")) or {}
    segments = plan.get("segments") or []
    if segments and isinstance(segments[0], dict) and isinstance(
            segments[0].get("reference"), dict):
        return segments[0]["reference"]
    config = _as_dict(attrs.get("config")) or {}
    for node in (config.get("reference"), (config.get("law") or {}).get("reference")):
        if isinstance(node, dict) and _number(node.get("frequency_hz")):
            return node
    return _DEFAULT_REFERENCE


def exercise_of(attrs: dict) -> Exercise:
    """The exercise of a log: its ``exercise`` attribute if present, else its sinusoid.

    Parameters
    ----------
    attrs : dict
        Root attributes of a session log.
    """
    node = _as_dict(attrs.get("exercise"))
    if node:
        rom = _rom_deg(node)
        period = _number(node.get("period_s"))
        if rom is not None and period:
            shape = str(node.get("shape") or "sine")
            if shape == "csv" and node.get("source"):
                shape = str(node["source"])  # a CSV cycle: named by its file
            if shape.lower().endswith(".csv"):
                shape = shape.replace("\\", "/").rsplit("/", 1)[-1]
            return Exercise(shape, rom, period, _number(node.get("hold_s")), "log")
    ref = _reference(attrs)
    offset = _number(ref.get("offset_rad"))
    amplitude = _number(ref.get("amplitude_rad"))
    frequency = _number(ref.get("frequency_hz"))
    if offset is None or amplitude is None or not frequency:
        ref = _DEFAULT_REFERENCE
        offset, amplitude, frequency = 0.7, 0.5, 0.25
    return Exercise("sine", (math.degrees(offset - amplitude), math.degrees(offset + amplitude)),
                    1.0 / frequency, None, "reference")


@dataclass(frozen=True)
class SessionDigest:
    """One session as a therapist reads it.

    Attributes
    ----------
    subject_id, mode, preset, condition, backend : str
    started_at : datetime or None
    simulated : bool
        A ``kneeaan simulate`` log (virtual subject, no kneeaan controller).
    exercise : Exercise
    repetitions : int
        Complete reference cycles inside the trials (soft start included).
    duration_s : float
        Length of the trials, s.
    rom_deg : (float, float)
        Knee range reached (2nd, 98th percentile), °.
    median_error_deg : dict
        Median tracking error θ − θr per phase, °.
    r_h : dict
        Human torque ratio per phase, 1.
    rms_mu_a, rms_mu_s : dict
        RMS of μA and μS per phase, 1 (NaN without the FLA).
    assisted, resisted : dict
        Share of the phases (``extension``, ``flexion``) in which the subject assisted or
        resisted, 1 (NaN without the FLA or without a complete cycle).
    torque_vs_relaxed : float
        ``1 − RMS(τe)/RMS(τe,relaxed)``, 1 (NaN without identified parameters).
    faults : list of (t_s, kind, message)
        Events that are faults.
    routine_events : int
        Count of the routine events.
    """

    subject_id: str
    mode: str
    preset: str
    condition: str
    backend: str
    started_at: datetime | None
    simulated: bool
    exercise: Exercise
    repetitions: int
    duration_s: float
    rom_deg: tuple[float, float]
    median_error_deg: dict[str, float]
    r_h: dict[str, float]
    rms_mu_a: dict[str, float]
    rms_mu_s: dict[str, float]
    assisted: dict[str, float]
    resisted: dict[str, float]
    torque_vs_relaxed: float
    faults: list = field(default_factory=list)
    routine_events: int = 0

    @property
    def mode_name(self) -> str:
        """The mode in words (``simulate`` logs say so)."""
        name = MODE_NAMES.get(self.mode, self.mode)
        return f"{name}, kneeaan simulate" if self.simulated else name

    @property
    def date(self) -> str:
        """``YYYY-MM-DD HH:MM UTC`` of the start, or ``unknown date``."""
        return self.started_at.strftime("%Y-%m-%d %H:%M UTC") if self.started_at else \
            "unknown date"

    def to_json(self) -> dict:
        """Plain data (ISO date, the exercise's label and the paragraph included)."""
        data = asdict(self)
        data["started_at"] = self.started_at.isoformat() if self.started_at else None
        data["exercise"]["label"] = self.exercise.label
        data["mode_name"] = self.mode_name
        data["faults"] = [{"t_s": t, "kind": k, "message": m} for t, k, m in self.faults]
        data["paragraph"] = self.paragraph()
        return data

    def paragraph(self) -> str:
        """The one plain paragraph of the report's first section."""
        parts = [f"{self.repetitions} repetition{'s' if self.repetitions != 1 else ''} in "
                 f"{self.duration_s:.0f} s, knee {self.rom_deg[0]:.0f}°–{self.rom_deg[1]:.0f}° "
                 f"(prescribed {self.exercise.rom_deg[0]:.0f}°–"
                 f"{self.exercise.rom_deg[1]:.0f}°)"]
        err = self.median_error_deg
        if all(math.isfinite(err[p]) for p in PHASES):
            parts.append(f"median tracking error {_signed(err['extension'])}° in extension "
                         f"and {_signed(err['flexion'])}° in flexion")
        if self.mode in FLA_MODES and any(math.isfinite(v) for v in self.assisted.values()):
            said = []
            for verb, share in (("assisted", self.assisted), ("resisted", self.resisted)):
                shown = [f"{share[p] * 100:.0f} % of {p}s" for p in PHASES
                         if math.isfinite(share[p]) and (share[p] > 0 or verb == "assisted")]
                if shown:
                    said.append(f"{verb} in {' and '.join(shown)}")
            parts.append("the subject " + "; ".join(said))
        elif self.mode not in FLA_MODES:
            parts.append(f"no intent detection ({self.mode} control has no fuzzy logic)")
        if math.isfinite(self.torque_vs_relaxed):
            word = "lower" if self.torque_vs_relaxed >= 0 else "higher"
            parts.append(f"robot torque {abs(self.torque_vs_relaxed) * 100:.0f} % {word} "
                         "than for a relaxed leg")
        if not self.faults:
            parts.append("no safety events")
        else:
            kinds = sorted({k for _, k, _ in self.faults})
            parts.append(f"{len(self.faults)} safety event{'s' if len(self.faults) > 1 else ''}"
                         f" ({', '.join(kinds)}; see Safety events)")
        return "; ".join(parts) + "."


def _signed(value: float) -> str:
    """``+1.2``, ``-0.4``; ``0.0`` for what rounds to zero (no ``-0.0``)."""
    text = f"{value:+.1f}"
    return "0.0" if text in ("+0.0", "-0.0") else text


def _started_at(value) -> datetime | None:
    if isinstance(value, str) and value:
        try:
            return datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError:
            return None
    return None


def _knee(attrs: dict) -> KneeParams | None:
    config = _as_dict(attrs.get("config")) or {}
    node = config.get("knee")
    if not isinstance(node, dict):
        profile = _as_dict(attrs.get("profile")) or {}
        node = ((profile.get("limb") or {}).get("combined"))
    try:
        return KneeParams(float(node["inertia"]), float(node["damping"]),
                          float(node["gravity_torque"]))
    except (TypeError, KeyError, ValueError):
        return None


def torque_vs_relaxed(control: dict, mask: np.ndarray, knee: KneeParams | None,
                      rate_hz: float) -> float:
    """``1 − RMS(τe)/RMS(τe,relaxed)`` over ``mask`` (NaN when it cannot be computed)."""
    theta = np.asarray(control["theta"], float)
    theta_dot = np.asarray(control["theta_dot"], float) if "theta_dot" in control else None
    window = int(round(0.1 * rate_hz)) | 1
    if knee is None or theta_dot is None or theta.size < window or not mask.any():
        return math.nan
    finite = np.isfinite(theta) & np.isfinite(theta_dot)
    accel = savgol_filter(np.where(finite, theta_dot, 0.0), window, 2, deriv=1,
                          delta=1.0 / rate_hz)
    relaxed = torque_for_motion(theta, theta_dot, accel, 0.0, knee)
    sel = mask & finite
    base = rms(relaxed[sel])
    if not math.isfinite(base) or base == 0:
        return math.nan
    return 1.0 - rms(np.asarray(control["tau_e"], float)[sel]) / base


def _shares(control: dict, mask: np.ndarray, in_trials: np.ndarray) -> tuple[dict, dict, int]:
    """Assisted and resisted shares over the steady part of the complete cycles (of the
    trials, soft start included), and the number of those cycles."""
    phase = np.asarray(control["ref_phase"], float)
    cycles, complete = complete_cycles(phase, n_bins=50, valid=in_trials)
    mu_a = np.asarray(control["mu_a"], float)
    mu_s = np.asarray(control["mu_s"], float)
    masks = phase_masks(phase)
    assisted, resisted = {}, {}
    with_fla = np.isfinite(mu_a[mask]).any()
    passive = np.clip(1.0 - np.nan_to_num(mu_a) - np.nan_to_num(mu_s), 0.0, 1.0)
    winner = np.argmax(np.stack([passive, np.nan_to_num(mu_a), np.nan_to_num(mu_s)]), axis=0)
    for p in PHASES:
        a = r = n = 0
        for c in complete:
            sel = mask & masks[p] & (cycles == c)
            if sel.any():
                n += 1
                a += np.mean(winner[sel] == 1) >= 0.5
                r += np.mean(winner[sel] == 2) >= 0.5
        assisted[p] = a / n if n and with_fla else math.nan
        resisted[p] = r / n if n and with_fla else math.nan
    return assisted, resisted, len(complete)


def digest_session(control: dict, events, attrs: dict) -> SessionDigest:
    """The :class:`SessionDigest` of one log's ``/control``, ``/events`` and attributes."""
    mask = steady_mask(control, events)
    if not mask.any():
        mask = np.ones(len(control["t"]), bool)
    theta = np.asarray(control["theta"], float)
    err = theta - np.asarray(control["theta_ref"], float)
    masks = phase_masks(control["ref_phase"])
    median_err, r_h, mu_a, mu_s = {}, {}, {}, {}
    for p in PHASES:
        sel = mask & masks[p]
        e = err[sel][np.isfinite(err[sel])]
        median_err[p] = math.degrees(float(np.median(e))) if e.size else math.nan
        r_h[p] = human_torque_ratio(np.asarray(control["tau_h_hat"], float)[sel],
                                    np.asarray(control["tau_e"], float)[sel])
        mu_a[p] = rms(np.asarray(control["mu_a"], float)[sel])
        mu_s[p] = rms(np.asarray(control["mu_s"], float)[sel])
    in_trials = trial_mask(np.asarray(control["t"], float), events)
    assisted, resisted, repetitions = _shares(control, mask, in_trials)
    reached = theta[mask][np.isfinite(theta[mask])]
    rom = tuple(math.degrees(float(v)) for v in np.percentile(reached, [2, 98])) \
        if reached.size else (math.nan, math.nan)
    t = np.asarray(control["t"], float)[in_trials]
    rate = _number(attrs.get("rate_hz")) or 500.0
    faults, routine = split_events(events)
    config = _as_dict(attrs.get("config")) or {}
    return SessionDigest(
        subject_id=str(attrs.get("subject_id", "?")), mode=str(attrs.get("mode", "?")),
        preset=str(attrs.get("preset") or "–"), condition=str(attrs.get("condition", "?")),
        backend=str(attrs.get("backend", "?")), started_at=_started_at(attrs.get("started_at")),
        simulated=config.get("command") == "simulate", exercise=exercise_of(attrs),
        repetitions=repetitions, duration_s=float(t[-1] - t[0] + 1.0 / rate) if t.size else 0.0,
        rom_deg=rom, median_error_deg=median_err, r_h=r_h, rms_mu_a=mu_a, rms_mu_s=mu_s,
        assisted=assisted, resisted=resisted,
        torque_vs_relaxed=torque_vs_relaxed(control, mask, _knee(attrs), rate),
        faults=[(float(a), str(b), str(c)) for a, b, c in faults], routine_events=len(routine))
