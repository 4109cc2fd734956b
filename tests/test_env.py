"""The MJX hexapod environment: spaces, standing, sim-to-sim agreement, resets, rewards, hazards."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from conftest import N_ENVS
from wbcl_jax import robot
from wbcl_jax.envs import EST_SIZE, OBS_SIZE, PRIV_SIZE, EnvConfig, HexapodEnv, rewards, safety, terrain
from wbcl_jax.envs.config import SafetyConfig, replace
from wbcl_jax.envs.hexapod import mjx_model


def test_spaces_have_the_papers_sizes(flat_env, flat_fns):
    n = 18
    assert OBS_SIZE == 10 + 3 * n and PRIV_SIZE == 40 + 2 * n and EST_SIZE == 4 + 6
    reset, _ = flat_fns
    s = reset(jax.random.split(jax.random.PRNGKey(0), N_ENVS))
    assert s.obs["state"].shape == (N_ENVS, 64)
    assert s.obs["privileged"].shape == (N_ENVS, 76)
    assert s.obs["estimator_target"].shape == (N_ENVS, 10)
    assert s.obs["history"].shape == (N_ENVS, flat_env.cfg.history_length + 1, 64)
    assert flat_env.action_size == 18
    assert flat_env.observation_size["critic"] == (150,)
    # o_t layout: unit quaternion first, then gyro, command, q - q0, qd, last action
    np.testing.assert_allclose(jnp.linalg.norm(s.obs["state"][:, :4], axis=-1), 1.0, atol=1e-5)


def test_reset_is_deterministic_for_a_seed(flat_fns):
    reset, _ = flat_fns
    keys = jax.random.split(jax.random.PRNGKey(3), N_ENVS)
    a, b = reset(keys), reset(keys)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c = reset(jax.random.split(jax.random.PRNGKey(4), N_ENVS))
    assert not np.allclose(a.info["command"], c.info["command"])


def test_pd_follower_stands_for_2s(flat_fns):
    """Zero action = default pose; the trunk stays within 2 cm of its standing height."""
    reset, step = flat_fns
    s = reset(jax.random.split(jax.random.PRNGKey(1), N_ENVS))
    qpos, done, energy = [], [], []
    for _ in range(100):  # 100 policy steps = 2 s; a Python loop reuses the compiled step
        s = step(s, jnp.zeros((N_ENVS, 18)))
        qpos.append(s.pipeline_state.qpos)
        done.append(s.done)
        energy.append(s.metrics["energy"])
    qpos, metrics = np.stack(qpos), {"energy": np.stack(energy)}
    z = np.asarray(qpos[:, :, 2])
    stand = 0.175  # default pose: feet 0.1588 m below the trunk origin, radius 0.02
    assert not np.any(np.asarray(done))
    assert np.all(np.abs(z[25:] - stand) < 0.02), z[:, 0]
    assert np.all(np.abs(np.asarray(qpos[-1, :, :2])) < 0.05)  # no drift
    assert np.all(np.isfinite(np.asarray(metrics["energy"])))
    # Standing: every foot down, so no air time is running (the optional feet_air_time term).
    assert np.asarray(s.info["contact"]).all() and not np.asarray(s.info["feet_air_time"]).any()
    # ... and no foot moves, so feet_clearance (computed even at weight 0) charges next to nothing
    assert np.all(np.abs(np.asarray(s.metrics["feet_clearance"])) < 0.05), s.metrics["feet_clearance"]
    feet = np.asarray(robot.robot_spec(robot.load_model("flat")).foot_site_ids)
    np.testing.assert_allclose(s.info["foot_xy"], np.asarray(s.pipeline_state.site_xpos)[:, feet, :2], atol=1e-6)


def test_mjx_matches_mujoco_c_on_the_same_controls():
    """Sim-to-sim: MJX and MuJoCo's C engine agree on a standing-and-swaying trajectory."""
    m = robot.load_model("flat")
    spec = robot.robot_spec(m)
    d = mujoco.MjData(m)
    d.qpos[2] = 0.18
    d.qpos[3] = 1.0
    d.qpos[7:] = spec.default_pose
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    offsets = 0.1 * rng.standard_normal(18)
    ctrls, qs = [], []
    for t in range(60):
        target = spec.default_pose + offsets * np.sin(t * 0.05)
        ctrl = np.clip(80 * (target - d.qpos[7:]) - 2 * d.qvel[6:], -33.5, 33.5)
        d.ctrl[:] = ctrl
        mujoco.mj_step(m, d)
        ctrls.append(ctrl.copy())
        qs.append(d.qpos.copy())
    flags = int(m.opt.disableflags)
    mx = mjx_model(m)  # the env's MJX model (sensors off) against the C engine with its sensors on
    assert int(m.opt.disableflags) == flags and not flags & int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(qs[0] * 0 + np.r_[0, 0, 0.18, 1, 0, 0, 0, spec.default_pose]))

    @jax.jit
    def run(dx, ctrls):
        def body(dx, c):
            dx = mjx.step(mx, dx.replace(ctrl=c))
            return dx, dx.qpos
        return jax.lax.scan(body, mjx.forward(mx, dx), ctrls)[1]

    qj = np.asarray(run(dx, jnp.asarray(np.array(ctrls), jnp.float32)))
    qc = np.array(qs)
    np.testing.assert_allclose(qj[:, :3], qc[:, :3], atol=3e-3)  # base position [m]
    np.testing.assert_allclose(qj[:, 7:], qc[:, 7:], atol=2e-2)  # joints [rad]


