"""The checkpoints shipped under checkpoints/ load on a CPU and do what checkpoints/README.md says.

These are the trained weights a fresh clone evaluates with, so a change to the env, the
networks or the deployment loop that breaks them must fail here.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
FLAT_PD = REPO / "checkpoints" / "flat_pd"
FLAT_WBC_FT = REPO / "checkpoints" / "flat_wbc_ft"
FLAT_STIFF = REPO / "checkpoints" / "flat_stiff"
FLAT_STIFF_FT = REPO / "checkpoints" / "flat_stiff_ft"
FLAT_STIFF_START = REPO / "checkpoints" / "flat_stiff_start"
ROUGH_AIR = REPO / "checkpoints" / "rough_air"
ROUGH_AIR_EST = REPO / "checkpoints" / "rough_air_est"
ROUGH_AIR_CMD = REPO / "checkpoints" / "rough_air_cmd"
ROUGH_AIR_DAGGER = REPO / "checkpoints" / "rough_air_dagger"
ROUGH_AIR_STAIRS = REPO / "checkpoints" / "rough_air_stairs"
ROUGH_AIR_STAIRS_HIGH = REPO / "checkpoints" / "rough_air_stairs_high"
E2E = REPO / "checkpoints" / "e2e"
RMA = REPO / "checkpoints" / "rma"


@pytest.mark.parametrize("path", [FLAT_PD, FLAT_WBC_FT, FLAT_STIFF, FLAT_STIFF_FT, FLAT_STIFF_START, ROUGH_AIR,
                                  ROUGH_AIR_EST, ROUGH_AIR_CMD, ROUGH_AIR_DAGGER], ids=lambda p: p.name)
def test_shipped_checkpoint_records_its_origin(path):
    meta = json.loads((path / "meta.json").read_text())
    assert meta["kind"] == "learner" and meta["config"]["name"] in ("flat", "flat_pd", "flat_stiff", "flat_stiff_start",
                                                                          "rough_stiff_air", "rough_air_cmd",
                                                                          "rough_air_dagger")
    assert meta["env_steps"] > 50_000_000 and meta["git_revision"]
    from wbcl_jax.rl.policy import Policy

    pol = Policy.from_checkpoint(path)
    assert pol.cfg.networks.method == "wbcl" and pol.history_length == 32
    # trained before the option existed (no key in meta): loaded as trained, the estimator reading the command
    hidden = path in (ROUGH_AIR_EST, ROUGH_AIR_CMD, ROUGH_AIR_DAGGER)
    assert ("estimator_sees_command" in meta["config"]["networks"]) == hidden
    assert pol.cfg.networks.estimator_sees_command == (not hidden)
    env = pol.cfg.env_config()
    # DAgger envs (student.dagger_fraction) only in rough_air_dagger; older metas lack the key (0: none)
    assert pol.cfg.student.dagger_fraction == (0.25 if path == ROUGH_AIR_DAGGER else 0.0)
    if path in (ROUGH_AIR_CMD, ROUGH_AIR_DAGGER):  # the terrain curriculum's rules of 2026-12-23, in the meta
        assert (meta["config"]["env"]["terrain_demotion"], meta["config"]["env"]["rough_command_level"]) == ("commanded", 2)
        assert (env.terrain_demotion, env.rough_command_level) == ("commanded", 2)
    else:  # ... the others ran legged_gym's demotion with commands grown on every tile
        assert not {"terrain_demotion", "rough_command_level"} & set(meta["config"].get("env", {}))
        assert (env.terrain_demotion, env.rough_command_level) == ("legged_gym", None)


@pytest.mark.parametrize("path", [E2E, RMA], ids=lambda p: p.name)
def test_shipped_rl_baseline_records_its_origin(path):
    meta = json.loads((path / "meta.json").read_text())
    assert meta["kind"] == "learner" and meta["config"]["name"] == path.name and meta["config"]["follower"] == "pd"
    assert meta["config"]["env"]["scene"] == "terrain_grid" and meta["env_steps"] > 200_000_000
    from wbcl_jax.rl.policy import Policy

    assert Policy.from_checkpoint(path).cfg.networks.method == path.name


@pytest.mark.slow
@pytest.mark.parametrize("path", [E2E, RMA], ids=lambda p: p.name)
def test_rl_baseline_walks_on_flat_ground_with_pd(path):
    """The RL baselines (experiments/e2e.json, 211M env steps; experiments/rma.json, 230M env steps,
    the student deployed; both on the terrain grid), PD follower, C engine, 0.5 m/s: each walks
    without a fall (measured: error 0.155 / 0.222 m/s over 2-4 s, 2.55 / 2.73 m in 4 s: both
    overshoot, as checkpoints/README.md says), so the Table IV rows measure walking policies.
    Built as the eval builds the method (make_controller: PD follower, the method check)."""
    from wbcl_jax.baselines import make_controller
    from wbcl_jax.deploy.interface import run_episode
    from wbcl_jax.eval import metrics

    log = run_episode(make_controller(path.name, path), "flat", (0.5, 0.0, 0.0), 4.0, seed=0)
    assert not log.fell
    err = metrics.steady_state_error(log, start_s=2.0)
    assert err < 0.3, err
    assert np.linalg.norm(log.base_pos[-1, :2] - log.base_pos[0, :2]) > 1.5


@pytest.mark.slow
def test_flat_pd_policy_walks_at_half_a_metre_per_second():
    """The PD-trained flat policy, student + estimator (no privileged input), PD follower, C engine:
    a 0.5 m/s command is tracked within 0.1 m/s (the issue's criterion) without a fall."""
    from wbcl_jax.baselines import policy_controller
    from wbcl_jax.deploy.interface import run_episode
    from wbcl_jax.eval import metrics
    from wbcl_jax.rl.policy import Policy

    ctrl = policy_controller(Policy.from_checkpoint(FLAT_PD), "pd", "flat_pd")
    log = run_episode(ctrl, "flat", (0.5, 0.0, 0.0), 4.0, seed=0)
    assert not log.fell
    err = metrics.steady_state_error(log, start_s=2.0)
    assert err < 0.1, err
    assert np.linalg.norm(log.base_pos[-1, :2] - log.base_pos[0, :2]) > 1.0  # it really went somewhere


@pytest.mark.slow
def test_flat_stiff_policy_walks_under_the_deployment_follower():
    """The policy trained with the whole-body follower in the loop (experiments/flat_stiff.json),
    student + estimator, deployment follower at 500 Hz with experiments/deploy/flat_stiff.toml
    (torques capped at 20 N m, a limit it never trained with): commanded 1 m/s from the spawn, it
    walks, with no torque hazard. (flat_pd under the same follower stands; from a settled stand this
    policy does not start either: checkpoints/README.md.)"""
    from wbcl_jax.eval import metrics

    log, h = _deploy_flat_stiff(FLAT_STIFF, (1.0, 0.0, 0.0))
    assert not log.fell
    err = metrics.steady_state_error(log, start_s=2.0)
    assert err < 0.2, err
    assert np.linalg.norm(log.base_pos[-1, :2] - log.base_pos[0, :2]) > 2.5
    _assert_no_torque_hazard(h)


@pytest.mark.slow
def test_flat_stiff_start_tracks_half_a_metre_per_second_after_setting_off():
    """flat_stiff_start (experiments/flat_stiff_start.json on the GPU, from flat_stiff_ft): 0.5 s at
    zero, 1 m/s to set off, then 0.5 m/s, which it tracks within the issue's 0.1 m/s under the
    deployment follower (student + estimator, 20 N m cap, no torque hazard). flat_stiff stops at
    0.5 m/s after 1 m/s; from a stand, 0.5 m/s still leaves this policy standing (README)."""
    from wbcl_jax.eval import metrics

    log, h = _deploy_flat_stiff(FLAT_STIFF_START, lambda t: (0.0 if t < 0.5 else 1.0 if t < 2.5 else 0.5, 0.0, 0.0),
                                duration=5.5)
    assert not log.fell
    err = metrics.steady_state_error(log, start_s=3.5)
    assert err < 0.1, err
    vx = _mean_vx(log, start_s=3.5)
    assert 0.4 < vx < 0.6, vx  # it walks at 0.5 m/s: standing would be an error of 0.5
    _assert_no_torque_hazard(h)


@pytest.mark.slow
def test_flat_stiff_start_sets_off_at_half_a_metre_per_second_with_its_training_follower():
    """From the spawn at 0.5 m/s: flat_stiff_start, student + estimator, under the follower it was
    trained with (training stack once per policy step, 50 Hz; experiments/deploy/flat_stiff_50hz.toml)
    with torques capped at 20 N m at deployment, sets off and walks near the command, no torque hazard.
    Its error sits at the issue's 0.1 m/s edge: 0.061 m/s at XLA's default optimisation, 0.102 at the
    suite's -O0 (rounding changes the trajectory), hence the looser bound here. (flat_stiff under the
    same follower stands: error 0.50.)"""
    from wbcl_jax.eval import metrics

    log, h = _deploy_flat_stiff(FLAT_STIFF_START, (0.5, 0.0, 0.0), duration=6.0, config="flat_stiff_50hz.toml")
    assert not log.fell
    err = metrics.steady_state_error(log, start_s=3.0)
    assert err < 0.15, err
    vx = _mean_vx(log, start_s=3.0)
    assert 0.4 < vx < 0.65, vx
    _assert_no_torque_hazard(h)


@pytest.mark.slow
def test_rough_air_sets_off_from_a_standing_zero_command():
    """rough_air (experiments/rough_stiff_air.json on the GPU from flat_stiff_start: terrain grid,
    feet air-time reward; an intermediate of that run): 0.5 s standing at a zero command, then
    0.5 m/s under the deployment follower (20 N m cap). It sets off, which flat_stiff_start does not
    (it stands: error 0.50), but overshoots: 0.75 m/s, error 0.26 (README of checkpoints/)."""
    log, h = _deploy_flat_stiff(ROUGH_AIR, lambda t: (0.0 if t < 0.5 else 0.5, 0.0, 0.0), duration=5.5)
    assert not log.fell
    assert log.base_pos[-1, 0] - log.base_pos[np.searchsorted(log.t, 0.5), 0] > 2.0  # standing: ~0.1 m
    assert 0.35 < _mean_vx(log, start_s=3.0) < 1.0
    _assert_no_torque_hazard(h)


def test_rough_air_cmd_was_trained_as_its_config_says_from_rough_air_est():
    """rough_air_cmd: rough_air_est continued with experiments/rough_air_cmd.json (the terrain curriculum's
    commanded demotion, start command ranges on rough tiles from level 2); its tiles sit higher."""
    from wbcl_jax.rl import config as config_lib
    from wbcl_jax.rl.policy import _with_legacy_defaults

    meta = json.loads((ROUGH_AIR_CMD / "meta.json").read_text())
    cfg = config_lib.load(REPO / "experiments" / "rough_air_cmd.json")
    shipped = config_lib.from_dict({**_with_legacy_defaults(meta["config"]), "log_every": cfg.log_every,
                                    "keep_checkpoints": cfg.keep_checkpoints})
    assert shipped == cfg
    before = json.loads((ROUGH_AIR_EST / "meta.json").read_text())
    assert meta["step"] > before["step"] and meta["env_steps"] > before["env_steps"]

    from wbcl_jax.rl.train import _mean_level

    assert _mean_level(meta["terrain_counts"]) > _mean_level(before["terrain_counts"]) + 1.0


def test_rough_air_dagger_was_trained_as_its_config_says_from_rough_air_cmd():
    """rough_air_dagger: rough_air_cmd continued one chunk with its own config, then with
    experiments/rough_air_dagger.json (a quarter of the envs driven by the student, DAgger)."""
    from wbcl_jax.rl import config as config_lib

    meta = json.loads((ROUGH_AIR_DAGGER / "meta.json").read_text())
    cfg = config_lib.load(REPO / "experiments" / "rough_air_dagger.json")
    shipped = config_lib.from_dict({**meta["config"], "log_every": cfg.log_every,
                                    "keep_checkpoints": cfg.keep_checkpoints})
    assert shipped == cfg
    before = json.loads((ROUGH_AIR_CMD / "meta.json").read_text())
    assert meta["step"] > before["step"] and meta["env_steps"] > before["env_steps"]
    log = [json.loads(line) for line in (ROUGH_AIR_DAGGER / "metrics.jsonl").read_text().splitlines()]
    dagger = [r for r in log if "student/tracking_lin_vel" in r]  # the chunks with DAgger envs log them
    assert dagger and all(r["iteration"] > before["step"] for r in dagger)
    assert meta["step"] - 5 < log[-1]["iteration"] <= meta["step"]  # logged every 5 iterations


def test_rough_air_est_was_trained_as_its_config_says_and_its_estimator_ignores_the_command():
    """rough_air_est: rough_air continued with rough_stiff_air.json --set networks.estimator_sees_command=false
    --set estimator.velocity_coef=10, which is experiments/rough_stiff_air_est.json; its pi_e reads no command."""
    from wbcl_jax.envs.hexapod import OBS_COMMAND
    from wbcl_jax.rl import config as config_lib
    from wbcl_jax.rl.policy import Policy, _with_legacy_defaults

    meta = json.loads((ROUGH_AIR_EST / "meta.json").read_text())
    cfg = config_lib.load(REPO / "experiments" / "rough_stiff_air_est.json")
    # log_every and keep_checkpoints: benchmarks/device_train_chunk.sh's bookkeeping options
    # (with the fields added since set as it was trained: Policy.from_checkpoint's legacy defaults)
    shipped = config_lib.from_dict({**_with_legacy_defaults(meta["config"]), "name": cfg.name,
                                    "log_every": cfg.log_every, "keep_checkpoints": cfg.keep_checkpoints})
    assert shipped == cfg
    pol = Policy.from_checkpoint(ROUGH_AIR_EST)
    assert not pol.cfg.networks.estimator_sees_command
    hist = np.random.default_rng(0).normal(size=(pol.history_length + 1, 64)).astype(np.float32)
    moved = hist.copy()
    moved[:, OBS_COMMAND] += 1.0
    np.testing.assert_array_equal(np.asarray(pol.estimate({"history": hist})), np.asarray(pol.estimate({"history": moved})))
    # ... while rough_air's, trained reading it, moves with it
    old = Policy.from_checkpoint(ROUGH_AIR)
    assert np.abs(np.asarray(old.estimate({"history": hist})) - np.asarray(old.estimate({"history": moved})))[0] > 1e-3


@pytest.mark.slow
def test_rough_air_est_sets_off_from_a_standing_zero_command_and_tracks_near_it():
    """rough_air_est (rough_air + 476 GPU iterations with the command hidden from its estimator): 0.5 s
    standing at a zero command, then 0.5 m/s under the deployment follower (20 N m cap). It sets off
    and walks near the command (measured at XLA's default optimisation: 0.61 m/s; rough_air: 0.75)."""
    from wbcl_jax.eval import metrics

    log, h = _deploy_flat_stiff(ROUGH_AIR_EST, lambda t: (0.0 if t < 0.5 else 0.5, 0.0, 0.0), duration=5.5)
    assert not log.fell
    assert log.base_pos[-1, 0] - log.base_pos[np.searchsorted(log.t, 0.5), 0] > 2.0  # standing: ~0.1 m
    vx = _mean_vx(log, start_s=3.0)
    assert 0.4 < vx < 0.7, vx
    assert metrics.steady_state_error(log, start_s=3.0) < 0.2
    _assert_no_torque_hazard(h)


@pytest.mark.slow
def test_rough_air_dagger_climbs_the_20_degree_ramp():
    """rough_air_dagger (rough_air_cmd + 529 GPU iterations, 411 of them with DAgger envs): 0.5 m/s up the
    slope course's 20 deg ramp (foot at x ~0.9 m) under the deployment follower, unsteered, 9 s: it climbs
    without falling (measured at XLA's default optimisation: x 4.42 m, 1.24 m up; rough_air_cmd the same
    way: 4.35 / 1.20, rough_air_est 2.78 / 0.64)."""
    log, h = _deploy_flat_stiff(ROUGH_AIR_DAGGER, (0.5, 0.0, 0.0), duration=9.0, scene="slope")
    assert not log.fell
    assert log.base_pos[-1, 0] > 3.5, log.base_pos[-1]
    assert log.base_pos[-1, 2] - log.base_pos[0, 2] > 0.9  # tan(20 deg) x the ~3 m of ramp climbed
    _assert_no_torque_hazard(h)


@pytest.mark.slow
def test_rough_air_dagger_sets_off_at_a_low_command():
    """The student trained on its own states (DAgger) walks at 0.3 m/s from 0.5 s standing, where
    rough_air_cmd's student stands (measured the same way: 0.38 m/s; rough_air_cmd 0.001 m/s)."""
    log, h = _deploy_flat_stiff(ROUGH_AIR_DAGGER, lambda t: (0.0 if t < 0.5 else 0.3, 0.0, 0.0), duration=6.0)
    assert not log.fell
    assert 0.2 < _mean_vx(log, start_s=3.0) < 0.45
    _assert_no_torque_hazard(h)


def test_rough_air_stairs_was_trained_as_its_config_says_on_the_sharp_riser_grid():
    """rough_air_stairs: three GPU chunks (the stairs curriculum, then the tile exit on the 2 cm grid);
    its last chunk ran experiments/rough_air_stairs_exit.json at a tree with the generated grid."""
    from wbcl_jax.rl import config as config_lib
    from wbcl_jax.rl.policy import Policy

    meta = json.loads((ROUGH_AIR_STAIRS / "meta.json").read_text())
    cfg = config_lib.load(REPO / "experiments" / "rough_air_stairs_exit.json")
    shipped = config_lib.from_dict({**meta["config"], "log_every": cfg.log_every,
                                    "keep_checkpoints": cfg.keep_checkpoints})
    assert shipped == cfg and meta["kind"] == "learner"
    assert meta["git_revision"].startswith("fcfea98")  # the commit that generates the 2 cm grid
    before = json.loads((ROUGH_AIR_DAGGER / "meta.json").read_text())
    assert meta["step"] > before["step"] and meta["env_steps"] > before["env_steps"]
    log = [json.loads(line) for line in (ROUGH_AIR_STAIRS / "metrics.jsonl").read_text().splitlines()]
    assert meta["step"] - 5 < log[-1]["iteration"] <= meta["step"]
    assert log[-1]["terrain/level_stairs_up"] > log[0]["terrain/level_stairs_up"] + 0.3
    pol = Policy.from_checkpoint(ROUGH_AIR_STAIRS)
    assert pol.cfg.env_config().tile_exit_ends_episode and pol.cfg.student.dagger_fraction == 0.25


def test_rough_air_stairs_high_was_trained_as_its_config_says_from_rough_air_stairs():
    """rough_air_stairs_high: two GPU chunks of experiments/rough_air_stairs_high.json from rough_air_stairs,
    on the grid whose stairs tiles have the 1 m landing, its stairs-up column held at levels >= 6."""
    from wbcl_jax.rl import config as config_lib
    from wbcl_jax.rl.policy import Policy

    meta = json.loads((ROUGH_AIR_STAIRS_HIGH / "meta.json").read_text())
    cfg = config_lib.load(REPO / "experiments" / "rough_air_stairs_high.json")
    shipped = config_lib.from_dict({**meta["config"], "log_every": cfg.log_every,
                                    "keep_checkpoints": cfg.keep_checkpoints})
    assert shipped == cfg and meta["kind"] == "learner"
    assert meta["git_revision"].startswith("e889728")  # a tree with STAIRS_LANDING and terrain_min_level
    before = json.loads((ROUGH_AIR_STAIRS / "meta.json").read_text())
    assert meta["step"] > before["step"] and meta["env_steps"] > before["env_steps"]
    log = [json.loads(line) for line in (ROUGH_AIR_STAIRS_HIGH / "metrics.jsonl").read_text().splitlines()]
    assert log[0]["iteration"] == before["step"] + 1 and meta["step"] - 5 < log[-1]["iteration"] <= meta["step"]
    assert all(r["terrain/level_stairs_up"] >= 6.0 for r in log)  # the column's floor held in every logged iteration
    # the curriculum's tile counts: every stairs-up env at level >= 6, none below
    stairs_up = [row[2] for row in meta["terrain_counts"]]
    assert sum(stairs_up[:6]) == 0 and sum(stairs_up[6:]) > 1000
    pol = Policy.from_checkpoint(ROUGH_AIR_STAIRS_HIGH)
    assert pol.cfg.env_config().terrain_min_level == {"stairs_up": 6}


def _mean_vx(log, start_s):
    """Mean forward speed [m/s] from ``start_s`` to the end, from the trunk's displacement."""
    i = np.searchsorted(log.t, start_s)
    return (log.base_pos[-1, 0] - log.base_pos[i, 0]) / (log.t[-1] - log.t[i])


def _assert_no_torque_hazard(h):
    """No torque-hazard tick, and no torque above flat_stiff.toml's 20 N m cap."""
    assert h["hazard_torque"] == 0 and h["max_torque"] <= 20.0 + 1e-3, h


def _deploy_flat_stiff(path, command, duration=4.0, config="flat_stiff.toml", scene="flat"):
    """``duration`` s on ``scene`` (flat ground) in the deployment loop with experiments/deploy/``config``
    and the safety monitor; ``command`` a (3,) tuple or a function of time."""
    from wbcl_jax.deploy import config as cfg_lib
    from wbcl_jax.deploy.controllers import PolicyController
    from wbcl_jax.deploy.interface import run_episode
    from wbcl_jax.deploy.monitor import SafetyMonitor
    from wbcl_jax.rl.policy import Policy
    from wbcl_jax.robot import load_model, robot_spec

    spec = robot_spec(load_model("flat"))
    cfg = cfg_lib.load_deploy_config(REPO / "experiments" / "deploy" / config, spec=spec)
    ctrl = PolicyController.from_config(Policy.from_checkpoint(path), cfg)
    monitor = SafetyMonitor(spec, control_dt=cfg.control_dt)
    log = run_episode(ctrl, scene, command, duration, seed=0, control_dt=cfg.control_dt, monitor=monitor,
                      plant=cfg.plant_options(), noise=cfg.noise)
    return log, monitor.summary()


@pytest.mark.slow
def test_flat_stiff_ft_starts_walking_from_a_settled_stand():
    """flat_stiff_ft (flat_stiff fine-tuned with commands resampled every 2 s, 15 % of them zero):
    0.5 s standing at a zero command, then 1 m/s: it sets off (flat_stiff stays standing) and holds
    the speed, with no torque hazard under the 20 N m cap."""
    from wbcl_jax.eval import metrics

    log, h = _deploy_flat_stiff(FLAT_STIFF_FT, lambda t: (0.0 if t < 0.5 else 1.0, 0.0, 0.0))
    assert not log.fell
    assert metrics.steady_state_error(log, start_s=2.5) < 0.2
    assert log.base_pos[-1, 0] - log.base_pos[np.searchsorted(log.t, 0.5), 0] > 2.0
    assert h["hazard_torque"] == 0, h
