"""Rigid-body terms for the whole-body follower: M, h, foot Jacobians J and the drift Jdot qdot.

Equation of motion, in MuJoCo's generalised coordinates (nv = 24):

    M qdd + h = S^T tau + J^T F,     h = qfrc_bias - qfrc_passive,

with S = [0_{18x6}, I_18] selecting the actuated joints and F (18) the three world-frame force
components the terrain exerts on each foot, feet ordered RF, RM, RB, LF, LM, LB.

Velocity convention (MuJoCo's, used everywhere in the follower). For the free joint,
``qvel[0:3]`` is the linear velocity of the trunk body's frame origin expressed in the WORLD frame,
``qvel[3:6]`` the angular velocity expressed in the trunk's BODY (local) frame; ``qvel[6:24]`` are
the hinge rates. ``tests/test_dynamics.py`` checks both against finite differences of qpos. The
paper writes qdot = [xdot_com, omega_b, qdot_j]; we do not change coordinates (a CoM/world
re-parameterisation would cost a 6x6 transform per step and buy nothing: tasks T4, T5 do not
touch the base rows, and T7 maps onto our coordinates directly, see follower/tasks.py).

Foot point: the Jacobian is that of the sphere foot's lowest point, ``site - radius * z_world``,
taken as a point fixed to the foot body at this instant. That is where MuJoCo applies the contact
force of a foot on flat ground, so J^T F is the generalised force the simulator produces; the site
(sphere centre) differs by a moment r x F on the foot (~0.02 m lever). ``contact_offset=0`` gives
the site Jacobian instead (what ``mj_jacSite`` returns).

Two back ends return the same :class:`DynamicsTerms`: ``terms_mjx`` (jit/vmap-able, float32 on
the accelerator, the training path) and ``terms_mujoco`` (numpy float64 from MuJoCo's C engine,
the deployment path).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
# jac_dot is not re-exported by mjx's public namespace; it is MuJoCo's own analytic
# Jacobian derivative (same algorithm as mj_jacDot), used here for Jdot qdot.
from mujoco.mjx._src import support as _mjx_support

from wbcl_jax.robot import RobotSpec


@struct.dataclass
class DynamicsTerms:
    """M qdd + h = S^T tau + J^T F; feet ordered RF, RM, RB, LF, LM, LB (one env)."""

    M: jax.Array  # (nv, nv) joint-space inertia incl. armature
    h: jax.Array  # (nv,) qfrc_bias - qfrc_passive
    J: jax.Array  # (3 nfeet, nv) world-frame translational Jacobians of the foot points, stacked
    Jdqd: jax.Array  # (3 nfeet,) Jdot qdot: foot-point acceleration at qdd = 0
    foot_pos: jax.Array  # (nfeet, 3) world positions of the foot points
    q: jax.Array  # (18,) joint positions
    qd: jax.Array  # (18,) joint velocities
    qvel: jax.Array  # (nv,) full generalised velocity
    base_rot: jax.Array  # (3, 3) trunk orientation (body -> world)


def refresh_smooth(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """Recompute the position/velocity stages the follower reads from the current qpos/qvel.

    After ``mjx.step`` the derived fields (xpos, cdof, qM, qfrc_bias) still describe the state at
    the start of that step; the follower must see the new state, so it runs only the smooth
    stages it needs (no collision, no constraint solve).
    """
    d = mjx.kinematics(m, d)
    d = mjx.com_pos(m, d)
    d = mjx.crb(m, d)
    d = mjx.com_vel(m, d)
    d = mjx.passive(m, d)
    d = mjx.rne(m, d)
    return d


def terms_mjx(m: mjx.Model, d: mjx.Data, spec: RobotSpec, contact_offset: float | None = None,
              refresh: bool = True) -> DynamicsTerms:
    """Dynamics terms from MJX. ``contact_offset`` defaults to the foot radius (see module doc)."""
    if refresh:
        d = refresh_smooth(m, d)
    r = spec.foot_radius if contact_offset is None else contact_offset
    M = mjx.full_m(m, d)
    h = d.qfrc_bias - d.qfrc_passive
    site_ids = np.asarray(spec.foot_site_ids)
    body_ids = np.asarray(spec.foot_body_ids)
    pts = d.site_xpos[site_ids] - jnp.array([0.0, 0.0, r], dtype=d.qpos.dtype)

    def one(p, b):
        jp, _ = mjx.jac(m, d, p, b)  # (nv, 3)
        jdp, _ = _mjx_support.jac_dot(m, d, p, b)
        return jp.T, jdp.T @ d.qvel

    J, Jdqd = jax.vmap(one)(pts, jnp.asarray(body_ids))
    nv = M.shape[0]
    return DynamicsTerms(
        M=M, h=h, J=J.reshape(-1, nv), Jdqd=Jdqd.reshape(-1), foot_pos=pts,
        q=d.qpos[np.asarray(spec.qpos_adr)], qd=d.qvel[np.asarray(spec.dof_adr)], qvel=d.qvel,
        base_rot=d.xmat[spec.trunk_body_id])


def terms_mujoco(m: mujoco.MjModel, d: mujoco.MjData, spec: RobotSpec,
                 contact_offset: float | None = None, refresh: bool = True) -> DynamicsTerms:
    """The same terms from MuJoCo's C engine, as float64 numpy (deployment path)."""
    if refresh:
        # mj_forward without the constraint solve is enough: fwdPosition + fwdVelocity.
        mujoco.mj_fwdPosition(m, d)
        mujoco.mj_fwdVelocity(m, d)
    r = spec.foot_radius if contact_offset is None else contact_offset
    nv = m.nv
    M = np.zeros((nv, nv))
    mujoco.mj_fullM(m, d, M)
    h = d.qfrc_bias - d.qfrc_passive
    J = np.zeros((3 * spec.n_feet, nv))
    Jd = np.zeros((3 * spec.n_feet, nv))
    # All foot points at once, one product for Jdot qdot: this runs every 500 Hz tick, and each
    # numpy call on 3-vectors costs about what a MuJoCo call does (~1 us).
    pts = d.site_xpos[list(spec.foot_site_ids)] - np.array([0.0, 0.0, r])
    for i, b in enumerate(spec.foot_body_ids):
        mujoco.mj_jac(m, d, J[3 * i:3 * i + 3], None, pts[i], int(b))
        mujoco.mj_jacDot(m, d, Jd[3 * i:3 * i + 3], None, pts[i], int(b))
    Jdqd = Jd @ d.qvel
    return DynamicsTerms(
        M=M, h=np.array(h), J=J, Jdqd=Jdqd, foot_pos=pts,
        q=np.array(d.qpos[spec.qpos_adr]), qd=np.array(d.qvel[spec.dof_adr]),
        qvel=np.array(d.qvel), base_rot=np.array(d.xmat[spec.trunk_body_id]).reshape(3, 3))


def foot_points_mujoco(m: mujoco.MjModel, d: mujoco.MjData, spec: RobotSpec,
                       points_local: np.ndarray) -> np.ndarray:
    """World positions of body-fixed foot points (for finite-difference tests)."""
    out = np.zeros((spec.n_feet, 3))
    for i, b in enumerate(spec.foot_body_ids):
        out[i] = d.xpos[b] + d.xmat[b].reshape(3, 3) @ points_local[i]
    return out