def test_env_steps_mjx_without_sensors(flat_env):
    """The env's MJX model computes no sensors (it never reads sensordata); its MuJoCo model keeps them."""
    sensor = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    assert int(flat_env.mx.opt.disableflags) & sensor
    assert not int(flat_env.mj_model.opt.disableflags) & sensor
    assert flat_env.mj_model.nsensor == 3


def test_nan_in_one_env_resets_that_env_only(flat_fns):
    reset, step = flat_fns
    s = reset(jax.random.split(jax.random.PRNGKey(2), N_ENVS))
    a = jnp.zeros((N_ENVS, 18))
    s = step(s, a)
    clean = step(s, a)
    poisoned = s.replace(pipeline_state=s.pipeline_state.replace(
        qvel=s.pipeline_state.qvel.at[0, 8].set(jnp.nan)))
    out = step(poisoned, a)
    assert float(out.done[0]) == 1.0 and float(out.metrics["nonfinite"][0]) == 1.0
    assert int(out.info["step"][0]) == 0  # env 0 was reset in place
    for leaf in jax.tree_util.tree_leaves(out):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf))), "NaN leaked into the batch"
    # env 1 is exactly what it would have been without the NaN next to it
    np.testing.assert_array_equal(np.asarray(out.pipeline_state.qpos[1]), np.asarray(clean.pipeline_state.qpos[1]))
    assert float(out.done[1]) == 0.0 and int(out.info["step"][1]) == 2


