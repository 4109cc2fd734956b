"""Deployment loop (issue 7): plant, sensors, controllers, config, monitor, export, CLI.

An untrained policy is used throughout: the tests check the mechanics (rates, shapes, what reaches
a controller, hazards, torque bounds, overrides, export round trips, errors), not walking. The
checkpoint is written once per module by ``checkpoint.save`` in the training loop's format (config
in meta.json) from freshly initialised networks; the deployment reads only the parameters and the
normaliser, so the batched env state of a full TrainState is left out (its MJX reset compile would
cost ~25 s here). The whole-body follower is compiled once per config and process (controllers
share it), and the durations are a few tens of ticks.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from wbcl_jax import robot as robot_lib
from wbcl_jax.deploy import config as dcfg
from wbcl_jax.deploy import export as dexport
from wbcl_jax.deploy.controllers import (ConstantPolicy, PolicyController, StandController, StatePacking,
                                         fuse_contacts,
                                         policy_source)
from wbcl_jax.deploy.interface import EpisodeLog, Sensors, run_episode
from wbcl_jax.deploy.loop import Plant, PlantOptions, Truth
from wbcl_jax.deploy.monitor import SafetyMonitor, format_report, timing_report
from wbcl_jax.deploy.sensors import SENSOR_FIELDS, SensorNoise, read_sensors

REPO = pathlib.Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
CMD = np.array([0.3, 0.0, 0.1])


@pytest.fixture(scope="module")
def spec():
    return robot_lib.robot_spec(robot_lib.load_model("flat"))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    from wbcl_jax.rl import checkpoint
    from wbcl_jax.rl import config as config_lib
    from wbcl_jax.rl.networks import Networks
    from wbcl_jax.rl.train import TrainState

    d = json.loads((REPO / "experiments" / "cpu_small.json").read_text())
    cfg = config_lib.from_dict(d)
    nets = Networks(cfg.networks)
    k = cfg.env_config().history_length
    params = nets.init(jax.random.PRNGKey(3), k)
    # Larger last-layer weights than the init's, so actions and estimates vary with the input.
    params = jax.tree_util.tree_map(lambda x: x * 3.0, params)
    state = TrainState(params=params, opt_state={}, normalizer=nets.init_normalizer(), curriculum={},
                       env_state=None, ep_return=jnp.zeros(1), ep_length=jnp.zeros(1),
                       rng=jax.random.PRNGKey(0), iteration=jnp.zeros((), jnp.int32))
    out = tmp_path_factory.mktemp("run") / "checkpoints"
    checkpoint.save(out, jax.tree_util.tree_map(jnp.asarray, state), 0, meta={"config": cfg.to_dict()})
    return out.parent


@pytest.fixture(scope="module")
def policy(ckpt):
    from wbcl_jax.rl.policy import Policy

    return Policy.from_checkpoint(ckpt)


@pytest.fixture(scope="module")
def wbc_log(policy):
    ctrl = PolicyController(policy, "wbc")
    log = run_episode(ctrl, "flat", CMD, 0.1)
    return ctrl, log


@pytest.fixture(scope="module")
def exports(policy, spec, tmp_path_factory):
    from wbcl_jax.follower import DEPLOYMENT_CONFIG, WholeBodyFollower

    d = tmp_path_factory.mktemp("export")
    p = dexport.export_policy(policy, d / "policy.zip")
    f = dexport.export_follower(WholeBodyFollower(spec, DEPLOYMENT_CONFIG), d / "follower.zip")
    return p, f


# ---------------------------------------------------------------------------- interface and plant
def test_interface_names():
    assert SENSOR_FIELDS == ("t", "imu_quat", "imu_gyro", "imu_acc", "q", "qd", "foot_pressure")
    s = Sensors(0.0, *(np.zeros(n) for n in (4, 3, 3, 18, 18, 6)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.t = 1.0
    names = {f.name for f in dataclasses.fields(EpisodeLog)}
    assert {"t", "base_pos", "base_quat", "base_lin_vel_world", "base_lin_vel_body", "base_ang_vel_body", "q", "qd",
            "tau", "foot_pos", "foot_contact", "foot_force", "command", "fell", "fall_time", "tick_time",
            "info"} <= names


@pytest.mark.parametrize("plant_dt", [0.001, 0.002])
def test_plant_contact_is_stable(spec, plant_dt):
    """A PD stand on the 500 Hz loop: six feet loaded with the weight, no bounce, no creep."""
    log = run_episode(StandController(), "flat", np.zeros(3), 1.0, plant=PlantOptions(plant_dt=plant_dt))
    assert len(log) == 500 and not log.fell
    half = slice(250, None)
    z = log.base_pos[half, 2]
    assert z.std() < 1e-3 and 0.15 < z.mean() < 0.2
    assert log.foot_contact[half].all()
    fz = log.foot_force[half, :, 2].sum(axis=1)
    np.testing.assert_allclose(fz, spec.total_mass * 9.81, rtol=0.03)
    assert np.abs(log.base_lin_vel_world[half, 2]).max() < 0.01
    creep = np.linalg.norm(log.foot_pos[-1, :, :2] - log.foot_pos[250, :, :2], axis=-1)
    assert creep.max() < 5e-3


def _creep_on_the_ramp(options: PlantOptions) -> np.ndarray:
    """Feet's slide [m] from 1 s to 3 s of a joint-PD stand on the slope scene's 20 deg ramp (x = 2 m)."""
    m = Plant("slope", options).model
    s = robot_lib.robot_spec(m)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0) if m.nkey else mujoco.mj_resetData(m, d)
    q0 = d.qpos[s.qpos_adr].copy()
    th = np.deg2rad(20.0)
    d.qpos[0], d.qpos[2] = 2.0, d.qpos[2] + np.tan(th) + 0.02
    d.qpos[3:7] = [np.cos(-th / 2), 0.0, np.sin(-th / 2), 0.0]  # pitched nose-up with the ramp
    sites = [m.site(f"{leg}_foot").id for leg in robot_lib.LEGS]
    feet = []
    for k in range(3000):
        d.ctrl[:] = np.clip(200.0 * (q0 - d.qpos[s.qpos_adr]) - 2.0 * d.qvel[s.dof_adr], -33.5, 33.5)
        mujoco.mj_step(m, d)
        if k in (999, 2999):
            feet.append(np.array([d.site_xpos[i][:2] for i in sites]))
    assert d.qpos[2] > 0.4  # still standing on the ramp
    return np.linalg.norm(feet[1] - feet[0], axis=-1)


def test_plant_noslip_or_impratio_removes_the_friction_creep_on_the_slope():
    """MuJoCo's soft friction lets loaded feet creep inside their friction cone (tan 20 deg = 0.36 < mu 1):
    ~3.5 cm in 2 s standing still, which the 4 cm slip hazard counts. noslip_iterations removes it."""
    default = _creep_on_the_ramp(PlantOptions())
    assert default.min() > 0.02, default
    noslip = _creep_on_the_ramp(PlantOptions(noslip_iterations=10))
    assert noslip.max() < 2e-3, noslip
    stiff = _creep_on_the_ramp(PlantOptions(impratio=100.0))  # stiffer friction: most of the creep goes
    assert stiff.max() < 0.3 * default.min(), stiff
    with pytest.raises(ValueError, match="noslip_iterations"):
        PlantOptions(noslip_iterations=-1)
    with pytest.raises(ValueError, match="impratio"):
        PlantOptions(impratio=0.0)


def test_stand_time_hands_over_a_standing_robot(spec):
    """PlantOptions.stand_time: the controller's first tick sees the robot standing on loaded feet at
    t = 0 (a robot after its stand-up routine); without it, the spawn with every foot in the air."""
    first = {}

    class Spy(StandController):
        def reset(self, s):
            first["reset"] = s
            super().reset(s)

    log = run_episode(Spy(), "flat", np.zeros(3), 0.01)
    assert first["reset"].t == 0.0 and np.all(first["reset"].foot_pressure == 0.0)
    z_spawn = log.base_pos[0, 2]
    log = run_episode(Spy(), "flat", np.zeros(3), 0.01, plant=PlantOptions(stand_time=0.3))
    s = first["reset"]
    assert s.t == 0.0 and log.t[0] == 0.0 and len(log) == 5
    assert np.all(s.foot_pressure > 20.0)  # each foot carries a share of the ~300 N weight
    np.testing.assert_allclose(s.foot_pressure.sum(), spec.total_mass * 9.81, rtol=0.05)
    assert z_spawn - 0.02 < log.base_pos[0, 2] < z_spawn  # settled a few mm below the spawn
    assert np.abs(log.base_lin_vel_world[0]).max() < 0.02
    with pytest.raises(ValueError, match="stand_time"):
        PlantOptions(stand_time=-1.0)


def test_heightfield_scene_spawns_on_the_terrain(spec):
    log = run_episode(StandController(), "rough", np.zeros(3), 0.3)
    assert not log.fell
    assert log.foot_contact[-1].sum() >= 5
    np.testing.assert_allclose(log.foot_force[-20:, :, 2].sum(1).mean(), spec.total_mass * 9.81, rtol=0.1)


@pytest.mark.parametrize("scene", ["flat", "rough"])
def test_spawn_puts_the_lowest_foot_at_the_clearance(scene):
    """As in the env: the lowest foot starts SPAWN_CLEARANCE above the terrain under it."""
    from wbcl_jax.deploy.loop import SPAWN_CLEARANCE, Plant, default_qpos

    plant = Plant(scene)
    for xy in (np.zeros(2), np.array([1.3, -0.7])):
        qpos = default_qpos(plant, 0.4, xy)
        d = mujoco.MjData(plant.model)
        d.qpos[:] = qpos
        mujoco.mj_kinematics(plant.model, d)
        feet = d.site_xpos[np.asarray(plant.spec.foot_site_ids)]
        gap = feet[:, 2] - plant.spec.foot_radius - plant.terrain_height(feet[:, :2])
        assert gap.min() == pytest.approx(SPAWN_CLEARANCE, abs=1e-9) and gap.max() < 0.05


def test_fall_is_detected_and_stops_the_episode():
    plant = Plant("flat")
    qpos = plant.model.qpos0.copy()
    qpos[2] = 0.4
    qpos[3:7] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # rolled 90 deg: over the 60 deg limit
    log = run_episode(StandController(), "flat", np.zeros(3), 0.5, init=qpos)
    assert log.fell and log.fall_time == pytest.approx(0.0) and len(log) == 1
    log = run_episode(StandController(), "flat", np.zeros(3), 0.05, init=qpos,
                      plant=PlantOptions(stop_on_fall=False))
    assert log.fell and len(log) == 25


def test_episode_stops_where_stop_when_holds():
    """A course trial ends at its goal (the eval's ``goal_reached``), so walking on past the end of
    the course's heightfield cannot turn a success into a fall."""
    from wbcl_jax.eval import metrics
    from wbcl_jax.eval.experiments import goal_reached

    log = run_episode(StandController(), "flat", np.zeros(3), 0.5, stop_when=lambda tr: tr.t >= 0.1 - 1e-9)
    assert len(log) == 51 and log.t[-1] == pytest.approx(0.1) and not log.fell
    log = run_episode(StandController(), "slope", np.zeros(3), 0.5, init={"xy": (7.5, 0.0)},
                      stop_when=goal_reached(6.85))
    assert len(log) == 1 and metrics.success(log, 6.85)
    log = run_episode(StandController(), "slope", np.zeros(3), 0.05, stop_when=goal_reached(6.85))
    assert len(log) == 25 and not metrics.success(log, 6.85)


def test_steer_changes_the_command_the_controller_gets():
    """``steer`` (the eval's operator) sees the truth and the command; the controller gets its output."""
    seen = []

    class Spy(StandController):
        def __call__(self, s, command):
            seen.append(np.array(command))
            return super().__call__(s, command)

    log = run_episode(Spy(), "flat", np.array([0.5, 0.0, 0.0]), 0.01,
                      steer=lambda tr, c: c + np.array([0.0, 0.0, 0.1 + tr.base_pos[1]]))
    np.testing.assert_allclose(np.stack(seen)[:, 2], 0.1 + log.base_pos[:, 1])
    np.testing.assert_allclose(log.command, np.stack(seen))
    with pytest.raises(ValueError, match="steer"):
        run_episode(StandController(), "flat", np.zeros(3), 0.01, steer=lambda tr, c: c[:2])


def test_run_episode_rejects_bad_input():
    with pytest.raises(ValueError, match="command"):
        run_episode(StandController(), "flat", np.zeros(2), 0.01)
    with pytest.raises(ValueError, match="duration"):
        run_episode(StandController(), "flat", np.zeros(3), -1.0)
    with pytest.raises(ValueError, match="control_dt"):
        run_episode(StandController(control_dt=0.004), "flat", np.zeros(3), 0.01)
    with pytest.raises(ValueError, match="init: unknown keys"):
        run_episode(StandController(), "flat", np.zeros(3), 0.01, init={"pos": 0})
    with pytest.raises(ValueError, match="unknown scene"):
        run_episode(StandController(), "moon", np.zeros(3), 0.01)

    class Bad(StandController):
        def __call__(self, s, c):
            return np.zeros(12)

    with pytest.raises(ValueError, match="shape"):
        run_episode(Bad(), "flat", np.zeros(3), 0.01)


# ---------------------------------------------------------------------------- sensors
def test_sensors_are_the_truth_without_noise(spec):
    plant = Plant("flat")
    plant.reset({"qvel": np.linspace(-0.5, 0.5, 24)})
    s = read_sensors(plant.model, plant.data, plant.layout)
    d = plant.data
    np.testing.assert_allclose(s.imu_quat, d.qpos[3:7], atol=1e-9)
    np.testing.assert_allclose(s.imu_gyro, d.qvel[3:6], atol=1e-9)  # the env's body-frame angular velocity
    np.testing.assert_allclose(s.q, d.qpos[spec.qpos_adr])
    np.testing.assert_allclose(s.qd, d.qvel[spec.dof_adr])
    for f in ("imu_quat", "imu_gyro", "imu_acc", "q", "qd", "foot_pressure"):
        assert not getattr(s, f).flags.writeable
    # Standing: the pressure sensors carry the weight, and equal the plant's normal forces.
    log_s = []

    class Spy(StandController):
        def __call__(self, sensors, command):
            log_s.append(sensors)
            return super().__call__(sensors, command)

    log = run_episode(Spy(), "flat", np.zeros(3), 0.5)
    assert log_s[-1].foot_pressure.sum() == pytest.approx(spec.total_mass * 9.81, rel=0.03)
    np.testing.assert_allclose(log_s[-1].foot_pressure, log.foot_force[-1, :, 2], rtol=0.05, atol=1.0)
    np.testing.assert_allclose(log_s[-1].imu_acc, [0.0, 0.0, 9.81], atol=0.3)  # at rest: the specific force is +g


def test_sensor_noise(spec):
    plant = Plant("flat")
    plant.reset()
    noise = SensorNoise(quat=0.01, gyro=0.05, acc=0.1, q=0.01, qd=0.1, pressure=1.0)
    rng = np.random.default_rng(0)
    clean = read_sensors(plant.model, plant.data, plant.layout)
    noisy = [read_sensors(plant.model, plant.data, plant.layout, noise, rng) for _ in range(300)]
    dq = np.stack([n.q - clean.q for n in noisy])
    assert dq.std() == pytest.approx(0.01, rel=0.1) and abs(dq.mean()) < 2e-3
    dg = np.stack([n.imu_gyro - clean.imu_gyro for n in noisy])
    assert dg.std() == pytest.approx(0.05, rel=0.15)
    assert all(abs(np.linalg.norm(n.imu_quat) - 1) < 1e-9 for n in noisy)
    assert all((n.foot_pressure >= 0).all() for n in noisy)
    with pytest.raises(ValueError, match="'gyro'"):
        SensorNoise(gyro=-1.0)


def test_controller_gets_only_sensors_and_the_command(policy):
    """Everything passed in is a Sensors or the (3,) command, and the torques are a function of
    those alone: a second controller fed the recorded inputs offline, with no plant, reproduces them."""
    seen = []

    class Recording(PolicyController):
        def reset(self, sensors):
            seen.append(("reset", sensors))
            super().reset(sensors)

        def __call__(self, sensors, command, *extra, **kw):
            assert not extra and not kw
            seen.append(("call", sensors, np.array(command)))
            return super().__call__(sensors, command)

    ctrl = Recording(policy, "pd")
    log = run_episode(ctrl, "flat", CMD, 0.06)
    assert seen[0][0] == "reset" and len(seen) == 1 + len(log)
    for item in seen:
        s = item[1]
        assert type(s) is Sensors
        assert tuple(f.name for f in dataclasses.fields(s)) == SENSOR_FIELDS
        if item[0] == "call":
            assert item[2].shape == (3,)
    replay = PolicyController(policy, "pd")
    replay.reset(seen[0][1])
    taus = np.stack([replay(s, c) for _, s, c in seen[1:]])
    np.testing.assert_allclose(taus, log.tau, atol=1e-9)


# ---------------------------------------------------------------------------- policy controller
def test_policy_rate_and_observation_match_the_env(policy, flat_env):
    ctrl = PolicyController(policy, "pd")
    seen = []

    class Spy:
        name = "spy"
        control_dt = ctrl.control_dt

        def reset(self, s):
            ctrl.reset(s)

        def __call__(self, s, c):
            seen.append((s, c))
            return ctrl(s, c)

    log = run_episode(Spy(), "flat", CMD, 0.1)
    info = log.info if log.info else ctrl.episode_info()
    ticks = np.asarray(info["policy_tick"])
    assert ctrl.decimation == 10 and np.nonzero(ticks)[0].tolist() == [0, 10, 20, 30, 40]
    tgt = np.asarray(info["target"])
    for a in range(0, 50, 10):  # targets held between policy ticks
        np.testing.assert_array_equal(tgt[a:a + 10], np.broadcast_to(tgt[a], (10, 18)))
    assert not np.allclose(tgt[0], tgt[10])
    # The last observation equals HexapodEnv._obs_state on the same state, command and last action.
    k1 = policy.history_length + 1
    assert ctrl._history.shape == (k1, 64)
    s, c = seen[40]
    last_action = (tgt[30] - ctrl.q0) / ctrl.source.action_scale
    qpos = np.concatenate([[0, 0, 0.2], s.imu_quat, s.q])
    qvel = np.concatenate([[0, 0, 0], s.imu_gyro, s.qd])
    ref = flat_env._obs_state(SimpleNamespace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.asarray(qvel, jnp.float32)),
                              jnp.asarray(c, jnp.float32), jnp.asarray(last_action, jnp.float32))
    np.testing.assert_allclose(ctrl._history[-1], np.asarray(ref), atol=1e-5)
    # History: oldest first; the first observation was tiled k+1 times at the first policy tick.
    assert np.allclose(ctrl._history[0], ctrl._history[k1 - 5])
    assert not np.allclose(ctrl._history[-1], ctrl._history[-2])


