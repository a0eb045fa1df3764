"""Identification of the knee model and the HTE reference torque (paper, "Parametric
Identification").

Pure numerics: arrays in, frozen results out. The calibration workflow that records the
trials and stores the results is ``kneeaan.workflows.calibration``.
"""

from kneeaan.identification.human_torque import (
    HteDataset,
    HteTrial,
    PhaseProfile,
    build_hte_dataset,
    phase_average,
    reference_human_torque,
)
from kneeaan.identification.knee import (
    KneeIdentification,
    TrialFit,
    identify_knee,
    subtract_exoskeleton,
)

__all__ = [
    "HteDataset",
    "HteTrial",
    "KneeIdentification",
    "PhaseProfile",
    "TrialFit",
    "build_hte_dataset",
    "identify_knee",
    "phase_average",
    "reference_human_torque",
    "subtract_exoskeleton",
]
