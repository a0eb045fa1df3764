"""Subject and device profile models: validation, calibration history, readiness per mode."""

from datetime import UTC, datetime

import pytest
from pydantic import ValidationError

from kneeaan.errors import ConfigError, NotCalibratedError
from kneeaan.model import KneeParams
from kneeaan.storage import (
    CalibrationRecord,
    DeviceProfile,
    ExoCalibration,
    HteCalibration,
    KneeParamsRecord,
    LimbCalibration,
    Provenance,
    SubjectProfile,
)


def identified(**extra):
    return Provenance(source="identified", logs=("a.h5", "b.h5"), extra=extra)


def limb(inertia=0.3, **kw):
    return LimbCalibration(
        inertia=inertia, damping=0.15, gravity_torque=10.0,
        combined=KneeParams(inertia + 0.0377, 0.1707, 11.75), rmse_nm=1.4,
        provenance=kw.pop("provenance", identified()), **kw,
    )


def hte(a1=200.0, **kw):
    return HteCalibration(
        b0=0.2, a1=a1, a2=-100.0, lead_s=-0.06, rmse_nm=2.8, nrmse=0.07, accuracy=0.93,
        cv_rmse_nm=3.0, envelope_lowpass_hz=2.0,
        provenance=kw.pop("provenance", identified()), **kw,
    )


def exo(inertia=0.0377):
    return ExoCalibration(
        params=KneeParams(inertia, 0.0207, 1.7536), rmse_nm=0.2, condition_number=12.0,
        residual_rms_nm=[{"frequency_hz": 0.25, "rms_nm": 0.1}], provenance=identified(),
    )


def test_defaults_and_controller_preferences():
    p = SubjectProfile(subject_id="S1")
    assert p.schema_version == 1
    assert p.sex == "unspecified"
    assert (p.controller.mode, p.controller.preset) == ("aan", "safe")
    assert (p.controller.p_a, p.controller.p_s, p.controller.r_th) == (0.5, 1.0, 0.8)
    assert p.controller.adaptation is False
    assert p.created_at.tzinfo is not None
    assert p.limb is None and p.hte is None and p.history == ()


@pytest.mark.parametrize("bad_id", ["../x", "a/b", "", ".hidden", "-x", "x" * 65, "a b", "é"])
def test_subject_id_rejects_path_tricks_and_bad_characters(bad_id):
    with pytest.raises(ValidationError, match="Invalid subject ID"):
        SubjectProfile(subject_id=bad_id)


@pytest.mark.parametrize(
    ("field", "value", "fragment"),
    [
        ("sex", "x", "sex"),
        ("weight_kg", -5.0, "greater than or equal to 10"),
        ("weight_kg", float("nan"), "finite"),
        ("age_years", 200, "less than or equal to 120"),
        ("height_cm", 20, "greater than or equal to 50"),
        ("controller", {"p_a": 1.5}, "less than or equal to 1"),
        ("controller", {"preset": "fast"}, "'safe' and 'paper' (any case)"),
        ("controller", {"mode": "turbo"}, "aan"),
        ("schema_version", 2, "1"),
        ("colour", "red", "Extra inputs are not permitted"),
    ],
)
def test_invalid_fields_name_the_problem(field, value, fragment):
    with pytest.raises(ValidationError) as info:
        SubjectProfile(subject_id="S1", **{field: value})
    text = str(info.value)
    assert field in text and fragment in text


def test_choices_are_accepted_in_any_case_and_stored_canonical():
    p = SubjectProfile(subject_id="S1", sex="F", controller={"mode": "AAN", "preset": "Safe"},
                       exercise={"shape": "Min-Jerk", "hold_s": 1.0})
    assert (p.sex, p.controller.mode, p.controller.preset, p.exercise.shape) == (
        "female", "aan", "safe", "min-jerk")
    assert SubjectProfile(subject_id="S1", sex=" Male ").sex == "male"
    assert SubjectProfile(subject_id="S1", exercise={"shape": "My.CSV"}).exercise.shape == \
        "My.CSV"  # a file name keeps its case
    device = DeviceProfile(hebi={"family": "Knee", "name": "J1", "model": "x8-9"})
    assert device.hebi.model == "X8-9"