def test_wbc_controller_torques_within_limits(wbc_log, spec):
    ctrl, log = wbc_log
    assert len(log) == 50 and log.tau.shape == (50, 18)
    assert np.all(np.isfinite(log.tau)) and np.all(np.abs(log.tau) <= spec.torque_limit + 1e-9)
    info = log.info
    assert np.asarray(info["policy_tick"]).sum() == 5
    assert info["e_hat"].shape == (50, 10) and info["contact_used"].shape == (50, 6)
    status = np.asarray(info["follower_status"])
    # 1 = the iteration cap (FollowerConfig.max_iter) returned the best feasible iterate; 2 = PD fallback.
    assert np.isin(status, (0, 1, 2)).all() and (status == 0).any()
    assert np.asarray(info["follower_fallback"]).mean() < 0.5
    assert np.all(np.asarray(info["follower_iterations"]) > 0)
    # Friction: the estimate clipped to the configured range (no fixed friction in the default config).
    mu = np.asarray(info["friction_used"])
    np.testing.assert_allclose(mu, np.clip(info["e_hat"][:, 9], 0.1, 1.5), atol=1e-6)
    # The WBC's torques are not the PD law's: it really solved the QP.
    pd = 80 * (np.asarray(info["target"]) - log.q) - 2 * log.qd
    assert np.abs(log.tau - np.clip(pd, -33.5, 33.5)).max() > 0.5


