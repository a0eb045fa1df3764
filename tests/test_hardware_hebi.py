"""HEBI actuator backend, driven through hebi-py's imitation group (no hardware)."""

import contextlib
import io
import math
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy import signal

with contextlib.redirect_stdout(io.StringIO()):  # hebi prints a pynput notice on stdout
    import hebi

from kneeaan.errors import ConfigError, DataError, NotCalibratedError
from kneeaan.hardware.base import Actuator, Backend
from kneeaan.hardware.common import DeviceNotFoundError
from kneeaan.hardware.factory import make_backend
from kneeaan.hardware.hebi import (
    HebiActuator,
    HebiSettings,
    JointCalibration,
    calibrate_joint,
    device_fault_from_states,
    joint_calibration_from_positions,
)

RATE_HZ = 500.0
SETTINGS = HebiSettings(family="kneeaan-test", name="knee", lookup_timeout_s=0.3)
#: Actuator position 1.0 rad with the shank hanging, position decreasing in extension.
CALIBRATION = JointCalibration(zero_offset_rad=1.0, direction=-1, travel_rad=1.0)


class RecordingGroup:
    """A real imitation group that also keeps every settings command it was sent, and can
    be 'unplugged' (no more feedback), as a pulled Ethernet cable would."""

    def __init__(self, group):
        object.__setattr__(self, "_group", group)
        object.__setattr__(self, "acknowledged", [])
        object.__setattr__(self, "unplugged", False)

    def __getattr__(self, name):
        return getattr(self._group, name)

    def __setattr__(self, name, value):
        if name == "unplugged":
            object.__setattr__(self, name, value)
        else:
            setattr(self._group, name, value)

    def send_command_with_acknowledgement(self, cmd, timeout_ms=None):
        self.acknowledged.append({
            f: float(getattr(cmd, f)[0]) for f in
            ("effort_limit_min", "effort_limit_max", "position_limit_min",
             "position_limit_max", "effort")
        })
        return self._group.send_command_with_acknowledgement(cmd, timeout_ms=timeout_ms)

    def get_next_feedback(self, timeout_ms=None, reuse_fbk=None):
        if self.unplugged:
            return None
        return self._group.get_next_feedback(timeout_ms=timeout_ms, reuse_fbk=reuse_fbk)


def _world_moves_joint(group, position_rad, velocity_rad_s=0.0):
    """Make the imitation module report a position/velocity (the leg moved)."""
    cmd = hebi.GroupCommand(1)
    cmd.position = position_rad
    cmd.velocity = velocity_rad_s
    group.send_command(cmd)


def _group_feedback(group):
    return group.get_next_feedback(timeout_ms=100)


@pytest.fixture
def opened():
    group = RecordingGroup(hebi.util.create_imitation_group(1))
    actuator = HebiActuator(SETTINGS, CALIBRATION, control_rate_hz=RATE_HZ,
                            theta_limits_rad=(0.0, 1.4), torque_limit_nm=20.0, group=group)
    actuator.open()
    yield actuator, group
    actuator.close()


def test_open_sets_feedback_rate_command_lifetime_and_firmware_limits(opened):
    actuator, group = opened
    assert isinstance(actuator, Actuator)
    assert group.feedback_frequency == RATE_HZ
    assert group.command_lifetime == 50  # ms, from command_lifetime_s = 0.05
    limits = group.acknowledged[0]
    # effort: the smaller of the device's 25 N·m and the subject's 20 N·m
    assert limits["effort_limit_min"] == -20.0 and limits["effort_limit_max"] == 20.0
    assert actuator.torque_limit_nm == 20.0
    # θ ∈ [0, 1.4] widened by 0.15 rad → position = 1 − θ ∈ [1 − 1.55, 1 + 0.15]
    assert limits["position_limit_min"] == pytest.approx(-0.55, abs=1e-6)
    assert limits["position_limit_max"] == pytest.approx(1.15, abs=1e-6)


def test_torque_commands_reach_the_group_with_direction_and_clamp(opened):
    actuator, group = opened
    for tau, sent in ((3.0, -3.0), (-7.5, 7.5), (40.0, -20.0), (-40.0, 20.0), (math.nan, 0.0)):
        actuator.command_torque(tau)
        fbk = _group_feedback(group)
        assert float(fbk.effort_command[0]) == pytest.approx(sent)
        # the imitation module 'measures' what it was commanded: τe comes back signed
        reading = actuator.read()
        assert reading.tau_e_measured == pytest.approx(-sent)


def test_feedback_maps_position_and_velocity_to_the_joint(opened):
    actuator, group = opened
    _world_moves_joint(group, 0.3, velocity_rad_s=-0.8)
    time.sleep(0.005)
    reading = actuator.read()
    assert reading.theta == pytest.approx(0.7, abs=1e-6)  # −(0.3 − 1.0)
    assert reading.device_fault is None  # the imitation reports no M-stop/limit states
    assert reading.t_s >= 0.0


def test_velocity_is_first_order_5hz_lowpassed():
    group = hebi.util.create_imitation_group(1)
    actuator = HebiActuator(SETTINGS, CALIBRATION, control_rate_hz=RATE_HZ, group=group)
    actuator.open()
    velocities = np.r_[np.zeros(1), np.full(60, 1.0), np.full(40, -0.5)]
    got = []
    for v in velocities:
        _world_moves_joint(group, 0.5, velocity_rad_s=-v)  # direction −1: θ̇ = v
        got.append(actuator.read().theta_dot)
    actuator.close()
    b, a = signal.butter(1, 5.0, fs=RATE_HZ)
    expected = signal.lfilter(b, a, velocities, zi=signal.lfilter_zi(b, a) * velocities[0])[0]
    np.testing.assert_allclose(got, expected, atol=1e-6)
    # one time constant (1/(2π·5) s ≈ 16 ticks) after the step: ≈ 63 %
    assert 0.55 < got[1 + 16] < 0.72


