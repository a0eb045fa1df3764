"""``kneeaan session --backend hebi``: the device profile's actuator and joint calibration
reach the HEBI backend through ``BackendSpec.options``, overridable per session.

The actuator is hebi-py's imitation group: the session's own path (profile → law
configuration → backend options → ``make_backend``) runs up to the backend, which is then
built on the imitation group and driven by the controller's ``RealtimeLoop``.
"""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
import tomllib
from datetime import UTC, datetime

import numpy as np
import pytest

with contextlib.redirect_stdout(io.StringIO()):  # hebi prints a pynput notice on stdout
    import hebi

from cli_run import run_cli

from kneeaan.control.realtime import Channel, ControllerSpec, RealtimeLoop, build_law
from kneeaan.errors import ConfigError, NotCalibratedError
from kneeaan.hardware.factory import make_backend
from kneeaan.storage import (
    DeviceProfile,
    EmgStreamProfile,
    HebiActuatorProfile,
    ProfileStore,
)
from kneeaan.workflows.session import (
    DeviceSelection,
    SessionRequest,
    backend_options,
    run_subject_session,
)

ZERO_RAD, DIRECTION = 1.0, -1  # actuator at 1.0 rad with the shank hanging, − = extension
THETA_RAD = 0.7


def _rig_profile(device: DeviceProfile, **hebi) -> DeviceProfile:
    return device.model_copy(update={
        "zero_offset_rad": ZERO_RAD, "direction": DIRECTION, "joint_travel_rad": 0.9,
        "joint_calibrated_at": datetime(2026, 1, 5, 9, 30, tzinfo=UTC),
        "torque_limit_nm": 18.0,
        "hebi": HebiActuatorProfile(family="kneeaan-test", name="knee",
                                    command_lifetime_s=0.03, lookup_timeout_s=0.3, **hebi),
    })


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    root = tmp_path_factory.mktemp("home")
    assert run_cli(root, "subject", "new", "S1", "--from-virtual", "paper-S1") == 0
    store = ProfileStore(root)
    store.save_device(_rig_profile(store.load_device(missing_ok=True)))
    return root


class _HeldLeg:
    """The imitation group with the leg held still at θ = 0.7 rad by the world.

    An imitation module reports only what it was last commanded, so every command the
    actuator sends goes on with the position and velocity the world imposes; its effort
    (what the controller commanded) goes on unchanged and comes back as the measured one.
    """

    position_rad = ZERO_RAD + DIRECTION * THETA_RAD

    def __init__(self, group):
        object.__setattr__(self, "_group", group)
        self.send_command(hebi.GroupCommand(1))

    def __getattr__(self, name):
        return getattr(self._group, name)

    def __setattr__(self, name, value):
        setattr(self._group, name, value)

    def send_command(self, cmd):
        world = hebi.GroupCommand(1)
        world.effort = cmd.effort
        world.position = self.position_rad
        world.velocity = 0.0
        return self._group.send_command(world)


class _ImitationRunner:
    """A ``session_runner`` that builds the session's backend on an imitation group and runs
    the controller's loop on it in this process (paced, no real-time priority)."""

    def __init__(self):
        self.group = _HeldLeg(hebi.util.create_imitation_group(1))
        self.spec = None
        self.opened = {}

    def __call__(self, plan, *, law_config, log_path, attrs, backend, loop, sim_attrs,
                 on_update, handle_signals):
        self.spec = backend
        spec = ControllerSpec(law=law_config.model_dump(mode="json"), backend=backend,
                              plan=plan, loop=loop.model_copy(
                                  update={"realtime_priority": 0, "cpu": None,
                                          "burst_count": 26}))
        law = build_law(spec.law, paced=True)
        device = make_backend(spec.backend, hebi_group=self.group)
        channel = Channel.create(round(spec.loop.ring_seconds * spec.loop.rate_hz))
        device.open()
        try:
            self.opened = {"feedback_frequency": self.group.feedback_frequency,
                           "command_lifetime_ms": self.group.command_lifetime,
                           "torque_limit_nm": device.actuator.torque_limit_nm,
                           "position_limits": device.actuator.firmware_position_limits_rad()}
            channel.status["supervisor_beat_ns"] = 2**62  # this process is the supervisor
            RealtimeLoop(spec, law, device, channel).run()
            records = channel.records.drain()
            fbk = self.group.get_next_feedback(timeout_ms=100)
            self.last_effort_command = float(fbk.effort_command[0])
        finally:
            device.close()
            channel.close()
        return records


