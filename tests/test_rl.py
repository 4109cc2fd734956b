"""The learning half: one jitted training step, losses, exact resume, checkpoint safety, CLI.

The training step is compiled once (tiny config) for the whole module and reused; the CLI test
uses the same config, so ``get_trainer``'s per-process cache hands it the same compiled step.
"""

from __future__ import annotations

import json
from dataclasses import replace
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wbcl_jax.rl import checkpoint
from wbcl_jax.rl import config as config_lib

REPO = pathlib.Path(__file__).resolve().parents[1]
# The smallest training config; notebook 03 runs the same file under the suite (WBCL_NOTEBOOK_SMALL), so
# the training step is compiled once between them through the shared compilation cache.
TINY = json.loads((REPO / "experiments" / "tiny.json").read_text())
# orbax closes its asyncio loop after a failed read; the leftover callback warning is harmless.
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


@pytest.fixture(scope="module")
def tiny_cfg():
    return config_lib.from_dict(TINY)


@pytest.fixture(scope="module")
def trainer(tiny_cfg):
    from wbcl_jax.rl.train import get_trainer

    return get_trainer(tiny_cfg)


@pytest.fixture(scope="module")
def state0(trainer):
    return trainer.init()


@pytest.fixture(scope="module")
def step(trainer, state0):
    return trainer.compiled_step(state0)


@pytest.fixture(scope="module")
def after_one(step, state0):
    return step(state0)


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


# ---------------------------------------------------------------------------- the training step
def test_one_step_runs_and_losses_finite(after_one):
    state1, metrics = after_one
    m = {k: float(v) for k, v in metrics.items()}
    assert int(state1.iteration) == 1
    losses = {k: v for k, v in m.items() if k.startswith("loss/")}
    for name in ("policy_loss", "v_loss", "entropy_loss", "student_loss", "student_latent_loss",
                 "student_action_loss", "estimator_loss", "estimator_velocity_mse", "estimator_contact_bce",
                 "estimator_friction_mse"):
        assert f"loss/{name}" in losses, name
    bad = {k: v for k, v in losses.items() if not np.isfinite(v)}
    assert not bad, bad
    for term in ("tracking_lin_vel", "tracking_ang_vel", "joint_motion", "energy", "lin_vel_z", "action_rate",
                 "action_jerk", "hazard_slip", "hazard_torque", "hazard_collision", "reward"):
        assert f"env/{term}" in m and np.isfinite(m[f"env/{term}"]), term
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(state1.params))


def test_curricula_advance(step, after_one):
    state1, m1 = after_one
    state2, m2 = step(state1)
    # Linear schedules of the tiny config: penalty 0.1 -> 1 and cmd 0 -> 1 over 4 iterations.
    assert float(m1["curriculum/penalty_scale"]) == pytest.approx(0.1)
    assert float(state2.curriculum["penalty_scale"]) == pytest.approx(0.1 + 0.9 * 2 / 4)
    assert float(state2.curriculum["cmd_progress"]) == pytest.approx(0.5)
    assert float(state2.env_state.info["cmd_progress"][0]) == pytest.approx(0.25)  # set at the start of it 2


