"""What the virtual person intends to do in each involvement condition.

The person is reactive, not a torque script: they see the reference on the monitor with a
visual reaction time and feel the leg's motion with a proprioceptive delay.

- ``R``: relaxed (no intended torque).
- ``EA`` / ``FA``: assisting in the extension / flexion phase: moving the leg themselves
  along their *aim*, the seen reference carried forward (second order) over their reaction
  time and an anticipation ``anticipation_s`` (visual prediction of a repeated movement).
  Their torque is, engaged while the aim moves in the assisted direction,

  ``bias + effort + K·(θ_aim − θ̂) + D·(θ̇_aim − θ̇_felt)``

  with θ̂ the felt angle carried forward over ``prediction_horizon_s`` (a forward model
  making up for the felt and electromechanical delays), K, D the gains of a second-order
  loop of ``tracking_frequency_hz`` and ``tracking_damping_ratio`` on the inertia they move,
  ``bias`` a constant effort in the assisted direction (``assist_bias_fraction`` of their
  peak) and ``effort`` what they learn to add while the leg lags their aim (it rises at
  their peak per ``effort_time_constant_s`` while the leg is ``effort_error_scale_rad``
  behind, falls while it is ahead, and is remembered from one assisted phase to the next).
  Everything is limited to their peak (× the strength ratio in flexion), in both
  directions: the person brakes their own leg too. A robot that holds the leg meets a
  person who pushes up to their peak; a robot that yields meets one who moves the leg just
  ahead of the reference at a human speed.
- ``ER`` / ``FR``: resisting in the extension / flexion phase: pushing against the motion,
  engaged while they see the reference move in that direction or feel the leg move so.

Flexion efforts are scaled by the flexion:extension strength ratio. The engagement is
shaped smoothly (``tanh`` of the velocity driving it); the effort fluctuates slowly
(people are not constant), is limited in strength and ramps at a finite rate.
"""

from __future__ import annotations

import math

import numpy as np

from kneeaan.hardware.sim.fluctuation import SlowFluctuation
from kneeaan.hardware.sim.scalar import PairDelay, at_least, clamp
from kneeaan.hardware.sim.subjects import BehaviourParams

#: For each condition: (kind, direction) with direction +1 = extension, −1 = flexion.
_CONDITION_EFFORT = {
    "R": ("relaxed", 0),
    "EA": ("assist", +1),
    "ER": ("resist", +1),
    "FA": ("assist", -1),
    "FR": ("resist", -1),
}


#: Time constant with which the person's estimate of the reference's acceleration follows the
#: seen velocity's change, s (motion perception of acceleration is sluggish and smoothed).
_ACCELERATION_TIME_CONSTANT_S = 0.05


def _gate(x: float) -> float:
    """Smooth one-sided engagement in [0, 1): ``max(0, tanh(x))``."""
    return at_least(math.tanh(x), 0.0)


