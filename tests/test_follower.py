"""The whole-body follower: config, task assembly, the HQP solution's physics, and MJX rollouts."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from wbcl_jax import dynamics as dyn
from wbcl_jax.follower import tasks as T
from wbcl_jax.follower.base import FollowerInput
from wbcl_jax.follower.config import (DEPLOYMENT_CONFIG, DEPLOYMENT_STACK, TRAINING_CONFIG, FollowerConfig,
                                      config_from_dict, load_config)
from wbcl_jax.follower.wbc import WholeBodyFollower
from wbcl_jax.robot import load_model, robot_spec

N_STATES = 6


def x64():
    """float64 for one block (never globally)."""
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64
    return enable_x64()


# Few configs, each compiled once (an HQP compile costs ~20-30 s on this CPU).
CAP = 12.0
TRAIN_CAP = dataclasses.replace(TRAINING_CONFIG, torque_cap=CAP)
# Deployment tasks, T6 above T5 so that the force bounds are the only task of their level
# (at one level, T5 and T6 are traded off in least squares and T6 may be violated by design).
DEPLOY_CAP = dataclasses.replace(DEPLOYMENT_CONFIG, torque_cap=CAP, control_dt=0.02, fixed_friction=0.25,
                                 stack=(("T1", "T2", "T3"), ("T4",), ("T6",), ("T5", "T7")))


@pytest.fixture(scope="module")
def robot():
    m = load_model("flat")
    return m, robot_spec(m)


_SOLVERS = {}


def solver(spec, cfg):
    """jit(vmap(solve_terms)) per config, shared by every test of this module."""
    key = cfg
    if key not in _SOLVERS:
        wbc = WholeBodyFollower(spec, cfg)
        _SOLVERS[key] = (wbc, jax.jit(jax.vmap(wbc.solve_terms)))
    return _SOLVERS[key]


def random_batch(m, spec, seed, n=N_STATES, near_limits=False, contact=None):
    """Random states (C-engine terms, float32) and inputs."""
    rng = np.random.default_rng(seed)
    terms, inps = [], []
    lo, hi = spec.joint_range.T
    for i in range(n):
        d = mujoco.MjData(m)
        d.qpos[2] = 0.18
        quat = np.array([1.0, *(0.1 * rng.standard_normal(3))])
        d.qpos[3:7] = quat / np.linalg.norm(quat)
        if near_limits:
            q = np.where(rng.random(18) < 0.5, lo + 0.02, hi - 0.02)
            d.qvel[6:] = np.where(q > (lo + hi) / 2, 1.0, -1.0) * rng.uniform(0, 8, 18)
        else:
            q = spec.default_pose + 0.3 * rng.standard_normal(18)
            d.qvel[6:] = rng.standard_normal(18)
        d.qpos[spec.qpos_adr] = np.clip(q, lo, hi)
        d.qvel[:6] = 0.3 * rng.standard_normal(6)
        t = dyn.terms_mujoco(m, d, spec)
        terms.append(t)
        c = (rng.random(6) < 0.7).astype(np.float32) if contact is None else np.asarray(contact, np.float32)
        inps.append(FollowerInput(
            target=rng.uniform(lo - 0.5, hi + 0.5).astype(np.float32),
            kp=np.full(18, 400.0, np.float32), kd=np.full(18, 40.0, np.float32),
            contact=c, friction=np.float32(rng.uniform(0.3, 1.0))))
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack(a), jnp.float32), *xs)
    return stack(terms), stack(inps)


def init_states(wbc, n=N_STATES):
    s = wbc.init_state()
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), s)


# --- config ---------------------------------------------------------------------------------

def test_config_validation_errors(robot, tmp_path):
    _, spec = robot
    with pytest.raises(ValueError, match="'kpp'"):
        config_from_dict({"kpp": 1.0})
    with pytest.raises(ValueError, match="fixed_friction"):
        config_from_dict({"fixed_friction": -0.2})
    with pytest.raises(ValueError, match="joint_range"):
        config_from_dict({"joint_range": {"RF_KFE": [-1.0, 2.0]}}, spec=spec)
    with pytest.raises(ValueError, match="joint_range"):
        config_from_dict({"joint_range": {"XX_KFE": [0.0, 1.0]}})
    with pytest.raises(ValueError, match="stack"):
        config_from_dict({"stack": [["T1", "T9"]]})
    with pytest.raises(ValueError, match="torque_cap"):
        config_from_dict({"torque_cap": 40.0}, spec=spec)
    with pytest.raises(ValueError, match="soil"):
        config_from_dict({"soil": "mud"})
    with pytest.raises(ValueError, match="compact"):
        config_from_dict({"compact": [0.25, 1.5]})
    assert config_from_dict({"compact": [0.5]}).compact == (0.5,)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="fast_iters"):
            config_from_dict({"fast_iters": bad})
    assert config_from_dict({"fast_iters": 3.0}).fast_iters == 3
    for bad in (1, "yes"):
        with pytest.raises(ValueError, match="block_rank"):
            config_from_dict({"block_rank": bad})
    assert config_from_dict({"block_rank": True}).block_rank is True
    for bad in (-0.1, 1.0, True, "0.1"):
        with pytest.raises(ValueError, match="batch_stop"):
            config_from_dict({"batch_stop": bad})
    assert config_from_dict({"batch_stop": 0.05}).batch_stop == 0.05
    for bad in (0, -3, 2.5, True, "6"):
        with pytest.raises(ValueError, match="iter_budget"):
            config_from_dict({"iter_budget": bad})
    assert config_from_dict({"iter_budget": 6.0}).iter_budget == 6
    assert config_from_dict({"iter_budget": None}).iter_budget is None
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"friction": 0.3}))
    with pytest.raises(ValueError, match="'friction'"):
        load_config(p)


def test_config_files_and_reprioritisation(robot, tmp_path):
    _, spec = robot
    p = tmp_path / "dep.toml"
    p.write_text('base = "deployment"\nfixed_friction = 0.4\nsoil = "dry_sand"\ntorque_cap = 26.8\n'
                 'stack = [["T1", "T2", "T3"], ["T4"], ["T6"], ["T7", "T5"]]\n'
                 '[joint_range]\nRF_KFE = [0.0, 2.5]\n')
    c = load_config(p, spec)
    assert c.control_dt == DEPLOYMENT_CONFIG.control_dt and c.fixed_friction == 0.4
    assert c.levels == (("T1", "T2", "T3"), ("T4",), ("T6",), ("T7", "T5"))  # T5 in stack: no tie-break
    wbc = WholeBodyFollower(spec, c)
    assert wbc.qp_levels == (("T2", "T3"), ("T4",), ("T6",), ("T7", "T5"))  # T1 eliminated
    assert wbc.limits.q_max[2] == 2.5 and wbc.limits.tau_max.max() == pytest.approx(26.8)
    q = tmp_path / "c.json"
    q.write_text(json.dumps({"stack": [["T1", "T2", "T3"], ["T4"]], "tie_break": []}))
    assert load_config(q).levels == (("T1", "T2", "T3"), ("T4",))
    assert TRAINING_CONFIG.levels == (("T1", "T2", "T3"), ("T4",), ("T5", "T6"))


# --- task assembly against the physics ------------------------------------------------------

def test_t2_signs_keep_the_joint_inside(robot):
    """Accelerating at the T2 bound for Dt reaches the limit exactly (not beyond, not short)."""
    _, spec = robot
    wbc = WholeBodyFollower(spec, dataclasses.replace(TRAINING_CONFIG, use_velocity_limit=False))
    lim = wbc.limits
    rng = np.random.default_rng(0)
    q = rng.uniform(lim.q_min, lim.q_max)
    qd = rng.standard_normal(18) * 3
    t = dyn.DynamicsTerms(M=jnp.eye(24), h=jnp.zeros(24), J=jnp.zeros((18, 24)), Jdqd=jnp.zeros(18),
                          foot_pos=jnp.zeros((6, 3)), q=jnp.asarray(q), qd=jnp.asarray(qd),
                          qvel=jnp.zeros(24), base_rot=jnp.eye(3))
    lo, up = (np.asarray(a) for a in T.t2_bounds(t, lim))
    H = lim.horizon
    np.testing.assert_allclose(q + qd * H + up * H**2 / 2, lim.q_max, atol=1e-5)
    np.testing.assert_allclose(q + qd * H + lo * H**2 / 2, lim.q_min, atol=1e-5)
    assert np.all(lo < up)


def test_elimination_satisfies_dynamics(robot):
    m, spec = robot
    terms, inp = random_batch(m, spec, 1, n=1)
    with x64():
        t = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a[0]), jnp.float64), terms)
        stance = jnp.array([1, 0, 1, 1, 0, 1], bool)
        red = T.eliminate_dynamics(t, stance, 50.0)
        t1 = T.t1_dynamics(t, stance)
        u = jnp.asarray(np.random.default_rng(0).standard_normal(36))
        x = red.x0 + red.N @ u
        r = (t1.A @ x - t1.b)[t1.masks()[0]]  # dynamics rows + swing-force rows
        assert r.shape == (24 + 6,) and float(jnp.abs(r).max()) < 1e-8
        F = np.asarray(x[T.FRC]).reshape(6, 3)
        assert np.all(F[~np.asarray(stance)] == 0) and np.abs(F[np.asarray(stance)]).min() > 0


# --- single solves on C-engine terms --------------------------------------------------------

def test_torques_within_limits_random(robot):
    m, spec = robot
    wbc, fn = solver(spec, TRAIN_CAP)
    for seed, near in [(2, False), (3, True)]:
        terms, inp = random_batch(m, spec, seed, near_limits=near)
        tau, st, sol = fn(terms, inp, init_states(wbc))
        tau, xt = np.asarray(tau), np.asarray(sol.x[:, T.TAU])
        assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= 12.0 + 1e-5)
        assert np.abs(xt).max() <= 12.0 * 1.02  # the QP itself respects T3 (up to its tolerance)
        assert np.abs(tau).max() > 11.0  # the cap is reached: the test exercises it
        assert int(np.asarray(st.info.fallbacks).sum()) == 0


def test_block_rank_gives_the_same_torques(robot):
    """The GPU's build of the active-set solve (held equalities added a level at a time,
    ``block_rank=True``) and the CPU's (row by row) give the same torques on limit-bound states."""
    m, spec = robot
    _, fn_rows = solver(spec, dataclasses.replace(TRAIN_CAP, block_rank=False))
    wbc, fn_block = solver(spec, dataclasses.replace(TRAIN_CAP, block_rank=True))
    terms, inp = random_batch(m, spec, 4, near_limits=True)
    t_rows, _, s_rows = fn_rows(terms, inp, init_states(wbc))
    t_block, st, s_block = fn_block(terms, inp, init_states(wbc))
    assert int(np.asarray(st.info.fallbacks).sum()) == 0
    assert np.asarray(s_rows.result.iterations).sum() > 0  # the active set ran (not only the fast path)
    # Measured 3e-4 N m at most (float32, other bases of the same spans).
    np.testing.assert_allclose(np.asarray(t_block), np.asarray(t_rows), atol=1e-2)
    np.testing.assert_array_equal(np.asarray(s_block.result.rank), np.asarray(s_rows.result.rank))