def test_randomisation_is_resampled_per_episode():
    cfg = EnvConfig(scene="flat", history_length=2)
    env = HexapodEnv(cfg)
    info_a = env._sample_episode(jax.random.PRNGKey(0), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
    info_b = env._sample_episode(jax.random.PRNGKey(1), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
    assert float(info_a["friction"]) != float(info_b["friction"])
    lo, hi = cfg.randomization.friction
    for info in (info_a, info_b):
        assert lo <= float(info["friction"]) <= hi
        assert np.all(np.abs(np.asarray(info["com_offset"])) <= cfg.randomization.com_offset)
    # the episode's model carries the sampled friction and trunk mass
    mxa = env._model(info_a)
    np.testing.assert_allclose(np.asarray(mxa.pair_friction[:, 0]), float(info_a["friction"]), rtol=1e-6)
    np.testing.assert_allclose(float(mxa.body_mass[env.spec.trunk_body_id]),
                               15.8991 + float(info_a["added_mass"]), rtol=1e-5)


def test_commands_respect_the_curriculum_range():
    env = HexapodEnv(EnvConfig(scene="flat", history_length=2))
    c = env.cfg.commands
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    lo = jax.vmap(lambda k: env._sample_command(k, 0.0))(keys)
    hi = jax.vmap(lambda k: env._sample_command(k, 1.0))(keys)
    assert float(jnp.max(jnp.abs(lo[:, 0]))) <= c.lin_x_start
    assert float(jnp.max(jnp.abs(hi[:, 0]))) > c.lin_x_start  # the range grew
    assert float(jnp.max(jnp.abs(hi[:, 0]))) <= c.lin_x_max and float(jnp.max(jnp.abs(hi[:, 2]))) <= c.yaw_max


# ---------------------------------------------------------------- rewards on known states
def _terms(**kw):
    base = dict(cmd=jnp.array([0.5, 0.0, 0.2]), v_body=jnp.array([0.5, 0.0, 0.0]), w_body=jnp.array([0.0, 0.0, 0.2]),
                dqd=jnp.zeros(18), qd=jnp.zeros(18), tau=jnp.zeros(18),
                actions=(jnp.zeros(18),) * 4, sigma=0.25)
    base.update(kw)
    return rewards.reward_terms(**base)


def test_tracking_terms():
    t = _terms()
    assert float(t["tracking_lin_vel"]) == pytest.approx(1.0)
    assert float(t["tracking_ang_vel"]) == pytest.approx(1.0)
    t = _terms(v_body=jnp.array([0.0, 0.0, 0.0]), w_body=jnp.array([0.0, 0.0, 0.7]))
    assert float(t["tracking_lin_vel"]) == pytest.approx(np.exp(-0.25 / 0.25))
    assert float(t["tracking_ang_vel"]) == pytest.approx(np.exp(-0.25 / 0.25))


def test_penalty_terms():
    t = _terms(dqd=jnp.full(18, 2.0), qd=jnp.full(18, 1.0), tau=jnp.full(18, 3.0),
               v_body=jnp.array([0.5, 0.0, 0.3]))
    assert float(t["joint_motion"]) == pytest.approx(-(18 * 4 + 18 * 1))
    assert float(t["energy"]) == pytest.approx(-18 * 9)
    assert float(t["lin_vel_z"]) == pytest.approx(-0.09)
    a = [jnp.full(18, v) for v in (1.0, 0.0, 0.0, 0.0)]
    t = _terms(actions=tuple(a))
    assert float(t["action_rate"]) == pytest.approx(-18.0)
    assert float(t["action_jerk"]) == pytest.approx(-18.0)  # a0 - 3a1 + 3a2 - a3 = 1
    a = [jnp.full(18, v) for v in (3.0, 2.0, 1.0, 0.0)]  # constant rate: zero jerk
    assert float(_terms(actions=tuple(a))["action_jerk"]) == pytest.approx(0.0)


def test_total_reward_uses_the_papers_weights_and_penalty_curriculum():
    terms = {"tracking_lin_vel": jnp.array(1.0), "energy": jnp.array(-100.0)}
    w = {"tracking_lin_vel": 5.5, "energy": 0.0008}
    full = rewards.total_reward(terms, w, 0.02, 1.0, ("energy",))
    assert float(full) == pytest.approx(5.5 * 0.02 - 0.0008 * 0.02 * 100)
    none = rewards.total_reward(terms, w, 0.02, 0.0, ("energy",))
    assert float(none) == pytest.approx(5.5 * 0.02)


def test_feet_clearance_charges_feet_moving_low():
    """Feet moving sideways below the target height pay (height deficit / target)^2 x speed; feet that
    stay put, or move at or above the target, pay nothing."""
    dt, target = 0.02, 0.05
    xy0 = jnp.zeros((6, 2))
    moved = xy0.at[0, 0].set(0.01)  # foot 0 moves 1 cm in a step: 0.5 m/s
    still = rewards.feet_clearance(jnp.zeros(6), xy0, xy0, dt=dt, target=target)
    assert float(still) == 0.0  # a loaded stance foot that holds
    slide = rewards.feet_clearance(jnp.zeros(6), moved, xy0, dt=dt, target=target)
    assert float(slide) == pytest.approx(-0.5)  # on the ground: the full speed
    half = rewards.feet_clearance(jnp.full(6, 0.025), moved, xy0, dt=dt, target=target)
    assert float(half) == pytest.approx(-0.5 * 0.25)
    high = rewards.feet_clearance(jnp.full(6, 0.06), moved, xy0, dt=dt, target=target)
    assert float(high) == 0.0
    assert EnvConfig().reward_weights["feet_clearance"] == 0.0  # off by default
    with pytest.raises(ValueError, match="clearance_target"):
        EnvConfig(clearance_target=0.0)


def test_feet_air_time_pays_swings_longer_than_the_target():
    """Foot 0 swings for k steps and lands; the other five stay down. With one step of contact
    memory the step it lifts off still counts as down, so it lands after (k - 1) dt in the air."""
    dt, target = 0.02, 0.5
    walk = jnp.array([0.5, 0.0, 0.0])

    def swing(k, cmd=walk):
        air, last = jnp.zeros(6), jnp.ones(6, bool)
        out = []
        for c0 in [True] + [False] * k + [True, True]:
            c = jnp.ones(6, bool).at[0].set(c0)
            air, term = rewards.feet_air_time(air, last, c, cmd=cmd, dt=dt, target=target)
            out.append(float(term))
            last = c
        return np.array(out), np.asarray(air)

    terms, air = swing(30)
    assert terms[:-2] == pytest.approx(0.0) and terms[-1] == 0.0       # scored once, at touch-down
    assert terms[-2] == pytest.approx(29 * dt - target)                # 0.58 s in the air: +0.08
    assert not air.any()
    assert swing(5)[0].sum() == pytest.approx(4 * dt - target)          # a shuffle costs
    assert swing(30, cmd=jnp.array([0.05, 0.0, 0.3]))[0].sum() == 0.0  # standing (turning) is not scored
    # Off by default: the paper's Table II rewards are the default reward.
    assert EnvConfig().reward_weights["feet_air_time"] == 0.0
    with pytest.raises(ValueError, match="air_time_target"):
        EnvConfig(air_time_target=-0.1)


# ---------------------------------------------------------------- hazards on synthetic trajectories
def _run_hazards(foot_x, contact, cfg=SafetyConfig()):
    h = safety.init_hazards(jnp.zeros((6, 2)), jnp.zeros(6, bool))
    total = {"hazard_slip": 0.0, "hazard_torque": 0.0, "hazard_collision": 0.0}
    for x, c in zip(foot_x, contact):
        xy = jnp.zeros((6, 2)).at[0, 0].set(x)
        con = jnp.zeros(6, bool).at[0].set(c)
        h, counts, _ = safety.update_hazards(h, foot_xy=xy, contact=con, tau_abs_max=jnp.zeros(18),
                                             q=jnp.zeros(18), joint_range=jnp.tile(jnp.array([-1.0, 1.0]), (18, 1)),
                                             cfg=cfg)
        total = {k: total[k] + float(v) for k, v in counts.items()}
    return total


def test_a_stance_foot_sliding_5cm_is_one_slip_hazard():
    xs = np.linspace(0.0, 0.05, 11)
    assert _run_hazards(xs, [True] * 11)["hazard_slip"] == 1.0


def test_a_stance_foot_sliding_3cm_is_none():
    xs = np.linspace(0.0, 0.03, 11)
    assert _run_hazards(xs, [True] * 11)["hazard_slip"] == 0.0


def test_swing_motion_is_not_slip_and_each_stance_counts_again():
    # 10 cm of swing (no contact), then two stance phases that each slide 5 cm
    xs = list(np.linspace(0, 0.1, 5)) + list(0.1 + np.linspace(0, 0.05, 6)) + [0.2] + list(0.2 + np.linspace(0, 0.05, 6))
    cs = [False] * 5 + [True] * 6 + [False] + [True] * 6
    assert _run_hazards(xs, cs)["hazard_slip"] == 2.0


def test_torque_and_limit_hazards_count_rising_edges():
    h = safety.init_hazards(jnp.zeros((6, 2)), jnp.zeros(6, bool))
    rng = jnp.tile(jnp.array([-1.0, 1.0]), (18, 1))
    counts_seq = []
    for tau, q in [(25.0, 0.0), (25.0, 0.0), (5.0, 0.995), (25.0, 0.995)]:
        h, c, _ = safety.update_hazards(h, foot_xy=jnp.zeros((6, 2)), contact=jnp.zeros(6, bool),
                                        tau_abs_max=jnp.zeros(18).at[3].set(tau), q=jnp.zeros(18).at[5].set(q),
                                        joint_range=rng, cfg=SafetyConfig())
        counts_seq.append((float(c["hazard_torque"]), float(c["hazard_collision"])))
    assert counts_seq == [(1.0, 0.0), (0.0, 0.0), (0.0, 1.0), (1.0, 0.0)]


# ---------------------------------------------------------------- terrain
def test_heightfield_height_matches_mujoco_raycast():
    m = robot.load_model("stairs")
    s = robot.robot_spec(m)
    info = terrain.terrain_info(m, s.terrain_geom_id)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-2.5, 8.5, 40), rng.uniform(-1.8, 1.8, 40)]
    ours = np.asarray(terrain.height(info, jnp.asarray(m.hfield_data), jnp.asarray(pts, jnp.float32)))
    geomid = np.zeros(1, np.int32)
    for p, z in zip(pts, ours):
        dist = mujoco.mj_ray(m, d, np.array([p[0], p[1], 3.0]), np.array([0, 0, -1.0]), None, 1, -1, geomid)
        # bilinear vs MuJoCo's triangles differ only on a step's edge cell (2 cm wide)
        assert abs((3.0 - dist) - z) < 0.125, (p, z, 3.0 - dist)
    exact = []
    for p, z in zip(pts, ours):
        dist = mujoco.mj_ray(m, d, np.array([p[0], p[1], 3.0]), np.array([0, 0, -1.0]), None, 1, -1, geomid)
        exact.append(abs((3.0 - dist) - z) < 1e-3)
    assert np.mean(exact) > 0.8
    assert np.max(ours) == pytest.approx(8 * 0.12, abs=1e-3)  # eight 12 cm steps


