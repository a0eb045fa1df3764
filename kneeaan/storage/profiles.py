"""Subject and device profiles: who is in the exoskeleton and what has been calibrated.

Profiles are frozen pydantic models (``extra="forbid"``, ``schema_version``) stored as TOML
by :mod:`kneeaan.storage.profile_store`. A calibration is never lost: ``with_limb``,
``with_hte`` and ``with_exo`` return a new profile whose ``history`` holds the calibration
it replaced. Units follow :mod:`kneeaan.units` (N·m, kg·m², N·m·s/rad, s, Hz).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Literal, get_args

from pydantic import AfterValidator, AwareDatetime, Field, FiniteFloat, model_validator

from kneeaan import __version__
from kneeaan.config import FrozenModel, any_case
from kneeaan.control.modes import MODES, REQUIREMENTS, ModeName
from kneeaan.errors import NotCalibratedError, check_option
from kneeaan.exercise import ExercisePrescription
from kneeaan.limits import END_STOPS_RAD, HEBI_MODELS, MAX_COMMAND_LIFETIME_S, MAX_TORQUE_NM
from kneeaan.model import KneeParams
from kneeaan.storage.paths import validate_name

SCHEMA_VERSION = 1
#: Device profile schema: 2 added ``hebi``, ``emg_stream`` and the joint calibration's
#: ``joint_travel_rad`` / ``joint_calibrated_at``; version 1 files load unchanged.
DEVICE_SCHEMA_VERSION = 2

SEXES: tuple[str, ...] = ("female", "male", "other", "unspecified")
PRESETS: tuple[str, ...] = ("safe", "paper")
CALIBRATION_KINDS: tuple[str, ...] = ("exo", "limb", "hte", "rom")

# Choices in a profile are a person's TOML: any case, as on the command line (``mode =
# "AAN"``, ``sex = "F"``), stored in the canonical spelling.
Sex = Annotated[Literal[SEXES], any_case(*SEXES, aliases={"f": "female", "m": "male"})]
Mode = Annotated[ModeName, any_case(*get_args(ModeName))]
Preset = Annotated[Literal[PRESETS], any_case(*PRESETS)]
CalibrationKind = Literal[CALIBRATION_KINDS]
Source = Literal["identified", "ground-truth"]
HebiModel = Annotated[Literal[tuple(HEBI_MODELS)], any_case(*HEBI_MODELS)]

#: Calibration steps each control mode needs before it may start (DESIGN §6): the law's
#: requirements (``kneeaan.control.modes.REQUIREMENTS``) in terms of steps — the knee model
#: comes from the exoskeleton and the limb identification.
_STEPS_OF = {"knee": ("exo", "limb"), "hte": ("hte",)}
REQUIRED_CALIBRATIONS: dict[str, tuple[str, ...]] = {
    mode: tuple(step for need in needs for step in _STEPS_OF[need])
    for mode, needs in REQUIREMENTS.items()
}

SubjectId = Annotated[str, AfterValidator(lambda v: validate_name(v, "subject ID"))]
DeviceId = Annotated[str, AfterValidator(lambda v: validate_name(v, "device ID"))]
NonNegative = Annotated[FiniteFloat, Field(ge=0)]
Positive = Annotated[FiniteFloat, Field(gt=0)]
UnitInterval = Annotated[FiniteFloat, Field(ge=0, le=1)]


def _below_torque_ceiling(value: float) -> float:
    if value > MAX_TORQUE_NM:
        raise ValueError(f"{value:g} N*m exceeds the built-in ceiling {MAX_TORQUE_NM:g} N*m "
                         "(the largest of any supported actuator; a file may only lower it)")
    return value


def _within_end_stops(bounds: tuple[float, float]) -> tuple[float, float]:
    low, high = bounds
    lo_stop, hi_stop = END_STOPS_RAD
    if low < lo_stop - 1e-12 or high > hi_stop + 1e-12:
        raise ValueError(f"[{low:g}, {high:g}] rad leaves the mechanical end stops "
                         f"[{lo_stop:.4f}, {hi_stop:.4f}] rad (-30 deg..90 deg; a file may "
                         "only narrow them)")
    return bounds


#: |τe| limit of a profile, N·m: positive, at most the largest built-in actuator ceiling
#: (``kneeaan.limits``); the backend's own ceiling is checked when a session starts.
TorqueLimit = Annotated[Positive, AfterValidator(_below_torque_ceiling)]
#: Joint bounds of a profile, rad: inside the mechanical end stops.
JointBounds = Annotated[tuple[FiniteFloat, FiniteFloat], AfterValidator(_within_end_stops)]

# Physical ranges of calibrated quantities (a shank, foot and knee exoskeleton; the paper's
# values are J 0.04-0.47 kg·m², B 0.02-0.19 N·m·s/rad, τg 1.8-16 N·m, a1 164-206 and a2
# -133..-91 N·m/mV, b0 0.13-0.20 N·m): generous bounds that catch a corrupt or hand-edited
# value (1e300) at load, long before a session.
Inertia = Annotated[FiniteFloat, Field(gt=0, le=2.0)]  # kg·m²
Damping = Annotated[FiniteFloat, Field(ge=0, le=10.0)]  # N·m·s/rad
GravityTorque = Annotated[FiniteFloat, Field(ge=0, le=60.0)]  # N·m
HteGain = Annotated[FiniteFloat, Field(ge=-1e4, le=1e4)]  # N·m/mV
HteOffset = Annotated[FiniteFloat, Field(ge=-100.0, le=100.0)]  # N·m
Residual = Annotated[FiniteFloat, Field(ge=0, le=1e3)]  # N·m


def utc_now() -> datetime:
    """The current time as an aware UTC datetime."""
    return datetime.now(UTC)


class Provenance(FrozenModel):
    """Where a calibration came from.

    Parameters
    ----------
    source : {"identified", "ground-truth"}
        ``identified`` from measured data; ``ground-truth`` copied from a simulator's
        virtual subject or device (no fit behind it).
    logs : tuple of str
        Session logs the calibration was computed from.
    date : datetime
        When it was computed (aware, UTC by default).
    software_version : str
        ``kneeaan.__version__`` of the software that computed it.
    extra : dict
        Further statistics or settings (numbers, strings, booleans, lists of numbers).
    """

    source: Source
    logs: tuple[str, ...] = ()
    date: AwareDatetime = Field(default_factory=utc_now)
    software_version: str = __version__
    extra: dict[str, bool | int | float | str | tuple[float, ...]] = {}


class KneeParamsRecord(FrozenModel):
    """``KneeParams`` as stored in a profile (J kg·m², B N·m·s/rad, τg N·m).

    A :class:`kneeaan.model.KneeParams` is accepted wherever this model is expected.
    """

    inertia: Inertia
    damping: Damping
    gravity_torque: GravityTorque

    @model_validator(mode="before")
    @classmethod
    def _from_knee_params(cls, data):
        return data.as_dict() if isinstance(data, KneeParams) else data

    def knee_params(self) -> KneeParams:
        """The parameters as the model's ``KneeParams``."""
        return KneeParams(self.inertia, self.damping, self.gravity_torque)