def test_packed_follower_tick_matches_solve_terms(policy):
    """The controller's packed tick (one float32 buffer in, one small vector out, the state kept
    as the jitted call's arrays) gives the torques and solver info of ``jit(solve_terms)`` on the
    separate arrays, tick by tick over an episode of a policy whose limits bind (active-set ticks
    included), each path carrying its own warm-start state."""
    ctrl = PolicyController(policy, "wbc")
    f = ctrl.follower
    calls = []
    step = f.step
    f.step = lambda *a: calls.append(a[:6]) or step(*a)
    run_episode(ctrl, "flat", CMD, 0.04)
    assert len(calls) >= 20
    s_new, s_old = f.init_state(), f.init_state()
    iters = 0
    for a in calls:
        tau, info, s_new = step(*a, s_new)
        tau_ref, info_ref, s_old = f.step_unpacked(*a, s_old)
        np.testing.assert_allclose(tau, tau_ref, atol=1e-6, rtol=0)
        assert info == pytest.approx(info_ref, abs=1e-6)
        for x, y in zip(jax.tree_util.tree_leaves(s_new), jax.tree_util.tree_leaves(s_old)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-6)
        iters += info["iterations"]
    assert iters > 0  # the active-set path ran, not only the fast path
    assert f._tick._cache_size() == 1  # one compile: no retracing per tick


