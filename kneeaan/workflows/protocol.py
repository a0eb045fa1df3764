"""Protocol files (DESIGN §8): a validated, ordered list of steps a lab runs on a subject.

A protocol is TOML::

    name = "quick-demo"
    description = "..."

    [defaults]             # applied to every step that accepts the field and leaves it unset
    preset = "safe"
    duration_s = 12

    [[steps]]
    kind = "exo-identification"
    instruction = "Detach the subject. Keep clear of the exoskeleton."

    [[steps]]
    kind = "session"
    mode = "aan"
    condition = "EA"
    instruction = "Help the robot lift your leg."

Step kinds: ``exo-identification``, ``limb-identification``, ``hte-calibration``,
``session``, ``pause``. Unknown kinds, unknown or missing fields, wrong types and
non-positive durations are rejected with one line naming the file, the step and the field.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

from kneeaan.config import CONDITIONS, MAX_SESSION_S, FrozenModel, any_case, plain_message
from kneeaan.errors import ConfigError
from kneeaan.exercise import ExercisePrescription
from kneeaan.storage.paths import NAME_PATTERN, NAME_RULE
from kneeaan.storage.profiles import Mode, Preset  # a person's choices, in any case

Condition = Annotated[Literal[CONDITIONS], any_case(*CONDITIONS)]
Frequencies = Annotated[tuple[Annotated[float, Field(gt=0, le=5)], ...],
                        Field(min_length=1, description="reference frequencies, Hz")]
Seconds = Annotated[float, Field(gt=0, le=MAX_SESSION_S, description="s")]

PAPER_FREQUENCIES_HZ = (0.1, 0.2, 0.25, 0.5, 1.0)


class _Step(FrozenModel):
    label: str | None = Field(None, max_length=64, description="name shown and logged")
    instruction: str = Field("", max_length=2000, description="text shown to the therapist")


class ExoIdentificationStep(_Step):
    """Exoskeleton alone under proportional control at the paper's five frequencies."""

    kind: Literal["exo-identification"]
    frequencies_hz: Frequencies = PAPER_FREQUENCIES_HZ
    cycles: int = Field(2, ge=1, le=50, description="reference cycles per frequency")


class LimbIdentificationStep(_Step):
    """The same trials with the relaxed subject attached."""

    kind: Literal["limb-identification"]
    frequencies_hz: Frequencies = PAPER_FREQUENCIES_HZ
    cycles: int = Field(2, ge=1, le=50, description="reference cycles per frequency")


class HteCalibrationStep(_Step):
    """MPC at m = 1 through the involvement conditions; HTE regression."""

    kind: Literal["hte-calibration"]
    conditions: tuple[Condition, ...] = Field(("R", "EA", "ER", "FA", "FR"), min_length=1)
    repetitions: int = Field(6, ge=1, le=50, description="4 s repetitions per condition")
    pause_s: float | None = Field(None, ge=0, le=60, description="pause before each "
                                  "condition but the first, s (None: the calibration's "
                                  "default; 0: none)")

    @property
    def resolved_pause_s(self) -> float:
        """The pause before each condition, s (the calibration default when not set)."""
        from kneeaan.workflows.calibration.settings import CalibrationSettings

        return CalibrationSettings().hte_pause_s if self.pause_s is None else self.pause_s


class SessionStep(_Step):
    """A controlled exercise session.

    The exercise fields (``rom_deg`` = [MIN, MAX] degrees, ``period_s``, ``shape`` =
    sine | min-jerk | FILE.csv relative to the protocol file, ``hold_s``, ``repetitions``
    or ``duration_s``) override the subject's default exercise field by field.
    """

    kind: Literal["session"]
    mode: Mode = "aan"
    condition: Condition = "R"
    duration_s: Seconds | None = None
    repetitions: int | None = Field(None, ge=1, le=1000, description="exercise cycles")
    rom_deg: tuple[float, float] | None = Field(None, description="range of motion, deg")
    period_s: float | None = Field(None, ge=0.5, le=120, description="cycle period, s")
    shape: str | None = Field(None, min_length=1, description="sine|min-jerk|FILE.csv")
    hold_s: float | None = Field(None, ge=0, le=60, description="min-jerk hold, s")
    preset: Preset | None = None
    p_a: float | None = Field(None, ge=0, le=1)
    p_s: float | None = Field(None, ge=0, le=1)
    r_th: float | None = Field(None, ge=0, le=1)
    adaptation: bool | None = None

    @model_validator(mode="after")
    def _exercise(self):
        if self.duration_s is not None and self.repetitions is not None:
            raise ValueError("give duration_s or repetitions, not both")
        self.prescription(None)  # the exercise fields are checked here, with the step
        return self

    def prescription(self, base_dir: Path | None) -> ExercisePrescription:
        """The step's exercise fields; a relative CSV ``shape`` taken from ``base_dir``."""
        shape = self.shape
        if shape is not None and shape.lower().endswith(".csv") and base_dir is not None \
                and not Path(shape).is_absolute():
            shape = str(Path(base_dir) / shape)
        return ExercisePrescription(rom_deg=self.rom_deg, period_s=self.period_s, shape=shape,
                                    hold_s=self.hold_s, repetitions=self.repetitions,
                                    duration_s=self.duration_s)