def test_limits_inactive_gives_inverse_dynamics(robot):
    """Without T2/T3: qdd_j = qdd*, T1 holds, and in the air tau = mj_inverse of those qdd."""
    m, spec = robot
    cfg = dataclasses.replace(TRAINING_CONFIG, stack=(("T1",), ("T4",)))
    wbc, fn = solver(spec, cfg)
    for contact in ([0] * 6, [1] * 6):
        terms, inp = random_batch(m, spec, 4, contact=contact)
        tau, _, sol = fn(terms, inp, init_states(wbc))
        x = np.asarray(sol.x, np.float64)
        for i in range(N_STATES):
            ti = jax.tree_util.tree_map(lambda a: np.asarray(a[i], np.float64), terms)
            qdd, F, tq = x[i, T.QDD], x[i, T.FRC], x[i, T.TAU]
            qdd_star = inp.kp[i] * (inp.target[i] - ti.q) - inp.kd[i] * ti.qd
            np.testing.assert_allclose(qdd[6:], qdd_star, rtol=2e-3, atol=2e-2 + 2e-4 * np.abs(qdd_star).max())
            res = ti.M @ qdd + ti.h - np.concatenate([np.zeros(6), tq]) - ti.J.T @ F
            assert np.abs(res).max() < 1e-3 * (1 + np.abs(ti.h).max())
            if contact[0] == 0:
                assert np.abs(F).max() == 0  # swing feet carry no force
            else:
                # tie-break T5: stance feet do not accelerate (as far as 6 base dof allow)
                acc = ti.J @ qdd + ti.Jdqd
                assert np.linalg.norm(acc) < np.linalg.norm(ti.J @ np.concatenate([np.zeros(6), qdd[6:]]) + ti.Jdqd) + 1e-6


