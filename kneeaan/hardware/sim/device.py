"""The simulated exoskeleton: plant, end stops, actuator and joint sensors.

The plant is ``kneeaan.model`` (exoskeleton + limb parameters superposed) integrated with
``rk4_step`` at ``substeps`` RK4 steps per control tick; the mechanical end stops are stiff
one-sided spring–dampers evaluated at every sub-step. The whole tick is one compiled
casadi function built from ``rk4_step``, so the simulator runs the model the MPC uses.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from scipy import signal

from kneeaan.hardware.base import JointFeedback
from kneeaan.hardware.sim.fluctuation import NormalStream
from kneeaan.hardware.sim.scalar import clamp
from kneeaan.hardware.sim.settings import SimulatorSettings
from kneeaan.limits import SIMULATOR
from kneeaan.model import KneeParams, rk4_step

#: The paper's exoskeleton (table "Human and Exoskeleton System Identified Parameters").
PAPER_EXO = KneeParams(0.0377, 0.0207, 1.7536)


def end_stop_torque(theta, theta_dot, settings: SimulatorSettings):
    """Torque of the mechanical end stops, N·m (numpy or casadi values).

    Zero between the stops; beyond one, a spring–damper pushing back that never pulls.
    """
    k = settings.end_stop_stiffness_nm_per_rad
    d = settings.end_stop_damping_nm_s_per_rad
    below = settings.theta_min_rad - theta
    above = theta - settings.theta_max_rad
    if isinstance(theta, ca.SX | ca.MX):
        push_up = ca.if_else(below > 0, ca.fmax(0, k * below - d * theta_dot), 0)
        push_down = ca.if_else(above > 0, ca.fmax(0, k * above + d * theta_dot), 0)
    else:
        push_up = np.where(below > 0, np.maximum(0, k * below - d * theta_dot), 0.0)
        push_down = np.where(above > 0, np.maximum(0, k * above + d * theta_dot), 0.0)
    return push_up - push_down


class Plant:
    """Knee + exoskeleton dynamics over one control tick.

    Parameters
    ----------
    params : KneeParams
        Total parameters (``PAPER_EXO`` or ``PAPER_EXO + subject.limb_params()``).
    settings : SimulatorSettings
        Tick length, sub-steps and end stops.
    """

    def __init__(self, params: KneeParams, settings: SimulatorSettings) -> None:
        self.params = params
        x = ca.SX.sym("x", 2)
        tau_e = ca.SX.sym("tau_e")
        tau_other = ca.SX.sym("tau_other")
        h = settings.dt_s / settings.substeps
        state = x
        for _ in range(settings.substeps):
            stop = end_stop_torque(state[0], state[1], settings)
            state = rk4_step(state, tau_e, tau_other + stop, params, h, 1)
        self._function = ca.Function("sim_plant_tick", [x, tau_e, tau_other], [state])
        # Evaluate through casadi's buffer interface: preallocated arrays, no conversions.
        self._x = np.zeros(2)
        self._tau_e = np.zeros(1)
        self._tau_other = np.zeros(1)
        self._x_next = np.zeros(2)
        self._buffer, self._trigger = self._function.buffer()
        self._buffer.set_arg(0, memoryview(self._x))
        self._buffer.set_arg(1, memoryview(self._tau_e))
        self._buffer.set_arg(2, memoryview(self._tau_other))
        self._buffer.set_res(0, memoryview(self._x_next))

    def step(self, theta: float, theta_dot: float, tau_e: float,
             tau_other: float) -> tuple[float, float]:
        """State ``(θ, θ̇)`` one tick later under torques held over the tick.

        Parameters
        ----------
        theta, theta_dot : float
            Angle (rad) and velocity (rad/s) now.
        tau_e : float
            Exoskeleton torque, N·m.
        tau_other : float
            Human plus external torque, N·m.
        """
        self._x[0] = theta
        self._x[1] = theta_dot
        self._tau_e[0] = tau_e
        self._tau_other[0] = tau_other
        self._trigger()
        theta_next, theta_dot_next = self._x_next.tolist()
        return theta_next, theta_dot_next


class JointSensors:
    """Encoder quantisation, velocity estimate and SEA torque measurement.

    The velocity is the difference quotient of the quantised angle through a first-order
    Butterworth low-pass (designed by scipy, run one sample per tick).

    Parameters
    ----------
    settings : SimulatorSettings
        Encoder resolution, velocity cut-off, torque noise and resolution.
    rng : numpy.random.Generator
        Source of the torque noise (owned by the sensors: see ``NormalStream``).
    theta0, theta_dot0 : float
        Joint angle (rad) and velocity (rad/s) at the start.
    """

    def __init__(
        self, settings: SimulatorSettings, rng: np.random.Generator, theta0: float,
        theta_dot0: float,
    ) -> None:
        self._torque_noise = NormalStream(rng)
        self._torque_noise_nm = settings.torque_noise_nm
        self._torque_resolution_nm = settings.torque_resolution_nm
        self._dt = settings.dt_s
        self._angle_step = 2 * math.pi / settings.encoder_counts_per_rev
        b, a = signal.butter(1, settings.velocity_cutoff_hz, fs=settings.timing.control_rate_hz)
        self._b0, self._b1, self._a1 = float(b[0]), float(b[1]), float(a[1])
        self._theta_prev = self.quantise_angle(theta0)
        self._raw_prev = theta_dot0
        self._filtered = theta_dot0

    def quantise_angle(self, theta: float) -> float:
        """The encoder's reading of a true angle, rad."""
        return round(theta / self._angle_step) * self._angle_step

    def sample(self, theta: float, tau_e_applied: float) -> tuple[float, float, float]:
        """Read the sensors once per tick.

        Returns
        -------
        theta_read, theta_dot_estimate, tau_e_measured : float
            rad, rad/s, N·m.
        """
        theta_q = self.quantise_angle(theta)
        raw = (theta_q - self._theta_prev) / self._dt
        self._filtered = self._b0 * raw + self._b1 * self._raw_prev - self._a1 * self._filtered
        self._theta_prev = theta_q
        self._raw_prev = raw
        tau = tau_e_applied + self._torque_noise_nm * self._torque_noise.draw()
        resolution = self._torque_resolution_nm
        if resolution > 0:
            tau = round(tau / resolution) * resolution
        return theta_q, self._filtered, tau


class SimActuator:
    """The simulated torque-controlled actuator (``kneeaan.hardware.base.Actuator``).

    Commands are clamped to the hard limit, never above the simulator's built-in ceiling
    (``kneeaan.limits.SIMULATOR``: the actuator saturates there whatever it is asked); a
    non-finite command is not applied (the actuator holds zero torque), as a drive rejects
    an invalid set-point.
    """

    def __init__(self, torque_limit_nm: float) -> None:
        self.torque_limit_nm = min(float(torque_limit_nm), SIMULATOR.torque_nm)
        self.tau_e_applied = 0.0
        self.feedback = JointFeedback(0.0, math.nan, math.nan, math.nan, None)

    def read(self) -> JointFeedback:
        """The newest feedback (sampled at the end of the last ``advance``)."""
        return self.feedback

    def command_torque(self, tau_e_nm: float) -> None:
        """Command τe, N·m; clamped to ±``torque_limit_nm``, zero if non-finite."""
        tau = float(tau_e_nm)
        if not math.isfinite(tau):
            tau = 0.0
        self.tau_e_applied = clamp(tau, -self.torque_limit_nm, self.torque_limit_nm)

    def relax(self) -> None:
        """Zero torque."""
        self.tau_e_applied = 0.0