class PauseStep(_Step):
    """A pause: waits ``duration_s`` or, without it, for the operator (skipped by --yes)."""

    kind: Literal["pause"]
    duration_s: Seconds | None = None


Step = Annotated[
    ExoIdentificationStep | LimbIdentificationStep | HteCalibrationStep | SessionStep
    | PauseStep,
    Field(discriminator="kind"),
]
STEP_KINDS = ("exo-identification", "limb-identification", "hte-calibration", "session",
              "pause")


class ProtocolDefaults(FrozenModel):
    """Values applied to every step that accepts them and does not set them itself.

    ``duration_s`` and the exercise (``rom_deg``, ``period_s``, ``shape``, ``hold_s``) apply
    to session steps only (a pause without a duration waits for the operator);
    ``repetitions`` to HTE calibration steps only (a session step sets its own), and a
    session step with ``repetitions`` takes no default ``duration_s``.
    """

    duration_s: Seconds | None = None
    rom_deg: tuple[float, float] | None = None
    period_s: float | None = Field(None, ge=0.5, le=120)
    shape: str | None = Field(None, min_length=1)
    hold_s: float | None = Field(None, ge=0, le=60)
    preset: Preset | None = None
    p_a: float | None = Field(None, ge=0, le=1)
    p_s: float | None = Field(None, ge=0, le=1)
    r_th: float | None = Field(None, ge=0, le=1)
    adaptation: bool | None = None
    repetitions: int | None = Field(None, ge=1, le=50)
    cycles: int | None = Field(None, ge=1, le=50)


class _Header(FrozenModel):
    name: str = Field(..., description="names the run manifests and reports: "
                      f"{NAME_RULE}")
    description: str = ""
    defaults: ProtocolDefaults = ProtocolDefaults()
    steps: list[dict] = Field(..., min_length=1)

    @field_validator("name")
    @classmethod
    def _a_plain_name(cls, name: str) -> str:
        # it becomes part of file names under the data root: never a path (docs/safety.md)
        if NAME_PATTERN.fullmatch(name) is None:
            raise ValueError(f"must be {NAME_RULE} (it names files under the data root)")
        return name


class Protocol(FrozenModel):
    """A loaded protocol: header and fully resolved steps (defaults applied)."""

    name: str
    description: str
    source: str
    steps: tuple[Step, ...]


_STEP_ADAPTER: TypeAdapter = TypeAdapter(Step)


def _describe(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = [str(p) for p in e["loc"] if p not in STEP_KINDS]
        where = ".".join(loc) or "(step)"
        given = e.get("input")
        given_txt = "" if isinstance(given, dict) else f" (got {given!r})"
        if e["type"] == "union_tag_invalid":
            msg = f"unknown step kind; allowed: {', '.join(STEP_KINDS)}"
        elif e["type"] == "union_tag_not_found":
            msg = f"missing field 'kind'; allowed: {', '.join(STEP_KINDS)}"
            where, given_txt = "kind", ""
        else:
            msg = plain_message(e)
        parts.append(f"{where}: {msg}{given_txt}")
    return "; ".join(parts)


def parse_protocol(data: dict, source: str) -> Protocol:
    """Validate a protocol given as a dict (e.g. parsed TOML).

    Parameters
    ----------
    data : dict
        The protocol document.
    source : str
        Where it came from, used in error messages (usually the file path).

    Raises
    ------
    ConfigError
        One line naming the source, the step (index and kind) and the field.
    """
    try:
        header = _Header.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"{source}: {_describe(err)}") from None
    defaults = header.defaults.model_dump(exclude_none=True)
    steps = []
    for i, raw in enumerate(header.steps, start=1):
        kind = raw.get("kind", "?") if isinstance(raw, dict) else "?"
        try:
            step = _STEP_ADAPTER.validate_python(raw)
        except ValidationError as err:
            raise ConfigError(f"{source}: step {i} ({kind}): {_describe(err)}") from None
        unset = {k: v for k, v in defaults.items()
                 if k in type(step).model_fields and k not in raw
                 and not (k == "duration_s" and not isinstance(step, SessionStep))
                 and not (k == "repetitions" and isinstance(step, SessionStep))
                 and not (k == "duration_s" and "repetitions" in raw)}
        if unset:
            try:
                step = _STEP_ADAPTER.validate_python(raw | unset)
            except ValidationError as err:
                raise ConfigError(
                    f"{source}: step {i} ({kind}) with [defaults]: {_describe(err)}"
                ) from None
        if isinstance(step, SessionStep) and step.shape is not None:
            # a CSV trajectory is taken from the protocol file's folder
            step = step.model_copy(update={"shape": step.prescription(
                Path(source).parent).shape})
        steps.append(step)
    return Protocol(name=header.name, description=header.description, source=source,
                    steps=tuple(steps))


def load_protocol(path: str | Path) -> Protocol:
    """Read and validate a protocol TOML file (see ``parse_protocol``)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: protocol file not found") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read protocol file ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}); save the protocol "
                          "as UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None
    return parse_protocol(data, str(path))


def step_label(index: int, step) -> str:
    """Stable label of step ``index`` (1-based): its ``label`` or ``<index>-<kind>[-cond]``."""
    if step.label:
        return step.label
    extra = f"-{step.mode}-{step.condition}" if isinstance(step, SessionStep) else ""
    return f"{index:02d}-{step.kind}{extra}"
