"""Dynamics terms (wbcl_jax.dynamics) against MuJoCo's C engine and finite differences."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from wbcl_jax import dynamics as dyn
from wbcl_jax.robot import load_model, robot_spec


@pytest.fixture(scope="module")
def model():
    m = load_model("flat")
    return m, robot_spec(m)


def random_state(m, spec, seed):
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    d.qpos[:3] = [0.1, -0.2, 0.3]
    quat = rng.standard_normal(4)
    d.qpos[3:7] = quat / np.linalg.norm(quat)
    lo, hi = spec.joint_range.T
    d.qpos[spec.qpos_adr] = rng.uniform(lo, hi)
    d.qvel[:] = rng.standard_normal(m.nv) * 2.0
    mujoco.mj_forward(m, d)
    return d


@pytest.fixture(scope="module")
def mjx_terms_fn(model):
    m, spec = model
    mx = mjx.put_model(m)
    return mx, jax.jit(lambda dx: dyn.terms_mjx(mx, dx, spec))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_c_terms_match_mujoco_primitives(model, seed):
    m, spec = model
    d = random_state(m, spec, seed)
    t = dyn.terms_mujoco(m, d, spec, contact_offset=0.0)
    # M through mj_rne with a unit acceleration basis: rne(qacc) - rne(0) = M qacc.
    bias = np.zeros(m.nv)
    mujoco.mj_rne(m, d, 0, bias)
    np.testing.assert_allclose(t.h, bias - d.qfrc_passive, atol=1e-9)
    rng = np.random.default_rng(seed)
    qacc = rng.standard_normal(m.nv)
    d.qacc[:] = qacc
    full = np.zeros(m.nv)
    mujoco.mj_rne(m, d, 1, full)
    # RNE is rigid-body only; MuJoCo's M also carries the rotor armature on its diagonal.
    np.testing.assert_allclose(t.M @ qacc + bias, full + m.dof_armature * qacc, atol=1e-8)
    assert np.all(m.dof_armature[6:] == 0.01)
    M2 = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M2)
    np.testing.assert_allclose(t.M, M2, atol=0)
    for i, s in enumerate(spec.foot_site_ids):
        jp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, None, int(s))
        np.testing.assert_allclose(t.J[3 * i:3 * i + 3], jp, atol=1e-12)


@pytest.mark.parametrize("offset", [0.0, None])
def test_jdot_qdot_finite_difference(model, offset):
    m, spec = model
    d = random_state(m, spec, 3)
    t = dyn.terms_mujoco(m, d, spec, contact_offset=offset)
    # The foot point is fixed to the foot body: express it in body coordinates once.
    local = np.array([d.xmat[b].reshape(3, 3).T @ (p - d.xpos[b])
                      for p, b in zip(t.foot_pos, spec.foot_body_ids)])
    eps = 1e-6

    def jqd(sign):
        dd = mujoco.MjData(m)
        dd.qpos[:] = d.qpos
        mujoco.mj_integratePos(m, dd.qpos, d.qvel, sign * eps)
        mujoco.mj_kinematics(m, dd)
        mujoco.mj_comPos(m, dd)
        out = []
        for p, b in zip(dyn.foot_points_mujoco(m, dd, spec, local), spec.foot_body_ids):
            jp = np.zeros((3, m.nv))
            mujoco.mj_jac(m, dd, jp, None, p, int(b))
            out.append(jp @ d.qvel)
        return np.concatenate(out)

    fd = (jqd(1) - jqd(-1)) / (2 * eps)
    np.testing.assert_allclose(t.Jdqd, fd, atol=1e-5 * (1 + np.abs(fd).max()))
    assert np.abs(fd).max() > 0.1  # the state is not trivial


def test_free_joint_velocity_convention(model):
    """qvel[0:3]: world-frame linear velocity of the trunk origin; qvel[3:6]: body-frame omega."""
    m, spec = model
    d = random_state(m, spec, 4)
    b = spec.trunk_body_id
    eps = 1e-7
    dd = mujoco.MjData(m)
    dd.qpos[:] = d.qpos
    mujoco.mj_integratePos(m, dd.qpos, d.qvel, eps)
    mujoco.mj_kinematics(m, dd)
    v_world = (dd.xpos[b] - d.xpos[b]) / eps
    np.testing.assert_allclose(v_world, d.qvel[0:3], atol=1e-5)
    R0, R1 = d.xmat[b].reshape(3, 3), dd.xmat[b].reshape(3, 3)
    W = R0.T @ (R1 - R0) / eps  # skew(omega_body)
    np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], d.qvel[3:6], atol=1e-5)
    # and it is NOT the world-frame angular velocity (the random orientation rotates it)
    assert np.abs(R0 @ d.qvel[3:6] - d.qvel[3:6]).max() > 1e-2


@pytest.mark.parametrize("seed", [0, 5])
def test_mjx_matches_c_engine(model, mjx_terms_fn, seed):
    m, spec = model
    mx, fn = mjx_terms_fn
    d = random_state(m, spec, seed)
    tc = dyn.terms_mujoco(m, d, spec)
    tj = fn(mjx.put_data(m, d))
    for k, tol in [("M", 1e-4), ("h", 1e-4), ("J", 1e-5), ("Jdqd", 1e-4), ("foot_pos", 1e-5),
                   ("base_rot", 1e-5), ("q", 1e-6), ("qd", 1e-6)]:
        a, b = np.asarray(getattr(tj, k)), getattr(tc, k)
        np.testing.assert_allclose(a, b, atol=tol * (1 + np.abs(b).max()), err_msg=k)


def test_mjx_refresh_after_step(model, mjx_terms_fn):
    """After mjx.step the derived fields are stale; terms_mjx recomputes them from qpos/qvel."""
    m, spec = model
    mx, fn = mjx_terms_fn
    d = random_state(m, spec, 6)
    d.qvel[:] *= 5
    dx = jax.jit(mjx.step)(mx, mjx.put_data(m, d))
    tj = fn(dx)
    dc = mujoco.MjData(m)
    dc.qpos[:], dc.qvel[:] = np.asarray(dx.qpos), np.asarray(dx.qvel)
    tc = dyn.terms_mujoco(m, dc, spec)
    np.testing.assert_allclose(np.asarray(tj.J), tc.J, atol=1e-5)
    np.testing.assert_allclose(np.asarray(tj.h), tc.h, atol=1e-3 * (1 + np.abs(tc.h).max()))
    stale = np.asarray(dx.qfrc_bias) - np.asarray(dx.qfrc_passive)
    assert np.abs(stale - tc.h).max() > 1e-3  # the stale value really is different
