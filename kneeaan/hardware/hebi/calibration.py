"""Zero-angle and direction calibration of the knee joint on the HEBI actuator.

The operator lets the empty shank segment (or the relaxed shank) hang, then lifts it into
extension by hand; the actuator is not commanded meanwhile. θ = 0 is the hanging position
and the sign of the travel gives the direction (positive θ = extension, DESIGN §1).
The result goes to the device profile (written by the caller: hardware never touches
storage).
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime

import numpy as np

from kneeaan.errors import DataError
from kneeaan.hardware.hebi.actuator import measure_raw_position
from kneeaan.hardware.hebi.settings import JointCalibration

HANG_PROMPT = "Let the shank segment hang straight down, hands off. Press Enter."
EXTEND_PROMPT = "Lift the shank by hand into extension (about 1 rad, 60°) and hold. Press Enter."


def joint_calibration_from_positions(
    hanging_rad: np.ndarray,
    extended_rad: np.ndarray,
    *,
    min_travel_rad: float = 0.3,
    max_spread_rad: float = 0.02,
) -> JointCalibration:
    """Zero offset and direction from positions recorded hanging and extended.

    Parameters
    ----------
    hanging_rad, extended_rad : ndarray
        Actuator positions, rad, recorded with the shank hanging and held in extension.
    min_travel_rad : float
        Smallest accepted travel between the two, rad.
    max_spread_rad : float
        Largest accepted standard deviation while hanging, rad (the shank must be still).

    Returns
    -------
    JointCalibration

    Raises
    ------
    DataError
        If a recording is empty, the shank moved while hanging, or it was not lifted far
        enough to tell the direction.
    """
    hanging = np.asarray(hanging_rad, dtype=float)
    extended = np.asarray(extended_rad, dtype=float)
    hanging = hanging[np.isfinite(hanging)]
    extended = extended[np.isfinite(extended)]
    if hanging.size == 0 or extended.size == 0:
        raise DataError(
            "zero calibration: no actuator position received "
            f"(hanging: {hanging.size} samples, extended: {extended.size})"
        )
    spread = float(np.std(hanging))
    if spread > max_spread_rad:
        raise DataError(
            f"zero calibration: the shank moved while hanging (SD {spread:.3f} rad, allowed "
            f"{max_spread_rad:g}); let it hang still and repeat"
        )
    zero = float(np.median(hanging))
    travel = float(np.median(extended)) - zero
    if abs(travel) < min_travel_rad:
        raise DataError(
            f"zero calibration: the shank was lifted only {abs(travel):.3f} rad (needs at "
            f"least {min_travel_rad:g}); lift it further into extension and repeat"
        )
    return JointCalibration(
        zero_offset_rad=zero,
        direction=1 if travel > 0 else -1,
        travel_rad=abs(travel),
        calibrated_at=datetime.now(UTC).isoformat(timespec="seconds"),
    )


def calibrate_joint(
    group,
    prompt: Callable[[str], None],
    *,
    duration_s: float = 1.0,
    min_travel_rad: float = 0.3,
) -> JointCalibration:
    """Run the zero-angle/direction procedure on a live actuator.

    Parameters
    ----------
    group : hebi.Group
        The knee actuator (from ``find_group``), not being commanded.
    prompt : callable
        Shows an instruction and returns when the operator is ready.
    duration_s : float
        Recording time of each pose, s.
    min_travel_rad : float
        Smallest accepted travel into extension, rad.
    """
    prompt(HANG_PROMPT)
    hanging = measure_raw_position(group, duration_s)
    prompt(EXTEND_PROMPT)
    extended = measure_raw_position(group, duration_s)
    return joint_calibration_from_positions(hanging, extended, min_travel_rad=min_travel_rad)
