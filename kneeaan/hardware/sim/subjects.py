"""Virtual subjects: the paper's three participants and user-defined ones from TOML.

Demographics, limb parameters and HTE coefficients of ``paper-S1/S2/S3`` are the paper's
(tables "Subjects' Information", "Human and Exoskeleton System Identified Parameters" and
"Human Torque Estimation Parameters and Error"). Muscle strength, activation dynamics and
behaviour are not in the paper: they are assumptions chosen to give human torques of the
paper's size (τhr range 40.6 N·m over all conditions) and are marked as such here.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from kneeaan.config import FrozenModel, validate
from kneeaan.errors import ConfigError
from kneeaan.model import KneeParams


class LimbParams(FrozenModel):
    """The shank–foot of a person (superposed on the exoskeleton's).

    Attributes
    ----------
    inertia : float
        J, kg·m².
    damping : float
        B, N·m·s/rad.
    gravity_torque : float
        τg, N·m.
    """

    inertia: float = Field(gt=0)
    damping: float = Field(ge=0)
    gravity_torque: float = Field(ge=0)


class HteTruth(FrozenModel):
    """The HTE coefficients the virtual subject's EMG is scaled to reproduce.

    ``τh ≈ b0 + a1·ch1 + a2·ch2`` with ch the EMG envelope in mV (band-pass 10–500 Hz,
    rectify, 2 Hz low-pass).

    Attributes
    ----------
    b0 : float
        Offset, N·m (not imposed: it emerges from the noise floor; kept for comparison).
    a1 : float
        Extensor (vastus medialis, channel 0) gain, N·m/mV, > 0.
    a2 : float
        Flexor (biceps femoris, channel 1) gain, N·m/mV, < 0.
    """

    b0: float = 0.0
    a1: float = Field(gt=0)
    a2: float = Field(lt=0)


class MuscleParams(FrozenModel):
    """Activation dynamics and torque capacity of the two muscle groups (assumed values).

    Attributes
    ----------
    activation_time_constant_s, deactivation_time_constant_s : float
        First-order activation dynamics from neural drive to (electrical) activation, s.
    electromechanical_delay_s : float
        Delay from activation (what the EMG shows) to torque, s: the EMG leads the torque.
    torque_shape : float
        Curvature A of the activation–torque relation ``f(a) = (e^{A·a} − 1)/(e^A − 1)``
        (Lloyd & Besier); −3 < A < 0, more negative = more nonlinear.
    extensor_max_torque_nm, flexor_max_torque_nm : float
        Torque at full activation, N·m.
    co_contraction : float
        Fraction of the agonist's drive that reaches the antagonist.
    rest_activation : float
        Resting tone of the extensor; the flexor's tone balances it (zero net torque).
    force_velocity_gain : float
        Force–velocity effect: the torque falls by up to this fraction while the muscle
        shortens fast and rises by as much while it is stretched (eccentric), 1.
    force_velocity_scale_rad_s : float
        Joint velocity at which 76 % (tanh(1)) of that effect is reached, rad/s.
    emg_amplitude_variability : float
        Relative RMS of a slow fluctuation of each channel's EMG amplitude for the same
        activation (the electrode sees one muscle of a group; skin contact, sweat), 1.
    emg_variability_time_constant_s : float
        Correlation time of that fluctuation, s.
    """

    activation_time_constant_s: float = Field(0.015, gt=0)
    deactivation_time_constant_s: float = Field(0.05, gt=0)
    electromechanical_delay_s: float = Field(0.05, ge=0, le=0.2)
    torque_shape: float = Field(-2.0, gt=-3.0, lt=0.0)
    extensor_max_torque_nm: float = Field(45.0, gt=0)
    flexor_max_torque_nm: float = Field(32.0, gt=0)
    co_contraction: float = Field(0.15, ge=0, lt=1)
    rest_activation: float = Field(0.01, ge=0, lt=0.2)
    force_velocity_gain: float = Field(0.5, ge=0, lt=1)
    force_velocity_scale_rad_s: float = Field(1.0, gt=0)
    emg_amplitude_variability: float = Field(0.2, ge=0, le=0.5)
    emg_variability_time_constant_s: float = Field(1.5, gt=0)


class BehaviourParams(FrozenModel):
    """How the virtual person reacts to the monitor and to the motion (assumed values).

    Attributes
    ----------
    reaction_time_s : float
        Visual reaction time to the reference shown on the monitor, s.
    proprioceptive_delay_s : float
        Delay with which the person feels the leg's motion, s.
    assist_peak_torque_nm, resist_peak_torque_nm : float
        Largest extension torque the person brings when assisting / resisting, N·m (an
        assisting person's torque is limited to it in both directions).
    flexion_strength_ratio : float
        Flexion efforts are this fraction of extension efforts (the hamstring:quadriceps
        strength ratio, ~0.5–0.8), 1.
    rise_time_s : float
        Time to ramp from zero to the peak torque (rate limit), s.
    velocity_scale_rad_s : float
        Velocity (seen or felt) at which the effort reaches 76 % (tanh(1)) of its peak.
    anticipation_s : float
        How far ahead of the reference an assisting person aims, beyond making up for their
        reaction time, s (visual prediction of a repeated movement).
    assist_bias_fraction : float
        An assisting person's constant effort in the assisted direction over what tracking
        their aim needs, as a fraction of ``assist_peak_torque_nm``, 1.
    effort_error_scale_rad, effort_time_constant_s : float
        The effort an assisting person learns to add rises by their peak torque per
        ``effort_time_constant_s`` (s) while the leg is ``effort_error_scale_rad`` (rad)
        behind their aim (proportionally; it falls while the leg is ahead).
    prediction_horizon_s : float
        How far an assisting person carries the felt motion forward to judge where the leg
        is when their torque acts (felt delay + electromechanical delay), s.
    tracking_frequency_hz, tracking_damping_ratio : float
        Natural frequency (Hz) and damping ratio (1) of an assisting person's delayed
        position / velocity feedback on the leg they move (gains scaled to its inertia).
    effort_variability : float
        Relative RMS of a slow random fluctuation of the effort (people are not constant).
    variability_time_constant_s : float
        Correlation time of that fluctuation, s.
    """

    reaction_time_s: float = Field(0.2, ge=0.05, le=0.5)
    proprioceptive_delay_s: float = Field(0.05, ge=0.0, le=0.2)
    assist_peak_torque_nm: float = Field(12.0, ge=0)
    resist_peak_torque_nm: float = Field(16.0, ge=0)
    flexion_strength_ratio: float = Field(0.65, gt=0, le=1.5)
    rise_time_s: float = Field(0.25, gt=0)
    velocity_scale_rad_s: float = Field(0.25, gt=0)
    anticipation_s: float = Field(0.1, ge=0.0, le=0.5)
    assist_bias_fraction: float = Field(0.6, ge=0.0, le=1.0)
    effort_error_scale_rad: float = Field(0.1, gt=0.0)
    effort_time_constant_s: float = Field(2.0, gt=0.0)
    prediction_horizon_s: float = Field(0.1, ge=0.0, le=0.3)
    tracking_frequency_hz: float = Field(1.0, gt=0.0, le=5.0)
    tracking_damping_ratio: float = Field(0.7, gt=0.0, le=3.0)
    effort_variability: float = Field(0.1, ge=0, le=0.5)
    variability_time_constant_s: float = Field(1.0, gt=0)


class VirtualSubject(FrozenModel):
    """A simulated person: demographics, limb, HTE truth, muscles, behaviour.

    Attributes
    ----------
    name : str
        Identifier (letters, digits, ``.``, ``_``, ``-``).
    sex : {"male", "female", "other"}
    age_years, height_cm, weight_kg : float
    limb : LimbParams
    hte : HteTruth
    muscles : MuscleParams
    behaviour : BehaviourParams
    comfortable_rom_rad : (float, float)
        The range the person's knee moves in without discomfort, rad (what ``kneeaan
        calibrate rom`` measures; assumed values for the paper's subjects).
    """

    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
    sex: Literal["male", "female", "other"]
    age_years: float = Field(gt=0, lt=130)
    height_cm: float = Field(gt=50, lt=250)
    weight_kg: float = Field(gt=10, lt=300)
    limb: LimbParams
    hte: HteTruth
    muscles: MuscleParams = MuscleParams()
    behaviour: BehaviourParams = BehaviourParams()
    comfortable_rom_rad: tuple[float, float] = (0.09, 1.31)

    @model_validator(mode="after")
    def _rom_ordered(self):
        low, high = self.comfortable_rom_rad
        if not low < high:
            raise ValueError(f"comfortable_rom_rad must be (min, max) with min < max, got "
                             f"({low:g}, {high:g})")
        return self

    def limb_params(self) -> KneeParams:
        """The limb's parameters as ``KneeParams`` (add ``PAPER_EXO`` for the plant)."""
        return KneeParams(self.limb.inertia, self.limb.damping, self.limb.gravity_torque)


def _paper_subject(name, sex, age, height, weight, limb, hte, muscles, behaviour, rom_deg):
    return VirtualSubject(
        name=name,
        sex=sex,
        age_years=age,
        height_cm=height,
        weight_kg=weight,
        limb=LimbParams(inertia=limb[0], damping=limb[1], gravity_torque=limb[2]),
        hte=HteTruth(b0=hte[0], a1=hte[1], a2=hte[2]),
        muscles=MuscleParams(extensor_max_torque_nm=muscles[0], flexor_max_torque_nm=muscles[1]),
        behaviour=BehaviourParams(
            reaction_time_s=behaviour[0],
            assist_peak_torque_nm=behaviour[1],
            resist_peak_torque_nm=behaviour[2],
        ),
        comfortable_rom_rad=(math.radians(rom_deg[0]), math.radians(rom_deg[1])),
    )


# Paper tables: (sex, age, height cm, weight kg), limb (J, B, τg), HTE (b0, a1, a2).
# Assumed: muscle capacity (extensor, flexor N·m, ~0.55 and ~0.4 N·m per kg of body mass)
# and behaviour (reaction time s, assist and resist peak torque N·m); the comfortable range
# of motion (degrees) wider than the paper's 11.5°–68.8° exercise.
_PAPER = {
    "paper-S1": _paper_subject(
        "paper-S1", "male", 27, 188, 85, (0.4315, 0.1676, 14.256), (0.181, 206.2, -90.5),
        (47.0, 34.0), (0.18, 16.0, 17.0), (4.0, 76.0),
    ),
    "paper-S2": _paper_subject(
        "paper-S2", "female", 22, 155, 53, (0.1927, 0.1534, 7.5008), (0.127, 163.8, -110.1),
        (29.0, 21.0), (0.20, 12.0, 13.0), (6.0, 78.0),
    ),
    "paper-S3": _paper_subject(
        "paper-S3", "male", 27, 179, 65, (0.3060, 0.1575, 10.595), (0.204, 181.7, -132.8),
        (36.0, 26.0), (0.22, 14.0, 16.0), (5.0, 74.0),
    ),
}

#: Names of the built-in virtual subjects.
VIRTUAL_SUBJECTS: tuple[str, ...] = tuple(_PAPER)


def load_virtual_subject(name_or_path: str | Path) -> VirtualSubject:
    """Return a built-in virtual subject by name, or load one from a TOML file.

    Parameters
    ----------
    name_or_path : str or Path
        ``paper-S1``, ``paper-S2``, ``paper-S3``, or the path of a TOML file holding the
        fields of ``VirtualSubject`` (see ``subjects/virtual-example.toml``).

    Raises
    ------
    ConfigError
        Unknown name, unreadable file, bad TOML or an invalid field (one line naming the
        file and the field).
    """
    key = str(name_or_path)
    if key in _PAPER:
        return _PAPER[key]
    path = Path(key)
    if path.suffix.lower() != ".toml" and not path.exists():
        allowed = ", ".join(repr(n) for n in VIRTUAL_SUBJECTS)
        raise ConfigError(
            f"Invalid value for the 'virtual subject' parameter. Allowed values are "
            f"{allowed} or a .toml file, but got {key!r} instead."
        )
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read virtual subject file ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}); save the virtual "
                          "subject as UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: invalid TOML ({err})") from None
    return validate(VirtualSubject, data, str(path))