def test_state_packing_round_trip(spec):
    """The follower state packed into (int32, float32) vectors and back is the same pytree, leaf
    for leaf (dtypes and shapes included, zero-size leaves too); other dtypes are refused."""
    from wbcl_jax.follower.config import DEPLOYMENT_CONFIG
    from wbcl_jax.follower.wbc import WholeBodyFollower

    wbc = WholeBodyFollower(spec, DEPLOYMENT_CONFIG)
    st0 = wbc.init_state()
    rng = np.random.default_rng(0)
    leaves, treedef = jax.tree_util.tree_flatten(st0)
    rand = [jnp.asarray(rng.random(a.shape) > 0.5) if a.dtype == bool else
            jnp.asarray(rng.integers(-5, 1 << 30, a.shape), a.dtype) if a.dtype == jnp.int32 else
            jnp.asarray(rng.standard_normal(a.shape), a.dtype) for a in leaves]
    st = jax.tree_util.tree_unflatten(treedef, rand)
    pk = StatePacking(st0)
    si, sf = pk.pack(st)
    assert si.dtype == jnp.int32 and sf.dtype == jnp.float32 and si.ndim == sf.ndim == 1
    back = pk.unpack(si, sf)
    assert jax.tree_util.tree_structure(back) == treedef
    for a, b in zip(jax.tree_util.tree_leaves(back), rand):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(TypeError, match="float64"):
        StatePacking({"x": np.zeros(3, np.float64)})


