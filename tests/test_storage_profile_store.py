"""ProfileStore: TOML round trips, one-line errors, atomic writes, backups, session paths."""

import os
import subprocess
import sys
import textwrap
import tomllib

import pytest

from kneeaan.errors import ProfileError
from kneeaan.model import KneeParams
from kneeaan.storage import (
    DeviceProfile,
    ExoCalibration,
    HteCalibration,
    LimbCalibration,
    ProfileStore,
    Provenance,
    SubjectProfile,
)
from kneeaan.storage import profile_store as profile_store_module


def calibrated_profile(subject_id="S1", weight_kg=70.0):
    prov = Provenance(source="identified", logs=("x.h5",),
                      extra={"n_trials": 5, "cutoff_hz": 5.0, "repeated": True, "rms": (1.0, 2.0)})
    profile = SubjectProfile(subject_id=subject_id, sex="female", age_years=30.5,
                             height_cm=165.0, weight_kg=weight_kg)
    profile = profile.with_limb(LimbCalibration(
        inertia=0.3, damping=0.15, gravity_torque=10.0, combined=KneeParams(0.3377, 0.1707, 11.7),
        rmse_nm=1.47, provenance=prov))
    profile = profile.with_limb(LimbCalibration(
        inertia=0.31, damping=0.16, gravity_torque=10.1, rmse_nm=1.3, provenance=prov))
    return profile.with_hte(HteCalibration(
        b0=0.181, a1=206.2, a2=-90.5, lead_s=-0.065, rmse_nm=2.82, nrmse=0.0695,
        accuracy=0.9305, envelope_lowpass_hz=2.0, provenance=prov))


def test_subject_round_trip_is_exact(tmp_path):
    store = ProfileStore(tmp_path)
    profile = calibrated_profile()
    path = store.save_subject(profile)
    assert path == tmp_path / "subjects" / "S1" / "profile.toml"
    assert store.load_subject("S1") == profile
    data = tomllib.loads(path.read_text())
    assert "virtual_subject" not in data  # None values are omitted
    assert data["limb"]["provenance"]["extra"]["n_trials"] == 5
    assert store.list_subjects() == ["S1"]


def test_device_round_trip_and_missing(tmp_path):
    store = ProfileStore(tmp_path)
    with pytest.raises(ProfileError, match="no device profile.*calibrate exo"):
        store.load_device()
    assert store.load_device(missing_ok=True) == DeviceProfile()
    device = DeviceProfile(direction=-1, zero_offset_rad=0.12).with_exo(ExoCalibration(
        params=KneeParams(0.0377, 0.0207, 1.7536), rmse_nm=0.1, condition_number=40.0,
        residual_rms_nm=[{"frequency_hz": f, "rms_nm": 0.1 * f} for f in (0.1, 0.25, 1.0)],
        provenance=Provenance(source="identified")))
    assert store.save_device(device) == tmp_path / "device" / "profile.toml"
    assert store.load_device() == device


def test_existing_id_is_refused_and_nothing_is_written(tmp_path):
    store = ProfileStore(tmp_path)
    path = store.save_subject(calibrated_profile(weight_kg=70.0))
    before = path.read_bytes()
    with pytest.raises(ProfileError, match="already exists; nothing was written"):
        store.save_subject(calibrated_profile(weight_kg=80.0))
    assert path.read_bytes() == before
    assert store.backups("S1") == []


def test_overwrites_keep_every_previous_version_as_backup(tmp_path):
    store = ProfileStore(tmp_path)
    path = store.save_subject(calibrated_profile(weight_kg=70.0))
    versions = [path.read_bytes()]
    for weight in (71.0, 72.0, 73.0):
        store.save_subject(calibrated_profile(weight_kg=weight), overwrite=True)
        versions.append(path.read_bytes())
    backups = store.backups("S1")
    assert [b.read_bytes() for b in backups] == versions[:-1]  # oldest first, none lost
    assert store.load_subject("S1").weight_kg == 73.0
    assert store.list_subjects() == ["S1"]


