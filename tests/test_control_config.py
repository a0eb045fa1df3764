"""LawConfig: presets, overrides, serialisation, injected faults, profiles → configuration."""

import json

import pytest

from kneeaan.control.law import ControlLaw, InjectedFault, LawConfig, law_config_from_profiles
from kneeaan.control.presets import PRESETS, describe_differences
from kneeaan.errors import ConfigError, NotCalibratedError
from kneeaan.hardware.sim import PAPER_EXO, load_virtual_subject
from kneeaan.hte import HteModel
from kneeaan.storage.profiles import (
    ControllerPreferences,
    DeviceProfile,
    ExoCalibration,
    HteCalibration,
    LimbCalibration,
    Provenance,
    SubjectProfile,
)

TRUTH = Provenance(source="ground-truth")


def test_presets_fill_every_setting_they_select():
    paper = LawConfig(preset="paper")
    assert (paper.torque_reference, paper.human_torque_in_model, paper.horizon_prediction,
            paper.soft_start_s, paper.adaptation) == ("zero", True, "hold", 0.0, False)
    safe = LawConfig()
    assert safe.preset == "safe"
    assert (safe.torque_reference, safe.horizon_prediction, safe.soft_start_s) == (
        "gravity", "compensate", PRESETS["safe"].soft_start_s)
    assert safe.soft_start_s > 0
    # the MPC's own copies follow the law's
    assert paper.mpc.torque_reference == "zero" and safe.mpc.torque_reference == "gravity"
    assert describe_differences(paper) == {} and describe_differences(safe) == {}


def test_overrides_are_reported_as_differences():
    cfg = LawConfig(preset="paper", torque_reference="gravity", soft_start_s=0.5)
    assert cfg.mpc.torque_reference == "gravity"
    assert describe_differences(cfg) == {
        "torque_reference": {"preset": "zero", "value": "gravity"},
        "soft_start_s": {"preset": 0.0, "value": 0.5},
    }
    # a value given on the MPC settings only counts as the law's choice too
    cfg2 = LawConfig(preset="paper", mpc={"human_torque_in_model": False})
    assert cfg2.human_torque_in_model is False
    assert set(cfg2.differences()) == {"human_torque_in_model"}


def test_conflicting_settings_are_refused_with_the_field_named():
    with pytest.raises(ValueError, match="torque_reference"):
        LawConfig(torque_reference="zero", mpc={"torque_reference": "gravity"})
    with pytest.raises(ValueError, match="preset"):
        LawConfig(preset="fast")
    with pytest.raises(ValueError, match="mode"):
        LawConfig(mode="turbo")
    with pytest.raises(ValueError, match="p_a"):
        LawConfig(p_a=1.5)


def test_json_round_trip_gives_the_same_configuration():
    cfg = LawConfig(
        preset="paper", mode="assist", p_a=0.3, adaptation=True,
        hte=HteModel(b0=0.1, a1=200.0, a2=-90.0, lead_s=-0.06),
        knee=PAPER_EXO, faults=("solver-failure@3", "overrun@2.5+0.01"),
    )
    text = cfg.model_dump_json()
    back = LawConfig.model_validate(json.loads(text))
    assert back == cfg
    assert describe_differences(back) == {"adaptation": {"preset": False, "value": True}}


def test_injected_faults_parse_and_time_out():
    fault = InjectedFault.model_validate("overrun@2.5+0.01")
    assert (fault.kind, fault.at_s, fault.duration_s) == ("overrun", 2.5, 0.01)
    assert not fault.active(2.49) and fault.active(2.5) and not fault.active(2.511)
    forever = InjectedFault.model_validate("solver-failure@3")
    assert forever.duration_s is None and forever.active(1e6)
    assert str(fault) == "overrun@2.5+0.01"
    for bad in ("solver-failure", "explode@1", "overrun@soon"):
        with pytest.raises(ValueError):
            LawConfig(faults=(bad,))


def test_a_mode_without_its_calibration_is_refused():
    with pytest.raises(NotCalibratedError, match="knee model"):
        ControlLaw.from_config(LawConfig(mode="passive"))
    with pytest.raises(NotCalibratedError, match="human torque estimation"):
        ControlLaw.from_config(LawConfig(mode="aan", knee=PAPER_EXO))


def test_run_time_parameters_are_validated():
    law = ControlLaw.from_config(LawConfig(mode="pd"))
    law.set_parameter("p_a", 0.25)
    assert law.p_a == 0.25
    with pytest.raises(ConfigError, match="p_a"):
        law.set_parameter("p_a", 2.0)
    with pytest.raises(ConfigError, match="parameter"):
        law.set_parameter("w_theta", 1.0)


# ---------------------------------------------------------------- from profiles
SUBJECT = load_virtual_subject("paper-S1")