def test_plane_height_is_zero_and_scan_has_35_points():
    m = robot.load_model("flat")
    info = terrain.terrain_info(m, robot.robot_spec(m).terrain_geom_id)
    h = terrain.scan(info, jnp.zeros(1), jnp.array([0.0, 0.0, 0.2]), jnp.array(0.3))
    assert h.shape == (35,)
    np.testing.assert_allclose(h, 0.2, atol=1e-6)


def test_terrain_curriculum_promotes_and_demotes():
    env = HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2))
    legacy = HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, terrain_demotion="legged_gym"))
    assert env.use_curriculum and env.terrain.grid_levels == 10

    class D:  # only qpos is read
        def __init__(self, xy):
            self.qpos = jnp.array([xy[0], xy[1], 0.2])

    def nxt(level, walked, cmd=0.5, steps=1000, travel=None, fell=False, e=env, ttype=2, key=0):
        travel = (cmd * steps * 0.02, 0.0) if travel is None else travel
        info = {"terrain_level": jnp.array(level), "spawn_xy": jnp.zeros(2), "step": jnp.array(steps),
                "command": jnp.array([cmd, 0.0, 0.0]), "rng": jax.random.PRNGKey(key),
                "cmd_travel": jnp.asarray(travel, jnp.float32), "terrain_type": jnp.array(ttype)}
        return int(e._next_level(info, D((walked, 0.0)), jnp.asarray(fell)))

    for e in (env, legacy):
        assert nxt(3, 3.5, e=e) == 4  # past half a 6 m tile
        assert nxt(3, 1.0, e=e) == 2  # under half of 0.5 m/s x 20 s
        assert nxt(3, 4.0, cmd=0.5, e=e) == 4
        assert nxt(0, 0.0, e=e) == 0  # never below the first level
        assert 0 <= nxt(9, 5.0, e=e) <= 9  # solving the top level sends the robot to a random level
    # Commands that turned back on themselves asked for 1.5 m net: a robot 1.2 m out tracked them and
    # stays; the legacy rule compares with 0.5 m/s x 20 s and demotes it.
    assert nxt(3, 1.2, travel=(0.9, 1.2)) == 3
    assert nxt(3, 1.2, travel=(0.9, 1.2), e=legacy) == 2
    assert nxt(3, 0.5, travel=(0.9, 1.2)) == 2  # a third of it: demoted
    assert nxt(3, 1.2, travel=(0.9, 1.2), fell=True) == 2  # a fall demotes
    assert nxt(3, 3.5, fell=True) == 4  # ... unless it got past half a tile first
    # "tracked" promotion: 1.2 of the 1.5 m asked (80 %) without a fall promotes; the default rule keeps it
    tracked = HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, terrain_promotion="tracked"))
    assert nxt(3, 1.2, travel=(0.9, 1.2), e=tracked) == 4 and nxt(3, 1.2, travel=(0.9, 1.2)) == 3
    assert nxt(3, 1.1, travel=(0.9, 1.2), e=tracked) == 3  # 73 %: stays
    assert nxt(3, 1.2, travel=(0.9, 1.2), fell=True, e=tracked) == 2  # a fall does not count as tracking
    assert nxt(3, 0.5, travel=(0.3, 0.4), e=tracked) == 3  # 0.5 m asked: under promotion_min_travel
    assert nxt(3, 3.5, fell=True, e=tracked) == 4  # past half a tile still promotes
    for bad in ({"terrain_promotion": "far"}, {"promotion_tracked": 0.0}, {"promotion_min_travel": -1.0}):
        with pytest.raises(ValueError, match="promotion"):
            EnvConfig(scene="terrain_grid", **bad)
    # terrain_min_level: the stairs-up column (type 2) is never demoted below 6 nor sent back below it
    floor = HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, terrain_min_level={"stairs_up": 6}))
    np.testing.assert_array_equal(floor.terrain_min_levels, [0, 0, 6, 0, 0, 0])
    assert nxt(6, 0.0, e=floor) == 6 and nxt(7, 0.0, e=floor) == 6 and nxt(6, 3.5, e=floor) == 7
    assert nxt(6, 0.0, e=floor, ttype=0) == 5  # other columns as before
    assert min(nxt(9, 5.0, e=floor, key=k) for k in range(40)) == 6
    assert min(nxt(9, 5.0, e=floor, ttype=0, key=k) for k in range(40)) < 6
    for bad in ({"stairs_up": -1}, {"stairs_up": 2.5}, {"stairs_up": True}, ["stairs_up"]):
        with pytest.raises(ValueError, match="terrain_min_level"):
            EnvConfig(scene="terrain_grid", terrain_min_level=bad)
    with pytest.raises(ValueError, match=r"terrain_min_level: unknown terrain types \['stair_up'\]"):
        HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, terrain_min_level={"stair_up": 6}))
    with pytest.raises(ValueError, match="above this grid's top level 9"):
        HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, terrain_min_level={"stairs_up": 10}))
    lv, ty = (np.asarray(a) for a in jax.jit(jax.vmap(floor.sample_tile))(jax.random.split(jax.random.PRNGKey(3), 300)))
    assert lv[ty == 2].min() == 6 and lv[ty != 2].max() == floor.cfg.max_init_level and lv[ty != 2].min() == 0
    # tile_exit_ends_episode: over half a tile from the spawn ends the episode; only on the grid, only when on
    exits = HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, tile_exit_ends_episode=True))
    left = lambda e, walked: bool(e._left_tile({"spawn_xy": jnp.zeros(2)}, D((0.0, walked))))  # noqa: E731
    assert left(exits, 3.1) and not left(exits, 2.9) and not left(env, 3.1)
    assert not left(HexapodEnv(EnvConfig(scene="flat", history_length=2, tile_exit_ends_episode=True)), 3.1)
    with pytest.raises(ValueError, match="tile_exit_ends_episode"):
        EnvConfig(scene="terrain_grid", tile_exit_ends_episode="yes")