def test_student_and_estimator_losses_fall_on_fixed_batch(trainer):
    """A few gradient steps on one fixed batch (separately jitted small update) reduce both losses."""
    import optax

    from wbcl_jax.rl import losses
    from wbcl_jax.rl.networks import estimate_to_features

    nets, cfg = trainer.nets, trainer.cfg
    k = trainer.env_cfg.history_length
    keys = jax.random.split(jax.random.PRNGKey(1), 6)
    b = 64
    hist = jax.random.normal(keys[0], (b, k + 1, 64))
    target = jnp.concatenate([jax.random.normal(keys[1], (b, 3)) * 0.5,
                              (jax.random.uniform(keys[2], (b, 6)) > 0.5).astype(jnp.float32),
                              jax.random.uniform(keys[3], (b, 1), minval=0.3, maxval=1.2)], axis=-1)
    obs = {"state": hist[:, -1], "history": hist, "privileged": jax.random.normal(keys[4], (b, 76)),
           "estimator_target": target, "e_hat": estimate_to_features(jnp.zeros((b, 10)))}
    params = nets.init(keys[5], k)
    norm = nets.init_normalizer()
    opt = optax.adam(3e-3)

    @jax.jit
    def fit(params):
        def body(carry, _):
            sp, ep, sos, eos = carry
            (ls, _), gs = jax.value_and_grad(losses.student_loss, has_aux=True)(
                sp, params["policy"], norm, obs, nets, cfg.student)
            (le, _), ge = jax.value_and_grad(losses.estimator_loss, has_aux=True)(ep, norm, obs, nets, cfg.estimator)
            us, sos = opt.update(gs, sos)
            ue, eos = opt.update(ge, eos)
            return (optax.apply_updates(sp, us), optax.apply_updates(ep, ue), sos, eos), (ls, le)

        init = (params["student"], params["estimator"], opt.init(params["student"]), opt.init(params["estimator"]))
        return jax.lax.scan(body, init, None, length=60)[1]

    ls, le = jax.device_get(fit(params))
    assert ls[-1] < 0.5 * ls[0], (ls[0], ls[-1])
    assert le[-1] < 0.7 * le[0], (le[0], le[-1])


# ---------------------------------------------------------------------------- checkpoints
def test_save_resume_equals_uninterrupted(trainer, step, state0, tmp_path):
    s = state0
    for _ in range(3):
        s, m_ref = step(s)
    s2 = state0
    for _ in range(2):
        s2, _ = step(s2)
    path = checkpoint.save(tmp_path, s2, 2)
    del s2
    restored, meta = checkpoint.restore(path, trainer.abstract_state())
    assert meta["step"] == 2
    resumed, m_res = step(restored)
    assert _leaves_equal(s, resumed), "resumed state differs from the uninterrupted run"
    assert _leaves_equal(m_ref, m_res)


