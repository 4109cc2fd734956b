"""What the robot measures, read from the plant's MjData: the trunk IMU, joint encoders, foot pressure.

Only these reach a controller (:class:`~wbcl_jax.deploy.interface.Sensors`): no base position, no
base linear velocity, no terrain, no friction, no contact flags. The arrays are fresh read-only
copies, so a controller can neither keep a view into the plant nor write to it.

The IMU is the MJCF's ``imu`` site on the trunk (framequat, gyro, accelerometer sensors); the site
has the trunk frame, so ``imu_quat`` and ``imu_gyro`` are what the env observes (qpos[3:7],
qvel[3:6]). Foot pressure is the summed normal force of the C engine's contacts on each foot geom
(a load cell in the foot). Values are those of the last ``mj_forward`` (the loop calls it at
the start of each tick, so they describe the current state).
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from wbcl_jax.deploy.interface import Sensors
from wbcl_jax.robot import RobotSpec


@dataclasses.dataclass(frozen=True)
class SensorNoise:
    """Zero-mean Gaussian noise (standard deviations) added to each reading; all 0 = exact."""

    quat: float = 0.0  # rad, a random small rotation applied to the orientation
    gyro: float = 0.0  # rad/s
    acc: float = 0.0  # m/s^2
    q: float = 0.0  # rad
    qd: float = 0.0  # rad/s
    pressure: float = 0.0  # N (the reading is clipped at 0)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"noise field {f.name!r}: must be a number >= 0, got {v!r}")

    @property
    def any(self) -> bool:
        return any(getattr(self, f.name) > 0 for f in dataclasses.fields(self))


@dataclasses.dataclass(frozen=True)
class SensorLayout:
    """Addresses in sensordata and contact geoms, resolved once per model."""

    quat: slice
    gyro: slice
    acc: slice
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    foot_geoms: np.ndarray

    @classmethod
    def of(cls, model: mujoco.MjModel, spec: RobotSpec) -> "SensorLayout":
        def sl(name, dim):
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
            if i < 0:
                raise ValueError(f"the MJCF has no sensor named {name!r} (the trunk IMU)")
            adr, n = int(model.sensor_adr[i]), int(model.sensor_dim[i])
            if n != dim:
                raise ValueError(f"sensor {name!r} has dimension {n}, expected {dim}")
            return slice(adr, adr + n)

        return cls(sl("imu_quat", 4), sl("imu_gyro", 3), sl("imu_acc", 3), np.asarray(spec.qpos_adr),
                   np.asarray(spec.dof_adr), np.asarray(spec.foot_geom_ids))


def foot_normal_forces(model: mujoco.MjModel, data: mujoco.MjData, foot_geoms: np.ndarray) -> np.ndarray:
    """(6,) summed normal contact force on each foot geom [N] (>= 0)."""
    out = np.zeros(len(foot_geoms))
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        hit = np.nonzero((foot_geoms == c.geom1) | (foot_geoms == c.geom2))[0]
        if hit.size == 0 or c.efc_address < 0:
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        out[hit[0]] += f6[0]  # the contact frame's first axis is the normal
    return out


def _frozen(x) -> np.ndarray:
    a = np.array(x, dtype=np.float64)
    a.setflags(write=False)
    return a


def _small_rotation(rng: np.random.Generator, std: float) -> np.ndarray:
    """Unit quaternion of a rotation by a Gaussian rotation vector of ``std`` rad per axis."""
    v = rng.normal(0.0, std, 3)
    a = np.linalg.norm(v)
    if a < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[math.cos(a / 2)], math.sin(a / 2) * v / a])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def read_sensors(model: mujoco.MjModel, data: mujoco.MjData, layout: SensorLayout,
                 noise: SensorNoise | None = None, rng: np.random.Generator | None = None) -> Sensors:
    """The robot's sensor readings now, with optional noise (``rng`` required if ``noise`` is set)."""
    sd = data.sensordata
    quat = np.array(sd[layout.quat])
    gyro = np.array(sd[layout.gyro])
    acc = np.array(sd[layout.acc])
    q = np.array(data.qpos[layout.qpos_adr])
    qd = np.array(data.qvel[layout.dof_adr])
    press = foot_normal_forces(model, data, layout.foot_geoms)
    if noise is not None and noise.any:
        if rng is None:
            raise ValueError("read_sensors: noise needs an rng")
        if noise.quat > 0:
            quat = quat_mul(quat, _small_rotation(rng, noise.quat))
        gyro = gyro + rng.normal(0.0, noise.gyro, 3) if noise.gyro > 0 else gyro
        acc = acc + rng.normal(0.0, noise.acc, 3) if noise.acc > 0 else acc
        q = q + rng.normal(0.0, noise.q, q.shape) if noise.q > 0 else q
        qd = qd + rng.normal(0.0, noise.qd, qd.shape) if noise.qd > 0 else qd
        if noise.pressure > 0:
            press = np.maximum(press + rng.normal(0.0, noise.pressure, press.shape), 0.0)
    quat = quat / np.linalg.norm(quat)
    return Sensors(t=float(data.time), imu_quat=_frozen(quat), imu_gyro=_frozen(gyro), imu_acc=_frozen(acc),
                   q=_frozen(q), qd=_frozen(qd), foot_pressure=_frozen(press))


SENSOR_FIELDS = tuple(f.name for f in dataclasses.fields(Sensors))

__all__ = ["SensorNoise", "SensorLayout", "read_sensors", "foot_normal_forces", "quat_mul", "SENSOR_FIELDS"]