def test_session_drives_the_profiles_actuator_through_the_backend_options(home):
    runner = _ImitationRunner()
    request = SessionRequest(subject_id="S1", mode="pd", duration_s=0.5, backend="hebi",
                             emg="sim")
    records = run_subject_session(home, request, session_runner=runner,
                                  handle_signals=False)
    options = runner.spec.options
    assert options["hebi"] == {"family": "kneeaan-test", "name": "knee", "model": "X8-9",
                               "command_lifetime_s": 0.03, "lookup_timeout_s": 0.3}
    assert options["joint"] == {"zero_offset_rad": ZERO_RAD, "direction": DIRECTION,
                                "travel_rad": 0.9, "calibrated_at": "2026-01-05T09:30:00+00:00"}
    # the actuator's own settings: feedback at the control rate, the profile's command
    # lifetime, firmware effort limit = the device's 18 N·m, position limits from the
    # joint range (0..1.4 rad + 0.15 rad margin) through the zero calibration
    assert runner.opened["feedback_frequency"] == 500.0
    assert runner.opened["command_lifetime_ms"] == 30
    assert runner.opened["torque_limit_nm"] == 18.0
    lo, hi = runner.opened["position_limits"]
    assert (lo, hi) == pytest.approx((ZERO_RAD - 1.55, ZERO_RAD + 0.15))
    # the loop read the joint through the calibration (the module sits at position 0.3 →
    # θ = −(0.3 − 1.0) = 0.7 rad) and its torques reached the group
    assert len(records) >= 250
    np.testing.assert_allclose(records["theta"], THETA_RAD, atol=1e-9)
    tau = records["tau_e"]
    assert np.abs(tau).max() > 1.0 and np.abs(tau).max() <= 18.0
    assert runner.last_effort_command == pytest.approx(DIRECTION * tau[-1])
    measured = records["tau_e_measured"][10:]  # the imitation module measures its command
    commanded = tau[:len(tau)]
    hits = [np.any(np.isclose(m, commanded[max(0, i + 10 - 5):i + 11], atol=1e-9))
            for i, m in enumerate(measured)]
    assert np.mean(hits) > 0.9


def test_per_session_selection_overrides_the_profile(home):
    device = ProfileStore(home).load_device()
    from kneeaan.control.law import law_config_from_profiles

    cfg = law_config_from_profiles(ProfileStore(home).load_subject("S1"), device, mode="pd")
    options = backend_options("hebi", "lsl", device, cfg,
                              DeviceSelection(hebi_name="knee-2", lsl_type="EEG"))
    assert options["hebi"]["family"] == "kneeaan-test"  # from the profile
    assert options["hebi"]["name"] == "knee-2"  # from the command line
    assert options["hebi"]["command_lifetime_s"] == 0.03
    # no stream in the profile: the given selector alone selects
    assert (options["lsl"]["name"], options["lsl"]["type"]) == (None, "EEG")
    device = device.model_copy(update={"emg_stream": EmgStreamProfile(
        name="tmsi", type="EEG", channels=(3, "BF"), unit="uV")})
    options = backend_options("sim", "lsl", device, cfg, DeviceSelection(lsl_source_id="t-1"))
    lsl = options["lsl"]
    assert (lsl["name"], lsl["type"], lsl["source_id"]) == (None, None, "t-1")
    assert (lsl["channels"], lsl["unit"]) == ([3, "BF"], "uV")  # kept from the profile
    assert "hebi" not in options and "joint" not in options
    assert backend_options("sim", "lsl", DeviceProfile(), cfg)["lsl"]["type"] == "EMG"


def test_missing_family_name_or_zero_calibration_is_refused(home):
    from kneeaan.control.law import law_config_from_profiles

    store = ProfileStore(home)
    cfg = law_config_from_profiles(store.load_subject("S1"), store.load_device(), mode="pd")
    with pytest.raises(ConfigError, match="--hebi-family and --hebi-name"):
        backend_options("hebi", "sim", DeviceProfile(), cfg)
    with pytest.raises(NotCalibratedError, match="kneeaan devices zero"):
        backend_options("hebi", "sim", DeviceProfile(), cfg,
                        DeviceSelection(hebi_family="f", hebi_name="n"))
    with pytest.raises(ConfigError, match="need --backend hebi"):
        backend_options("sim", "sim", DeviceProfile(), cfg, DeviceSelection(hebi_name="n"))
    with pytest.raises(ConfigError, match="need --emg lsl"):
        backend_options("sim", "sim", DeviceProfile(), cfg, DeviceSelection(lsl_name="n"))