def test_wbc_stands_the_robot_from_sensors_alone(spec):
    """No network (ConstantPolicy: default-pose targets, all feet in stance): the deployment stack,
    on dynamics built from the sensors only, holds the trunk where it stands."""
    plant = Plant("flat")
    qpos = plant.model.qpos0.copy()
    qpos[2] = 0.1745  # the PD stand's height: feet on the ground from the first tick
    qpos[spec.qpos_adr] = spec.default_pose
    ctrl = PolicyController(ConstantPolicy(), "wbc")
    log = run_episode(ctrl, "flat", np.zeros(3), 0.1, init={"qpos": qpos})
    assert not log.fell and (np.asarray(log.info["follower_status"]) == 0).all()
    assert not np.asarray(log.info["follower_fallback"]).any()
    assert np.abs(log.base_pos[:, 2] - qpos[2]).max() < 4e-3
    assert np.abs(log.q - spec.default_pose).max() < 0.02
    np.testing.assert_allclose(log.foot_force[-1, :, 2].sum(), spec.total_mass * 9.81, rtol=0.05)


def test_contact_fusion():
    p = np.array([0.9, 0.9, 0.1, 0.1, 0.5, 0.5])
    F = np.array([50.0, 0.0, 50.0, 0.0, 5.0, 0.0])
    assert np.array_equal(fuse_contacts(p, F, "estimator", 5.0, 2.0), p)
    fused = fuse_contacts(p, F, "fused", 5.0, 2.0) > 0.5
    assert fused.tolist() == [True, False, True, False, False, False]  # a loaded foot is stance
    assert fuse_contacts(p, F, "fused", 5.0, 2.0)[4] == pytest.approx(0.5)  # neutral pressure: the estimate
    assert (fuse_contacts(p, F, "pressure", 5.0, 2.0) > 0.5).tolist() == [True, False, True, False, False, False]


def test_overrides_change_the_follower_bounds(policy, spec):
    base = PolicyController(policy, "wbc")
    over = PolicyController(policy, "wbc", overrides={"joint_range": {"KFE": [0.3, 2.0], "RF_KFE": [0.4, 1.8]},
                                                      "torque_cap": 20.0, "fixed_friction": 0.3, "soil": "clay",
                                                      "stack": [["T1", "T2", "T3"], ["T4"], ["T6"], ["T5", "T7"]]})
    kfe = [i for i, n in enumerate(spec.joint_names) if n.endswith("KFE")]
    lb, lo = base.follower.wbc.limits, over.follower.wbc.limits
    np.testing.assert_allclose(np.asarray(lo.q_min)[kfe], [0.4, 0.3, 0.3, 0.3, 0.3, 0.3])
    np.testing.assert_allclose(np.asarray(lo.q_max)[kfe], [1.8, 2.0, 2.0, 2.0, 2.0, 2.0])
    np.testing.assert_allclose(np.asarray(lb.q_min)[kfe], spec.joint_range[kfe, 0])
    assert np.all(np.asarray(lo.tau_max) == 20.0) and np.all(np.asarray(lb.tau_max) == 33.5)
    assert over.follower.wbc.qp_levels != base.follower.wbc.qp_levels
    assert over.config.soil == "clay" and over.config.fixed_friction == 0.3
    # The fixed friction replaces the estimate (the follower's own precedence rule, no compile needed).
    from wbcl_jax.follower.base import FollowerInput

    inp = FollowerInput(np.zeros(18), np.zeros(18), np.zeros(18), np.ones(6), np.asarray(0.9))
    assert float(over.follower.wbc.friction(inp)) == pytest.approx(0.3)
    assert float(base.follower.wbc.friction(inp)) == pytest.approx(0.9)


def test_pd_follower_uses_training_gains_and_overrides(policy):
    ctrl = PolicyController(policy, "pd", overrides={"torque_cap": 5.0, "joint_range": {"HFE": [0.7, 1.0]}})
    assert (ctrl.pd_kp, ctrl.pd_kd) == (80.0, 2.0)  # follower/pd.py's training defaults
    log = run_episode(ctrl, "flat", CMD, 0.04)
    assert np.abs(log.tau).max() <= 5.0 + 1e-12
    hfe = [i for i, n in enumerate(ctrl.spec.joint_names) if n.endswith("HFE")]
    t = np.clip(log.info["target"], ctrl._target_lo, ctrl._target_hi)
    assert t[:, hfe].min() >= 0.7 - 1e-12
    np.testing.assert_allclose(log.tau, np.clip(80 * (t - log.q) - 2 * log.qd, -5, 5), atol=1e-6)


def test_wbc_tracks_with_the_policys_training_gains(policy, exports):
    """A policy trained under the WBC is deployed with its T4 gains; a PD-trained one, and an explicit
    follower_config, keep the deployment defaults."""
    from wbcl_jax.follower import DEPLOYMENT_CONFIG
    from wbcl_jax.rl import config as config_lib
    from wbcl_jax.rl.policy import Policy

    d = dict(policy.cfg.to_dict(), follower="wbc", wbc={"kp": 900.0, "kd": 55.0, "max_iter": 6})
    wbc_pol = Policy(config_lib.from_dict(d), policy.params, policy.normalizer)
    ctrl = PolicyController(wbc_pol, "wbc")
    assert (ctrl.config.kp, ctrl.config.kd) == (900.0, 55.0) and (ctrl.follower.kp, ctrl.follower.kd) == (900.0, 55.0)
    assert ctrl.config.stack == DEPLOYMENT_CONFIG.stack and ctrl.config.max_iter == DEPLOYMENT_CONFIG.max_iter
    assert PolicyController(wbc_pol, "wbc", follower_config=DEPLOYMENT_CONFIG).config.kp == DEPLOYMENT_CONFIG.kp
    assert PolicyController(policy, "wbc").config.kp == DEPLOYMENT_CONFIG.kp  # trained with PD
    e = dexport.ExportedPolicy.load(exports[0])
    assert e.trained_follower == "pd" and e.trained_gains is None
    p = dexport.export_policy(wbc_pol, pathlib.Path(str(exports[0]).replace("policy.zip", "wbc_policy.zip")))
    assert dexport.ExportedPolicy.load(p).trained_gains == (900.0, 55.0)


