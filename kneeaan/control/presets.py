"""The controller presets ``paper`` and ``safe`` (DESIGN §1.4).

A preset is a named choice of the settings where the paper's controller and a safe one
differ. ``LawConfig`` fills every such setting from its preset unless it is given
explicitly, so a configuration always holds concrete values, and
``describe_differences`` tells a log or report which of them depart from the preset.

=======================  =====================  ==============================
setting                  ``paper``              ``safe`` (default)
=======================  =====================  ==============================
``torque_reference``     ``"zero"``             ``"gravity"`` (τe − τg·sin θ)
``human_torque_in_model`` True                  True
``horizon_prediction``   ``"hold"``             ``"compensate"`` (lag-compensated)
``soft_start_s``         0.0 (none)             1.0 s
``adaptation``           False (no halting)     False
``mode_weight_rise_per_s`` None (unlimited)     2.0 /s (m rises 0 → 1 in ≥ 0.5 s)
``bound_margin_rad``     0.0                    0.05 rad (MPC θ bounds shrunk)
``bound_margin_rad_s``   0.0                    0.5 rad/s (MPC θ̇ bounds shrunk)
``tracking_weight_decades`` 0 (linear m)        3 (m·10^(−3·(1−m)))
``human_torque_tracking_exponent`` 0 (full τ̂h) 0.25 (φ(m)^0.25·τ̂h)
=======================  =====================  ==============================
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Literal

from pydantic import Field

from kneeaan.config import FrozenModel
from kneeaan.hte import HorizonStrategy

PresetName = Literal["paper", "safe"]
PRESET_NAMES = ("paper", "safe")
DEFAULT_PRESET = "safe"

TorqueReference = Literal["zero", "gravity", "need"]
HorizonPrediction = HorizonStrategy


class PresetSettings(FrozenModel):
    """The settings a preset selects.

    Attributes
    ----------
    torque_reference : {"zero", "gravity"}
        What the MPC's torque cost is referenced to: 0 (the paper) or the gravity torque
        τg·sin θ (safety mode then means "compliant, leg carried").
    human_torque_in_model : bool
        Whether τ̂h enters the MPC's prediction model (the paper) or only the FLA.
    horizon_prediction : {"hold", "lead", "extrapolate", "compensate"}
        How τ̂h is predicted over the horizon (``kneeaan.hte.HorizonSettings.strategy``): the
        newest estimate held (the paper), or extrapolated over the estimate's lag to the
        present and then held (``compensate``, DESIGN §1.3), ...
    soft_start_s : float
        Duration of the start ramp from the torque measured at start to the law's torque, s
        (0 = none).
    adaptation : bool
        Trajectory halting while μS > R_th (paper Appendix, DESIGN §1.7).
    mode_weight_rise_per_s : float or None
        Largest rate at which the mode weight m may rise, 1/s (None: unlimited, the paper).
        m falls (the robot becomes compliant) at once; after compliance it stiffens over
        at least 1/rate s instead of within one FLA transition, so the MPC does not yank
        a leg that is far from the reference back at full tracking weight (in simulation
        that recovery kick reaches 2.4 rad/s).
    tracking_weight_decades : float
        D of the MPC's tracking weight ``m·10^(−D·(1−m))·wθ`` (``MpcSettings``): 0 is the
        paper's linear m, which at wθ/wτ = 1e5 leaves the MPC stiff until m ≲ 0.1; with
        D = 3 the stiffness falls by three more decades from m = 1 to m → 0, so pS and pA act
        over the whole range of m (docs/control.md, "The compliance dial").
    human_torque_tracking_exponent : float
        k of the share ``φ(m)^k`` of an assisting τ̂h (pushing the way the reference goes;
        a resisting one stays whole) the MPC's prediction carries (``MpcSettings``): 0 is
        the paper's full τ̂h; with k = 0.25 a robot asked to yield (low m) no longer
        foresees an assisting person's whole torque as a runaway and brakes them for it
        (docs/control.md, "The compliance dial").
    bound_margin_rad, bound_margin_rad_s : float
        How far inside the configured joint and velocity limits the MPC's (soft) state
        bounds lie, rad and rad/s. The MPC's bounds are soft and hold only at the interval
        ends of its model's prediction, while τ̂h lags the real torque: without a margin a
        person who suddenly stops resisting lets the leg reach |θ̇| ≈ 2.4 rad/s and the
        lower joint limit in simulation; with 0.05 rad and 0.5 rad/s it stays within them.
    """

    torque_reference: TorqueReference
    human_torque_in_model: bool
    horizon_prediction: HorizonPrediction
    soft_start_s: float = Field(ge=0.0, le=10.0)
    adaptation: bool
    mode_weight_rise_per_s: float | None = Field(gt=0.0)
    bound_margin_rad: float = Field(ge=0.0, le=0.5)
    bound_margin_rad_s: float = Field(ge=0.0, le=2.0)
    tracking_weight_decades: float = Field(ge=0.0, le=8.0)
    human_torque_tracking_exponent: float = Field(ge=0.0, le=4.0)


PRESETS: MappingProxyType[str, PresetSettings] = MappingProxyType(
    {
        "paper": PresetSettings(
            torque_reference="zero",
            human_torque_in_model=True,
            horizon_prediction="hold",
            soft_start_s=0.0,
            adaptation=False,
            mode_weight_rise_per_s=None,
            bound_margin_rad=0.0,
            bound_margin_rad_s=0.0,
            tracking_weight_decades=0.0,
            human_torque_tracking_exponent=0.0,
        ),
        "safe": PresetSettings(
            torque_reference="gravity",
            human_torque_in_model=True,
            horizon_prediction="compensate",
            soft_start_s=1.0,
            adaptation=False,
            mode_weight_rise_per_s=2.0,
            bound_margin_rad=0.05,
            bound_margin_rad_s=0.5,
            tracking_weight_decades=3.0,
            human_torque_tracking_exponent=0.25,
        ),
    }
)

#: Names of the settings a preset selects (fields of ``PresetSettings``).
PRESET_FIELDS = tuple(PresetSettings.model_fields)


def describe_differences(cfg) -> dict[str, dict[str, object]]:
    """Settings of a law configuration that differ from its preset.

    Parameters
    ----------
    cfg : LawConfig
        Any object with a ``preset`` attribute and the attributes of ``PRESET_FIELDS``.

    Returns
    -------
    dict
        ``{setting: {"preset": value the preset selects, "value": value in cfg}}`` for each
        differing setting; empty when cfg follows its preset exactly.
    """
    chosen = PRESETS[cfg.preset]
    return {
        name: {"preset": getattr(chosen, name), "value": getattr(cfg, name)}
        for name in PRESET_FIELDS
        if getattr(cfg, name) != getattr(chosen, name)
    }
