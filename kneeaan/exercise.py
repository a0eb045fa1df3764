"""The prescribed exercise: range of motion, cycle period, shape and length (issue 14).

A therapist prescribes in degrees (``rom_deg = [MIN, MAX]``, ``period_s``, ``shape`` =
``sine`` | ``min-jerk`` | ``FILE.csv``, ``hold_s``, ``repetitions`` or ``duration_s``) in the
subject's profile (their default), a protocol's session step or on the ``session`` command
line; each level overrides the one before it (:meth:`ExercisePrescription.over`).
:func:`resolve_exercise` turns a prescription into a reference in radians
(:mod:`kneeaan.trajectory`) and a length; :func:`check_exercise` holds it against the
subject's measured range of motion and the device's joint, velocity, acceleration and torque
limits and names the limit it breaks (``ConfigError``, exit 2).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field, field_validator, model_validator

from kneeaan.config import FrozenModel
from kneeaan.errors import ConfigError
from kneeaan.model import KneeParams
from kneeaan.trajectory import MinJerkReference, SinusoidReference, TableReference

SHAPES = ("sine", "min-jerk")
#: The paper's exercise: 0.2–1.2 rad (11.5°–68.8°) every 4 s, 24 s a session.
PAPER_ROM_RAD = (0.2, 1.2)
PAPER_PERIOD_S = 4.0
DEFAULT_DURATION_S = 24.0
#: Largest |θ̈r| a prescribed reference may ask for, rad/s² (about 8 times the paper's sine;
#: a minimum-jerk move over 70° in 1 s needs 7 rad/s²).
MAX_REFERENCE_ACCELERATION_RAD_S2 = 10.0
#: How far a CSV cycle's last angle may be from its first, rad (0.5°).
CSV_CLOSE_RAD = math.radians(0.5)


def _degrees_text(value: float) -> str:
    """An angle in degrees to 0.1°, without a trailing ``.0`` (15, 11.5)."""
    return f"{value:.1f}".rstrip("0").rstrip(".")


def exercise_label(shape: str, rom_deg: tuple[float, float], period_s: float,
                   hold_s: float | None = None) -> str:
    """The one wording of an exercise, everywhere it is shown (CLI messages, the report,
    ``kneeaan progress``, ``kneeaan sessions``), e.g. ``sine 11.5°–68.8°, period 4 s`` or
    ``min-jerk 15°–80°, period 6 s, hold 0.5 s``; also the key sessions are grouped by.

    Parameters
    ----------
    shape : str
        ``sine``, ``min-jerk`` or the CSV file's name.
    rom_deg : (float, float)
        Knee range (min, max), °.
    period_s : float
        Cycle period, s.
    hold_s : float or None
        Hold at each end (min-jerk), s; not shown when 0 or None.
    """
    hold = f", hold {hold_s:g} s" if hold_s else ""
    return (f"{shape} {_degrees_text(rom_deg[0])}°–{_degrees_text(rom_deg[1])}°, "
            f"period {period_s:.3g} s{hold}")


class ExercisePrescription(FrozenModel):
    """What a therapist prescribes; unset fields come from the level below.

    Attributes
    ----------
    rom_deg : (float, float) or None
        Range of motion [MIN, MAX] of the knee, degrees (0° = shank hanging).
    period_s : float or None
        Length of one cycle (extension + flexion), s.
    shape : str or None
        ``sine`` (the paper's), ``min-jerk`` (point to point with holds) or a CSV file of
        one cycle (time s, angle deg).
    hold_s : float or None
        Hold at each end of a ``min-jerk`` cycle, s.
    repetitions : int or None
        Number of cycles (the length is repetitions × period).
    duration_s : float or None
        Length of the session, s (instead of ``repetitions``).
    """

    rom_deg: tuple[float, float] | None = None
    period_s: float | None = Field(None, ge=0.5, le=120)
    shape: str | None = Field(None, min_length=1)
    hold_s: float | None = Field(None, ge=0, le=60)
    repetitions: int | None = Field(None, ge=1, le=1000)
    duration_s: float | None = Field(None, gt=0, le=3600)

    @field_validator("rom_deg")
    @classmethod
    def _ordered(cls, value):
        if value is not None:
            low, high = value
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ValueError(f"rom_deg must be [MIN, MAX] with MIN < MAX, got "
                                 f"[{low:g}, {high:g}]")
        return value

    @field_validator("shape")
    @classmethod
    def _known_shape(cls, value):
        if value is None or value.lower().endswith(".csv"):
            return value  # a file name keeps its case
        canonical = {shape.lower(): shape for shape in SHAPES}.get(value.strip().lower())
        if canonical is None:
            raise ValueError(f"shape must be one of {', '.join(SHAPES)} (any case) or a .csv "
                             f"file, got {value!r}")
        return canonical

    @model_validator(mode="after")
    def _one_length(self):
        if self.repetitions is not None and self.duration_s is not None:
            raise ValueError("give the length as repetitions or duration_s, not both")
        return self

    def over(self, base: ExercisePrescription | None) -> ExercisePrescription:
        """This prescription over ``base``: every field set here wins; a length given here
        (repetitions or duration) replaces both of ``base``'s."""
        if base is None:
            return self
        data = base.model_dump()
        given = self.model_dump(exclude_none=True)
        if "repetitions" in given or "duration_s" in given:
            data["repetitions"] = data["duration_s"] = None
        return ExercisePrescription(**{**data, **given})


@dataclass(frozen=True)
class Exercise:
    """A resolved exercise.

    Attributes
    ----------
    reference : SinusoidReference, MinJerkReference or TableReference
        The reference on its own clock, rad.
    duration_s : float
        Planned length, s.
    shape : str
        ``sine``, ``min-jerk`` or ``csv``.
    rom_rad : (float, float)
        The range the reference covers, rad.
    source : str
        The CSV file (``csv``), else ``""``.
    hold_s : float
        Hold at each end (``min-jerk``), s.
    """

    reference: object
    duration_s: float
    shape: str
    rom_rad: tuple[float, float]
    source: str = ""
    hold_s: float = 0.0

    @property
    def period_s(self) -> float:
        """Cycle length, s."""
        return float(self.reference.period_s)

    @property
    def repetitions(self) -> float:
        """Cycles in the planned length."""
        return self.duration_s / self.period_s

    def attrs(self) -> dict:
        """The log's ``exercise`` attribute (degrees, as prescribed; ``label`` its wording)."""
        return {"label": self.label, "shape": self.shape, "source": self.source,
                "rom_deg": [round(math.degrees(x), 6) for x in self.rom_rad],
                "period_s": self.period_s, "hold_s": self.hold_s,
                "repetitions": round(self.repetitions, 6), "duration_s": self.duration_s}

    @property
    def label(self) -> str:
        """The exercise in the words of :func:`exercise_label` (a CSV by its file name)."""
        shape = Path(self.source).name if self.shape == "csv" else self.shape
        return exercise_label(shape, tuple(math.degrees(x) for x in self.rom_rad),
                              self.period_s, self.hold_s)

    def describe(self) -> str:
        """One line for an operator: :attr:`label` and the length."""
        return f"{self.label}, {self.repetitions:g} repetitions ({self.duration_s:g} s)"


def load_cycle_csv(path: str | Path) -> TableReference:
    """Read one cycle from a CSV file of time (s) and knee angle (degrees).

    Two numeric columns per row; a first row that is not numeric is taken as a header.
    Times are shifted to start at 0; the cycle must return to its start angle within 0.5°
    (the last sample is then set to the first, so the loop closes without a jump). The
    samples become a periodic cubic spline (:class:`kneeaan.trajectory.TableReference`).

    Raises
    ------
    ConfigError
        Unreadable file, a non-numeric cell, fewer than 4 rows, times not increasing, or a
        cycle that does not close (one line naming the file and the row).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read the trajectory CSV "
                          f"({err.strerror or err})") from None
    rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
    t, theta = [], []
    for i, row in enumerate(rows, start=1):
        if len(row) < 2:
            raise ConfigError(f"{path}: row {i}: needs two columns, time s and angle deg")
        try:
            ti, thi = float(row[0]), float(row[1])
        except ValueError:
            if i == 1:
                continue  # header
            raise ConfigError(f"{path}: row {i}: {row[0]!r}, {row[1]!r} are not numbers "
                              "(time s, angle deg)") from None
        if not (math.isfinite(ti) and math.isfinite(thi)):
            raise ConfigError(f"{path}: row {i}: time and angle must be finite")
        t.append(ti)
        theta.append(math.radians(thi))
    if len(t) < 4:
        raise ConfigError(f"{path}: {len(t)} data rows; a cycle needs at least 4 "
                          "(time s, angle deg)")
    t_arr = np.asarray(t) - t[0]
    steps = np.diff(t_arr)
    if not np.all(steps > 0):
        bad = int(np.argmax(steps <= 0)) + 2
        raise ConfigError(f"{path}: times must increase strictly (data row {bad})")
    if abs(theta[-1] - theta[0]) > CSV_CLOSE_RAD:
        raise ConfigError(
            f"{path}: the cycle ends at {math.degrees(theta[-1]):.2f}° but starts at "
            f"{math.degrees(theta[0]):.2f}°; the last row must return to the start angle "
            f"(within {math.degrees(CSV_CLOSE_RAD):g}°) so that the cycle loops")
    theta[-1] = theta[0]
    return TableReference(source=str(path), t_s=tuple(float(x) for x in t_arr),
                          theta_rad=tuple(theta))


def _default_rom_rad(measured_rom_rad: tuple[float, float] | None) -> tuple[float, float]:
    """The paper's range, or the measured comfortable range when the paper's leaves it."""
    if measured_rom_rad is None:
        return PAPER_ROM_RAD
    lo, hi = measured_rom_rad
    if lo <= PAPER_ROM_RAD[0] and PAPER_ROM_RAD[1] <= hi:
        return PAPER_ROM_RAD
    return (lo, hi)


def resolve_exercise(prescription: ExercisePrescription | None, *,
                     base_dir: Path | str | None = None,
                     measured_rom_rad: tuple[float, float] | None = None,
                     default_duration_s: float = DEFAULT_DURATION_S) -> Exercise:
    """The reference and length a prescription asks for.

    Unset fields default to the paper's exercise (sine, 0.2–1.2 rad, 4 s, 24 s); without a
    prescribed range the range is the paper's, or the measured comfortable range when the
    paper's does not fit inside it.

    Parameters
    ----------
    prescription : ExercisePrescription or None
    base_dir : path, optional
        Folder a relative CSV path is taken from (default: the current directory).
    measured_rom_rad : (float, float), optional
        The subject's measured comfortable range, rad.
    default_duration_s : float
        Length when neither repetitions nor duration is given, s.

    Raises
    ------
    ConfigError
        A field that does not apply to the shape (hold with a sine, a range with a CSV) or
        a bad CSV file.
    """
    p = prescription or ExercisePrescription()
    shape = p.shape or "sine"
    period = p.period_s
    if shape in SHAPES:
        lo, hi = ((math.radians(p.rom_deg[0]), math.radians(p.rom_deg[1])) if p.rom_deg
                  else _default_rom_rad(measured_rom_rad))
        period = PAPER_PERIOD_S if period is None else period
        if shape == "sine":
            if p.hold_s:
                raise ConfigError("hold_s (--hold-s) applies to --shape min-jerk only; the "
                                  "sine has no holds")
            reference = SinusoidReference(offset_rad=(lo + hi) / 2, amplitude_rad=(hi - lo) / 2,
                                          frequency_hz=1.0 / period)
        else:
            hold = p.hold_s or 0.0
            if not hold < period / 2:
                raise ConfigError(f"hold_s (--hold-s) {hold:g} s leaves no time to move: it "
                                  f"must be less than half the period ({period / 2:g} s)")
            reference = MinJerkReference(theta_min_rad=lo, theta_max_rad=hi, period_s=period,
                                         hold_s=hold)
        source = ""
    else:
        if p.rom_deg is not None or p.hold_s:
            raise ConfigError(f"rom_deg (--rom-deg) and hold_s (--hold-s) do not apply to a "
                              f"CSV trajectory ({shape}): its angles are the file's")
        path = Path(shape)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        reference = load_cycle_csv(path)
        if period is not None:  # the file's cycle stretched to the prescribed period
            scale = period / reference.period_s
            reference = reference.model_copy(
                update={"t_s": tuple(t * scale for t in reference.t_s)})
        source = str(path)
    if p.repetitions is not None:
        duration = p.repetitions * reference.period_s
    else:
        duration = p.duration_s if p.duration_s is not None else default_duration_s
    _, theta, _, _ = reference.cycle_samples()
    return Exercise(reference=reference, duration_s=float(duration),
                    shape="csv" if source else shape,
                    rom_rad=(float(theta.min()), float(theta.max())), source=source,
                    hold_s=float(p.hold_s or 0.0) if shape == "min-jerk" else 0.0)


@dataclass(frozen=True)
class ExerciseLimits:
    """What a prescribed reference must stay within.

    Attributes
    ----------
    theta_bounds_rad : (float, float)
        The device's joint range as the MPC enforces it, rad.
    theta_dot_limit_rad_s : float
        The device's |θ̇| limit as the MPC enforces it, rad/s.
    acceleration_limit_rad_s2 : float
        Largest |θ̈r|, rad/s².
    measured_rom_rad : (float, float) or None
        The subject's comfortable range (profile ``[rom]``), rad.
    knee : KneeParams or None
        Exoskeleton + limb model; with it the torque the reference needs is checked.
    torque_limit_nm : float or None
        |τe| limit, N·m.
    """

    theta_bounds_rad: tuple[float, float]
    theta_dot_limit_rad_s: float
    acceleration_limit_rad_s2: float = MAX_REFERENCE_ACCELERATION_RAD_S2
    measured_rom_rad: tuple[float, float] | None = None
    knee: KneeParams | None = None
    torque_limit_nm: float | None = None


def limits_from_law_config(law_config, measured_rom_rad=None) -> ExerciseLimits:
    """The limits a session's law configuration enforces (MPC bounds inside their margins,
    the supervisor's torque limit, the knee model)."""
    solver = law_config.solver_settings()
    v_lo, v_hi = solver.theta_dot_bounds
    return ExerciseLimits(
        theta_bounds_rad=tuple(solver.theta_bounds),
        theta_dot_limit_rad_s=min(-v_lo, v_hi, law_config.safety.theta_dot_limit_rad_s),
        measured_rom_rad=measured_rom_rad, knee=law_config.knee,
        torque_limit_nm=law_config.safety.tau_limit_nm)


def _deg(x: float) -> str:
    return f"{math.degrees(x):.1f}°"


def check_exercise(exercise: Exercise, limits: ExerciseLimits) -> None:
    """Refuse an exercise that leaves a limit; the message names the limit.

    Checked over one cycle: the range against the measured comfortable range and the
    device's joint range; the peak velocity against the device's velocity limit; the peak
    acceleration against ``acceleration_limit_rad_s2``; with a knee model, the torque
    ``J·θ̈ + B·θ̇ + τg·sin θ`` the reference needs against the torque limit.

    Raises
    ------
    ConfigError
    """
    lo, hi = exercise.rom_rad
    what = f"the exercise ({exercise.describe()})"
    if limits.measured_rom_rad is not None:
        rom_lo, rom_hi = limits.measured_rom_rad
        if lo < rom_lo - 1e-9 or hi > rom_hi + 1e-9:
            raise ConfigError(
                f"{what} leaves the subject's measured range of motion {_deg(rom_lo)}–"
                f"{_deg(rom_hi)} (profile [rom] rom_deg; `kneeaan calibrate rom` measures "
                "it)")
    b_lo, b_hi = limits.theta_bounds_rad
    if lo < b_lo - 1e-9 or hi > b_hi + 1e-9:
        raise ConfigError(f"{what} leaves the device's joint range {_deg(b_lo)}–{_deg(b_hi)} "
                          "(theta_bounds inside the MPC's bound margin)")
    _, theta, theta_dot, theta_ddot = exercise.reference.cycle_samples()
    v_max = float(np.max(np.abs(theta_dot)))
    if v_max > limits.theta_dot_limit_rad_s:
        raise ConfigError(
            f"{what} needs {v_max:.2f} rad/s ({math.degrees(v_max):.0f}°/s), above the "
            f"device's velocity limit {limits.theta_dot_limit_rad_s:g} rad/s "
            f"({math.degrees(limits.theta_dot_limit_rad_s):.0f}°/s; theta_dot_bounds inside "
            "the MPC's bound margin): lengthen the period or narrow the range")
    a_max = float(np.max(np.abs(theta_ddot)))
    if a_max > limits.acceleration_limit_rad_s2:
        raise ConfigError(
            f"{what} needs {a_max:.2f} rad/s² of acceleration, above the reference "
            f"acceleration limit {limits.acceleration_limit_rad_s2:g} rad/s²: lengthen the "
            "period, shorten the holds or smooth the CSV")
    if limits.knee is not None and limits.torque_limit_nm is not None:
        k = limits.knee
        tau = k.inertia * theta_ddot + k.damping * theta_dot + k.gravity_torque * np.sin(theta)
        tau_max = float(np.max(np.abs(tau)))
        if tau_max > limits.torque_limit_nm:
            raise ConfigError(
                f"{what} needs up to {tau_max:.1f} N·m of exoskeleton torque with the "
                f"calibrated knee model, above the torque limit {limits.torque_limit_nm:g} "
                "N·m (tau_limit_nm)")