# ---------------------------------------------------------------------------- config
def test_example_configs_load(spec):
    files = sorted((REPO / "experiments" / "deploy").glob("*.*"))
    assert len(files) >= 3
    for f in files:
        c = dcfg.load_deploy_config(f, spec=spec)
        assert c.follower_config.control_dt == c.control_dt
    c = dcfg.load_deploy_config(REPO / "experiments" / "deploy" / "sand_reduced_range.toml", spec=spec)
    rng = dict((n, (lo, hi)) for n, lo, hi in c.follower_config.joint_range)
    assert rng["RF_KFE"] == (0.3, 1.8) and rng["LB_KFE"] == (0.2, 2.2) and len(rng) == 6
    fc = dcfg.load_deploy_config(REPO / "experiments" / "deploy" / "stiff_tracking.toml", spec=spec).follower_config
    assert (fc.kp, fc.kd, fc.torque_cap, fc.stack) == (2000.0, 90.0, 20.0, dcfg.DeployConfig().follower_config.stack)
    fb = dcfg.load_deploy_config(REPO / "experiments" / "deploy" / "stiff_tracking_budget.toml", spec=spec).follower_config
    assert (fb.kp, fb.kd, fb.torque_cap, fb.iter_budget) == (2000.0, 90.0, 20.0, 5) and fc.iter_budget is None
    assert c.follower_config.soil == "dry_sand" and c.noise.gyro == 0.01
    caps = {n: dcfg.load_deploy_config(REPO / "experiments" / "deploy" / f"flat_stiff{n}.toml", spec=spec)
            .follower_config for n in ("", "_cap25", "_nocap")}
    assert [(f.kp, f.kd) for f in caps.values()] == [(1000.0, 60.0)] * 3
    assert (caps[""].torque_cap, caps["_cap25"].torque_cap) == (20.0, 25.0)
    # no cap: T3 holds the motors' limit
    assert caps["_nocap"].torque_cap is None
    k = dcfg.load_deploy_config(REPO / "experiments" / "deploy" / "flat_stiff_k1250.toml", spec=spec).follower_config
    assert (k.kp, k.kd, k.torque_cap) == (1250.0, 67.0, 20.0)
    # the deployment-stiffness sweep: the trained gains scaled at their damping ratio (kd ~ sqrt(kp)), cap kept
    for kp in (1500, 3000, 4000):
        f = dcfg.load_deploy_config(REPO / "experiments" / "deploy" / f"flat_stiff_k{kp}.toml", spec=spec).follower_config
        assert f.kp == kp and f.torque_cap == 20.0 and abs(f.kd - 60.0 * (kp / 1000.0) ** 0.5) < 0.1
    mu = dcfg.load_deploy_config(REPO / "experiments" / "deploy" / "stiff_tracking_mu04.toml", spec=spec).follower_config
    assert (mu.kp, mu.kd, mu.torque_cap, mu.fixed_friction, mu.stack) == (2000.0, 90.0, 20.0, 0.4, fc.stack)
    rt = dcfg.load_deploy_config(REPO / "experiments" / "deploy" / "stiff_tracking_mu04_rate4.toml", spec=spec)
    assert dataclasses.replace(rt.follower_config, torque_rate=None) == mu and rt.follower_config.torque_rate == 4.0
    assert mu.torque_rate is None


@pytest.mark.parametrize("d, field", [
    ({"sceen": "flat"}, "'sceen'"),
    ({"follower_config": {"frction": 0.3}}, "'frction'"),
    ({"noise": {"gyroscope": 0.1}}, "'noise.gyroscope'"),
    ({"follower_config": {"fixed_friction": -0.2}}, "'fixed_friction'"),
    ({"follower_config": {"joint_range": {"RF_KFE": [0.0, 4.5]}}}, "'joint_range'"),
    ({"follower_config": {"joint_range": {"HAA": [-1.0, 0.5]}}}, "outside the mechanical range"),
    ({"follower_config": {"joint_range": {"KNEE": [0.0, 1.0]}}}, "'follower_config.joint_range'"),
    ({"follower_config": {"stack": [["T1", "T9"]]}}, "'stack'"),
    ({"follower_config": {"control_dt": 0.02}}, "'follower_config.control_dt'"),
    ({"follower": "mpc"}, "'follower'"),
    ({"command": [0.5, 0.0]}, "'command'"),
    ({"policy_dt": 0.015}, "'policy_dt'"),
    ({"plant_dt": 0.0015}, "'plant_dt'"),
    ({"plant_noslip_iterations": -1}, "'plant_noslip_iterations'"),
    ({"plant_impratio": -1.0}, "'plant_impratio'"),
    ({"friction_range": [0.5, 0.1]}, "'friction_range'"),
    ({"contact_source": "vision"}, "'contact_source'"),
    ({"stand_time": -0.5}, "'stand_time'"),
    ({"scene": "moon"}, "'scene'"),
])
def test_deploy_config_errors_name_the_field(d, field, spec):
    with pytest.raises(ValueError) as e:
        dcfg.config_from_dict(d, spec=spec)
    assert field in str(e.value)


def test_config_file_errors(tmp_path, spec):
    p = tmp_path / "bad.toml"
    p.write_text('scene = "flat"\n[follower_config]\nfixed_friction = -1.0\n')
    with pytest.raises(ValueError, match="fixed_friction"):
        dcfg.load_deploy_config(p, spec=spec)
    p.write_text("scene = \n")
    with pytest.raises(ValueError, match="cannot parse"):
        dcfg.load_deploy_config(p, spec=spec)
    y = tmp_path / "x.yaml"
    y.write_text("a: 1")
    with pytest.raises(ValueError, match="use a .toml or .json"):
        dcfg.load_deploy_config(y, spec=spec)