class FrequencyResidual(FrozenModel):
    """RMS torque residual of an identification at one excitation frequency."""

    frequency_hz: Positive
    rms_nm: NonNegative


class ExoCalibration(FrozenModel):
    """Identified (or ground-truth) parameters of the exoskeleton alone.

    Parameters
    ----------
    params : KneeParamsRecord
        J, B, τg of the device.
    rmse_nm : float or None
        RMSE of the τe fit, N·m (None for ground truth).
    residual_rms_nm : tuple of FrequencyResidual
        RMS residual per excitation frequency, N·m.
    condition_number : float or None
        Condition number of the least-squares regressor matrix.
    provenance : Provenance
    """

    params: KneeParamsRecord
    rmse_nm: Residual | None = None
    residual_rms_nm: tuple[FrequencyResidual, ...] = ()
    condition_number: Annotated[FiniteFloat, Field(ge=1)] | None = None
    provenance: Provenance

    def knee_params(self) -> KneeParams:
        """The device's ``KneeParams``."""
        return self.params.knee_params()


class LimbCalibration(FrozenModel):
    """The subject's limb parameters (combined − exoskeleton, by superposition).

    Parameters
    ----------
    inertia, damping, gravity_torque : float
        The limb's J (kg·m²), B (N·m·s/rad) and τg (N·m).
    combined : KneeParamsRecord or None
        Parameters of exoskeleton + limb as identified together.
    rmse_nm : float or None
        RMSE of the combined τe fit, N·m (None for ground truth).
    provenance : Provenance
    """

    inertia: Inertia
    damping: Damping
    gravity_torque: GravityTorque
    combined: KneeParamsRecord | None = None
    rmse_nm: Residual | None = None
    provenance: Provenance

    def knee_params(self) -> KneeParams:
        """The limb's ``KneeParams``."""
        return KneeParams(self.inertia, self.damping, self.gravity_torque)


