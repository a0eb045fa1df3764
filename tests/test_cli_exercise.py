"""The exercise, the ROM step and the remembered virtual subject through the installed
console script (issue 14 §1, §2, §4)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from console import assert_no_traceback, assert_one_line_error, run_kneeaan

from kneeaan.storage import ProfileStore, read_session_log

#: paper-S3's comfortable range (kneeaan.hardware.sim.subjects), degrees.
S3_ROM_DEG = (5.0, 74.0)
#: How close calibrate rom recovers it on the simulator, degrees.
ROM_TOLERANCE_DEG = 0.25


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    root = tmp_path_factory.mktemp("home")
    done = run_kneeaan(root, "subject", "new", "S1", "--from-virtual", "paper-S1")
    assert done.code == 0, done.stderr
    for subject in ("R3", "BARE"):
        assert run_kneeaan(root, "subject", "new", subject).code == 0
    return root


def _unstarved(home, *args):
    """Run ``kneeaan ARGS`` again (at most twice more) when the machine's load starved the
    supervisor of its heartbeat (the controller then safe-stops: not what is tested here)."""
    for _ in range(3):
        done = run_kneeaan(home, *args, timeout=900)
        if "heartbeat lost" not in done.stdout + done.stderr:
            return done
    return done


def _csv(path, rows):
    path.write_text("time_s,angle_deg\n" + "\n".join(f"{t},{a}" for t, a in rows) + "\n")
    return path


@pytest.mark.parametrize("args, needle", [
    (["--rom-deg", "10:75", "--period-s", "1"], "velocity limit"),
    (["--rom-deg", "0:90"], "joint range"),
    (["--rom-deg", "10:25", "--period-s", "1", "--shape", "min-jerk", "--hold-s", "0.15"],
     "acceleration limit"),
    (["--rom-deg", "60"], "--rom-deg"),
    (["--shape", "zigzag"], "--shape"),
    (["--hold-s", "1"], "min-jerk only"),
    (["--repetitions", "3", "--duration", "10"], "not both"),
    (["--shape", "CSV:open"], "start angle"),
])
def test_a_bad_exercise_exits_2_naming_the_limit(home, tmp_path, args, needle):
    path = _csv(tmp_path / "open.csv", [(0, 10), (1, 30), (2, 50), (3, 40)])
    args = [str(path) if a == "CSV:open" else a for a in args]
    before = sorted(home.rglob("*.h5"))
    done = run_kneeaan(home, "session", "--subject", "S1", "--fast", *args)
    assert_one_line_error(done, mentions=needle)
    assert sorted(home.rglob("*.h5")) == before  # nothing ran, nothing logged


def test_a_prescribed_min_jerk_session_stays_inside_its_rom(home):
    done = _unstarved(home, "session", "--subject", "S1", "--mode", "aan", "--fast",
                      "--shape", "min-jerk", "--rom-deg", "20:60", "--period-s", "5",
                      "--hold-s", "0.5", "--repetitions", "2", "--json")
    assert done.code == 0, done.stderr
    result = json.loads(done.stdout)
    log = read_session_log(result["log_path"])
    exercise = log.attrs["exercise"]
    exercise = json.loads(exercise) if isinstance(exercise, str) else exercise
    assert log.attrs["exercise_shape"] == "min-jerk" and exercise["shape"] == "min-jerk"
    assert exercise["rom_deg"] == pytest.approx([20.0, 60.0])
    assert exercise["repetitions"] == pytest.approx(2) and exercise["duration_s"] == 10
    # one wording of the exercise: the log's, the report's (and progress', sessions')
    from kneeaan.report.digest import exercise_of

    assert exercise["label"] == "min-jerk 20°–60°, period 5 s, hold 0.5 s"
    assert exercise_of(dict(log.attrs)).label == exercise["label"]
    plan = log.attrs["plan"]
    plan = json.loads(plan) if isinstance(plan, str) else plan
    assert plan["segments"][0]["reference"]["shape"] == "min-jerk"
    c = log.control
    t = np.asarray(c["t"])
    theta = np.degrees(np.asarray(c["theta"]))
    theta_ref = np.degrees(np.asarray(c["theta_ref"]))
    assert t[-1] >= 10.0
    # the ramp-in starts at the leg (the simulator's 0.2 rad) and joins the exercise
    assert theta_ref[0] == pytest.approx(theta[0], abs=0.2)
    assert theta_ref.max() <= 60.0 + 1e-6 and theta_ref.min() >= min(theta[0], 20.0) - 1e-6
    after = (t > 2.5) & (t <= 10.0)  # past the ramp-in, inside the plan
    assert theta_ref[after].min() == pytest.approx(20.0, abs=0.05)
    assert theta_ref[after].max() == pytest.approx(60.0, abs=0.05)
    assert theta[after].min() > 20.0 - 2.0 and theta[after].max() < 60.0 + 2.0
    # the holds are neither extension nor flexion: the phases of the summary add up short
    phases = result["summary"]["phases"]
    n_ext = phases["extension"]["tracking_error_rad"]["n"]
    n_flex = phases["flexion"]["tracking_error_rad"]["n"]
    assert n_ext + n_flex < 0.85 * t.size


def test_calibrate_rom_recovers_the_virtual_subjects_range(home):
    done = _unstarved(home, "calibrate", "rom", "--subject", "R3", "--virtual-subject",
                      "paper-S3", "--yes", "--json")
    assert done.code == 0, done.stderr
    result = json.loads(done.stdout)
    measured = result["values"]["measured_deg"]
    assert measured == pytest.approx(S3_ROM_DEG, abs=ROM_TOLERANCE_DEG)
    assert result["values"]["rom_deg"] == pytest.approx(
        [measured[0] + 2.0, measured[1] - 2.0], abs=1e-3)
    profile = ProfileStore(home).load_subject("R3")
    assert profile.rom.rom_deg == pytest.approx(result["values"]["rom_deg"])
    assert profile.virtual_subject == "paper-S3"  # given once, remembered
    log = result["logs"][0]
    # the analysis alone, declined at the prompt: the profile keeps its range
    again = run_kneeaan(home, "calibrate", "rom", "--subject", "R3", "--from-log", log,
                        "--margin-deg", "5", stdin="n\n")
    assert again.code == 0, again.stderr
    assert ProfileStore(home).load_subject("R3").rom == profile.rom
    # the session finds the virtual subject in the profile and holds the exercise to the ROM
    ok = run_kneeaan(home, "session", "--subject", "R3", "--mode", "pd", "--duration", "1",
                     "--fast", "--json")
    assert ok.code == 0, ok.stderr
    outside = run_kneeaan(home, "session", "--subject", "R3", "--mode", "pd", "--fast",
                          "--rom-deg", "3:60")
    assert_one_line_error(outside, mentions="measured range of motion")


def test_calibrate_all_without_a_virtual_subject_fails_before_the_exo_step(home):
    device_logs = sorted((home / "device").rglob("*.h5"))
    done = run_kneeaan(home, "calibrate", "all", "--subject", "BARE", "--yes")
    assert_one_line_error(done, mentions="--virtual-subject")
    assert_no_traceback(done)
    assert sorted((home / "device").rglob("*.h5")) == device_logs