# ---------------------------------------------------------------------------- monitor
def _truth(t, foot_xy, contact, q, fz=0.0):
    z3 = np.zeros(3)
    fp = np.concatenate([foot_xy, np.zeros((6, 1))], axis=1)
    force = np.zeros((6, 3))
    force[:, 2] = fz
    return Truth(t, z3, np.array([1.0, 0, 0, 0]), np.eye(3), z3, z3, z3, q, np.zeros(18), fp, contact, force, 0.1)


def test_monitor_counts_rising_edges_per_policy_window(spec):
    mon = SafetyMonitor(spec)
    xy = np.zeros((6, 2))
    c = np.ones(6, bool)
    q = np.asarray(spec.default_pose, float)
    mon.reset(_truth(0.0, xy, c, q))
    tau = np.zeros(18)
    for i in range(10):  # window 1: a 25 N m spike on one tick of joint 0
        mon.update(_truth(0.002 * i, xy, c, q), tau + (25.0 if i == 3 else 0.0) * np.eye(18)[0])
    assert mon.counts["hazard_torque"] == 1 and mon.windows == 1
    for i in range(10):  # window 2: quiet, so the torque hazard can rise again
        mon.update(_truth(0.02 + 0.002 * i, xy, c, q), tau)
    xy2 = xy.copy()
    xy2[2] = (0.05, 0.0)  # foot RB slides 5 cm in stance
    q2 = q.copy()
    q2[4] = spec.joint_range[4, 1]  # RM_HFE at its upper limit
    for w in range(3):  # three windows with the same state: each hazard counted once (rising edge)
        for i in range(10):
            mon.update(_truth(0.04 + 0.02 * w + 0.002 * i, xy2, c, q2), tau + 25.0 * np.eye(18)[0])
    s = mon.summary()
    assert s["hazard_slip"] == 1 and s["hazard_collision"] == 1 and s["hazard_torque"] == 2
    assert s["hazard_slip_loaded"] == 0  # no contact force on the feet: the loaded rule sees no stance
    assert s["max_slip"] == pytest.approx(0.05, abs=1e-6) and s["max_torque"] == pytest.approx(25.0)
    assert s["windows"] == 5
    # A new stance phase (lift-off, touch-down elsewhere) and another 5 cm slide count again.
    c2 = c.copy()
    c2[2] = False
    for xy_, cc in ((xy2, c2), (xy2, c), (xy2 + np.array([0.05, 0.0]), c)):
        for i in range(10):
            mon.update(_truth(0.1, xy_, cc, q2), tau)
    assert mon.counts["hazard_slip"] >= 2
    # The same slide with 80 N on the feet is a loaded slip as well.
    mon = SafetyMonitor(spec)
    mon.reset(_truth(0.0, xy, c, q, fz=80.0))
    for w, xy_ in enumerate((xy, xy2)):
        for i in range(10):
            mon.update(_truth(0.02 * w + 0.002 * i, xy_, c, q, fz=80.0), tau)
    assert mon.counts["hazard_slip"] == 1 and mon.counts["hazard_slip_loaded"] == 1


def test_monitor_on_the_plant(spec):
    """A controller driving RF_HAA against its stop at full torque: one torque and one limit hazard."""

    class Push(StandController):
        def __call__(self, s, c):
            tau = super().__call__(s, c)
            tau[0] = 33.5
            return tau

    mon = SafetyMonitor(spec)
    log = run_episode(Push(), "flat", np.zeros(3), 0.3, monitor=mon)
    h = log.hazards
    assert h["hazard_torque"] == 1 and h["hazard_collision"] >= 1 and h["windows"] == 15
    assert log.q[-1, 0] >= spec.joint_range[0, 1] - 0.01
    quiet = run_episode(StandController(), "flat", np.zeros(3), 0.3, monitor=SafetyMonitor(spec))
    assert quiet.hazards["hazard_torque"] == 0 and quiet.hazards["hazard_collision"] == 0


def test_timing_report(wbc_log):
    _, log = wbc_log
    rep = timing_report(log)
    for k in ("tick", "follower", "policy"):
        s = rep[k]
        assert s["p50_ms"] <= s["p99_ms"] <= s["max_ms"] and s["p50_ms"] > 0
    assert rep["policy"]["n"] == 5 and rep["tick"]["n"] == 50
    assert rep["overrun_ticks"] == int(np.sum(log.tick_time > 0.002))
    text = format_report(log)
    assert "p99" in text and "policy ticks" in text


def test_realtime_counts_overruns_and_keeps_going():
    class Slow(StandController):
        def __call__(self, s, c):
            time.sleep(0.003)  # over the 2 ms budget every tick
            return super().__call__(s, c)

    log = run_episode(Slow(), "flat", np.zeros(3), 0.02, realtime=True)
    assert len(log) == 10 and log.overruns >= 9
    t0 = time.perf_counter()
    log = run_episode(StandController(), "flat", np.zeros(3), 0.1, realtime=True)
    assert len(log) == 50 and time.perf_counter() - t0 >= 0.095  # paced to wall time