class HteCalibration(FrozenModel):
    """Human torque estimation ``τ̂h = b0 + a1·e_ext + a2·e_flex`` (envelopes in mV).

    Parameters
    ----------
    b0 : float
        Offset, N·m.
    a1, a2 : float
        Extensor and flexor coefficients, N·m/mV.
    lead_s : float
        Lead k1 of the EMG over the torque, s (negative: the estimate lags).
    rmse_nm, nrmse, accuracy, cv_rmse_nm : float or None
        Fit statistics as the paper reports them (None for ground truth).
    envelope_lowpass_hz : float
        Cut-off of the envelope low-pass the coefficients were fitted with, Hz.
    provenance : Provenance
    """

    b0: HteOffset
    a1: HteGain
    a2: HteGain
    lead_s: Annotated[FiniteFloat, Field(ge=-1, le=1)] = 0.0
    rmse_nm: Residual | None = None
    nrmse: NonNegative | None = None
    accuracy: Annotated[FiniteFloat, Field(le=1)] | None = None
    cv_rmse_nm: NonNegative | None = None
    envelope_lowpass_hz: Annotated[FiniteFloat, Field(gt=0, le=100)]
    provenance: Provenance


class RomCalibration(FrozenModel):
    """The subject's comfortable range of motion, measured with the device transparent
    (``kneeaan calibrate rom``).

    Parameters
    ----------
    rom_deg : (float, float)
        The range exercises must stay in: the measured extremes moved ``margin_deg`` inward,
        degrees.
    measured_deg : (float, float)
        The extremes the therapist moved the leg to, degrees.
    margin_deg : float
        Safety margin taken off each end, degrees.
    provenance : Provenance
    """

    rom_deg: tuple[FiniteFloat, FiniteFloat]
    measured_deg: tuple[FiniteFloat, FiniteFloat]
    margin_deg: NonNegative
    provenance: Provenance

    @model_validator(mode="after")
    def _ordered(self):
        for name in ("rom_deg", "measured_deg"):
            low, high = getattr(self, name)
            if not low < high:
                raise ValueError(f"{name} must be [MIN, MAX] with MIN < MAX, got "
                                 f"[{low:g}, {high:g}]")
        return self

    @property
    def rom_rad(self) -> tuple[float, float]:
        """``rom_deg`` in radians."""
        import math

        return (math.radians(self.rom_deg[0]), math.radians(self.rom_deg[1]))


_CALIBRATION_TYPES = {"exo": ExoCalibration, "limb": LimbCalibration, "hte": HteCalibration,
                      "rom": RomCalibration}


class CalibrationRecord(FrozenModel):
    """A calibration that was replaced, kept in a profile's ``history``."""

    kind: CalibrationKind
    replaced_at: AwareDatetime
    value: ExoCalibration | LimbCalibration | HteCalibration | RomCalibration

    @model_validator(mode="after")
    def _kind_matches_value(self):
        expected = _CALIBRATION_TYPES[self.kind]
        if not isinstance(self.value, expected):
            raise ValueError(
                f"history entry of kind {self.kind!r} holds a {type(self.value).__name__}, "
                f"expected {expected.__name__}"
            )
        return self


class ControllerPreferences(FrozenModel):
    """The subject's controller settings (overridable per session).

    Parameters
    ----------
    mode : {"aan", "passive", "assist", "safety", "pd"}
    preset : {"safe", "paper"}
        DESIGN §1.4.
    p_a, p_s : float
        Assistance and safety levels pA, pS in [0, 1].
    r_th : float
        Halting threshold R_th on μS in [0, 1].
    adaptation : bool
        Trajectory halting on/off.
    torque_limit_nm : float or None
        The subject's own |τe| limit, N·m (None: the device limit only); at most the
        actuator's built-in ceiling (``kneeaan.limits``).
    """

    mode: Mode = "aan"
    preset: Preset = "safe"
    p_a: UnitInterval = 0.5
    p_s: UnitInterval = 1.0
    r_th: UnitInterval = 0.8
    adaptation: bool = False
    torque_limit_nm: TorqueLimit | None = None