def test_walking_out_of_the_tile_truncates_the_episode_and_promotes():
    """With ``tile_exit_ends_episode`` a robot past half a tile from its spawn is done this step as a
    truncation (not a termination) and auto-resets one level up; one still on its tile walks on."""
    env = HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, tile_exit_ends_episode=True))
    flat = env.grid_type_names.index("flat")
    st = jax.jit(jax.vmap(env.reset_on_tile))(jax.random.split(jax.random.PRNGKey(0), 2), jnp.array([3, 3]),
                                     jnp.array([flat, flat]))
    # the second robot 3.2 m along y (the next level's flat tile), standing on it as the first does
    qpos = st.pipeline_state.qpos.at[1, 1].add(3.2)
    st = st.replace(pipeline_state=st.pipeline_state.replace(qpos=qpos))
    out = jax.jit(jax.vmap(env.step))(st, jnp.zeros((2, 18)))
    np.testing.assert_array_equal(np.asarray(out.info["truncation"]), [0.0, 1.0])
    np.testing.assert_array_equal(np.asarray(out.metrics["terminated"]), [0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(out.info["terrain_level"]), [3, 4])
    assert float(out.info["step"][0]) == 1 and float(out.info["step"][1]) == 0  # a fresh episode


def test_commands_off_the_flat_tiles_keep_the_start_ranges_from_rough_command_level():
    env = HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2))
    legacy = HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, rough_command_level=None))
    assert env.cfg.rough_command_level == 2 and env._flat_types == (5,)  # the MJCF names its columns
    prog = lambda e, lvl, t: float(e._command_progress(jnp.asarray(0.8), jnp.asarray(lvl), jnp.asarray(t)))  # noqa: E731
    assert prog(env, 1, 2) == pytest.approx(0.8)  # below the level: the grown ranges
    assert prog(env, 2, 2) == 0.0 and prog(env, 9, 0) == 0.0  # stairs, slopes from level 2: start ranges
    assert prog(env, 9, 5) == pytest.approx(0.8)  # the flat column keeps them at any level
    assert prog(legacy, 9, 2) == pytest.approx(0.8)
    c = env.cfg.commands
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    sample = jax.vmap(lambda k, t: env._sample_command(k, jnp.asarray(1.0), jnp.asarray(4), t), in_axes=(0, None))
    rough, flat = np.asarray(sample(keys, jnp.asarray(2))), np.asarray(sample(keys, jnp.asarray(5)))
    assert np.all(np.abs(rough) <= np.array([c.lin_x_start, c.lin_y_start, c.yaw_start]) + 1e-6)
    assert np.abs(flat[:, 0]).max() > c.lin_x_start and np.abs(flat[:, 2]).max() > c.yaw_start