# ---------------------------------------------------------------------------- export
def test_policy_export_round_trip(policy, exports):
    p, _ = exports
    e = dexport.ExportedPolicy.load(p)
    assert e.history_length == policy.history_length and e.policy_dt == pytest.approx(0.02)
    assert e.action_scale == pytest.approx(0.5) and e.meta["format"] == dexport.POLICY_FORMAT
    rng = np.random.default_rng(1)
    act = policy_source(policy)._fn  # the jitted policy.student_fn() the controllers use
    for _ in range(3):
        s = rng.normal(size=64).astype(np.float32)
        h = rng.normal(size=(policy.history_length + 1, 64)).astype(np.float32)
        a_ref, aux = act({"state": s, "history": h})
        a, est = e.act(s, h)
        np.testing.assert_allclose(a, np.asarray(a_ref), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(est, np.asarray(aux["e_hat_vector"]), rtol=1e-5, atol=1e-6)
        assert np.abs(a).max() > 1e-3
    # The controller runs from the file as from the checkpoint.
    log_ck = run_episode(PolicyController(policy, "pd"), "flat", CMD, 0.04)
    log_ex = run_episode(PolicyController(p, "pd"), "flat", CMD, 0.04)
    np.testing.assert_allclose(log_ex.tau, log_ck.tau, atol=1e-4)


def test_follower_export_round_trip(policy, exports, wbc_log):
    _, f = exports
    ef = dexport.ExportedFollower.load(f)
    assert ef.control_dt == pytest.approx(0.002) and ef.config["stack"][2] == ["T5", "T6"]
    ctrl = PolicyController(p := exports[0], f)
    assert ctrl.kind == "wbc" and isinstance(ctrl.source, dexport.ExportedPolicy)
    log = run_episode(ctrl, "flat", CMD, 0.04)
    _, live = wbc_log  # the same episode with the live follower and the checkpoint's policy
    np.testing.assert_allclose(log.tau, live.tau[:20], atol=1e-3)
    np.testing.assert_array_equal(log.info["follower_status"], live.info["follower_status"][:20])
    with pytest.raises(ValueError, match="frozen"):
        PolicyController(p, f, overrides={"torque_cap": 20.0})


def test_bad_export_files(tmp_path):
    bad = tmp_path / "x.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(dexport.ExportError, match="not an export file"):
        dexport.ExportedPolicy.load(bad)
    with pytest.raises(dexport.ExportError, match="no such"):
        dexport.ExportedFollower.load(tmp_path / "missing.zip")


# ---------------------------------------------------------------------------- CLI
def test_cli(ckpt, tmp_path, capsys):
    from wbcl_jax.deploy.__main__ import build_parser, main

    helptext = build_parser().format_help()
    for opt in ("--scene", "--checkpoint", "--config", "--duration", "--command", "--follower", "--realtime",
                "--export", "--stand-time"):
        assert opt in helptext
    out = tmp_path / "rep.json"
    rc = main(["--checkpoint", str(ckpt), "--duration", "0.04", "--follower", "pd", "--command", "0.2", "0", "0",
               "--json", str(out), "--log", str(tmp_path / "log.npz"), "--stand-time", "0.05"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "hazards: slip" in text and "p99" in text
    rep = json.loads(out.read_text())
    assert rep["config"]["follower"] == "pd" and rep["timing"]["tick"]["n"] == 20
    assert rep["config"]["stand_time"] == 0.05
    assert set(rep["hazards"]) >= {"hazard_slip", "hazard_torque", "hazard_collision"}
    assert np.load(tmp_path / "log.npz")["tau"].shape == (20, 18)
    # --operator: the heading hold replaces the yaw-rate command (0.3 rad/s asked, ~0 given at heading 0)
    rc = main(["--checkpoint", str(ckpt), "--duration", "0.04", "--follower", "pd", "--command", "0.2", "0", "0.3",
               "--log", str(tmp_path / "op.npz"), "--operator"])
    assert rc == 0
    from wbcl_jax.deploy.operator import Operator

    lg = np.load(tmp_path / "op.npz")
    assert np.all(np.abs(lg["command"][:, 2]) < 0.05) and np.all(lg["command"][:, 0] == 0.2)
    heading = np.arctan2(2 * (lg["base_quat"][:, 0] * lg["base_quat"][:, 3] + lg["base_quat"][:, 1] * lg["base_quat"][:, 2]),
                         1 - 2 * (lg["base_quat"][:, 2] ** 2 + lg["base_quat"][:, 3] ** 2))
    op = Operator()
    want = np.clip(op.k_heading * (np.clip(-op.k_lateral * lg["base_pos"][:, 1], -op.max_heading, op.max_heading) - heading),
                   -op.max_yaw_rate, op.max_yaw_rate)
    np.testing.assert_allclose(lg["command"][:, 2], want, atol=1e-9)
    bad = tmp_path / "bad.toml"
    bad.write_text('[follower_config]\njoint_range = { RF_HFE = [-2.0, 1.0] }\n')
    assert main(["--checkpoint", str(ckpt), "--config", str(bad)]) == 2
    assert "joint_range" in capsys.readouterr().err
    rc = main(["--checkpoint", str(ckpt), "--export", str(tmp_path / "exp"), "--export-only"])
    assert rc == 0 and (tmp_path / "exp" / "policy.zip").is_file() and (tmp_path / "exp" / "follower.zip").is_file()


def test_live_wbc_compiled_tick_is_shared_per_spec_and_config(spec):
    """The compiled deployment tick is shared by controllers of the same robot and follower
    config, and not by a robot whose limits differ (they are constants of the compiled tick)."""
    import dataclasses

    from wbcl_jax.deploy.controllers import _LiveWBC
    from wbcl_jax.follower.config import DEPLOYMENT_CONFIG

    a, b = _LiveWBC(spec, DEPLOYMENT_CONFIG), _LiveWBC(dataclasses.replace(spec), DEPLOYMENT_CONFIG)
    assert a._tick is b._tick and a.wbc is b.wbc
    weaker = dataclasses.replace(spec, torque_limit=0.5 * spec.torque_limit)
    c = _LiveWBC(weaker, DEPLOYMENT_CONFIG)
    assert c._tick is not a._tick
    np.testing.assert_array_equal(c.wbc.spec.torque_limit, 0.5 * spec.torque_limit)
    assert spec.key() == dataclasses.replace(spec).key() != weaker.key()
    hash(spec.key())