def _pushed(history, kind: str, old, replaced_at: datetime | None):
    if old is None:
        return history
    record = CalibrationRecord(kind=kind, replaced_at=replaced_at or utc_now(), value=old)
    return (*history, record)


class SubjectProfile(FrozenModel):
    """Everything kneeaan keeps about one subject (``subjects/<ID>/profile.toml``).

    Parameters
    ----------
    schema_version : 1
    subject_id : str
        1–64 letters, digits, ``-``, ``_`` (see :func:`kneeaan.storage.paths.validate_name`).
    sex : {"female", "male", "other", "unspecified"}
    age_years : float or None
        1–120 years.
    height_cm : float or None
        50–250 cm.
    weight_kg : float or None
        10–300 kg.
    created_at : datetime
    virtual_subject : str or None
        The simulator's virtual subject this profile describes (name or TOML file path);
        None for a real person.
    ground_truth : bool
        True while a calibration holds the simulator's truth rather than identified values;
        every session log made with the profile records it.
    controller : ControllerPreferences
    exercise : ExercisePrescription
        The subject's default exercise (range of motion in degrees, period, shape, length);
        a protocol step or the session's options override it field by field.
    rom : RomCalibration or None
        The measured comfortable range of motion (``kneeaan calibrate rom``).
    limb, hte : calibration or None
    history : tuple of CalibrationRecord
        Replaced limb, HTE and ROM calibrations, oldest first.
    """

    schema_version: Literal[1] = SCHEMA_VERSION
    subject_id: SubjectId
    sex: Sex = "unspecified"
    age_years: Annotated[FiniteFloat, Field(ge=1, le=120)] | None = None
    height_cm: Annotated[FiniteFloat, Field(ge=50, le=250)] | None = None
    weight_kg: Annotated[FiniteFloat, Field(ge=10, le=300)] | None = None
    created_at: AwareDatetime = Field(default_factory=utc_now)
    virtual_subject: str | None = None
    ground_truth: bool = False
    controller: ControllerPreferences = ControllerPreferences()
    exercise: ExercisePrescription = ExercisePrescription()
    rom: RomCalibration | None = None
    limb: LimbCalibration | None = None
    hte: HteCalibration | None = None
    history: tuple[CalibrationRecord, ...] = ()

    @model_validator(mode="after")
    def _consistent(self):
        if self.ground_truth and self.virtual_subject is None:
            raise ValueError("ground_truth = true needs the virtual_subject it came from")
        if self._holds_ground_truth() and not self.ground_truth:
            raise ValueError("a calibration has source 'ground-truth' but ground_truth = false")
        for record in self.history:
            if record.kind == "exo":
                raise ValueError("exo calibrations belong in the device profile's history")
        return self

    def _holds_ground_truth(self) -> bool:
        return any(
            c is not None and c.provenance.source == "ground-truth" for c in (self.limb, self.hte)
        )

    def _replace(self, **update) -> SubjectProfile:
        data = {**dict(self), **update}
        holds_truth = any(
            c is not None and c.provenance.source == "ground-truth"
            for c in (data["limb"], data["hte"])
        )
        data["ground_truth"] = holds_truth
        return type(self)(**data)

    def with_limb(
        self, limb: LimbCalibration, *, replaced_at: datetime | None = None
    ) -> SubjectProfile:
        """A copy with a new limb calibration; the old one (if any) goes to ``history``."""
        history = _pushed(self.history, "limb", self.limb, replaced_at)
        return self._replace(limb=limb, history=history)

    def with_hte(
        self, hte: HteCalibration, *, replaced_at: datetime | None = None
    ) -> SubjectProfile:
        """A copy with a new HTE calibration; the old one (if any) goes to ``history``."""
        history = _pushed(self.history, "hte", self.hte, replaced_at)
        return self._replace(hte=hte, history=history)

    def with_rom(
        self, rom: RomCalibration, *, replaced_at: datetime | None = None
    ) -> SubjectProfile:
        """A copy with a new measured range of motion; the old one (if any) goes to
        ``history``."""
        history = _pushed(self.history, "rom", self.rom, replaced_at)
        return self._replace(rom=rom, history=history)

    def with_virtual_subject(self, name: str) -> SubjectProfile:
        """A copy that remembers the simulator's virtual subject ``name`` (or TOML path)."""
        return self._replace(virtual_subject=name)

    def missing_calibrations(
        self, mode: str, device: DeviceProfile | None = None
    ) -> tuple[str, ...]:
        """The calibrations ``mode`` needs that are not present.

        Parameters
        ----------
        mode : str
            One of :data:`MODES`.
        device : DeviceProfile or None
            The device profile; None counts as "exo" missing.

        Returns
        -------
        tuple of str
            Subset of ``("exo", "limb", "hte")`` in that order; empty when ready.
        """
        check_option("mode", mode, MODES)
        present = {
            "exo": device is not None and device.exo is not None,
            "limb": self.limb is not None,
            "hte": self.hte is not None,
        }
        return tuple(kind for kind in REQUIRED_CALIBRATIONS[mode] if not present[kind])

    def require_calibrations(self, mode: str, device: DeviceProfile | None = None) -> None:
        """Raise ``NotCalibratedError`` if ``mode`` needs a calibration that is missing."""
        missing = self.missing_calibrations(mode, device)
        if missing:
            raise NotCalibratedError(
                f"Subject {self.subject_id!r} cannot run mode {mode!r}: missing calibration "
                f"{', '.join(missing)} (run `kneeaan calibrate {missing[0]}`"
                + ("" if missing[0] == "exo" else f" --subject {self.subject_id}")
                + ")."
            )