def test_mj_inverse_in_the_air(robot):
    """The deployment path (C-engine terms, float64): tau equals MuJoCo's own inverse dynamics."""
    m, spec = robot
    cfg = dataclasses.replace(TRAINING_CONFIG, stack=(("T1",), ("T4",)), tie_break=())
    wbc = WholeBodyFollower(spec, cfg)
    rng = np.random.default_rng(7)
    d = mujoco.MjData(m)
    d.qpos[2] = 1.0  # in the air
    d.qpos[spec.qpos_adr] = spec.default_pose + 0.2 * rng.standard_normal(18)
    d.qvel[:] = rng.standard_normal(24)
    terms = dyn.terms_mujoco(m, d, spec)
    inp = FollowerInput(target=jnp.asarray(spec.default_pose + 0.3), kp=jnp.full(18, 400.0), kd=jnp.full(18, 40.0),
                        contact=jnp.zeros(6), friction=jnp.asarray(0.8))
    with x64():
        tau, _, sol = jax.jit(wbc.solve_numpy)(terms, jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), inp),
                                               wbc.init_state())
        x = np.asarray(sol.x)
    d.qacc[:] = x[T.QDD]
    mujoco.mj_inverse(m, d)
    np.testing.assert_allclose(d.qfrc_inverse[6:], x[T.TAU], atol=1e-6)
    np.testing.assert_allclose(d.qfrc_inverse[:6], 0, atol=1e-6)  # the base is unactuated
    qdd_star = 400.0 * (spec.default_pose + 0.3 - terms.q) - 40.0 * terms.qd
    np.testing.assert_allclose(x[T.QDD][6:], qdd_star, rtol=1e-6, atol=1e-6)


