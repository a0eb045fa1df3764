"""What the virtual person intends to do in each involvement condition.

The person is reactive, not a torque script: they see the reference on the monitor with a
visual reaction time and feel the leg's motion with a proprioceptive delay.

- ``R``: relaxed (no intended torque).
- ``EA`` / ``FA``: assisting in the extension / flexion phase: pushing the leg toward where
  the reference goes (the seen reference velocity, corrected toward where they predict the
  reference is now), as far as it moves in the assisted direction.
- ``ER`` / ``FR``: resisting in the extension / flexion phase: pushing against the motion,
  engaged while they see the reference move in that direction or feel the leg move so.

Flexion efforts are scaled by the flexion:extension strength ratio. The effort is shaped
smoothly (``tanh`` of the velocity driving it), fluctuates slowly (people are not
constant), is limited in strength and ramps at a finite rate.
"""

from __future__ import annotations

import math

import numpy as np

from kneeaan.hardware.sim.fluctuation import SlowFluctuation
from kneeaan.hardware.sim.subjects import BehaviourParams

#: For each condition: (kind, direction) with direction +1 = extension, −1 = flexion.
_CONDITION_EFFORT = {
    "R": ("relaxed", 0),
    "EA": ("assist", +1),
    "ER": ("resist", +1),
    "FA": ("assist", -1),
    "FR": ("resist", -1),
}


class _DelayLine:
    """Fixed delay of a pair of values in whole ticks."""

    def __init__(self, delay_ticks: int, initial: tuple[float, float]) -> None:
        self._buffer = np.tile(np.asarray(initial, dtype=float), (delay_ticks + 1, 1))
        self._head = 0

    def push(self, a: float, b: float) -> None:
        self._head = (self._head + 1) % len(self._buffer)
        self._buffer[self._head, 0] = a
        self._buffer[self._head, 1] = b

    def delayed(self) -> tuple[float, float]:
        row = self._buffer[(self._head + 1) % len(self._buffer)]
        return float(row[0]), float(row[1])


def _gate(x: float) -> float:
    """Smooth one-sided engagement in [0, 1): ``max(0, tanh(x))``."""
    return max(0.0, math.tanh(x))


class Behaviour:
    """The virtual person's intention, stepped once per control tick.

    Parameters
    ----------
    params : BehaviourParams
        Reaction times, strengths, ramps.
    dt_s : float
        Tick length, s.
    rng : numpy.random.Generator
        Source of the effort's slow fluctuation.
    initial_state : tuple of float
        Joint (θ rad, θ̇ rad/s) at the start, what the person feels before anything moves.
    """

    def __init__(
        self,
        params: BehaviourParams,
        dt_s: float,
        rng: np.random.Generator,
        initial_state: tuple[float, float],
    ) -> None:
        self.params = params
        self._dt = dt_s
        self._seen = _DelayLine(int(round(params.reaction_time_s / dt_s)), (math.nan, math.nan))
        self._felt = _DelayLine(int(round(params.proprioceptive_delay_s / dt_s)), initial_state)
        self._variability = SlowFluctuation(params.variability_time_constant_s, dt_s, rng)
        peak = max(params.assist_peak_torque_nm, params.resist_peak_torque_nm)
        self._max_step_nm = peak / params.rise_time_s * dt_s
        self.intended_torque_nm = 0.0

    def see(self, theta_ref: float, theta_dot_ref: float) -> None:
        """The reference the monitor shows this tick, rad and rad/s."""
        self._seen.push(theta_ref, theta_dot_ref)

    def feel(self, theta: float, theta_dot: float) -> None:
        """The leg's true motion this tick, rad and rad/s."""
        self._felt.push(theta, theta_dot)

    def _target_torque(self, condition: str) -> float:
        kind, direction = _CONDITION_EFFORT[condition]
        if kind == "relaxed":
            return 0.0
        p = self.params
        theta_ref_seen, theta_dot_ref_seen = self._seen.delayed()
        theta_felt, theta_dot_felt = self._felt.delayed()
        seen = math.isfinite(theta_ref_seen) and math.isfinite(theta_dot_ref_seen)
        if kind == "assist":
            if not seen:
                return 0.0
            # Where the person expects the reference to be now (compensating their delay).
            theta_expected = theta_ref_seen + theta_dot_ref_seen * p.reaction_time_s
            desired_velocity = theta_dot_ref_seen + p.position_gain_per_s * (
                theta_expected - theta_felt
            )
            engagement = _gate(direction * desired_velocity / p.velocity_scale_rad_s)
            return direction * p.assist_peak_torque_nm * engagement
        seen_motion = direction * theta_dot_ref_seen if seen else 0.0
        engagement = max(
            _gate(seen_motion / p.velocity_scale_rad_s),
            _gate(direction * theta_dot_felt / p.velocity_scale_rad_s),
        )
        return -direction * p.resist_peak_torque_nm * engagement

    def step(self, condition: str) -> float:
        """Update the intention for this tick; returns the intended net torque, N·m."""
        variability = float(self._variability.step()[0])
        target = self._target_torque(condition)
        if target < 0:
            target *= self.params.flexion_strength_ratio
        target *= max(0.0, 1.0 + self.params.effort_variability * variability)
        change = min(self._max_step_nm, max(-self._max_step_nm, target - self.intended_torque_nm))
        self.intended_torque_nm += change
        return self.intended_torque_nm