class Behaviour:
    """The virtual person's intention, stepped once per control tick.

    Parameters
    ----------
    params : BehaviourParams
        Reaction times, strengths, ramps, the assisting person's tracking.
    dt_s : float
        Tick length, s.
    rng : numpy.random.Generator
        Source of the effort's slow fluctuation.
    initial_state : tuple of float
        Joint (θ rad, θ̇ rad/s) at the start, what the person feels before anything moves.
    moved_inertia : float
        Inertia the person moves (their shank–foot with the exoskeleton's), kg·m²: an
        assisting person's feedback gains are tuned to it.
    """

    def __init__(
        self,
        params: BehaviourParams,
        dt_s: float,
        rng: np.random.Generator,
        initial_state: tuple[float, float],
        moved_inertia: float,
    ) -> None:
        self.params = params
        self._dt = dt_s
        self._seen = PairDelay(int(round(params.reaction_time_s / dt_s)), (math.nan, math.nan))
        self._felt = PairDelay(int(round(params.proprioceptive_delay_s / dt_s)), initial_state)
        self._variability = SlowFluctuation(params.variability_time_constant_s, dt_s, rng)
        peak = max(params.assist_peak_torque_nm, params.resist_peak_torque_nm)
        self._max_step_nm = peak / params.rise_time_s * dt_s
        omega = 2.0 * math.pi * params.tracking_frequency_hz
        self._stiffness = moved_inertia * omega**2
        self._damping = 2.0 * params.tracking_damping_ratio * moved_inertia * omega
        self._accel_alpha = -math.expm1(-dt_s / _ACCELERATION_TIME_CONSTANT_S)
        self._theta_dot_ref_seen_last = math.nan
        self._theta_ddot_ref_seen = 0.0
        self._effort_nm = 0.0
        self.intended_torque_nm = 0.0

    def see(self, theta_ref: float, theta_dot_ref: float) -> None:
        """The reference the monitor shows this tick, rad and rad/s."""
        self._seen.push(theta_ref, theta_dot_ref)
        seen_velocity = self._seen.delayed()[1]
        if math.isfinite(seen_velocity) and math.isfinite(self._theta_dot_ref_seen_last):
            accel = (seen_velocity - self._theta_dot_ref_seen_last) / self._dt
            self._theta_ddot_ref_seen += self._accel_alpha * (accel - self._theta_ddot_ref_seen)
        self._theta_dot_ref_seen_last = seen_velocity

    def feel(self, theta: float, theta_dot: float) -> None:
        """The leg's true motion this tick, rad and rad/s."""
        self._felt.push(theta, theta_dot)

    def _assist_torque(self, direction: int) -> float:
        """An assisting person's torque, N·m (see the module's docstring)."""
        p = self.params
        theta_ref_seen, theta_dot_ref_seen = self._seen.delayed()
        if not (math.isfinite(theta_ref_seen) and math.isfinite(theta_dot_ref_seen)):
            return 0.0
        # Visual prediction: the reference seen reaction_time_s ago, carried forward over the
        # reaction time and the anticipation.
        h = p.reaction_time_s + p.anticipation_s
        accel = self._theta_ddot_ref_seen
        theta_target = theta_ref_seen + theta_dot_ref_seen * h + 0.5 * accel * h * h
        theta_dot_target = theta_dot_ref_seen + accel * h
        engagement = _gate(direction * theta_dot_target / p.velocity_scale_rad_s)
        if engagement == 0.0:
            return 0.0
        # Proprioception carried forward over the sensorimotor loop (a forward model).
        theta_felt, theta_dot_felt = self._felt.delayed()
        theta_now = theta_felt + theta_dot_felt * p.prediction_horizon_s
        strength = 1.0 if direction > 0 else p.flexion_strength_ratio
        limit = p.assist_peak_torque_nm * strength
        error = theta_target - theta_now
        rate = limit / (p.effort_error_scale_rad * p.effort_time_constant_s)  # N·m/(rad·s)
        self._effort_nm = clamp(self._effort_nm + rate * error * self._dt, -limit, limit)
        bias = direction * p.assist_bias_fraction * limit
        torque = (bias + self._effort_nm + self._stiffness * error
                  + self._damping * (theta_dot_target - theta_dot_felt))
        return engagement * clamp(torque, -limit, limit)

    def _target_torque(self, condition: str) -> float:
        kind, direction = _CONDITION_EFFORT[condition]
        if kind == "relaxed":
            return 0.0
        if kind == "assist":
            return self._assist_torque(direction)
        p = self.params
        theta_dot_ref_seen = self._seen.delayed()[1]
        theta_dot_felt = self._felt.delayed()[1]
        seen_motion = direction * theta_dot_ref_seen if math.isfinite(theta_dot_ref_seen) else 0.0
        engagement = max(
            _gate(seen_motion / p.velocity_scale_rad_s),
            _gate(direction * theta_dot_felt / p.velocity_scale_rad_s),
        )
        strength = p.flexion_strength_ratio if direction > 0 else 1.0
        return -direction * p.resist_peak_torque_nm * strength * engagement

    def step(self, condition: str) -> float:
        """Update the intention for this tick; returns the intended net torque, N·m."""
        variability = self._variability.step()[0]
        target = self._target_torque(condition)
        target *= at_least(1.0 + self.params.effort_variability * variability, 0.0)
        change = clamp(target - self.intended_torque_nm, -self._max_step_nm, self._max_step_nm)
        self.intended_torque_nm += change
        return self.intended_torque_nm