def test_commanded_travel_integrates_the_command_along_the_heading(flat_fns):
    """info['cmd_travel'] is sum(R(heading) c_xy) dt over the episode, whatever the robot did."""
    reset, step = flat_fns
    state = reset(jax.random.split(jax.random.PRNGKey(3), N_ENVS))
    expected = np.zeros((N_ENVS, 2))
    for _ in range(3):
        cmd = np.asarray(state.info["command"])
        state = step(state, jnp.zeros((N_ENVS, 18)))
        w, x, y, z = np.asarray(state.pipeline_state.qpos)[:, 3:7].T  # the heading after the step's physics
        heading = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        c, s = np.cos(heading), np.sin(heading)
        expected += 0.02 * np.stack([c * cmd[:, 0] - s * cmd[:, 1], s * cmd[:, 0] + c * cmd[:, 1]], axis=1)
    assert np.abs(expected).max() > 1e-3  # some env was commanded to move
    np.testing.assert_allclose(np.asarray(state.info["cmd_travel"]), expected, atol=1e-5)


def test_config_validation():
    with pytest.raises(ValueError, match="unknown terms"):
        EnvConfig(reward_weights={"speed": 1.0})
    with pytest.raises(ValueError, match="terrain_demotion"):
        EnvConfig(terrain_demotion="never")
    with pytest.raises(ValueError, match="rough_command_level"):
        EnvConfig(rough_command_level=-1)
    with pytest.raises(ValueError, match="friction"):
        replace(EnvConfig(), randomization={"friction": (-0.1, 0.5)})
    with pytest.raises(ValueError, match="unknown field"):
        replace(EnvConfig(), colour="red")
    with pytest.raises(ValueError, match="multiple"):
        HexapodEnv(EnvConfig(ctrl_dt=0.0123))