def test_device_profile_round_trip_and_version_1_files(tmp_path):
    store = ProfileStore(tmp_path)
    device = _rig_profile(DeviceProfile()).model_copy(update={
        "emg_stream": EmgStreamProfile(name="tmsi", channels=("VM", 1), scale_to_mv=1e-3)})
    path = store.save_device(device)
    assert store.load_device() == device
    text = tomllib.loads(path.read_text())
    assert text["schema_version"] == 2 and text["hebi"]["family"] == "kneeaan-test"
    assert "type" not in text["emg_stream"]  # not given: not written, and not selecting
    assert store.load_device().emg_stream.type is None
    # a file of schema version 1 (before hebi/emg_stream/joint_*) still loads
    path.write_text('schema_version = 1\ndevice_id = "default"\nzero_offset_rad = 0.3\n'
                    'direction = -1\ntorque_limit_nm = 20.0\ntheta_bounds = [0.0, 1.3]\n')
    old = store.load_device()
    assert (old.schema_version, old.zero_offset_rad, old.direction) == (2, 0.3, -1)
    assert old.hebi is None and old.emg_stream is None and old.joint_calibrated_at is None
    with pytest.raises(ValueError, match="at least one of name, type and source_id"):
        EmgStreamProfile(channels=(0, 1))
    with pytest.raises(ValueError, match="command_lifetime_s"):
        HebiActuatorProfile(family="f", name="n", command_lifetime_s=5.0)


@pytest.mark.parametrize("args, needle", [
    (["--hebi-family", "x"], "--backend hebi"),
    (["--lsl-name", "x"], "--emg lsl"),
    (["--on-emg-fault", "ignore"], "--on-emg-fault"),
    (["--backend", "hebi", "--hebi-name", ""], "--hebi-name"),
])
def test_bad_device_options_exit_2_with_one_line(home, capsys, args, needle):
    before = sorted(home.rglob("*.h5"))
    assert run_cli(home, "session", "--subject", "S1", "--mode", "pd", "--json", *args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert json.loads(captured.out) == {"error": lines[0].removeprefix("kneeaan: error: "),
                                        "exit_code": 2}
    assert len(lines) == 1, captured.err
    assert needle in lines[0] and "Traceback" not in captured.err
    assert sorted(home.rglob("*.h5")) == before


def test_hebi_without_family_and_name_exits_2(tmp_path, capsys):
    assert run_cli(tmp_path, "subject", "new", "S1", "--from-virtual", "paper-S1") == 0
    capsys.readouterr()
    assert run_cli(tmp_path, "session", "--subject", "S1", "--mode", "pd", "--backend",
                    "hebi", "--json") == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--hebi-family and --hebi-name" in lines[0]


def test_absent_actuator_exits_2_with_one_line_and_no_log(home):
    proc = subprocess.run(
        [sys.executable, "-m", "kneeaan", "--home", str(home), "session", "--subject", "S1",
         "--mode", "pd", "--backend", "hebi", "--hebi-family", "kneeaan-absent", "--json"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "family='kneeaan-absent' name='knee' not found" in lines[0]
    assert json.loads(proc.stdout)["exit_code"] == 2 and not list(home.rglob("*.h5"))


def test_zero_calibration_stores_the_joint_and_the_actuator():
    from kneeaan.cli.devices import device_after_zero
    from kneeaan.hardware.hebi import JointCalibration

    result = JointCalibration(zero_offset_rad=2.1, direction=-1, travel_rad=0.85,
                              calibrated_at="2026-02-01T10:00:00+00:00")
    kept = HebiActuatorProfile(family="Knee", name="X8-9", command_lifetime_s=0.02)
    device = device_after_zero(DeviceProfile(hebi=kept), result, "Knee", "X8-9")
    assert device.hebi == kept  # same actuator: its settings stay
    assert JointCalibration(**device.joint_calibration()) == result
    other = device_after_zero(device, result, "Knee", "spare")
    assert other.hebi == HebiActuatorProfile(family="Knee", name="spare")  # defaults again


def test_calibration_on_hebi_uses_the_profiles_actuator(home):
    """``kneeaan calibrate exo --backend hebi`` looks up the profile's actuator: absent here,
    so exit 2 naming it, with no trial logged."""
    proc = subprocess.run(
        [sys.executable, "-m", "kneeaan", "--home", str(home), "calibrate", "exo",
         "--backend", "hebi", "--yes", "--json"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert json.loads(proc.stdout)["exit_code"] == 2 and "Traceback" not in proc.stderr
    assert "family='kneeaan-test' name='knee' not found" in proc.stderr.strip().splitlines()[-1]
    assert not list(home.rglob("*.h5"))