def test_contact_forces_satisfy_t6_and_fixed_mu(robot):
    m, spec = robot
    wbc, fn = solver(spec, DEPLOY_CAP)
    terms, inp = random_batch(m, spec, 5)
    tau, st, sol = fn(terms, inp, init_states(wbc))
    F = np.asarray(sol.x[:, T.FRC]).reshape(N_STATES, 6, 3)
    stance = np.asarray(sol.stance)
    mu = np.asarray(sol.mu)
    np.testing.assert_allclose(mu, 0.25)  # the fixed override, not the estimate (0.3-1.0)
    co = wbc.limits.force
    for i in range(N_STATES):
        fmax = co.c0 + np.sqrt(0.5) * mu[i] * co.s * F[i, :, 2]  # paper: sqrt2/2 (pi R^2 a + mu Fz) s
        tol = 0.2 + 2e-3 * np.abs(F[i]).max()  # N, float32 HQP tolerance
        s = stance[i]
        assert np.all(F[i, ~s] == 0)
        assert np.all(F[i, s, 2] >= -tol) and np.all(F[i, s, 2] <= co.fz_max + tol)
        assert np.all(np.abs(F[i, s, 0]) <= fmax[s] + tol) and np.all(np.abs(F[i, s, 1]) <= fmax[s] + tol)
    assert np.abs(F[..., 2]).max() > 10  # forces are really requested
    assert np.abs(F[..., :2]).max() > 1  # and tangential ones: the cone is exercised
    # the override changes the rows the QP sees: +Fx row of foot 0 is [1, 0, -mu/sqrt2]
    probe = FollowerInput(jnp.zeros(18), jnp.zeros(18), jnp.zeros(18), jnp.ones(6), jnp.asarray(0.9))
    for w, mu_expect in ((wbc, 0.25), (WholeBodyFollower(spec, dataclasses.replace(DEPLOY_CAP, fixed_friction=None)), 0.9)):
        t6 = T.t6_force_bounds(_dummy_terms(), w.limits, jnp.ones(6, bool), w.friction(probe))
        assert float(t6.D[0, T.NV + 2]) == pytest.approx(-mu_expect / np.sqrt(2), rel=1e-5)


