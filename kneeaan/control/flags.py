"""Per-tick status bits logged in ``/control/flags`` (uint32)."""

from enum import IntFlag


class Flag(IntFlag):
    """What happened in one control tick. Several bits may be set at once."""

    TORQUE_CLAMPED = 1 << 0  # τe clamped to the device/subject limit
    NONFINITE_TORQUE = 1 << 1  # the law produced a non-finite τe
    STATE_LIMIT = 1 << 2  # θ or θ̇ beyond limits + margin
    EMG_FAULT = 1 << 3  # EMG stale/flat/saturated/non-finite: HTE off (τ̂h = 0)
    MPC_FAILURE = 1 << 4  # the solver failed or returned non-finite values
    MPC_FALLBACK = 1 << 5  # τe taken from the shifted previous plan
    OVERRUN = 1 << 6  # the tick's compute time exceeded its budget
    SAFE_STOP = 1 << 7  # safe stop in progress (τe ramping to the safe torque)
    SOFT_START = 1 << 8  # soft start ramp active
    HALTED = 1 << 9  # reference halted (μS > R_th)
    DEVICE_FAULT = 1 << 10  # the actuator reported a fault
    ESTOP = 1 << 11  # e-stop / Ctrl-C / SIGTERM received
    HEARTBEAT_LOST = 1 << 12  # the supervisor's heartbeat is missing
    LATE = 1 << 13  # the tick started late by more than the lateness tolerance
    ENCODER_FAULT = 1 << 14  # non-finite joint angle or velocity