def test_unplugged_module_reads_stale(opened):
    actuator, group = opened
    assert actuator.read().device_fault is None
    group.unplugged = True
    time.sleep(SETTINGS.feedback_stale_s * 1.5)
    reading = actuator.read()
    assert reading.device_fault == "stale"


@pytest.mark.parametrize(
    ("states", "fault"),
    [
        ({"mstop": 0}, "m-stop"),  # Triggered
        ({"mstop": 1}, None),  # NotTriggered
        ({"temperature": 1}, "temperature"),  # Critical: output being limited
        ({"temperature": 3}, "temperature"),  # ExceedMaxBoard: output disabled
        ({"temperature": 0}, None),
        ({"position_limit": 0}, "position-limit"),
        ({"position_limit": 1}, "position-limit"),
        ({"position_limit": 2}, None),  # Inside
        ({"position_limit": 3}, "position-limit"),
        ({"position_limit": 4}, "position-limit"),
        ({"position_limit": 5}, None),  # Uninitialized
        ({"effort_limit": 4}, "effort-limit"),
        ({"effort_limit": 3}, None),  # near the limit: the firmware only limits
        ({"mstop": 0, "temperature": 2, "position_limit": 4}, "m-stop"),
        ({"temperature": 2, "position_limit": 4}, "temperature"),
        ({}, None),  # nothing reported (imitation group)
    ],
)
def test_device_states_map_to_faults(states, fault):
    full = {"mstop": None, "temperature": None, "position_limit": None, "effort_limit": None}
    assert device_fault_from_states(**(full | states)) == fault


def test_close_relaxes_and_stops_feedback():
    group = hebi.util.create_imitation_group(1)
    actuator = HebiActuator(SETTINGS, CALIBRATION, control_rate_hz=RATE_HZ, group=group)
    actuator.open()
    actuator.command_torque(5.0)
    actuator.close()
    assert float(_group_feedback(group).effort_command[0]) == 0.0
    assert group.feedback_frequency == 0.0


def test_zero_calibration_recovers_offset_and_direction():
    group = hebi.util.create_imitation_group(1)
    poses = iter([2.10, 1.25])  # hanging at 2.10 rad, extension lowers the position

    def operator(_instruction):
        _world_moves_joint(group, next(poses))

    result = calibrate_joint(group, operator, duration_s=0.1)
    assert result.zero_offset_rad == pytest.approx(2.10, abs=1e-6)
    assert result.direction == -1
    assert result.travel_rad == pytest.approx(0.85, abs=1e-6)
    assert result.theta_from_position(1.25) == pytest.approx(0.85, abs=1e-6)


def test_zero_calibration_refuses_too_little_travel_or_a_moving_shank():
    with pytest.raises(DataError, match="lifted only 0.100 rad"):
        joint_calibration_from_positions(np.full(50, 0.5), np.full(50, 0.6))
    rng = np.random.default_rng(0)
    with pytest.raises(DataError, match="moved while hanging"):
        joint_calibration_from_positions(0.5 + 0.1 * rng.standard_normal(50), np.full(50, 1.5))
    with pytest.raises(DataError, match="no actuator position"):
        joint_calibration_from_positions(np.full(5, np.nan), np.full(5, 1.0))


def test_factory_builds_hebi_backend_on_a_group():
    group = hebi.util.create_imitation_group(1)
    backend = make_backend("hebi", "sim", hebi=SETTINGS.model_dump(),
                           joint=CALIBRATION.model_dump(), hebi_group=group)
    assert isinstance(backend, Backend)
    backend.open()
    try:
        backend.actuator.command_torque(2.0)
        assert float(_group_feedback(group).effort_command[0]) == -2.0
        time.sleep(0.02)
        chunk = backend.emg.read()  # simulated relaxed EMG at wall-clock pace
        assert chunk.samples_mv.shape[1] == 2 and len(chunk.t_s) >= 20
        assert backend.ground_truth() is None
    finally:
        backend.close()
    assert float(_group_feedback(group).effort_command[0]) == 0.0


def test_factory_needs_settings_and_calibration_for_hebi():
    with pytest.raises(ConfigError, match="hebi.family"):
        make_backend("hebi", "sim", joint=CALIBRATION)
    with pytest.raises(NotCalibratedError, match="zero angle"):
        make_backend("hebi", "sim", hebi=SETTINGS)
    with pytest.raises(ConfigError, match="Allowed values are 'sim' and 'hebi'"):
        make_backend("hebl", "sim")
    with pytest.raises(ConfigError, match="hebi settings: name"):
        make_backend("hebi", "sim", hebi={"family": "x"}, joint=CALIBRATION)


def test_missing_actuator_is_a_clear_exit_2_error():
    backend = make_backend("hebi", "sim", hebi=SETTINGS, joint=CALIBRATION)
    t0 = time.monotonic()
    with pytest.raises(DeviceNotFoundError, match="family='kneeaan-test' name='knee' not found") \
            as err:
        backend.open()
    assert err.value.exit_code == 2
    assert time.monotonic() - t0 < 3.0  # the 0.3 s lookup timeout, not forever


def test_missing_actuator_via_cli_exits_2_with_one_line():
    proc = subprocess.run(
        [sys.executable, "-m", "kneeaan", "devices", "--family", "kneeaan-test",
         "--name", "knee", "--timeout", "0.2"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "family='kneeaan-test' name='knee' not found" in lines[0]
    assert "Traceback" not in proc.stderr