def test_load_errors_name_file_and_field(tmp_path):
    store = ProfileStore(tmp_path)
    with pytest.raises(ProfileError, match=r"subjects/S1/profile.toml: no profile.*subject new S1"):
        store.load_subject("S1")
    path = store.save_subject(calibrated_profile())
    text = path.read_text()

    path.write_text(text.replace("weight_kg = 70.0", "weight_kg = -3.0"))
    with pytest.raises(ProfileError) as info:
        store.load_subject("S1")
    message = str(info.value)
    assert str(path) in message and "weight_kg" in message and "-3.0" in message
    assert "\n" not in message

    path.write_text(text.replace('mode = "aan"', 'mode = "turbo"'))
    with pytest.raises(ProfileError, match=r"controller\.mode.*'aan'.*turbo"):
        store.load_subject("S1")

    path.write_text(text + "\nthis is = = not toml\n")
    with pytest.raises(ProfileError, match=r"not valid TOML.*line"):
        store.load_subject("S1")

    path.write_text(text.replace('subject_id = "S1"', 'subject_id = "S2"'))
    with pytest.raises(ProfileError, match="subject_id: the file says 'S2'"):
        store.load_subject("S1")


@pytest.mark.parametrize("bad_id", ["../x", "/etc", "a/../b", "..", ""])
def test_path_tricks_never_leave_the_data_root(tmp_path, bad_id):
    store = ProfileStore(tmp_path / "home")
    with pytest.raises(ProfileError, match="Invalid subject ID"):
        store.subject_profile_path(bad_id)
    with pytest.raises(ProfileError, match="Invalid subject ID"):
        store.load_subject(bad_id)
    with pytest.raises(ProfileError, match="Invalid session label"):
        store.new_session_path("S1", "../evil")
    assert not (tmp_path / "home").exists()


def test_failed_rename_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    store = ProfileStore(tmp_path)
    path = store.save_subject(calibrated_profile(weight_kg=70.0))
    before = path.read_bytes()

    def failing_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(profile_store_module.os, "replace", failing_replace)
    with pytest.raises(OSError, match="No space"):
        store.save_subject(calibrated_profile(weight_kg=90.0), overwrite=True)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert not list(path.parent.glob(".*.tmp"))


def test_crash_between_temp_file_and_rename_leaves_the_old_profile(tmp_path):
    """A process killed (SIGKILL) after writing the temp file but before the rename."""
    store = ProfileStore(tmp_path)
    path = store.save_subject(calibrated_profile(weight_kg=70.0))
    before = path.read_bytes()
    child = textwrap.dedent(f"""
        import os, signal
        from kneeaan.storage import ProfileStore, SubjectProfile
        store = ProfileStore({str(tmp_path)!r})
        old = store.load_subject("S1")
        new = SubjectProfile(**{{**dict(old), "weight_kg": 99.0}})
        real_replace = os.replace
        def crash_before_profile_rename(src, dst):
            if str(dst).endswith("profile.toml"):
                os.kill(os.getpid(), signal.SIGKILL)
            real_replace(src, dst)
        os.replace = crash_before_profile_rename
        store.save_subject(new, overwrite=True)
    """)
    result = subprocess.run([sys.executable, "-c", child], capture_output=True, timeout=60)
    assert result.returncode == -9, result.stderr.decode()
    assert path.read_bytes() == before
    assert store.load_subject("S1").weight_kg == 70.0
    temps = list(path.parent.glob(".profile.toml.*.tmp"))
    assert len(temps) == 1 and "weight_kg = 99.0" in temps[0].read_text()  # died mid-write
    assert [b.read_bytes() for b in store.backups("S1")] == [before]
    assert store.list_subjects() == ["S1"]


def test_new_session_paths_sort_by_time_and_never_collide(tmp_path):
    store = ProfileStore(tmp_path)
    paths = [store.new_session_path("S1", "aan-R") for _ in range(200)]
    assert len(set(paths)) == len(paths)
    assert sorted(paths) == paths
    assert all(p.parent == tmp_path / "subjects" / "S1" / "sessions" for p in paths)
    assert paths[0].name.endswith("Z-aan-R.h5")
    stamp = paths[0].name.split("-")[0]
    assert len(stamp) == len("20250101T120000_000000Z") and stamp[8] == "T"
    paths[-1].touch()
    labelled = store.new_session_path("S1", "exo-0.25Hz")
    assert labelled.name > paths[-1].name
    assert store.list_sessions("S1") == [paths[-1]]


def test_atomic_write_creates_directories_and_is_fsynced(tmp_path):
    target = tmp_path / "a" / "b" / "file.toml"
    profile_store_module.atomic_write_bytes(target, b"x = 1\n")
    assert target.read_bytes() == b"x = 1\n"
    assert os.listdir(target.parent) == ["file.toml"]