class HebiActuatorProfile(FrozenModel):
    """The knee actuator as named in HEBI Scope (device profile ``[hebi]``).

    Parameters
    ----------
    family, name : str
        HEBI family and name of the module (no default: guessing would pick up another
        lab's module).
    model : str
        The actuator model, whose built-in ceiling (``kneeaan.limits.HEBI_MODELS``) caps
        every torque and speed limit: ``"X8-9"`` (the paper's).
    command_lifetime_s : float
        The module drops a command older than this, s (4–100 ms): a dead controller
        cannot leave torque applied for longer.
    lookup_timeout_s : float
        How long to look for the module on the network, s.
    """

    family: str = Field(min_length=1)
    name: str = Field(min_length=1)
    model: HebiModel = "X8-9"
    command_lifetime_s: Annotated[FiniteFloat, Field(ge=0.004, le=MAX_COMMAND_LIFETIME_S)] = 0.05
    lookup_timeout_s: Annotated[FiniteFloat, Field(gt=0, le=60)] = 2.0

    def backend_settings(self) -> dict:
        """The ``hebi`` backend option (``kneeaan.hardware.hebi.HebiSettings`` data)."""
        return self.model_dump(mode="json")


class EmgStreamProfile(FrozenModel):
    """The amplifier's Lab Streaming Layer stream (device profile ``[emg_stream]``).

    At least one of ``name``, ``type`` and ``source_id`` selects the stream; every one
    given must match (TMSi's LSL writer declares type ``EEG``).

    Parameters
    ----------
    name, type, source_id : str or None
        LSL stream name, type and source id.
    channels : (int or str, int or str)
        Extensor (vastus medialis) and flexor (biceps femoris) channel: index or label.
    unit : str or None
        Unit of the samples when the stream declares none (or a wrong one): ``V``,
        ``mV``, ``uV``...
    scale_to_mv : float or None
        Explicit factor to mV; overrides every unit.
    stale_timeout_s : float
        No sample for this long is a stale stream (EMG fault), s; must exceed the
        amplifier's block interval.
    resolve_timeout_s : float
        How long to look for the stream, s.
    """

    name: str | None = Field(None, min_length=1)
    type: str | None = Field(None, min_length=1)
    source_id: str | None = Field(None, min_length=1)
    channels: tuple[int | str, int | str] = (0, 1)
    unit: str | None = None
    scale_to_mv: Positive | None = None
    stale_timeout_s: Annotated[FiniteFloat, Field(gt=0, le=5)] = 0.05
    resolve_timeout_s: Annotated[FiniteFloat, Field(gt=0, le=60)] = 2.0

    @model_validator(mode="after")
    def _selects_a_stream(self):
        if self.name is None and self.type is None and self.source_id is None:
            raise ValueError("give at least one of name, type and source_id")
        return self

    def backend_settings(self) -> dict:
        """The ``lsl`` backend option (``kneeaan.hardware.lsl.LslSettings`` data); the
        selectors not given are passed as None so that only the given ones select."""
        return self.model_dump(mode="json")


