"""Base state from the robot's own sensors: IMU, joint encoders and foot pressure (no simulator state).

* Orientation and angular velocity: the IMU's quaternion and gyro as given.
* Linear velocity: leg kinematics. A stance foot does not move, so for each foot in contact
  (pressure above a threshold) the trunk velocity is v = -(omega x r_i + R J_i(q) qd), with r_i
  the foot point relative to the trunk origin; the stance feet's values are averaged (weighted by
  their pressure). A complementary filter fuses it with the integrated accelerometer
  (v <- v + dt (R a_imu - g); v <- v + alpha (v_kin - v)): the accelerometer carries the
  high-frequency part and bridges ticks without contact, the kinematics remove its drift.
* Height: the stance feet are taken to be on the ground (z = 0 of the estimator's frame), so the
  trunk height is minus the mean vertical offset of the stance foot points, low-pass filtered
  in the same way. Horizontal position: the integral of the estimated velocity (dead reckoning).

The kinematics run on the caller's own MjData (``data``), which is left at the estimated state
(qpos = [p, imu quat, q], qvel = [v, gyro, qd]) with positions and velocities propagated, so the
controller can take its dynamics terms from it without another forward pass.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from wbcl_jax.robot import RobotSpec

GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class OdometryConfig:
    contact_threshold: float = 5.0  # N of foot pressure above which a foot counts as stance
    vel_gain: float = 0.1  # complementary-filter weight of the kinematic velocity per tick
    height_gain: float = 0.1  # weight of the kinematic height per tick
    use_accelerometer: bool = True  # False: pure low-pass of the leg kinematics


@dataclasses.dataclass(frozen=True)
class OdometryState:
    t: float
    pos: np.ndarray  # (3,) trunk origin, estimator's world frame (stance feet at z = 0)
    vel: np.ndarray  # (3,) trunk origin velocity, world frame
    contact: np.ndarray  # (6,) bool
    v_kin: np.ndarray  # (3,) the last raw leg-kinematics velocity (before filtering)


def _set_state(model, data, spec, pos, quat, lin_vel, gyro, q, qd):
    data.qpos[:3] = pos
    data.qpos[3:7] = quat
    data.qpos[spec.qpos_adr] = q
    data.qvel[:3] = lin_vel
    data.qvel[3:6] = gyro
    data.qvel[spec.dof_adr] = qd


def foot_kinematics(model, data, spec: RobotSpec):
    """Foot points (6, 3) and their world velocities (6, 3) at data's state (positions propagated)."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    pts = data.site_xpos[spec.foot_site_ids] - np.array([0.0, 0.0, spec.foot_radius])
    vel = np.zeros((spec.n_feet, 3))
    jac = np.zeros((3, model.nv))
    for i, b in enumerate(spec.foot_body_ids):
        mujoco.mj_jac(model, data, jac, None, pts[i], int(b))
        vel[i] = jac @ data.qvel
    return pts, vel


def _normalise(quat):
    quat = np.asarray(quat, float)
    return quat / np.linalg.norm(quat)


def kinematic_estimate(model, data, spec, sensors, contact):
    """Leg-kinematics trunk velocity (world) and height from the stance feet, or None without contact.

    Runs the kinematics with the trunk at the origin and zero linear velocity, so each stance
    foot's computed velocity is exactly -v_trunk."""
    _set_state(model, data, spec, np.zeros(3), _normalise(sensors.imu_quat), np.zeros(3),
               sensors.imu_gyro, sensors.q, sensors.qd)
    pts, vel = foot_kinematics(model, data, spec)
    w = np.where(contact, np.maximum(np.asarray(sensors.foot_pressure, float), 1e-3), 0.0)
    if w.sum() <= 0:
        return None, None, pts
    w = w / w.sum()
    v = -(w[:, None] * vel).sum(0)
    z = -(w * pts[:, 2]).sum()
    return v, z, pts


def init(model, data, spec: RobotSpec, cfg: OdometryConfig, sensors) -> OdometryState:
    contact = np.asarray(sensors.foot_pressure) > cfg.contact_threshold
    v, z, pts = kinematic_estimate(model, data, spec, sensors, contact)
    if z is None:  # not touching yet: take the feet as being on the ground
        z = -float(pts[:, 2].mean())
    st = OdometryState(t=float(sensors.t), pos=np.array([0.0, 0.0, z]), vel=np.zeros(3), contact=contact,
                       v_kin=np.zeros(3) if v is None else v)
    _finish(model, data, spec, st, sensors)
    return st


def update(model, data, spec: RobotSpec, cfg: OdometryConfig, st: OdometryState, sensors) -> OdometryState:
    dt = max(float(sensors.t) - st.t, 0.0)
    contact = np.asarray(sensors.foot_pressure) > cfg.contact_threshold
    v_kin, z_kin, _ = kinematic_estimate(model, data, spec, sensors, contact)
    vel = st.vel.copy()
    if cfg.use_accelerometer:
        R = data.xmat[spec.trunk_body_id].reshape(3, 3)  # orientation set by kinematic_estimate
        vel = vel + dt * (R @ np.asarray(sensors.imu_acc, float) - np.array([0.0, 0.0, GRAVITY]))
    pos = st.pos + dt * 0.5 * (st.vel + vel)
    if v_kin is not None:
        vel = vel + cfg.vel_gain * (v_kin - vel)
        pos[2] = pos[2] + cfg.height_gain * (z_kin - pos[2])
    new = OdometryState(t=float(sensors.t), pos=pos, vel=vel, contact=contact,
                        v_kin=st.v_kin if v_kin is None else v_kin)
    _finish(model, data, spec, new, sensors)
    return new


def _finish(model, data, spec, st: OdometryState, sensors):
    """Leave ``data`` at the estimated state, positions and velocities propagated."""
    _set_state(model, data, spec, st.pos, _normalise(sensors.imu_quat), st.vel, sensors.imu_gyro,
               sensors.q, sensors.qd)
    mujoco.mj_fwdPosition(model, data)
    mujoco.mj_fwdVelocity(model, data)