def _dummy_terms():
    return dyn.DynamicsTerms(M=jnp.eye(24), h=jnp.zeros(24), J=jnp.zeros((18, 24)), Jdqd=jnp.zeros(18),
                             foot_pos=jnp.zeros((6, 3)), q=jnp.zeros(18), qd=jnp.zeros(18),
                             qvel=jnp.zeros(24), base_rot=jnp.eye(3))


def test_lower_priority_never_degrades_higher(robot):
    """Adding P2 (T6) and P3 (T5, T7) leaves the P0 slacks and the P1 (T4) residual unchanged."""
    m, spec = robot
    # same P0 and P1 (control_dt, limits); TRAIN_CAP has only the tie-break below them
    w_hi, f_hi = solver(spec, TRAIN_CAP)
    w_lo, f_lo = solver(spec, DEPLOY_CAP)
    terms, inp = random_batch(m, spec, 8, near_limits=True)
    _, _, s_hi = f_hi(terms, inp, init_states(w_hi))
    _, _, s_lo = f_lo(terms, inp, init_states(w_lo))
    for k in range(2):
        v_hi, v_lo = np.asarray(s_hi.result.v[k]), np.asarray(s_lo.result.v[k])
        w_h, w_l = np.asarray(s_hi.result.w[k]), np.asarray(s_lo.result.w[k])
        nh = np.linalg.norm(v_hi, axis=-1) + np.linalg.norm(w_h, axis=-1)
        nl = np.linalg.norm(v_lo, axis=-1) + np.linalg.norm(w_l, axis=-1)
        assert np.all(nl <= nh * (1 + 1e-3) + 1e-2 * (1 + nh)), (k, nh, nl)
    w1 = np.linalg.norm(np.asarray(s_hi.result.w[1]), axis=-1)
    assert w1.max() > 1.0  # the limits are active: tracking has a residual to protect


def test_non_finite_terms_fall_back_to_pd(robot):
    m, spec = robot
    wbc, fn = solver(spec, TRAIN_CAP)
    terms, inp = random_batch(m, spec, 9)
    terms = terms.replace(h=terms.h.at[0, 3].set(jnp.nan))
    tau, st, _ = fn(terms, inp, init_states(wbc))
    tau = np.asarray(tau)
    assert np.all(np.isfinite(tau))
    assert bool(st.info.fallback[0]) and int(st.info.fallbacks[0]) == 1
    pd = np.clip(80.0 * (np.asarray(inp.target[0]) - np.asarray(terms.q[0])) - 2.0 * np.asarray(terms.qd[0]),
                 -CAP, CAP)
    np.testing.assert_allclose(tau[0], pd, rtol=1e-5, atol=1e-4)
    assert not np.asarray(st.info.fallback[1:]).any()


# --- MJX rollouts ---------------------------------------------------------------------------

ROLL_STEPS = 250  # 5 s at 50 Hz, 4 physics substeps of 0.005 s each


