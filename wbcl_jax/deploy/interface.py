"""The contract between the deployment loop, the plant and a controller.

A controller sees only :class:`Sensors` (what the real Elspider-Air measures) and the command;
the loop records the plant's ground truth in :class:`EpisodeLog` for evaluation only.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Protocol, Union, runtime_checkable

import numpy as np

FEET = ("RF", "RM", "RB", "LF", "LM", "LB")


@dataclasses.dataclass(frozen=True)
class Sensors:
    """One sample of the robot's own sensors (no simulator state)."""

    t: float
    imu_quat: np.ndarray  # (4,) w,x,y,z trunk orientation (world->body)
    imu_gyro: np.ndarray  # (3,) body-frame angular velocity [rad/s]
    imu_acc: np.ndarray  # (3,) body-frame specific force [m/s^2]
    q: np.ndarray  # (18,) joint encoders, MJCF joint order [rad]
    qd: np.ndarray  # (18,) [rad/s]
    foot_pressure: np.ndarray  # (6,) normal force at each foot [N], feet RF RM RB LF LM LB


@runtime_checkable
class Controller(Protocol):
    """Called every follower tick (control_dt) with the sensors and the command; returns torques.

    A controller runs its own policy at its own rate inside (the paper: policy 50 Hz, follower 500 Hz).
    """

    name: str

    def reset(self, sensors: Sensors) -> None: ...

    def __call__(self, sensors: Sensors, command: np.ndarray) -> np.ndarray: ...  # (18,) torques [N m]


Command = Union[np.ndarray, Callable[[float], np.ndarray]]


@dataclasses.dataclass
class EpisodeLog:
    """Ground truth over the T follower ticks of one episode (for evaluation only)."""

    t: np.ndarray  # (T,) s
    base_pos: np.ndarray  # (T, 3) world
    base_quat: np.ndarray  # (T, 4) w,x,y,z
    base_lin_vel_world: np.ndarray  # (T, 3)
    base_lin_vel_body: np.ndarray  # (T, 3)
    base_ang_vel_body: np.ndarray  # (T, 3)
    q: np.ndarray  # (T, 18)
    qd: np.ndarray  # (T, 18)
    tau: np.ndarray  # (T, 18) torques applied to the plant (after the motor clip)
    foot_pos: np.ndarray  # (T, 6, 3) world
    foot_contact: np.ndarray  # (T, 6) bool
    foot_force: np.ndarray  # (T, 6, 3) world-frame contact force on each foot [N]
    command: np.ndarray  # (T, 3)
    fell: bool
    fall_time: float | None
    tick_time: np.ndarray  # (T,) s of controller wall time per tick
    info: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # controller extras
    overruns: int = 0  # realtime mode: ticks whose wall time exceeded control_dt
    hazards: dict[str, Any] = dataclasses.field(default_factory=dict)  # filled by a monitor, if any

    def __len__(self) -> int:
        return int(self.t.shape[0])


def run_episode(controller: Controller, scene, command: Command, duration: float, *, seed: int = 0,
                control_dt: float = 0.002, init=None, realtime: bool = False, monitor=None,
                progress: bool = False, **options) -> EpisodeLog:
    """Runs ``controller`` on the MuJoCo plant for ``duration`` s; see :func:`wbcl_jax.deploy.loop.run_episode`
    (``options``: ``plant`` (PlantOptions), ``noise`` (SensorNoise))."""
    from wbcl_jax.deploy import loop  # the loop imports this module

    return loop.run_episode(controller, scene, command, duration, seed=seed, control_dt=control_dt, init=init,
                            realtime=realtime, monitor=monitor, progress=progress, **options)


__all__ = ["Sensors", "Controller", "EpisodeLog", "run_episode", "FEET", "Command"]