def test_terrain_type_weights_set_the_share_of_envs_per_grid_column():
    from wbcl_jax.rl.train import reweighted_tile_counts

    for bad in ({"stairs_up": -1.0}, {"stairs_up": float("nan")}, {"stairs_up": "3"}, ["stairs_up"]):
        with pytest.raises(ValueError, match="terrain_type_weights"):
            EnvConfig(scene="terrain_grid", terrain_type_weights=bad)
    with pytest.raises(ValueError, match=r"unknown terrain types \['stair_up'\].*stairs_up"):
        HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, terrain_type_weights={"stair_up": 2.0}))
    zero = {n: 0.0 for n in ("smooth_slope", "rough_slope", "stairs_up", "stairs_down", "rough_flat", "flat")}
    with pytest.raises(ValueError, match="every type weighs 0"):
        HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, terrain_type_weights=zero))
    # off the grid the weights do not apply (eval reuses training configs on other scenes)
    assert HexapodEnv(EnvConfig(scene="flat", history_length=2, terrain_type_weights={"x": 1.0})).terrain_type_probs is None

    env = HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2, terrain_type_weights={"stairs_up": 5.0, "flat": 0.0}))
    np.testing.assert_allclose(env.terrain_type_probs, np.array([1, 1, 5, 1, 1, 0]) / 9)
    uniform = HexapodEnv(EnvConfig(scene="terrain_grid", history_length=2))
    keys = jax.random.split(jax.random.PRNGKey(3), 900)
    lv, ty = (np.asarray(a) for a in jax.jit(jax.vmap(env.sample_tile))(keys))
    share = np.bincount(ty, minlength=6) / ty.size
    assert share[5] == 0 and abs(share[2] - 5 / 9) < 0.05 and abs(share[0] - 1 / 9) < 0.03
    assert lv.min() == 0 and lv.max() == env.cfg.max_init_level
    ulv, uty = (np.asarray(a) for a in jax.jit(jax.vmap(uniform.sample_tile))(keys))
    assert abs(np.bincount(uty, minlength=6)[2] / uty.size - 1 / 6) < 0.04
    np.testing.assert_array_equal(ulv, lv)  # the level draw is the same with or without weights

    # a resumed run: 12 envs on two columns -> 10 envs by the weights, each column's levels kept
    counts = np.zeros((10, 6), np.int64)
    counts[7, 0], counts[8, 0], counts[2, 2], counts[4, 2] = 6, 2, 3, 1
    p = np.array([1, 0, 3, 0, 0, 0]) / 4
    out = reweighted_tile_counts(counts, p, 10, 3)
    assert out.sum() == 10 and out[:, 1:2].sum() == 0 and out[:, 3:].sum() == 0
    assert out[:, 2].sum() in (7, 8) and out[:, 0].sum() in (2, 3)
    assert set(np.nonzero(out[:, 0])[0]) <= {7, 8} and set(np.nonzero(out[:, 2])[0]) <= {2, 4}
    assert out[2, 2] > out[4, 2]
    # the types' shares hold within one env even when every column spreads over many levels
    spread = np.full((10, 6), 50, np.int64)
    out = reweighted_tile_counts(spread, np.array([1, 1, 3, 1, 1, 1]) / 8, 16, 3)
    np.testing.assert_array_equal(out.sum(0), [2, 2, 6, 2, 2, 2])
    # a weighted column the run had no env on starts at the initial levels
    out = reweighted_tile_counts(counts, np.array([0, 0, 0, 0, 0, 1.0]), 8, 3)
    assert out[:, 5].sum() == 8 and set(np.nonzero(out[:, 5])[0]) <= {0, 1, 2, 3} and out[:4, 5].min() == 2
