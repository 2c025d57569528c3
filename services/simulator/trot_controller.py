"""Phase-based trot for the A1: foot trajectories in the base frame, closed-form IK to joints.

Stance feet sweep backwards at the foot's velocity relative to the body (linear command plus
the yaw term); swing feet blend by a cosine to the next foothold, placed half a stance ahead
plus a Raibert correction on the velocity error, with a sinusoidal lift. The controller is
evaluated at every physics substep so joint targets move smoothly within a control step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.simulator import leg_kinematics as kin


@dataclass(frozen=True)
class GaitParams:
    period_s: float = 0.36
    duty: float = 0.6
    body_height: float = 0.28
    lift: float = 0.05
    raibert_gain_s: float = 0.08
    # Nominal feet this far ahead of the hips (negative: behind). At 0 the trot drifted
    # backwards by about 0.06 m/s at every speed; -2.5 cm removes the bias.
    foot_x_offset: float = -0.025
    max_linear_accel: float = 1.0  # m/s^2, command rate limit
    max_yaw_accel: float = 1.0  # rad/s^2
    # Diagonal pairs in phase: FR with RL, FL with RR.
    phase_offsets: tuple[float, float, float, float] = (0.0, 0.5, 0.5, 0.0)


NOMINAL_FOOT_HIP = np.stack([np.zeros(4), kin.HIP_OFFSET * kin.SIDE, np.zeros(4)], axis=1)


class TrotController:
    def __init__(self, params: GaitParams | None = None):
        self.params = params or GaitParams()
        self.reset()

    def reset(self) -> None:
        p = self.params
        self.time = 0.0
        self.command = np.zeros(3)  # rate-limited command being tracked
        self.nominal = NOMINAL_FOOT_HIP + kin.HIP_FROM_COM
        self.nominal[:, 0] += p.foot_x_offset
        self.nominal[:, 2] = -p.body_height
        self.feet = self.nominal.copy()  # foot targets in the base (CoM) frame
        self.liftoff = self.nominal[:, :2].copy()
        self.was_stance = self._stance(self.phase())

    def phase(self) -> np.ndarray:
        return np.mod(self.time / self.params.period_s + np.asarray(self.params.phase_offsets), 1.0)

    def _stance(self, phase: np.ndarray) -> np.ndarray:
        return phase < self.params.duty

    def track(self, desired: np.ndarray, dt: float) -> np.ndarray:
        """Move the tracked command towards `desired` within the acceleration limits."""
        p = self.params
        limit = np.array([p.max_linear_accel, p.max_linear_accel, p.max_yaw_accel]) * dt
        self.command = self.command + np.clip(np.asarray(desired, dtype=float) - self.command, -limit, limit)
        return self.command

    def advance(self, dt: float, measured_velocity: np.ndarray) -> np.ndarray:
        """Advance the gait by `dt`; return joint targets (12,) in FR, FL, RR, RL order.

        `measured_velocity`: base-frame (vx, vy, yaw rate), for the Raibert correction.
        Computed for all legs and selected by stance (cheaper than masked updates at 250 Hz).
        """
        p = self.params
        self.time += dt
        phase = self.phase()
        stance = self._stance(phase)
        v = self.command[:2]
        yaw_rate = self.command[2]
        xy = self.feet[:, :2]

        # Stance: the foot moves against the body's motion at its own position.
        swept = xy - (v + yaw_rate * xy[:, ::-1] * _YAW_SIGN) * dt
        lifted = (~stance & self.was_stance)[:, None]
        self.liftoff = np.where(lifted, xy, self.liftoff)
        # Swing: cosine blend from lift-off to half a stance ahead plus the Raibert term, and a lift.
        nominal = self.nominal[:, :2]
        stance_time = p.duty * p.period_s
        ahead = (v + yaw_rate * nominal[:, ::-1] * _YAW_SIGN) * (stance_time / 2)
        touchdown = nominal + ahead + p.raibert_gain_s * (np.asarray(measured_velocity[:2]) - v)
        s = np.maximum((phase - p.duty) / (1.0 - p.duty), 0.0)
        blend = ((1.0 - np.cos(np.pi * s)) / 2)[:, None]
        swing = self.liftoff + (touchdown - self.liftoff) * blend
        self.feet = np.column_stack(
            [
                np.where(stance[:, None], swept, swing),
                np.where(stance, 0.0, p.lift * np.sin(np.pi * s)) - p.body_height,
            ]
        )
        self.was_stance = stance
        return kin.inverse(self.feet - kin.HIP_FROM_COM).reshape(12)


_YAW_SIGN = np.array([-1.0, 1.0])  # yaw_rate x (x, y) = yaw_rate * (-y, x)