@pytest.fixture(scope="module")
def rollout(robot):
    """Two envs under one compiled 5 s rollout: env 0 holds the default pose, env 1 random targets."""
    m, spec = robot
    lo, hi = spec.joint_range.T
    # A reduced range of motion (the deployment override), default pose +- 0.3 rad, and
    # policy-like targets (default +- 0.6 rad: action scale 0.5 plus margin) that leave it half
    # the time. (Targets over the whole mechanical range make the robot jump; the follower's
    # contact model is then wrong for a step and limits can be overrun: docs/follower.md.)
    p0 = spec.default_pose
    cfg = dataclasses.replace(TRAINING_CONFIG, joint_range=tuple(
        (n, float(max(a, p - 0.3)), float(min(b, p + 0.3))) for n, a, b, p in zip(spec.joint_names, lo, hi, p0)))
    wbc = WholeBodyFollower(spec, cfg)
    mx = mjx.put_model(m)
    d = mujoco.MjData(m)
    d.qpos[spec.qpos_adr] = spec.default_pose
    mujoco.mj_kinematics(m, d)
    d.qpos[2] -= d.site_xpos[spec.foot_site_ids][:, 2].min() - spec.foot_radius
    mujoco.mj_kinematics(m, d)
    z0 = float(d.qpos[2])
    dx0 = mjx.put_data(m, d)
    rng = np.random.default_rng(0)
    # random targets, held 0.2 s each
    tg = (p0 + rng.uniform(-0.6, 0.6, size=(ROLL_STEPS // 10, 18))).repeat(10, axis=0)
    targets = np.stack([np.broadcast_to(spec.default_pose, tg.shape), tg]).astype(np.float32)
    sites = np.asarray(spec.foot_site_ids)

    def env_roll(target_seq):
        def step(carry, target):
            dx, fs = carry
            contact = (dx.site_xpos[sites, 2] - spec.foot_radius < 0.01).astype(jnp.float32)
            inp = FollowerInput(target=target, kp=jnp.full(18, wbc.kp, jnp.float32),
                                kd=jnp.full(18, wbc.kd, jnp.float32), contact=contact,
                                friction=jnp.asarray(1.0, jnp.float32))
            tau, fs = wbc(mx, dx, inp, fs)
            dx = dx.replace(ctrl=tau)
            for _ in range(4):
                dx = mjx.step(mx, dx)
            return (dx, fs), (dx.qpos, tau, fs.info.fallback)

        (dxf, fsf), out = jax.lax.scan(step, (dx0, wbc.init_state()), target_seq)
        return out, fsf.info

    out, info = jax.jit(jax.vmap(env_roll))(jnp.asarray(targets))
    qpos, tau, fb = (np.asarray(a) for a in out)
    return dict(qpos=qpos, tau=tau, fallback=fb, info=info, z0=z0, wbc=wbc, spec=spec)


def test_stands_still_for_5s(rollout):
    spec = rollout["spec"]
    q = rollout["qpos"][0]
    assert abs(rollout["z0"] - 0.175) < 0.01
    assert np.abs(q[:, 2] - rollout["z0"]).max() < 0.01  # trunk height
    assert np.linalg.norm(q[-1, :2] - q[0, :2]) < 0.01  # no drift
    assert np.abs(q[:, 7:] - spec.default_pose).max() < 0.03  # joints hold
    assert np.abs(q[:, 4:6]).max() < 0.02  # level (quaternion x, y)
    assert not rollout["fallback"][0].any()


def test_random_targets_never_pass_the_range(rollout):
    spec, wbc = rollout["spec"], rollout["wbc"]
    q = rollout["qpos"][1][:, 7:]
    lo, hi = wbc.limits.q_min, wbc.limits.q_max
    tol = 0.02  # rad: torques are held for 0.02 s and the follower's model is not the simulator
    assert np.all(q >= lo - tol) and np.all(q <= hi + tol), (
        (lo - q).max(axis=0).round(3), (q - hi).max(axis=0).round(3))
    # the targets really push outside the range, so the limits were exercised
    assert min((q - lo).min(), (hi - q).min()) < 0.1  # T2 slows joints down before the limit
    assert np.all(np.abs(rollout["tau"]) <= spec.torque_limit + 1e-5)
    assert np.all(np.isfinite(rollout["tau"]))


def test_hold_torque_tracks_the_solves_predicted_motion(robot):
    """Between solves the torque is the solve's plus joint impedance around its own prediction."""
    _, spec = robot
    wbc = WholeBodyFollower(spec, TRAIN_CAP)
    st = wbc.init_state()
    rng = np.random.default_rng(3)
    q0, qd0, qdd = (jnp.asarray(rng.normal(size=18), jnp.float32) for _ in range(3))
    st = st.replace(ref=jnp.stack([q0, qd0, qdd]))
    tau = jnp.asarray(rng.uniform(-5, 5, 18), jnp.float32)
    t = 0.01
    q_pred, qd_pred = q0 + qd0 * t + 0.5 * qdd * t * t, qd0 + qdd * t
    # on the predicted motion (and at t = 0) nothing is added
    np.testing.assert_allclose(wbc.hold_torque(tau, st, q0, qd0, 0.0), tau, atol=1e-6)
    np.testing.assert_allclose(wbc.hold_torque(tau, st, q_pred, qd_pred, t), tau, atol=1e-5)
    # a joint behind its prediction is pushed forward, by hold_kp per radian
    out = wbc.hold_torque(tau, st, q_pred - 0.01, qd_pred, t)
    np.testing.assert_allclose(out - tau, TRAIN_CAP.hold_kp * 0.01, rtol=1e-3)
    out = wbc.hold_torque(tau, st, q_pred, qd_pred + 0.5, t)
    np.testing.assert_allclose(out - tau, -TRAIN_CAP.hold_kd * 0.5, rtol=1e-3)
    # never past the configured torque cap
    assert np.abs(np.asarray(wbc.hold_torque(tau, st, q_pred - 1.0, qd_pred, t))).max() <= CAP + 1e-6


@pytest.mark.slow
def test_randomised_spawns_stand_with_the_50hz_follower():
    """Training env, whole-body follower once per policy step, every randomisation on, zero action.
    Before the hold feedback and the spawn clearance, 7 of 16 envs fell within 1.2 s; with them but
    T5 alone as the tie-break, 1 of these 16 within 1.2 s (XLA -O0 and -O3 alike, not the same env;
    feet assumed to pull on the ground lift off)."""
    from wbcl_jax.envs import EnvConfig, HexapodEnv

    m = load_model("flat")
    env = HexapodEnv(EnvConfig(scene="flat", history_length=4), follower=WholeBodyFollower(robot_spec(m)))
    n = 16
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    feet = np.asarray(s.pipeline_state.site_xpos[:, env.spec.foot_site_ids, 2]) - env.spec.foot_radius
    np.testing.assert_allclose(feet.min(axis=1), env.cfg.spawn_clearance, atol=1e-5)  # lowest foot just clear

    def roll(s):
        def body(s, _):
            s = env.step(s, jnp.zeros(env.action_size))
            return s, s.metrics["terminated"]
        return jax.lax.scan(body, s, None, length=40)

    s, term = jax.jit(jax.vmap(roll))(s)
    assert float(np.asarray(term).sum()) == 0.0
    z = np.asarray(s.pipeline_state.qpos[:, 2])
    # Within 2 cm of the nominal height, or a few cm lower where the feet spread on low friction
    # (the training stack has no friction-cone task, T6; seed 0 env 0: mu 0.34, 0.144 m).
    assert np.all(z > 0.13) and np.median(np.abs(z - 0.175)) < 0.01, z


def test_torque_rate_bounds_the_change_between_solves(robot):
    """``torque_rate``: the second solve's torques stay within the rate of the first's (T3's band), where
    the same solves without it move further; the first solve of a state has the plain limits."""
    m, spec = robot
    rate = 2.0
    with pytest.raises(ValueError, match="torque_rate"):
        config_from_dict({"torque_rate": -1.0})
    wbc, fn = solver(spec, dataclasses.replace(TRAIN_CAP, torque_rate=rate))
    _, fn_free = solver(spec, TRAIN_CAP)
    terms, inp = random_batch(m, spec, 5)
    # Same states and stances, new targets: the first solve's answer stays feasible for the hard level.
    inp2 = inp.replace(target=random_batch(m, spec, 6)[1].target)
    tau1, st1, _ = fn(terms, inp, init_states(wbc))
    tau1_free, st1_free, _ = fn_free(terms, inp, init_states(wbc))
    np.testing.assert_allclose(np.asarray(tau1), np.asarray(tau1_free), atol=1e-4)   # no band before a solve
    tau2, st2, _ = fn(terms, inp2, st1)
    tau2_free, _, _ = fn_free(terms, inp2, st1_free)
    step, step_free = np.abs(np.asarray(tau2) - np.asarray(tau1)), np.abs(np.asarray(tau2_free) - np.asarray(tau1))
    assert step_free.max() > 3 * rate                      # the targets' change would move the torques further
    assert step.max() <= rate * 1.02 + 1e-3, step.max()    # the band holds (up to the QP's tolerance)
    assert int(np.asarray(st2.info.fallbacks).sum()) == 0
    np.testing.assert_allclose(np.asarray(st2.tau), np.asarray(tau2))
