"""The operator in the loop: a person steering the robot with a joystick, as a function of the
plant's ground truth (``run_episode(steer=...)``). The controller still sees only its sensors and
the command the operator gives it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class Operator:
    """Heading hold towards the line y = 0 (the eval's course trials, ``deploy --operator``): the
    yaw-rate command turns the heading back to the centre line; vx and vy pass unchanged.
    The policies are blind and drift (~2 m sideways over a 10 s slope trial, measured for E2E and
    RMA); the courses are 4 m wide, so without steering a trial measures walking off the side."""

    k_lateral: float = 0.5  # rad of heading towards the centre line per m off it
    max_heading: float = 0.35  # rad
    k_heading: float = 1.5  # rad/s of yaw-rate command per rad of heading error
    max_yaw_rate: float = 0.5  # rad/s

    def __call__(self, truth, cmd: np.ndarray) -> np.ndarray:
        if cmd[0] <= 0.0:  # standing before the start: no steering
            return cmd
        R = np.asarray(truth.base_rot)
        heading = math.atan2(R[1, 0], R[0, 0])
        ref = float(np.clip(-self.k_lateral * truth.base_pos[1], -self.max_heading, self.max_heading))
        err = math.remainder(ref - heading, 2 * math.pi)
        out = np.array(cmd, float)
        out[2] = float(np.clip(self.k_heading * err, -self.max_yaw_rate, self.max_yaw_rate))
        return out


__all__ = ["Operator"]