class DeviceProfile(FrozenModel):
    """The exoskeleton's profile (``device/profile.toml``).

    Parameters
    ----------
    schema_version : {2}
        Files of version 1 (no ``hebi``, ``emg_stream``, ``joint_*``) load and are
        written back as version 2.
    device_id : str
    exo : ExoCalibration or None
    zero_offset_rad : float
        Encoder reading at θ = 0 (shank hanging), rad.
    direction : {1, -1}
        Sign that maps the encoder to θ positive in extension.
    joint_travel_rad : float or None
        Travel measured by the zero calibration (``kneeaan devices zero``), rad.
    joint_calibrated_at : datetime or None
        When the zero calibration ran; None: the joint was never zero-calibrated (the
        ``hebi`` backend refuses to start).
    torque_limit_nm : float
        Hard |τe| limit of the device, N·m; at most the actuator's built-in ceiling
        (``kneeaan.limits``: 25 N·m on the simulator, 20 N·m on a HEBI X8-9).
    theta_bounds : (float, float)
        Allowed joint range, rad; within the mechanical end stops [−π/6, π/2].
    hebi : HebiActuatorProfile or None
        The knee actuator on the network (``--backend hebi``).
    emg_stream : EmgStreamProfile or None
        The amplifier's LSL stream (``--emg lsl``; None: the first stream of type EMG).
    lsl_outlet : bool
        Publish the controller's state and events on LSL in every session (``kneeaan
        session --lsl-outlet/--no-lsl-outlet`` overrides it).
    history : tuple of CalibrationRecord
        Replaced exoskeleton calibrations, oldest first.
    """

    schema_version: Literal[2] = DEVICE_SCHEMA_VERSION
    device_id: DeviceId = "default"
    exo: ExoCalibration | None = None
    zero_offset_rad: FiniteFloat = 0.0
    direction: Literal[1, -1] = 1
    joint_travel_rad: Positive | None = None
    joint_calibrated_at: AwareDatetime | None = None
    torque_limit_nm: TorqueLimit = 25.0
    theta_bounds: JointBounds = (0.0, 1.4)
    hebi: HebiActuatorProfile | None = None
    emg_stream: EmgStreamProfile | None = None
    lsl_outlet: bool = False
    history: tuple[CalibrationRecord, ...] = ()

    @model_validator(mode="before")
    @classmethod
    def _upgrade(cls, data):
        # version 1 had a subset of the fields of version 2, with the same meaning
        if isinstance(data, dict) and data.get("schema_version") == 1:
            data = {**data, "schema_version": DEVICE_SCHEMA_VERSION}
        return data

    @model_validator(mode="after")
    def _consistent(self):
        low, high = self.theta_bounds
        if not low < high:
            raise ValueError(f"theta_bounds must be (low, high) with low < high, got {low, high}")
        for record in self.history:
            if record.kind != "exo":
                raise ValueError(
                    f"{record.kind} calibrations belong in a subject profile's history"
                )
        return self

    def with_exo(
        self, exo: ExoCalibration, *, replaced_at: datetime | None = None
    ) -> DeviceProfile:
        """A copy with a new exoskeleton calibration; the old one goes to ``history``."""
        history = _pushed(self.history, "exo", self.exo, replaced_at)
        return type(self)(**{**dict(self), "exo": exo, "history": history})

    def joint_calibration(self) -> dict:
        """The ``joint`` backend option (``kneeaan.hardware.hebi.JointCalibration`` data).

        Raises
        ------
        NotCalibratedError
            The joint was never zero-calibrated.
        """
        if self.joint_calibrated_at is None or self.joint_travel_rad is None:
            raise NotCalibratedError(
                "the device profile has no zero-angle calibration of the joint (needed by "
                "--backend hebi); run `kneeaan devices zero --family F --name N` with the "
                "exoskeleton empty"
            )
        return {"zero_offset_rad": self.zero_offset_rad, "direction": self.direction,
                "travel_rad": self.joint_travel_rad,
                "calibrated_at": self.joint_calibrated_at.isoformat(timespec="seconds")}
