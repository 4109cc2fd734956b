"""The PD follower: tau = kp (a - q) - kd qd, clipped to the motor limits (the E2E/RMA baseline)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from wbcl_jax.follower.base import FollowerInput
from wbcl_jax.robot import JOINT_KD, JOINT_KP, RobotSpec


@dataclasses.dataclass(frozen=True)
class PDFollower:
    spec: RobotSpec
    kp: float = JOINT_KP
    kd: float = JOINT_KD
    name: str = "pd"

    def init_state(self):
        return ()

    def __call__(self, model: mjx.Model, data: mjx.Data, inp: FollowerInput, state):
        q = data.qpos[np.asarray(self.spec.qpos_adr)]
        qd = data.qvel[np.asarray(self.spec.dof_adr)]
        tau = inp.kp * (inp.target - q) - inp.kd * qd
        return clip_torques(tau, self.spec), state


def clip_torques(tau: jax.Array, spec: RobotSpec) -> jax.Array:
    lim = jnp.asarray(spec.torque_limit, dtype=tau.dtype)
    return jnp.clip(tau, -lim, lim)
