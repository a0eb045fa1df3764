"""``SimBackend``: the simulated rig behind the ``Backend`` protocol.

One call of ``advance(dt_s)`` is one control tick: the plant is integrated over the tick
under the commanded (clamped) torque, the human torque and any external push; then the
sensors are sampled, the virtual person reacts to what they saw and felt, the muscles
respond, and the EMG samples of the tick are synthesised with their exact times.
"""

from __future__ import annotations

import math

import numpy as np

from kneeaan.config import CONDITIONS
from kneeaan.errors import ConfigError, HardwareError, check_option
from kneeaan.hardware.base import EmgChunk, JointFeedback
from kneeaan.hardware.sim.behaviour import Behaviour
from kneeaan.hardware.sim.device import PAPER_EXO, JointSensors, Plant, SimActuator
from kneeaan.hardware.sim.emg_synth import EmgSynthesizer
from kneeaan.hardware.sim.faults import ScheduledFault, make_fault
from kneeaan.hardware.sim.fluctuation import SlowFluctuation
from kneeaan.hardware.sim.muscles import MuscleModel, emg_gains_mv
from kneeaan.hardware.sim.scalar import at_least
from kneeaan.hardware.sim.settings import SimulatorSettings
from kneeaan.hardware.sim.subjects import VirtualSubject

#: EMG channels of the simulator: 0 extensor (vastus medialis), 1 flexor (biceps femoris).
N_EMG_CHANNELS = 2


class SimEmgSource:
    """The simulated EMG amplifier stream (``kneeaan.hardware.base.EmgSource``)."""

    def __init__(self, rate_hz: float, stale_timeout_s: float) -> None:
        self.rate_hz = float(rate_hz)
        self.n_channels = N_EMG_CHANNELS
        self._stale_timeout_s = stale_timeout_s
        self._pending_t: list[np.ndarray] = []
        self._pending_x: list[np.ndarray] = []
        self._last_sample_t = 0.0
        self._now = 0.0

    def _deliver(self, t_s: np.ndarray, samples_mv: np.ndarray) -> None:
        self._pending_t.append(t_s)
        self._pending_x.append(samples_mv)
        self._last_sample_t = float(t_s[-1])

    def _set_clock(self, now_s: float) -> None:
        self._now = now_s

    def read(self) -> EmgChunk:
        """Every sample since the previous call; ``stale`` once none came for a while."""
        if self._pending_t:
            if len(self._pending_t) == 1:
                t, x = self._pending_t[0], self._pending_x[0]
            else:
                t, x = np.concatenate(self._pending_t), np.concatenate(self._pending_x)
            self._pending_t.clear()
            self._pending_x.clear()
            return EmgChunk(t, x, False)
        stale = self._now - self._last_sample_t > self._stale_timeout_s
        return EmgChunk(np.empty(0), np.empty((0, self.n_channels)), stale)


