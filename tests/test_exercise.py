"""The prescribed exercise (issue 14 §1): shapes against their closed form, the CSV round trip,
the ramp-in, halting on any shape, the phases of the metrics and the limits."""

import math

import numpy as np
import pytest

from kneeaan.errors import ConfigError
from kneeaan.exercise import (
    ExerciseLimits,
    ExercisePrescription,
    check_exercise,
    load_cycle_csv,
    resolve_exercise,
)
from kneeaan.model import KneeParams
from kneeaan.report.metrics import movement_phase_masks
from kneeaan.trajectory import (
    HaltingReference,
    HaltingSettings,
    MinJerkReference,
    SinusoidReference,
    TableReference,
)
from kneeaan.workflows.protocol import parse_protocol

DT = 0.002
LO, HI, PERIOD, HOLD = 0.3, 1.1, 5.0, 0.5
MOVE = PERIOD / 2 - HOLD  # 2 s


def _min_jerk():
    return MinJerkReference(theta_min_rad=LO, theta_max_rad=HI, period_s=PERIOD, hold_s=HOLD)


def test_min_jerk_boundary_conditions_and_peaks_match_the_closed_form():
    ref = _min_jerk()
    span = HI - LO
    # the ends of each move: at rest, at the ROM ends
    for t, theta in ((0.0, LO), (MOVE, HI), (MOVE + HOLD, HI), (2 * MOVE + HOLD, LO),
                     (PERIOD, LO)):
        assert ref.theta(t) == pytest.approx(theta, abs=1e-12)
        assert ref.theta_dot(t) == pytest.approx(0.0, abs=1e-12)
        assert ref.theta_ddot(t) == pytest.approx(0.0, abs=1e-12)
    t = np.linspace(0.0, PERIOD, 200001)
    # holds: still at the ends
    top = (t > MOVE) & (t < MOVE + HOLD)
    np.testing.assert_allclose(ref.theta(t[top]), HI)
    np.testing.assert_array_equal(ref.theta_dot(t[top]), 0.0)
    # the peak velocity 15/8·D/T at mid-move, peak acceleration 10/√3·D/T²
    v = ref.theta_dot(t)
    assert v.max() == pytest.approx(15 / 8 * span / MOVE, rel=1e-9)
    assert t[np.argmax(v)] == pytest.approx(MOVE / 2, abs=1e-4)
    assert v.min() == pytest.approx(-15 / 8 * span / MOVE, rel=1e-9)
    assert np.abs(ref.theta_ddot(t)).max() == pytest.approx(10 / math.sqrt(3) * span / MOVE**2,
                                                            rel=1e-6)
    # derivatives consistent with θ
    h = 1e-5
    inside = t[(t > 0.01) & (t < PERIOD - 0.01)]
    np.testing.assert_allclose(ref.theta_dot(inside),
                               (ref.theta(inside + h) - ref.theta(inside - h)) / (2 * h),
                               atol=1e-6)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_table_kernel_follows_the_min_jerk_closed_form(compiled, mpc_cache_dir):
    ref = _min_jerk()
    gen = HaltingReference(ref, 21, 0.01, compiled=compiled, cache_dir=mpc_cache_dir)
    assert gen.backend == ("compiled" if compiled else "numpy")
    worst_theta = worst_dot = 0.0
    for _ in range(3000):  # 6 s: more than a cycle, across the wrap
        gen.advance(DT, 0.0)
        t = gen.clock_s + 0.01 * np.arange(21)
        worst_theta = max(worst_theta, np.abs(gen.theta_ref - ref.theta(t)).max())
        worst_dot = max(worst_dot, np.abs(gen.theta_dot_ref - ref.theta_dot(t)).max())
    assert worst_theta < 2e-6 and worst_dot < 2e-5  # linear interpolation of 4097 samples
    assert gen.phase == pytest.approx((6.0 / PERIOD) % 1.0)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_ramp_in_starts_at_the_leg_and_joins_the_shape(compiled, mpc_cache_dir):
    for ref in (SinusoidReference(), _min_jerk()):
        gen = HaltingReference(ref, 21, 0.01, compiled=compiled, cache_dir=mpc_cache_dir)
        gen.reset(0.0, ramp_from_rad=0.9)
        assert gen.theta_ref[0] == pytest.approx(0.9, abs=1e-12)
        assert gen.theta_dot_ref[0] == pytest.approx(ref.theta_dot(0.0), abs=1e-12)
        ramp = gen.ramp_s
        assert ramp >= 2.0 and ramp >= 1.875 * abs(0.9 - ref.theta(0.0)) / 0.5
        thetas = [gen.theta_ref[0]]
        for _ in range(int(4 / DT)):
            gen.advance(DT, 0.0)
            thetas.append(gen.theta_ref[0])
        steps = np.abs(np.diff(thetas))
        assert steps.max() < 1.875 * 0.6 / ramp * DT + 1.875 * 0.8 / MOVE * DT  # smooth
        t = gen.clock_s + 0.01 * np.arange(21)  # past the ramp: the shape itself
        np.testing.assert_allclose(gen.theta_ref, ref.theta(t), atol=2e-6)