def test_corrupt_checkpoint_refused(trainer, after_one, tmp_path):
    state1, _ = after_one
    path = checkpoint.save(tmp_path, state1, 1)
    files = sorted((p for p in (path / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    big = files[-1]
    data = bytearray(big.read_bytes())
    for i in range(0, len(data), 7):
        data[i] ^= 0x5A
    big.write_bytes(bytes(data))
    with pytest.raises(checkpoint.CheckpointError, match="corrupt") as e:
        checkpoint.restore(path, trainer.abstract_state())
    assert str(path) in str(e.value)
    # A truncated meta.json too.
    path2 = checkpoint.save(tmp_path / "b", state1, 1)
    (path2 / "meta.json").write_text('{"format": "wbcl_jax.tr')
    with pytest.raises(checkpoint.CheckpointError, match="corrupt") as e:
        checkpoint.restore(path2, trainer.abstract_state())
    assert str(path2) in str(e.value)


def test_incompatible_checkpoint_refused(trainer, after_one, tmp_path):
    from wbcl_jax.rl.networks import NetworkConfig, Networks

    state1, _ = after_one
    path = checkpoint.save(tmp_path, state1, 1)
    other = Networks(NetworkConfig(policy_layers=(64, 32))).init(jax.random.PRNGKey(0), 4)
    template = trainer.abstract_state()
    template = template.replace(params=jax.eval_shape(lambda: other))
    with pytest.raises(checkpoint.CheckpointError, match="incompatible") as e:
        checkpoint.restore(path, template)
    assert str(path) in str(e.value) and "pi_b" in str(e.value)


def test_failed_save_keeps_previous_checkpoint(trainer, after_one, tmp_path, monkeypatch):
    state1, _ = after_one
    good = checkpoint.save(tmp_path, state1, 1)

    class Failing:
        def save(self, directory, *a, **k):
            pathlib.Path(directory).mkdir(parents=True)
            (pathlib.Path(directory) / "partial").write_bytes(b"half")
            raise OSError("disk full (simulated)")

    monkeypatch.setattr(checkpoint, "_checkpointer", lambda: Failing())
    with pytest.raises(OSError, match="disk full"):
        checkpoint.save(tmp_path, state1, 2)
    with pytest.raises(OSError):  # a failing re-save of the same step must not destroy it either
        checkpoint.save(tmp_path, state1, 1)
    monkeypatch.undo()
    assert checkpoint.latest(tmp_path) == good
    assert not list(tmp_path.glob(".tmp-*"))
    restored, _ = checkpoint.restore(good, trainer.abstract_state())
    assert _leaves_equal(restored, state1)


def test_keep_last_few(after_one, tmp_path):
    state1, _ = after_one
    for i in range(1, 5):
        checkpoint.save(tmp_path, state1, i, keep=2)
    assert [p.name for p in checkpoint.list_checkpoints(tmp_path)] == ["step_00000003", "step_00000004"]


def test_git_revision_names_the_checkout_or_the_callers_revision(monkeypatch):
    monkeypatch.delenv("WBCL_GIT_REVISION", raising=False)
    rev = checkpoint.git_revision()
    assert rev == "unknown" or len(rev.split("-")[0]) == 40
    monkeypatch.setenv("WBCL_GIT_REVISION", "0123abc")
    assert checkpoint.git_revision() == "0123abc"


def test_meta_config_writes_out_the_fields_with_legacy_defaults(tiny_cfg):
    """A checkpoint's meta names the env fields that a meta without them would read as legacy."""
    from wbcl_jax.envs.config import LEGACY_ENV_DEFAULTS
    from wbcl_jax.rl.policy import _with_legacy_defaults

    d = config_lib.meta_dict(tiny_cfg)
    assert set(LEGACY_ENV_DEFAULTS) <= set(d["env"])
    back = config_lib.from_dict(_with_legacy_defaults(json.loads(json.dumps(d))))
    assert back.env_config() == tiny_cfg.env_config()
    # the same dict without them loads as a run from before they existed
    old = {**d, "env": {k: v for k, v in d["env"].items() if k not in LEGACY_ENV_DEFAULTS}}
    assert config_lib.from_dict(_with_legacy_defaults(old)).env_config().rough_command_level is None


def test_policy_from_checkpoint(tiny_cfg, after_one, tmp_path):
    from wbcl_jax.rl.policy import Policy

    state1, _ = after_one
    checkpoint.save(tmp_path / "checkpoints", state1, 1, meta={"config": tiny_cfg.to_dict()})
    pol = Policy.from_checkpoint(tmp_path)
    obs = jax.tree_util.tree_map(lambda x: x[0], state1.env_state.obs)
    a, aux = pol.student_fn()({"state": obs["state"], "history": obs["history"]})
    assert a.shape == (18,) and np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1)
    assert aux["e_hat"]["contact"].shape == (6,)
    at, _ = pol.teacher_fn()(obs)
    assert at.shape == (18,)


def test_learner_checkpoint_and_init_from(trainer, tiny_cfg, after_one, step, tmp_path):
    """A learner-only checkpoint holds no per-env arrays, loads as a Policy, and continues learning
    (parameters, optimisers, normaliser, curricula, iteration) with fresh envs; a full checkpoint
    serves as a learner source too."""
    from wbcl_jax.rl.policy import Policy

    state1, _ = after_one
    lpath = checkpoint.save(tmp_path / "learner", trainer.learner_state(state1), 1,
                            meta={"config": tiny_cfg.to_dict()})
    leaf_paths = [m["path"] for m in checkpoint.read_meta(lpath)["leaves"]]
    assert not any(p.startswith((".env_state", ".ep_")) for p in leaf_paths)
    assert any(p.startswith(".params") for p in leaf_paths)
    Policy.from_checkpoint(lpath)  # what eval and deployment load
    template = trainer.learner_state(trainer.abstract_state())
    fpath = checkpoint.save(tmp_path / "full", state1, 1)
    for src in (lpath, fpath):
        learner, _ = checkpoint.restore(src, template, allow_extra=True)
        cont = trainer.from_learner(learner)
        assert int(cont.iteration) == 1
        assert _leaves_equal(cont.params, state1.params) and _leaves_equal(cont.opt_state, state1.opt_state)
        assert _leaves_equal(cont.normalizer, state1.normalizer)
        assert np.all(np.asarray(cont.ep_length) == 0)  # envs start fresh
        np.testing.assert_allclose(cont.env_state.info["penalty_scale"], state1.curriculum["penalty_scale"])
        s2, m = step(cont)  # same structure: the compiled step accepts it
        assert int(s2.iteration) == 2 and all(np.isfinite(float(v)) for k, v in m.items() if k.startswith("loss/"))
    with pytest.raises(checkpoint.CheckpointError, match="incompatible"):
        checkpoint.restore(lpath, trainer.abstract_state())  # env arrays missing: not a resume source
    # --fresh-commands: the command range restarts at cmd_start, in the learner and in the envs
    from wbcl_jax.rl.train import restart_commands

    moved = learner.replace(curriculum={**learner.curriculum, "cmd_progress": np.float32(0.8)})
    fresh = trainer.from_learner(restart_commands(moved, tiny_cfg.curriculum))
    assert float(fresh.curriculum["cmd_progress"]) == tiny_cfg.curriculum.cmd_start != 0.8
    np.testing.assert_allclose(fresh.env_state.info["cmd_progress"], tiny_cfg.curriculum.cmd_start)
    np.testing.assert_allclose(fresh.curriculum["penalty_scale"], learner.curriculum["penalty_scale"])
    kept = trainer.from_learner(moved)
    np.testing.assert_allclose(kept.env_state.info["cmd_progress"], 0.8)


def test_terrain_levels_travel_with_the_learner(tmp_path, capsys):
    """A run moved between machines keeps its terrain curriculum: the tile counts a checkpoint's meta
    records put the fresh envs back on the same tiles (exactly for the same env count), and counts
    for another grid are refused with a warning, the envs then starting at the initial levels."""
    from wbcl_jax.envs import terrain
    from wbcl_jax.rl.train import Trainer

    cfg = config_lib.from_dict({**TINY, "num_envs": 6,
                                "env": {**TINY["env"], "scene": "terrain_grid", "terrain_curriculum": True}})
    tr = Trainer(cfg)
    state = tr.init(shard=False)
    L, T = tr.env.terrain.grid_levels, tr.env.terrain.grid_types
    init_counts = np.asarray(tr.terrain_counts(state))
    assert init_counts.shape == (L, T) and init_counts.sum() == 6
    assert not init_counts[cfg.env_config().max_init_level + 1:].any()  # initial levels only
    from wbcl_jax.rl.train import terrain_level_metrics

    assert tr.env.grid_type_names[2] == "stairs_up"
    c = np.zeros((L, T), np.int64)
    c[2, 2], c[6, 2], c[9, 5] = 1, 3, 2  # stairs up: one env at 2, three at 6; flat: two at 9
    lm = terrain_level_metrics(c.tolist(), tr.env.grid_type_names)
    assert lm == {"terrain/level_stairs_up": 5.0, "terrain/level_flat": 9.0}
    counts = np.zeros((L, T), np.int64)
    counts[7, 0], counts[8, T - 1], counts[5, 1 % T] = 3, 2, 1  # a run far up the curriculum
    learner = tr.learner_state(state)
    moved = tr.from_learner(learner, terrain_counts=counts.tolist())
    np.testing.assert_array_equal(tr.terrain_counts(moved), counts)
    # through a learner checkpoint's meta, as `train --init-from` starts (run's own helpers)
    from wbcl_jax.rl.train import checkpoint_meta, start_from_learner

    path = checkpoint.save(tmp_path / "learner", learner, 0, meta=checkpoint_meta(tr, moved, {"kind": "learner"}))
    assert checkpoint.read_meta(path)["terrain_counts"] == counts.tolist()
    again, _, text, _ = start_from_learner(tr, path)
    np.testing.assert_array_equal(tr.terrain_counts(again), counts)
    assert "terrain levels carried, mean 7.00" in text
    info = moved.env_state.info
    centres = jax.vmap(lambda lv, ty: terrain.tile_center(tr.env.terrain, lv, ty))(
        info["terrain_level"], info["terrain_type"])
    np.testing.assert_allclose(moved.env_state.pipeline_state.qpos[:, :2], centres, atol=1e-5)  # spawned there
    # counts from another env count (here twice as many): sampled in proportion, only on those tiles
    other_e = tr.from_learner(learner, terrain_counts=(2 * counts).tolist())
    c6 = np.asarray(tr.terrain_counts(other_e))
    assert c6.sum() == 6 and not c6[counts == 0].any()
    # with terrain_type_weights the resumed envs follow the weights, each type keeping its levels
    tr.env.terrain_type_probs = np.eye(T)[1 % T]  # every env on column 1, as {"t1": 1, others 0}
    try:
        weighted = np.asarray(tr.terrain_counts(tr.from_learner(learner, terrain_counts=counts.tolist())))
    finally:
        tr.env.terrain_type_probs = None
    assert weighted[5, 1 % T] == 6 and weighted.sum() == 6
    # with terrain_min_level the resumed envs start no lower than their column's floor
    tr.env.terrain_min_levels = np.eye(T, dtype=np.int32)[0] * 8  # as {"smooth_slope": 8}
    try:
        floored = np.asarray(tr.terrain_counts(tr.from_learner(learner, terrain_counts=counts.tolist())))
    finally:
        tr.env.terrain_min_levels = None
    assert floored[8, 0] == 3 and floored[7, 0] == 0 and floored[5, 1 % T] == 1 and floored.sum() == 6
    # another grid: a warning, and the initial levels
    capsys.readouterr()
    other = tr.from_learner(learner, terrain_counts=[[1, 2], [3, 0]])
    assert "do not fit this grid" in capsys.readouterr().err
    tr.from_learner(learner, terrain_counts=[[1, 2], [3]])  # ragged (a damaged meta): the same
    assert "do not fit this grid" in capsys.readouterr().err
    np.testing.assert_array_equal(tr.terrain_counts(other), init_counts)


# ---------------------------------------------------------------------------- DAgger
@pytest.fixture(scope="module")
def dagger_trainer():
    from wbcl_jax.rl.train import Trainer

    return Trainer(config_lib.from_dict({**TINY, "student": {"dagger_fraction": 0.5}}))


def test_dagger_envs_act_with_the_student(dagger_trainer, after_one):
    """With student.dagger_fraction, the first envs take the student's deterministic action (what
    deploys) and the rest the teacher's sample (PPO's behaviour policy)."""
    from wbcl_jax.rl.policy import Policy

    tr = dagger_trainer
    assert tr.dagger_envs == 2  # 0.5 of 4 envs, a multiple of the 2 minibatches
    state = after_one[0]  # trained parameters: the student and the teacher differ
    pol = Policy(tr.cfg, state.params, state.normalizer, {})
    obs = state.env_state.obs
    key = jax.random.PRNGKey(3)
    _, logits, raw, _, action = jax.jit(tr.rollout_actions)(state.params, state.normalizer, obs, key, jnp.arange(4))
    student_a = jax.jit(jax.vmap(lambda o: pol.student(o)[0]))(obs)
    teacher_sample = tr.nets.dist.postprocess(raw)
    np.testing.assert_allclose(action[:2], student_a[:2], atol=1e-5)
    np.testing.assert_allclose(action[2:], teacher_sample[2:], atol=1e-6)
    assert not np.allclose(action[:2], teacher_sample[:2], atol=1e-3)
    # no DAgger: every env samples from the teacher, the same draw
    from wbcl_jax.rl.train import get_trainer

    plain = get_trainer(config_lib.from_dict(TINY))
    assert plain.dagger_envs == 0
    _, _, raw0, _, action0 = jax.jit(plain.rollout_actions)(state.params, state.normalizer, obs, key, jnp.arange(4))
    np.testing.assert_allclose(action0, teacher_sample, atol=1e-6)


@pytest.mark.slow
def test_dagger_training_step(dagger_trainer):
    """One training step with DAgger envs compiles and runs with its split minibatches (PPO's over the
    2 teacher envs, a minibatch of 1 env; the student's and estimator's over all 4), updates the policy
    and the student, and logs the DAgger envs under student/."""
    tr = dagger_trainer
    s0 = tr.init(shard=False)
    s1, m = tr.compiled_step(s0)(s0)
    m = {k: float(v) for k, v in m.items()}
    assert all(np.isfinite(v) for v in m.values())
    for k in ("tracking_lin_vel", "lin_vel_error", "terminated", "episodes"):
        assert f"student/{k}" in m
    assert 0.0 < m["student/tracking_lin_vel"] <= 1.0 and m["student/lin_vel_error"] > 0.0
    assert m["student/episodes"] >= 0 and float(m["student/episodes"]).is_integer()  # a count of episodes
    changed = lambda a, b: not _leaves_equal(a, b)
    assert changed(s0.params["student"], s1.params["student"]) and changed(s0.params["policy"], s1.params["policy"])


def test_dagger_config_checked():
    from wbcl_jax.rl.train import Trainer

    with pytest.raises(ValueError, match="dagger_fraction"):
        config_lib.from_dict({**TINY, "student": {"dagger_fraction": 1.0}})
    with pytest.raises(ValueError, match="dagger_fraction"):
        config_lib.from_dict({**TINY, "student": {"dagger_fraction": -0.1}})
    with pytest.raises(ValueError, match="no latent"):
        Trainer(config_lib.from_dict({**TINY, "networks": {"method": "e2e"}, "student": {"dagger_fraction": 0.5}}))
    with pytest.raises(ValueError, match="leaves no env for PPO"):
        Trainer(config_lib.from_dict({**TINY, "student": {"dagger_fraction": 0.9}}))


# ---------------------------------------------------------------------------- config
def test_config_unknown_key_is_an_error(tmp_path):
    bad = dict(TINY, ppo={"learning_rat": 1e-3})
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"ppo.*learning_rat"):
        config_lib.load(f)
    with pytest.raises(ValueError, match="bogus"):
        config_lib.from_dict(dict(TINY, env={"bogus": 1}))


def test_fresh_commands_needs_init_from(tmp_path, capsys):
    from wbcl_jax import train as cli

    f = tmp_path / "tiny.json"
    f.write_text(json.dumps(TINY))
    assert cli.main(["--config", str(f), "--fresh-commands", "--print-config"]) == 2
    assert "--init-from" in capsys.readouterr().err


def test_training_follower_overrides():
    cfg = config_lib.override(config_lib.from_dict(TINY), **{"wbc.max_iter": 5, "wbc.fast_path": False})
    fc = cfg.follower_config()
    assert fc.max_iter == 5 and fc.fast_path is False and fc.stack == (("T1", "T2", "T3"), ("T4",))
    with pytest.raises(ValueError, match="wbc.*max_itr"):
        config_lib.from_dict(dict(TINY, wbc={"max_itr": 5}))
    with pytest.raises(ValueError, match="wbc"):
        config_lib.from_dict(dict(TINY, wbc={"kp": -1.0}))


def test_experiment_configs_load():
    files = sorted((REPO / "experiments").glob("*.json"))
    assert {f.stem for f in files} >= {"cpu_small", "flat", "rough", "flat_pd", "e2e", "rma"}
    for f in files:
        cfg = config_lib.load(f)
        assert cfg.num_iterations >= 1
    # the next GPU run: flat_stiff with commands resampled often enough to learn starting and stopping
    start = config_lib.load(REPO / "experiments" / "flat_stiff_start.json").env_config()
    stiff = config_lib.load(REPO / "experiments" / "flat_stiff.json").env_config()
    assert (start.commands.resample_s, start.commands.still_fraction) == (3.0, 0.15)
    assert stiff.commands.resample_s == 10.0 and start.commands.lin_x_max == stiff.commands.lin_x_max
    # ours on rough terrain, to go on from flat_stiff_start: its follower and commands, the terrain grid
    rough, start_cfg = (config_lib.load(REPO / "experiments" / f"{n}.json") for n in ("rough_stiff", "flat_stiff_start"))
    assert rough.follower == "wbc" and rough.wbc == start_cfg.wbc
    assert rough.env_config().scene == "terrain_grid" and rough.env_config().terrain_curriculum
    assert rough.env_config().commands == start.commands
    # rough_stiff_air (checkpoints/rough_air): the same plus the feet air-time term, nothing else
    air = config_lib.load(REPO / "experiments" / "rough_stiff_air.json")
    assert air.env_config().reward_weights["feet_air_time"] == 2.0 > rough.env_config().reward_weights["feet_air_time"]
    assert replace(air.env_config(), reward_weights=rough.env_config().reward_weights) == rough.env_config()
    assert air.wbc == rough.wbc and air.ppo == rough.ppo and air.curriculum == rough.curriculum
    # rough_stiff_air_est (checkpoints/rough_air_est): the same with the command hidden from pi_e, its velocity x10
    est = config_lib.load(REPO / "experiments" / "rough_stiff_air_est.json")
    assert not est.networks.estimator_sees_command and air.networks.estimator_sees_command
    # the configs behind shipped checkpoints pin what they were trained with; new ones hide the command
    for n in ("flat", "flat_pd", "flat_stiff", "flat_stiff_start", "e2e", "rma"):
        assert config_lib.load(REPO / "experiments" / f"{n}.json").networks.estimator_sees_command, n
    assert not config_lib.load(REPO / "experiments" / "cpu_small.json").networks.estimator_sees_command
    assert est.estimator.velocity_coef == 10 * air.estimator.velocity_coef
    assert replace(est, name=air.name, networks=air.networks, estimator=air.estimator) == air
    # ... they pin the terrain demotion rule they ran with too; rough_air_cmd goes on with the new one
    for n in ("e2e", "rma", "rough", "rough_stiff", "rough_stiff_air", "rough_stiff_air_est"):
        env = config_lib.load(REPO / "experiments" / f"{n}.json").env_config()
        assert (env.terrain_demotion, env.rough_command_level) == ("legged_gym", None), n
    cmd = config_lib.load(REPO / "experiments" / "rough_air_cmd.json")
    from wbcl_jax.envs import EnvConfig
    assert cmd.env_config().terrain_demotion == "commanded" == EnvConfig().terrain_demotion
    assert cmd.env_config().rough_command_level == 2 == EnvConfig().rough_command_level
    assert replace(cmd, name=est.name, env=est.env) == est
    # rough_air_dagger: rough_air_cmd with DAgger envs; the next runs from it change one thing each
    dag = config_lib.load(REPO / "experiments" / "rough_air_dagger.json")
    assert dag.student.dagger_fraction == 0.25 and replace(dag, name=cmd.name, student=cmd.student) == cmd
    clear = config_lib.load(REPO / "experiments" / "rough_air_clear.json")
    assert clear.env_config().reward_weights["feet_clearance"] == 0.5
    assert replace(clear, name=dag.name, env=dag.env) == dag
    cap = config_lib.load(REPO / "experiments" / "rough_air_cap20.json")
    assert cap.follower_config().torque_cap == 20.0 and dag.follower_config().torque_cap is None
    assert replace(cap, name=dag.name, wbc=dag.wbc) == dag
    # rough_air_stairs_exit: rough_air_stairs_curr with the tile exit, which the recorded schedule names
    curr, exits = (config_lib.load(REPO / "experiments" / f"{n}.json") for n in ("rough_air_stairs_curr", "rough_air_stairs_exit"))
    assert exits.env_config().tile_exit_ends_episode and not curr.env_config().tile_exit_ends_episode
    assert replace(exits.env_config(), tile_exit_ends_episode=False) == curr.env_config()
    assert replace(exits, name=curr.name, env=curr.env) == curr
    # rough_air_stairs_fast: rough_air_stairs_exit with three times the flat tiles, the only ones whose
    # commands reach the full +-2.3 m/s (rough_command_level 0), to train the top speed
    fast = config_lib.load(REPO / "experiments" / "rough_air_stairs_fast.json")
    assert fast.env_config().terrain_type_weights == {"stairs_up": 3.0, "flat": 3.0}
    assert replace(fast.env_config(), terrain_type_weights=exits.env_config().terrain_type_weights) == exits.env_config()
    assert replace(fast, name=exits.name, env=exits.env) == exits
    # rough_air_stairs_k1250: rough_air_stairs_exit trained under the stiffer T4 of flat_stiff_k1250.toml
    stiff = config_lib.load(REPO / "experiments" / "rough_air_stairs_k1250.json")
    assert (stiff.follower_config().kp, stiff.follower_config().kd) == (1250.0, 67.0)
    assert (exits.follower_config().kp, exits.follower_config().kd) == (1000.0, 60.0)
    assert replace(stiff, name=exits.name, wbc=exits.wbc) == exits
    # rough_air_stairs_high: rough_air_stairs_exit with the stairs-up column kept at 10-14 cm risers
    high = config_lib.load(REPO / "experiments" / "rough_air_stairs_high.json")
    assert high.env_config().terrain_min_level == {"stairs_up": 6}
    assert replace(high.env_config(), terrain_min_level=None) == exits.env_config()
    assert replace(high, name=exits.name, env=exits.env) == exits
    from types import SimpleNamespace

    from wbcl_jax.rl.train import Trainer

    terrain_text = lambda c: Trainer.schedule_description(SimpleNamespace(cfg=c, env_cfg=c.env_config()))["terrain"]  # noqa: E731
    assert "walking out of the tile ends the episode" in terrain_text(exits) and "walking out" not in terrain_text(curr)
    assert "lowest levels {'stairs_up': 6}" in terrain_text(high) and "lowest" not in terrain_text(exits)


# ---------------------------------------------------------------------------- CLI end to end
@pytest.mark.slow
def test_cli_trains_checkpoints_and_resumes(trainer, tmp_path, capsys):
    from wbcl_jax import train as cli

    with pytest.raises(SystemExit):
        cli.main(["--help"])
    assert "--chunk-minutes" in capsys.readouterr().out
    cfg_file = tmp_path / "tiny.json"
    cfg_file.write_text(json.dumps(TINY))
    out = tmp_path / "run"
    assert cli.main(["--config", str(cfg_file), "--out", str(out), "--iterations", "2", "--no-progress"]) == 0
    status = json.loads((out / "status.json").read_text())
    assert status["finished"] and status["iteration"] == 2
    assert checkpoint.latest(out / "checkpoints").name == "step_00000002"
    assert (out / "metrics.jsonl").read_text().count("\n") == 2
    assert list((out / "tb").glob("events.*"))
    assert cli.main(["--config", str(cfg_file), "--out", str(out), "--iterations", "3", "--resume",
                     "--no-progress"]) == 0
    status = json.loads((out / "status.json").read_text())
    assert status["iteration"] == 3 and status["resumed_from"].endswith("step_00000002")
    assert status["env_steps"] == 3 * 16
    # --init-from counts env steps on from the source's own count (a run continued with another batch
    # size must not report iterations x the new batch): give the source a count no batch size makes.
    src = checkpoint.latest(out / "checkpoints")
    meta = json.loads((src / "meta.json").read_text())
    (src / "meta.json").write_text(json.dumps(dict(meta, env_steps=1_000_003)))
    out2 = tmp_path / "continued"
    assert cli.main(["--config", str(cfg_file), "--out", str(out2), "--iterations", "4", "--init-from", str(src),
                     "--no-progress"]) == 0
    status = json.loads((out2 / "status.json").read_text())
    assert status["iteration"] == 4 and status["env_steps"] == 1_000_003 + 16
    assert checkpoint.read_meta(checkpoint.latest(out2 / "checkpoints"))["env_steps"] == 1_000_003 + 16
    assert json.loads((out2 / "metrics.jsonl").read_text().splitlines()[-1])["env_steps"] == 1_000_003 + 16
