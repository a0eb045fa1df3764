"""Control modes: what each one computes and which calibration it needs.

=========  ===========================================  =================================
mode       torque                                       needs
=========  ===========================================  =================================
``aan``    MPC, m from the FLA (paper)                  knee parameters, HTE model
``passive`` MPC, m = 1 (robot dominant)                 knee parameters
``assist`` MPC, m = 1 − pA (fixed active-assist)        knee parameters, HTE model
``safety`` MPC, m = 1 − pS (fixed safety mode)          knee parameters, HTE model
``pd``     τe = K·(θr − θ) + D·(θ̇r − θ̇), no MPC         nothing (used by calibration)
=========  ===========================================  =================================

``passive`` needs no HTE model so that the HTE calibration itself can run in it (paper:
MPC with m = 1 and no human torque in its model); with an HTE model it still uses τ̂h in
the MPC model when ``human_torque_in_model`` is set.
"""

from __future__ import annotations

from typing import Literal

from kneeaan.errors import NotCalibratedError

ModeName = Literal["aan", "passive", "assist", "safety", "pd"]
MODES = ("aan", "passive", "assist", "safety", "pd")

#: Modes that run the MPC.
MPC_MODES = frozenset({"aan", "passive", "assist", "safety"})

#: Calibrations each mode needs: ``"knee"`` (combined exoskeleton + limb parameters) and
#: ``"hte"`` (human torque estimation model).
REQUIREMENTS: dict[str, tuple[str, ...]] = {
    "aan": ("knee", "hte"),
    "passive": ("knee",),
    "assist": ("knee", "hte"),
    "safety": ("knee", "hte"),
    "pd": (),
}

_WHAT = {
    "knee": "the knee model parameters (exoskeleton + limb identification: "
    "'kneeaan calibrate exo' and 'kneeaan calibrate limb')",
    "hte": "the human torque estimation model ('kneeaan calibrate hte')",
}


def missing_calibrations(mode: str, *, has_knee: bool, has_hte: bool) -> list[str]:
    """Calibrations ``mode`` needs that are absent (``"knee"``, ``"hte"``)."""
    present = {"knee": has_knee, "hte": has_hte}
    return [need for need in REQUIREMENTS[mode] if not present[need]]


def require_calibrations(mode: str, *, has_knee: bool, has_hte: bool, who: str = "") -> None:
    """Refuse a mode whose calibration is missing.

    Raises
    ------
    NotCalibratedError
        Naming the mode and each missing calibration with the command that provides it.
    """
    missing = missing_calibrations(mode, has_knee=has_knee, has_hte=has_hte)
    if missing:
        where = f" for {who}" if who else ""
        raise NotCalibratedError(
            f"mode {mode!r} needs {' and '.join(_WHAT[m] for m in missing)}, "
            f"which {'is' if len(missing) == 1 else 'are'} missing{where}"
        )


def fixed_mode_weight(mode: str, p_a: float, p_s: float) -> float:
    """Mode weight m (1) of the modes that do not use the FLA: passive 1, assist 1 − pA,
    safety 1 − pS."""
    if mode == "passive":
        return 1.0
    if mode == "assist":
        return 1.0 - p_a
    if mode == "safety":
        return 1.0 - p_s
    raise ValueError(f"mode {mode!r} has no fixed mode weight")
