"""The HEBI X-series actuator behind the ``Actuator`` protocol (``hebi-py``)."""

from kneeaan.hardware.hebi.actuator import (
    HebiActuator,
    device_fault_from_states,
    measure_raw_position,
)
from kneeaan.hardware.hebi.calibration import calibrate_joint, joint_calibration_from_positions
from kneeaan.hardware.hebi.discovery import HebiModule, find_group, list_modules
from kneeaan.hardware.hebi.settings import HebiSettings, JointCalibration

__all__ = [
    "HebiActuator",
    "HebiModule",
    "HebiSettings",
    "JointCalibration",
    "calibrate_joint",
    "device_fault_from_states",
    "find_group",
    "joint_calibration_from_positions",
    "list_modules",
    "measure_raw_position",
]