class SimBackend:
    """The simulated exoskeleton with a virtual subject (``kneeaan.hardware.base.Backend``).

    Parameters
    ----------
    settings : SimulatorSettings
        Device, sensors, EMG amplifier, initial state.
    subject : VirtualSubject or None
        The person attached; None = the exoskeleton alone (for exoskeleton identification:
        no limb, no human torque, the EMG shows only noise).
    condition : str
        Involvement condition ``R``, ``EA``, ``ER``, ``FA`` or ``FR``.
    seed : int
        Seed of every random process (EMG, sensor noise, effort fluctuation): the same
        seed and inputs give bit-identical outputs.
    """

    name = "sim"

    def __init__(
        self,
        settings: SimulatorSettings = SimulatorSettings(),
        subject: VirtualSubject | None = None,
        condition: str = "R",
        seed: int = 0,
    ) -> None:
        check_option("condition", condition, CONDITIONS)
        self.settings = settings
        self.subject = subject
        self.condition = condition
        self.seed = int(seed)
        dt = settings.dt_s
        self._dt = dt  # the settings' property, computed once
        self._emg_rate_hz = settings.timing.emg_rate_hz
        self._control_rate_hz = settings.timing.control_rate_hz
        self.plant_params = PAPER_EXO if subject is None else PAPER_EXO + subject.limb_params()
        self._plant = Plant(self.plant_params, settings)
        emg_seed, sensor_seed, behaviour_seed, electrode_seed = np.random.SeedSequence(
            self.seed
        ).spawn(4)
        self.actuator = SimActuator(settings.torque_limit_nm)
        self.emg = SimEmgSource(settings.timing.emg_rate_hz, settings.emg_stale_timeout_s)
        self._synth = EmgSynthesizer(
            settings.timing.emg_rate_hz, N_EMG_CHANNELS, settings.emg, seed=emg_seed
        )
        # the true joint state: angle (rad) and velocity (rad/s)
        self._theta = float(settings.initial_theta_rad)
        self._theta_dot = float(settings.initial_theta_dot_rad_s)
        self._sensors = JointSensors(
            settings, np.random.default_rng(sensor_seed), self._theta, self._theta_dot
        )
        if subject is None:
            self._muscles = None
            self._behaviour = None
            self._emg_drift = None
            self.emg_gains_mv = np.zeros(N_EMG_CHANNELS)
        else:
            self._muscles = MuscleModel(subject.muscles, dt)
            self._behaviour = Behaviour(
                subject.behaviour, dt, np.random.default_rng(behaviour_seed),
                (self._theta, self._theta_dot), self.plant_params.inertia,
            )
            self.emg_gains_mv = emg_gains_mv(subject)
            self._emg_drift = SlowFluctuation(
                subject.muscles.emg_variability_time_constant_s, dt,
                np.random.default_rng(electrode_seed), N_EMG_CHANNELS,
            )
        self._emg_gains_mv = self.emg_gains_mv.tolist()
        self._emg_scale = self._emg_gains_mv  # mV per unit activation, this tick
        self._no_activation = (0.0,) * N_EMG_CHANNELS
        self._faults: list[ScheduledFault] = []
        self._tick = 0
        self._opened = False
        self._closed = False
        self._tau_external = 0.0
        self._hand = None
        if settings.therapist_hand is not None and subject is not None:
            from kneeaan.hardware.sim.therapist import TherapistHand

            self._hand = TherapistHand(settings.therapist_hand, subject.comfortable_rom_rad,
                                       settings.initial_theta_rad, subject.limb.gravity_torque)

    # -- Backend protocol -------------------------------------------------------------

    def open(self) -> None:
        """Start the simulated rig: first sensor reading at t = 0."""
        if self._closed:
            raise HardwareError("SimBackend: cannot reopen a closed backend")
        if self._opened:
            return
        self._opened = True
        self._sample_sensors()

    @property
    def t_s(self) -> float:
        """Backend clock, s (ticks × control period)."""
        return self._tick * self._dt

    def advance(self, dt_s: float) -> None:
        """Integrate one control period (must equal the configured period)."""
        if not self._opened or self._closed:
            raise HardwareError("SimBackend.advance: call open() first (and not after close())")
        dt = self._dt
        if abs(dt_s - dt) > 1e-9 * dt:
            raise ConfigError(
                f"SimBackend.advance: dt_s must be the control period {dt!r} s, got {dt_s!r}"
            )
        t_start = self._tick * dt
        push = (self.settings.joint_limit_push_nm if self._fault_active("joint-limit", t_start)
                else 0.0)
        if self._hand is not None:  # the therapist's hand (calibrate rom)
            push += self._hand.torque(t_start, self._theta, self._theta_dot)
        self._tau_external = push
        velocity_start = self._theta_dot
        activation_start = self._activation_now()
        self._theta, self._theta_dot = self._plant.step(
            self._theta, self._theta_dot, self.actuator.tau_e_applied, self.tau_h + push
        )
        self._tick += 1
        self._sample_sensors()
        if self._behaviour is not None:
            self._behaviour.feel(self._theta, self._theta_dot)
            intended = self._behaviour.step(self.condition)
            self._muscles.step(self._muscles.drives_for_torque(intended), self._theta_dot)
            variability = self.subject.muscles.emg_amplitude_variability
            self._emg_scale = [
                gain * at_least(1.0 + variability * drift, 0.0)
                for gain, drift in zip(self._emg_gains_mv, self._emg_drift.step(), strict=True)
            ]
        self._emit_emg(t_start, velocity_start, activation_start)

    def show_reference(self, theta_ref: float, theta_dot_ref: float) -> None:
        """The monitor shows the person the reference of this tick (rad, rad/s)."""
        if self._behaviour is not None:
            self._behaviour.see(float(theta_ref), float(theta_dot_ref))

    def ground_truth(self) -> dict[str, np.ndarray | float]:
        """True values now.

        Returns
        -------
        dict
            ``tau_h`` (N·m, the muscles' net torque applied over the next tick),
            ``activation`` (ndarray (2,), the electrical activation the EMG shows),
            ``tau_external`` (N·m, injected push or the therapist's hand), ``theta``
            (rad), ``theta_dot`` (rad/s).
        """
        return {
            "tau_h": self.tau_h,
            "activation": self.activation,
            "tau_external": self._tau_external,
            "theta": self._theta,
            "theta_dot": self._theta_dot,
        }

    def close(self) -> None:
        """Relax the actuator and stop."""
        self.actuator.relax()
        self._closed = True

    # -- simulator controls -----------------------------------------------------------

    def set_condition(self, condition: str) -> None:
        """Change the person's behaviour (between trials): ``R``, ``EA``, ``ER``, ``FA``, ``FR``."""
        check_option("condition", condition, CONDITIONS)
        self.condition = condition

    def schedule_fault(self, kind: str, at_s: float, duration_s: float | None = None) -> None:
        """Inject a fault at backend time ``at_s`` (s), for ``duration_s`` (None = to the end;
        ``joint-limit`` defaults to ``settings.joint_limit_push_s``).

        Kinds: ``emg-dropout``, ``emg-saturation``, ``encoder-nan``, ``joint-limit``.
        """
        if kind == "joint-limit" and duration_s is None:
            duration_s = self.settings.joint_limit_push_s
        self._faults.append(make_fault(kind, at_s, duration_s))

    @property
    def tau_h(self) -> float:
        """True human torque now, N·m."""
        return 0.0 if self._muscles is None else self._muscles.tau_h

    @property
    def activation(self) -> np.ndarray:
        """True (electrical) activations [extensor, flexor] now, in [0, 1]."""
        return np.array(self._activation_now())

    # -- internals --------------------------------------------------------------------

    def _activation_now(self) -> tuple[float, ...]:
        """True (electrical) activations (extensor, flexor) now, in [0, 1]."""
        return self._no_activation if self._muscles is None else self._muscles.activation

    def _fault_active(self, kind: str, t_s: float | None = None) -> bool:
        if not self._faults:  # the usual case: nothing scheduled
            return False
        t = self.t_s if t_s is None else t_s
        return any(f.kind == kind and f.active(t) for f in self._faults)

    def _sample_sensors(self) -> None:
        applied = self.actuator.tau_e_applied
        theta, theta_dot, tau_measured = self._sensors.sample(self._theta, applied)
        t_s = self._tick * self._dt
        if self._fault_active("encoder-nan", t_s):
            theta, theta_dot = math.nan, math.nan
        self.actuator.feedback = JointFeedback(t_s, theta, theta_dot, tau_measured, None)

    def _emit_emg(self, t_start: float, velocity_start: float,
                  activation_start: tuple[float, ...]) -> None:
        fs = self._emg_rate_hz
        rate = self._control_rate_hz
        # Samples n at t = n/fs with t_start <= t < t_end (integer arithmetic: no drift).
        first = math.ceil((self._tick - 1) * fs / rate)
        end = math.ceil(self._tick * fs / rate)
        k = end - first
        self.emg._set_clock(self._tick * self._dt)
        if k <= 0:
            return
        disturbance = None
        if self._fault_active("emg-saturation", t_start):
            disturbance = [2.0 * self.settings.emg.amplifier_range_mv] * N_EMG_CHANNELS
        # Activation and velocity move linearly over the tick. Four or five samples a tick:
        # in Python floats, as numpy's cost per call is larger than the arithmetic.
        t = [n / fs for n in range(first, end)]
        fractions = [(t_n - t_start) / self._dt for t_n in t]  # of the tick, in [0, 1)
        channels = [(a0, a1 - a0, scale) for a0, a1, scale in
                    zip(activation_start, self._activation_now(), self._emg_scale, strict=True)]
        envelope = [(a0 + frac * change) * scale for frac in fractions
                    for a0, change, scale in channels]  # sample by sample, channel by channel
        velocity_change = self._theta_dot - velocity_start
        velocity = [velocity_start + frac * velocity_change for frac in fractions]
        raw = self._synth.synthesize_flat(envelope, velocity, disturbance)
        if not self._fault_active("emg-dropout", t_start):
            # the amplifier's samples are float32, as an LSL stream carries them and the
            # session log stores them: a log then holds exactly what the controller read
            samples = np.array(raw, dtype=np.float32).astype(np.float64)
            self.emg._deliver(np.array(t), samples.reshape(k, N_EMG_CHANNELS))