def _device(exo=True, limit=25.0):
    calib = ExoCalibration(params=PAPER_EXO, provenance=TRUTH) if exo else None
    return DeviceProfile(exo=calib, torque_limit_nm=limit, theta_bounds=(0.05, 1.35))


def _subject(limb=True, hte=True, **prefs):
    truth = SUBJECT
    return SubjectProfile(
        subject_id="S1",
        virtual_subject="paper-S1",
        ground_truth=limb or hte,
        controller=ControllerPreferences(**prefs),
        limb=LimbCalibration(inertia=truth.limb.inertia, damping=truth.limb.damping,
                             gravity_torque=truth.limb.gravity_torque,
                             provenance=TRUTH) if limb else None,
        hte=HteCalibration(b0=truth.hte.b0, a1=truth.hte.a1, a2=truth.hte.a2, lead_s=-0.06,
                           envelope_lowpass_hz=3.0, provenance=TRUTH) if hte else None,
    )


def test_configuration_from_profiles_takes_calibrations_limits_and_preferences():
    subject = _subject(p_a=0.4, r_th=0.6, adaptation=True, torque_limit_nm=18.0,
                       preset="paper")
    cfg = law_config_from_profiles(subject, _device())
    assert cfg.mode == "aan" and cfg.preset == "paper" and cfg.adaptation
    assert (cfg.p_a, cfg.r_th) == (0.4, 0.6)
    assert cfg.knee == PAPER_EXO + SUBJECT.limb_params()
    assert (cfg.hte.a1, cfg.hte.a2, cfg.hte.lead_s) == (SUBJECT.hte.a1, SUBJECT.hte.a2, -0.06)
    assert cfg.envelope.lowpass_hz == 3.0  # the cut-off the HTE was fitted with
    assert cfg.safety.tau_limit_nm == 18.0 and cfg.mpc.tau_bounds == (-18.0, 18.0)
    assert cfg.mpc.theta_bounds == (0.05, 1.35) == cfg.safety.theta_limits_rad


def test_configuration_from_profiles_applies_overrides():
    cfg = law_config_from_profiles(_subject(), _device(), mode="passive", preset="safe",
                                   overrides={"p_s": 0.7, "mpc": {"w_theta": 5e3},
                                              "faults": ["overrun@1"]})
    assert cfg.mode == "passive" and cfg.p_s == 0.7
    assert cfg.mpc.w_theta == 5e3 and cfg.mpc.tau_bounds == (-25.0, 25.0)
    assert cfg.faults[0].kind == "overrun"
    with pytest.raises(ConfigError, match="p_s"):
        law_config_from_profiles(_subject(), _device(), overrides={"p_s": -1})


@pytest.mark.parametrize(
    ("mode", "subject", "device", "missing"),
    [
        ("aan", dict(hte=False), dict(), "hte"),
        ("passive", dict(limb=False, hte=False), dict(), "limb"),
        ("passive", dict(), dict(exo=False), "exo"),
        ("assist", dict(hte=False), dict(), "hte"),
    ],
)
def test_profiles_without_the_calibration_a_mode_needs_are_refused(mode, subject, device,
                                                                   missing):
    with pytest.raises(NotCalibratedError, match=missing):
        law_config_from_profiles(_subject(**subject), _device(**device), mode=mode)


def test_pd_mode_needs_no_calibration():
    cfg = law_config_from_profiles(_subject(limb=False, hte=False), _device(exo=False),
                                   mode="pd")
    assert cfg.knee is None and cfg.hte is None
    ControlLaw.from_config(cfg)


def test_the_record_keeps_the_newest_emg_samples_and_says_when_some_do_not_fit():
    import numpy as np

    from kneeaan.control.record import MAX_EMG_PER_TICK, RECORD_DTYPE
    from kneeaan.hardware.base import EmgChunk, JointFeedback

    law = ControlLaw.from_config(LawConfig(mode="pd"))
    rec = np.zeros(1, RECORD_DTYPE)[0]
    fb = JointFeedback(t_s=0.0, theta=0.2, theta_dot=0.0, tau_e_measured=0.0)
    law.start(fb)
    n = MAX_EMG_PER_TICK + 8
    t = np.arange(n) / 2048.0
    x = np.column_stack([np.sin(t * 500), np.cos(t * 700)])
    law.tick(fb, EmgChunk(t, x), rec)
    assert rec["emg_count"] == MAX_EMG_PER_TICK
    assert np.array_equal(rec["emg_t"], t[-MAX_EMG_PER_TICK:])
    assert np.allclose(rec["emg_raw"], x[-MAX_EMG_PER_TICK:], atol=1e-6)
    assert [k for _, k, _ in law.pop_events()] == ["start", "emg-overflow"]
    law.tick(JointFeedback(0.002, 0.2, 0.0, 0.0), EmgChunk(t[:3] + 1, x[:3]), rec)
    assert rec["emg_count"] == 3 and law.pop_events() == []