def test_with_limb_and_hte_keep_every_previous_calibration():
    first_limb, second_limb, third_limb = limb(0.30), limb(0.31), limb(0.32)
    first_hte, second_hte = hte(200), hte(210)
    p = SubjectProfile(subject_id="S1").with_limb(first_limb)
    assert p.history == ()  # nothing replaced yet
    when = datetime(2025, 1, 2, 3, 4, 5, tzinfo=UTC)
    p = p.with_limb(second_limb, replaced_at=when).with_hte(first_hte).with_hte(second_hte)
    p = p.with_limb(third_limb)
    assert p.limb == third_limb and p.hte.a1 == 210
    assert [(r.kind, r.value) for r in p.history] == [
        ("limb", first_limb), ("hte", first_hte), ("limb", second_limb)
    ]
    assert p.history[0].replaced_at == when


def test_ground_truth_follows_the_calibrations_it_holds():
    truth = Provenance(source="ground-truth")
    p = SubjectProfile(subject_id="S1", virtual_subject="paper-S1", ground_truth=True,
                       limb=limb(provenance=truth), hte=hte(provenance=truth))
    p = p.with_limb(limb())
    assert p.ground_truth  # the HTE is still the simulator's truth
    p = p.with_hte(hte())
    assert not p.ground_truth and p.virtual_subject == "paper-S1"
    with pytest.raises(ValidationError, match="virtual_subject"):
        SubjectProfile(subject_id="S1", ground_truth=True)
    with pytest.raises(ValidationError, match="ground_truth = false"):
        SubjectProfile(subject_id="S1", virtual_subject="paper-S1", limb=limb(provenance=truth))


def test_missing_calibrations_per_mode():
    device = DeviceProfile(exo=exo())
    bare = SubjectProfile(subject_id="S1")
    assert bare.missing_calibrations("aan") == ("exo", "limb", "hte")
    assert bare.missing_calibrations("passive", device) == ("limb",)
    assert bare.missing_calibrations("pd") == ()
    limb_only = bare.with_limb(limb())
    assert limb_only.missing_calibrations("passive", device) == ()
    assert limb_only.missing_calibrations("assist", device) == ("hte",)
    full = limb_only.with_hte(hte())
    for mode in ("aan", "assist", "safety", "passive", "pd"):
        assert full.missing_calibrations(mode, device) == ()
    assert full.missing_calibrations("safety", DeviceProfile()) == ("exo",)
    with pytest.raises(ConfigError, match="Allowed values are 'aan'"):
        full.missing_calibrations("turbo")
    with pytest.raises(NotCalibratedError, match=r"missing calibration hte .*--subject S1"):
        limb_only.require_calibrations("aan", device)
    full.require_calibrations("aan", device)


def test_calibration_values_are_validated():
    with pytest.raises(ValidationError, match="inertia"):
        LimbCalibration(inertia=-0.1, damping=0.1, gravity_torque=1.0, provenance=identified())
    with pytest.raises(ValidationError, match="source"):
        Provenance(source="guessed")
    with pytest.raises(ValidationError, match="envelope_lowpass_hz"):
        HteCalibration(b0=0, a1=1, a2=-1, provenance=identified())
    with pytest.raises(ValidationError, match="condition_number"):
        ExoCalibration(params=KneeParams(1, 1, 1), condition_number=0.5, provenance=identified())
    with pytest.raises(ValidationError, match="expected LimbCalibration"):
        CalibrationRecord(kind="limb", replaced_at=datetime.now(UTC), value=hte())


def test_knee_params_round_trip_through_the_record():
    params = KneeParams(0.0377, 0.0207, 1.7536)
    record = KneeParamsRecord.model_validate(params)
    assert record.knee_params() == params
    assert exo().knee_params() == params
    assert limb(0.3).knee_params() == KneeParams(0.3, 0.15, 10.0)


def test_device_profile_history_and_bounds():
    device = DeviceProfile()
    assert (device.torque_limit_nm, device.direction, device.theta_bounds) == (25.0, 1, (0, 1.4))
    first, second = exo(0.0377), exo(0.04)
    device = device.with_exo(first).with_exo(second)
    assert device.exo == second
    assert [(r.kind, r.value) for r in device.history] == [("exo", first)]
    with pytest.raises(ValidationError, match="low < high"):
        DeviceProfile(theta_bounds=(1.0, 0.5))
    with pytest.raises(ValidationError, match="direction"):
        DeviceProfile(direction=0)
    with pytest.raises(ValidationError, match="subject profile"):
        DeviceProfile(history=[{"kind": "limb", "replaced_at": datetime.now(UTC),
                                "value": limb()}])