@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_halting_a_min_jerk_reference_freezes_its_clock(compiled, mpc_cache_dir):
    ref = _min_jerk()
    gen = HaltingReference(ref, 21, 0.01, HaltingSettings(enabled=True, r_th=0.5),
                           compiled=compiled, cache_dir=mpc_cache_dir)
    thetas = []
    for k in range(2000):
        halted = gen.advance(DT, 0.9 if 300 <= k < 600 else 0.1)
        thetas.append(gen.theta_ref[0])
        if halted:
            np.testing.assert_allclose(gen.theta_ref, ref.theta(gen.clock_s), atol=2e-6)
            np.testing.assert_array_equal(gen.theta_dot_ref, 0.0)
            np.testing.assert_allclose(gen.theta_dot_fla,
                                       ref.theta_dot(gen.clock_s + 0.01 * np.arange(21)),
                                       atol=2e-5)
    assert gen.clock_s == pytest.approx((2000 - 300) * DT)
    assert np.abs(np.diff(thetas)).max() < 15 / 8 * (HI - LO) / MOVE * DT * 1.01


def _write_csv(path, t, theta_deg, header=True):
    lines = (["time_s,angle_deg"] if header else []) + [f"{a!r},{b!r}" for a, b in
                                                        zip(t, theta_deg, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_csv_round_trip(tmp_path):
    t = np.linspace(0.0, 4.0, 81)
    theta_deg = 40.0 - 25.0 * np.cos(2 * np.pi * t / 4.0)
    theta_deg[-1] = theta_deg[0]
    ref = load_cycle_csv(_write_csv(tmp_path / "cycle.csv", t, theta_deg))
    assert isinstance(ref, TableReference) and ref.period_s == pytest.approx(4.0)
    np.testing.assert_allclose(ref.theta(t), np.radians(theta_deg), atol=1e-12)  # the knots
    fine = np.linspace(0.0, 8.0, 4001)  # looped, between the knots: the sine it came from
    truth = np.radians(40.0 - 25.0 * np.cos(2 * np.pi * fine / 4.0))
    np.testing.assert_allclose(ref.theta(fine), truth, atol=2e-6)
    truth_dot = np.radians(25.0 * 2 * np.pi / 4.0 * np.sin(2 * np.pi * fine / 4.0))
    np.testing.assert_allclose(ref.theta_dot(fine), truth_dot, atol=2e-4)
    # resolved as an exercise: the log's shape and range
    ex = resolve_exercise(ExercisePrescription(shape=str(tmp_path / "cycle.csv"),
                                               repetitions=3))
    assert ex.shape == "csv" and ex.duration_s == pytest.approx(12.0)
    assert np.degrees(ex.rom_rad) == pytest.approx((15.0, 65.0), abs=1e-6)
    # a period stretches the file's cycle
    slow = resolve_exercise(ExercisePrescription(shape=str(tmp_path / "cycle.csv"),
                                                 period_s=8.0))
    assert slow.period_s == pytest.approx(8.0)
    assert slow.reference.theta(4.0) == pytest.approx(ref.theta(2.0))


@pytest.mark.parametrize("rows, needle", [
    ([("0", "10"), ("1", "30"), ("2", "50"), ("3", "30")], "start angle"),
    ([("0", "10"), ("1", "x"), ("2", "50"), ("3", "10")], "row 2"),
    ([("0", "10"), ("2", "30"), ("1", "50"), ("3", "10")], "increase"),
    ([("0", "10"), ("1", "30"), ("2", "10")], "at least 4"),
])
def test_bad_csv_is_refused_naming_the_row(tmp_path, rows, needle):
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    with pytest.raises(ConfigError, match=needle):
        load_cycle_csv(path)


def _limits(**extra):
    return ExerciseLimits(theta_bounds_rad=(0.05, 1.35), theta_dot_limit_rad_s=1.5, **extra)


@pytest.mark.parametrize("prescription, limits, needle", [
    (ExercisePrescription(rom_deg=(20, 85)), {}, "joint range"),
    (ExercisePrescription(rom_deg=(5, 60)), {"measured_rom_rad": (0.17, 1.2)},
     "measured range of motion"),
    (ExercisePrescription(rom_deg=(10, 75), period_s=1.0), {}, "velocity limit"),
    (ExercisePrescription(rom_deg=(10, 25), period_s=1.0, shape="min-jerk", hold_s=0.15), {},
     "acceleration limit"),
    (ExercisePrescription(rom_deg=(10, 75)),
     {"knee": KneeParams(0.5, 0.2, 30.0), "torque_limit_nm": 25.0}, "torque limit"),
])
def test_a_violation_names_the_limit(prescription, limits, needle):
    with pytest.raises(ConfigError, match=needle):
        check_exercise(resolve_exercise(prescription), _limits(**limits))


def test_the_papers_exercise_passes_and_defaults_fit_the_measured_rom():
    paper = resolve_exercise(None)
    assert isinstance(paper.reference, SinusoidReference)
    assert paper.reference == SinusoidReference() and paper.duration_s == 24.0
    check_exercise(paper, _limits(knee=KneeParams(0.5, 0.2, 15.0), torque_limit_nm=25.0))
    narrow = resolve_exercise(None, measured_rom_rad=(0.3, 1.0))
    assert narrow.rom_rad == pytest.approx((0.3, 1.0))
    with pytest.raises(ConfigError, match="min-jerk only"):
        resolve_exercise(ExercisePrescription(hold_s=1.0))
    with pytest.raises(ConfigError, match="half the period"):
        resolve_exercise(ExercisePrescription(shape="min-jerk", hold_s=2.0, period_s=4.0))


def test_prescriptions_override_field_by_field():
    profile = ExercisePrescription(rom_deg=(15, 60), period_s=6.0, repetitions=10)
    session = ExercisePrescription(shape="min-jerk", duration_s=30.0)
    merged = session.over(profile)
    assert merged == ExercisePrescription(rom_deg=(15, 60), period_s=6.0, shape="min-jerk",
                                          duration_s=30.0)


def test_protocol_session_steps_carry_the_exercise(tmp_path):
    data = {"name": "x", "defaults": {"repetitions": 4, "duration_s": 20, "period_s": 5},
            "steps": [{"kind": "session", "rom_deg": [15, 60], "shape": "cycle.csv"},
                      {"kind": "session", "repetitions": 3, "shape": "min-jerk",
                       "hold_s": 0.5},
                      {"kind": "hte-calibration"}]}
    protocol = parse_protocol(data, str(tmp_path / "p.toml"))
    first, second, hte = protocol.steps
    assert first.shape == str(tmp_path / "cycle.csv")  # from the protocol's folder
    assert first.duration_s == 20 and first.repetitions is None and first.period_s == 5
    assert second.repetitions == 3 and second.duration_s is None  # no default duration
    assert hte.repetitions == 4
    with pytest.raises(ConfigError, match="not both"):
        parse_protocol({"name": "x", "steps": [{"kind": "session", "duration_s": 10,
                                                "repetitions": 2}]}, "p.toml")
    with pytest.raises(ConfigError, match="shape"):
        parse_protocol({"name": "x", "steps": [{"kind": "session", "shape": "zigzag"}]},
                       "p.toml")


def test_metric_phases_follow_the_sign_of_the_reference_velocity():
    ref = _min_jerk()
    t = np.arange(0.0, 2 * PERIOD, DT)
    theta_dot_ref = ref.theta_dot(t)
    flags = np.zeros(t.size, dtype=np.uint32)
    halted = (t > 1.0) & (t < 1.5)  # halted during an extension
    theta_dot_ref[halted] = 0.0
    flags[halted] = 1 << 9
    masks = movement_phase_masks({"theta_dot_ref": theta_dot_ref, "flags": flags,
                                  "ref_phase": ref.phase(t)})
    ext, flex = masks["extension"], masks["flexion"]
    assert ext[halted].all()
    hold = (t % PERIOD > MOVE + 1e-3) & (t % PERIOD < MOVE + HOLD - 1e-3)
    assert not ext[hold].any() and not flex[hold].any()
    down = (t % PERIOD > MOVE + HOLD + 1e-3) & (t % PERIOD < 2 * MOVE + HOLD - 1e-3)
    assert flex[down].all() and not ext[down].any()


def test_one_wording_of_an_exercise_in_messages_logs_and_reports(tmp_path):
    """The resolved exercise (CLI messages, the log's ``exercise.label``) and the report's
    reading of the log (report, progress, sessions) say the same words."""
    from kneeaan.report.digest import exercise_of

    t = np.linspace(0.0, 4.0, 81)
    csv_file = _write_csv(tmp_path / "walk.csv", t, 40.0 - 25.0 * np.cos(2 * np.pi * t / 4))
    cases = [
        (ExercisePrescription(), "sine 11.5°–68.8°, period 4 s"),
        (ExercisePrescription(shape="Min-Jerk", rom_deg=(15, 80), period_s=6, hold_s=0.5,
                              repetitions=3), "min-jerk 15°–80°, period 6 s, hold 0.5 s"),
        (ExercisePrescription(shape=str(csv_file)), "walk.csv 15°–65°, period 4 s"),
    ]
    for prescription, words in cases:
        exercise = resolve_exercise(prescription)
        assert exercise.label == words
        assert exercise.describe() == (f"{words}, {exercise.repetitions:g} repetitions "
                                       f"({exercise.duration_s:g} s)")
        attrs = {"exercise": exercise.attrs()}
        assert attrs["exercise"]["label"] == words == exercise_of(attrs).label
    # a log from before prescriptions (its sine in the plan only) reads the same way
    assert exercise_of({}).label == cases[0][1]
    with pytest.raises(ConfigError, match=r"sine 11\.5°–68\.8°, period 1 s, 24 repetitions"):
        check_exercise(resolve_exercise(ExercisePrescription(period_s=1.0)), _limits())
