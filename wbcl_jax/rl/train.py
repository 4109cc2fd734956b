"""The training program: one jitted step = rollout + PPO epochs + student + estimator updates.

``Trainer(cfg).step(state)`` runs one iteration of

  1. the curricula's current values written into every env (``HexapodEnv.set_curriculum``);
  2. a ``lax.scan`` rollout of ``unroll_length`` steps of the vmapped env, the teacher acting
     (pi_b on o_t, z = phi(d_t) and the estimator's e_hat), Brax-style transitions;
  3. the observation normaliser updated on the rollout (Brax's running statistics);
  4. ``num_epochs`` x ``num_minibatches`` SGD steps, each: Brax's PPO loss on the teacher and the
     value function (adaptive-KL learning rate), the student's distillation loss on sigma, the
     estimator's supervised loss on pi_e, each with its own optax optimiser;
  5. the curricula advanced (penalty-weight ramp, command range), the iteration counter + 1.

Everything the next iteration depends on is in :class:`TrainState`, so a checkpoint of it
resumes bit-identically. Data parallelism: the step is written per device, reductions over
envs go through ``_psum``/``_pmean`` with ``axis_name``; ``Trainer(..., devices=n)`` wraps the
same function in ``shard_map`` with the envs split over a 1-D mesh (gradients averaged).
"""

from __future__ import annotations

import functools
import json
import pathlib
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.training import gradients
from brax.training import types as brax_types
from brax.training.acme import running_statistics
from flax import struct

from wbcl_jax._compiled_cache import CompiledCache
from wbcl_jax.rl import losses
from wbcl_jax.rl.config import TrainConfig, meta_dict
from wbcl_jax.rl.networks import NORM_KEYS, Networks, estimate_to_features

AXIS = "dev"


@struct.dataclass
class TrainState:
    params: dict
    opt_state: dict
    normalizer: Any
    curriculum: dict  # {'penalty_scale': (), 'cmd_progress': ()}
    env_state: Any  # brax State, batched over envs
    ep_return: jax.Array  # (E,) running undiscounted return of each env's current episode
    ep_length: jax.Array  # (E,)
    rng: jax.Array
    iteration: jax.Array  # int32 ()


# What the log shows of the DAgger envs (student/...): the student's own tracking and falls.
DAGGER_METRICS = ("tracking_lin_vel", "tracking_ang_vel", "lin_vel_error", "terminated", "terrain_level")


def make_follower(name: str, spec, wbc_config=None):
    if name == "pd":
        from wbcl_jax.follower import PDFollower

        return PDFollower(spec)
    if name == "wbc":
        try:
            from wbcl_jax.follower.wbc import WholeBodyFollower  # lazy: the QP stack is heavy to import
        except ImportError as e:
            raise ImportError(f"follower 'wbc' needs wbcl_jax.follower.wbc.WholeBodyFollower: {e}") from e
        return WholeBodyFollower(spec) if wbc_config is None else WholeBodyFollower(spec, wbc_config)
    raise ValueError(f"unknown follower {name!r}; use 'pd' or 'wbc'")


def make_env(cfg: TrainConfig, env_cfg=None, **env_kw):
    """The env ``cfg`` trains in, with its follower; ``env_cfg`` replaces ``cfg.env_config()`` (a probe's
    variant of it) and ``env_kw`` go to ``HexapodEnv`` (``auto_reset``)."""
    from wbcl_jax import robot as robot_lib
    from wbcl_jax.envs import HexapodEnv

    env_cfg = cfg.env_config() if env_cfg is None else env_cfg
    spec = robot_lib.robot_spec(robot_lib.load_model(env_cfg.scene))
    return HexapodEnv(env_cfg, follower=make_follower(cfg.follower, spec, cfg.follower_config()), **env_kw)


def _ppo_optimizer(cfg):
    # inject_hyperparams exposes the learning rate in the optimiser state, where the adaptive-KL
    # rule changes it (and where a checkpoint keeps it).
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                       optax.inject_hyperparams(optax.adam)(learning_rate=cfg.learning_rate))


def _aux_optimizer(cfg):
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.learning_rate))


def _tree_asarray(tree):
    return jax.tree_util.tree_map(jnp.asarray, tree)


class Trainer:
    """Builds the env, networks and optimisers of a config; ``init`` and the jitted ``step``."""

    def __init__(self, cfg: TrainConfig, env=None, devices: int | None = None):
        self.cfg = cfg
        self.env = env if env is not None else make_env(cfg)
        self.env_cfg = self.env.cfg
        self.nets = Networks(cfg.networks)
        self.ppo_opt = _ppo_optimizer(cfg.ppo)
        self.student_opt = _aux_optimizer(cfg.student)
        self.estimator_opt = _aux_optimizer(cfg.estimator)
        self._reset = jax.jit(jax.vmap(self.env.reset))
        self._reset_on_tile = None  # jitted on first use (_envs_on_tiles): only grid envs have reset_on_tile
        self._compiled = None
        self.n_devices = devices or 1
        if cfg.num_envs % self.n_devices:
            raise ValueError(f"num_envs {cfg.num_envs} must be divisible by the device count {self.n_devices}")
        self.local_envs = cfg.num_envs // self.n_devices
        if self.local_envs % cfg.ppo.num_minibatches:
            raise ValueError(f"envs per device ({self.local_envs}) must be divisible by num_minibatches "
                             f"({cfg.ppo.num_minibatches})")
        # DAgger envs: the first dagger_envs of each device's envs, a multiple of num_minibatches so
        # that both the PPO envs and all envs split into equal minibatches.
        nmb = cfg.ppo.num_minibatches
        self.dagger_envs = int(round(cfg.student.dagger_fraction * self.local_envs / nmb)) * nmb
        if self.dagger_envs and not self.nets.cfg.uses_latent:
            raise ValueError("student.dagger_fraction > 0 needs a student: this network config has no latent "
                             "(end-to-end), so the teacher is what deploys")
        if self.dagger_envs >= self.local_envs:
            raise ValueError(f"student.dagger_fraction {cfg.student.dagger_fraction} leaves no env for PPO")
        if self.n_devices == 1:
            self.mesh = None
            self.step = jax.jit(functools.partial(self._step, axis_name=None), donate_argnums=())
        else:
            self.mesh = jax.sharding.Mesh(np.asarray(jax.devices()[: self.n_devices]), (AXIS,))
            self.step = jax.jit(self._sharded_step())

    # ------------------------------------------------------------------ schedules
    def schedule(self, iteration, tracking, cur):
        """Curriculum values for the next iteration (pure, traced)."""
        c = self.cfg.curriculum
        it = iteration.astype(jnp.float32)
        ramp = jnp.minimum(it / max(c.penalty_ramp_iters, 1), 1.0)
        penalty = c.penalty_start + (1.0 - c.penalty_start) * ramp
        if c.cmd_mode == "adaptive":
            cmd = jnp.where(tracking > c.cmd_threshold, cur["cmd_progress"] + c.cmd_step, cur["cmd_progress"])
        elif c.cmd_mode == "linear":
            cmd = c.cmd_start + (1.0 - c.cmd_start) * jnp.minimum(it / max(c.cmd_ramp_iters, 1), 1.0)
        else:
            cmd = jnp.asarray(c.cmd_start)
        return {"penalty_scale": jnp.asarray(penalty, jnp.float32),
                "cmd_progress": jnp.clip(cmd, 0.0, 1.0).astype(jnp.float32)}

    def schedule_description(self) -> dict:
        """What the logs and checkpoints record about the curricula."""
        c, e = self.cfg.curriculum, self.env_cfg
        return {
            "penalty_scale": f"linear {c.penalty_start} -> 1.0 over {c.penalty_ramp_iters} iterations, "
                             f"multiplying the penalty terms' Table II weights",
            "cmd_progress": ({"adaptive": f"+{c.cmd_step} whenever mean tracking_lin_vel > {c.cmd_threshold}",
                              "linear": f"linear {c.cmd_start} -> 1.0 over {c.cmd_ramp_iters} iterations",
                              "fixed": f"fixed at {c.cmd_start}"}[c.cmd_mode]
                             + "; ranges grow to the env's max (2.3 m/s, 2.6 rad/s)"),
            "terrain": (f"env-side on the terrain_grid scene: {'legged_gym' if e.terrain_promotion == 'half_tile' else e.terrain_promotion!r} promotion, '{e.terrain_demotion}' demotion; "
                        + ("commands grown on every tile" if e.rough_command_level is None else
                           f"start command ranges off the flat tiles from level {e.rough_command_level}")
                        + ("; walking out of the tile ends the episode (truncation, promoted)"
                           if e.tile_exit_ends_episode else "")
                        + (f"; lowest levels {e.terrain_min_level}" if e.terrain_min_level else "")),
        }

    # ------------------------------------------------------------------ init
    def init(self, seed: int | None = None, shard: bool = True, env_state=None) -> TrainState:
        """A fresh training state; ``env_state``, if given, replaces the envs' reset (``from_learner``)."""
        seed = self.cfg.seed if seed is None else seed
        rng = jax.random.PRNGKey(seed)
        rng, k_net, k_env = jax.random.split(rng, 3)
        params = self.nets.init(k_net, self.env_cfg.history_length)
        ppo_params = losses.PPONetworkParams(policy=params["policy"], value=params["value"])
        opt_state = {"ppo": self.ppo_opt.init(ppo_params), "estimator": self.estimator_opt.init(params["estimator"])}
        if "student" in params:
            opt_state["student"] = self.student_opt.init(params["student"])
        cur = {"penalty_scale": jnp.asarray(self.cfg.curriculum.penalty_start, jnp.float32),
               "cmd_progress": jnp.asarray(self.cfg.curriculum.cmd_start, jnp.float32)}
        if env_state is None:
            env_state = self._reset(jax.random.split(k_env, self.cfg.num_envs))
        env_state = self.env.set_curriculum(env_state, **cur)
        e = self.cfg.num_envs
        state = TrainState(params=params, opt_state=opt_state, normalizer=self.nets.init_normalizer(),
                           curriculum=cur, env_state=env_state, ep_return=jnp.zeros(e), ep_length=jnp.zeros(e),
                           rng=rng, iteration=jnp.zeros((), jnp.int32))
        state = _tree_asarray(state)  # python scalars (e.g. the normaliser's std_eps) -> arrays: stable structure
        return self.shard(state) if shard else state

    # ------------------------------------------------------------------ sharding helpers
    def state_specs(self, state):
        """PartitionSpecs: env-batched fields split over the mesh axis, everything else replicated."""
        P = jax.sharding.PartitionSpec
        rep = jax.tree_util.tree_map(lambda _: P(), state)
        split = lambda t: jax.tree_util.tree_map(lambda _: P(AXIS), t)  # noqa: E731
        return rep.replace(env_state=split(state.env_state), ep_return=P(AXIS), ep_length=P(AXIS))

    def shard(self, state):
        if self.mesh is None:
            return state
        specs = self.state_specs(state)
        shardings = jax.tree_util.tree_map(lambda s: jax.sharding.NamedSharding(self.mesh, s), specs)
        return jax.device_put(state, shardings)

    def _sharded_step(self):
        P = jax.sharding.PartitionSpec
        trainer = self

        def run(state):
            specs = trainer.state_specs(state)
            f = jax.shard_map(functools.partial(trainer._step, axis_name=AXIS), mesh=trainer.mesh,
                              in_specs=(specs,), out_specs=(specs, P()), check_vma=False)
            return f(state)

        return run

    # ------------------------------------------------------------------ the step
    def rollout_actions(self, params, norm, obs, key, env_ids):
        """The rollout's actions for one step: the teacher samples (PPO's behaviour policy) in every env
        but the first ``dagger_envs``, which take the student's deterministic action (DAgger). Returns
        (obs with e_hat, the teacher's logits, its raw sample and log-prob, the action sent to the env)."""
        nets, D = self.nets, self.dagger_envs
        e_hat = estimate_to_features(nets.estimate_raw(norm, params["estimator"], obs))
        obs_in = dict(obs, e_hat=e_hat)
        logits = nets.teacher_logits(norm, params["policy"], obs_in)
        keys = jax.vmap(jax.random.fold_in, (None, 0))(key, env_ids)
        raw = jax.vmap(nets.dist.sample_no_postprocessing)(logits, keys)
        action = nets.dist.postprocess(raw)
        if D:  # the student's raw sample and log-prob are never read: PPO skips these envs
            sub = jax.tree_util.tree_map(lambda x: x[:D], obs_in)
            student_a = nets.dist.mode(nets.student_logits(norm, params["policy"], params["student"], sub))
            action = action.at[:D].set(student_a)
        return obs_in, logits, raw, nets.dist.log_prob(logits, raw), action

    def _step(self, state: TrainState, axis_name=None):
        cfg, nets, env = self.cfg, self.nets, self.env
        E, T = self.local_envs, cfg.unroll_length

        def psum(x):
            return jax.lax.psum(x, axis_name) if axis_name else x

        def pmean(x):
            return jax.lax.pmean(x, axis_name) if axis_name else x

        def preduce(m):  # Brax's loss metrics: means, plus a few maxima/minima over the batch
            if not axis_name:
                return m
            return {k: (jax.lax.pmax(v, axis_name) if "_max_" in k else jax.lax.pmin(v, axis_name)
                        if "_min_" in k else jax.lax.pmean(v, axis_name)) for k, v in m.items()}

        dev = jax.lax.axis_index(axis_name) if axis_name else 0
        env_ids = jnp.arange(E) + dev * E  # global env index: per-env keys independent of the device split

        rng, k_roll, k_sgd = jax.random.split(state.rng, 3)
        env_state = env.set_curriculum(state.env_state, **state.curriculum)
        params, norm = state.params, state.normalizer

        # ---------------- rollout
        D = self.dagger_envs  # envs [0, D) act with the student (DAgger), [D, E) with the teacher (PPO)

        def act(env_state, key):
            return self.rollout_actions(params, norm, env_state.obs, key, env_ids)

        def unroll(carry, key):
            env_state, ep_ret, ep_len = carry
            obs_in, logits, raw, log_prob, action = act(env_state, key)
            nxt = jax.vmap(env.step)(env_state, action)
            done = nxt.done
            ep_ret = ep_ret + nxt.reward
            ep_len = ep_len + 1
            # env/ metrics, episode stats and the command curriculum read the teacher's (PPO) envs [D:];
            # student/ metrics the DAgger envs [:D]
            ep_stats = (jnp.sum((done * ep_ret)[D:]), jnp.sum((done * ep_len)[D:]), jnp.sum(done[D:]))
            tr = brax_types.Transition(
                observation=obs_in, action=action, reward=nxt.reward, discount=1.0 - done,
                # Brax's loss bootstraps from next_observation[-1] through the value net only.
                next_observation={"critic": nxt.obs["critic"]},
                extras={"policy_extras": {"raw_action": raw, "log_prob": log_prob, "distribution_params": logits},
                        "state_extras": {"truncation": nxt.info["truncation"]}})
            step_metrics = {k: jnp.sum(v[D:]) for k, v in nxt.metrics.items()}
            step_metrics["reward"] = jnp.sum(nxt.reward[D:])
            dagger_metrics = ({**{k: jnp.sum(nxt.metrics[k][:D]) for k in DAGGER_METRICS}, "episodes": jnp.sum(done[:D])}
                              if D else {})
            return (nxt, ep_ret * (1 - done), ep_len * (1 - done)), (tr, step_metrics, dagger_metrics, ep_stats)

        (env_state, ep_return, ep_length), (data, step_metrics, dagger_metrics, ep_stats) = jax.lax.scan(
            unroll, (env_state, state.ep_return, state.ep_length), jax.random.split(k_roll, T))
        n_samples = psum(jnp.asarray((E - D) * T, jnp.float32))
        env_metrics = {k: psum(jnp.sum(v)) / n_samples for k, v in step_metrics.items()}
        student_metrics = {}
        if D:
            n_dagger = psum(jnp.asarray(D * T, jnp.float32))
            student_metrics = {k: psum(jnp.sum(v)) / n_dagger for k, v in dagger_metrics.items() if k != "episodes"}
            student_metrics["episodes"] = psum(jnp.sum(dagger_metrics["episodes"]))  # a count, not a rate
        n_eps = psum(jnp.sum(ep_stats[2]))
        env_metrics["episodes"] = n_eps
        env_metrics["episode_return"] = psum(jnp.sum(ep_stats[0])) / jnp.maximum(n_eps, 1)
        env_metrics["episode_length"] = psum(jnp.sum(ep_stats[1])) / jnp.maximum(n_eps, 1)

        data = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), data)  # [E, T, ...] as Brax's loss wants
        norm = running_statistics.update(norm, {k: data.observation[k] for k in NORM_KEYS},
                                         pmap_axis_name=axis_name)

        # ---------------- updates
        ppo_update = gradients.gradient_update_fn(
            functools.partial(losses.ppo_loss, nets=nets, cfg=cfg.ppo), self.ppo_opt, axis_name, has_aux=True)
        student_update = gradients.gradient_update_fn(
            functools.partial(losses.student_loss, nets=nets, cfg=cfg.student), self.student_opt, axis_name,
            has_aux=True)
        estimator_update = gradients.gradient_update_fn(
            functools.partial(losses.estimator_loss, nets=nets, cfg=cfg.estimator), self.estimator_opt, axis_name,
            has_aux=True)
        pc = cfg.ppo

        def minibatch(carry, mb_aux):
            (mb, aux_obs), (params, opt_state, key) = mb_aux, carry
            key, k_loss = jax.random.split(key)
            ppo_params = losses.PPONetworkParams(policy=params["policy"], value=params["value"])
            (_, m), ppo_params, ppo_os = ppo_update(ppo_params, norm, mb, k_loss, optimizer_state=opt_state["ppo"])
            m = preduce(m)
            lr = ppo_os[1].hyperparams["learning_rate"]
            if pc.desired_kl > 0:  # legged_gym's adaptive rule, on the KL of this minibatch
                lr = jnp.where(m["kl_mean"] > 2 * pc.desired_kl, lr / 1.5,
                               jnp.where(m["kl_mean"] < pc.desired_kl / 2, lr * 1.5, lr))
                lr = jnp.clip(lr, pc.min_learning_rate, pc.max_learning_rate)
                inj = ppo_os[1]
                ppo_os = (ppo_os[0], inj._replace(hyperparams={**inj.hyperparams, "learning_rate": lr}))
            m["learning_rate"] = lr
            params = dict(params, policy=ppo_params.policy, value=ppo_params.value)
            opt_state = dict(opt_state, ppo=ppo_os)
            flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), aux_obs)
            if "student" in params:
                (_, sm), sp, sos = student_update(params["student"], params["policy"], norm, flat,
                                                  optimizer_state=opt_state["student"])
                params, opt_state = dict(params, student=sp), dict(opt_state, student=sos)
                m.update({k: pmean(v) for k, v in sm.items()})
            (_, em), ep, eos = estimator_update(params["estimator"], norm, flat, optimizer_state=opt_state["estimator"])
            params, opt_state = dict(params, estimator=ep), dict(opt_state, estimator=eos)
            m.update({k: pmean(v) for k, v in em.items()})
            return (params, opt_state, key), m

        nmb = pc.num_minibatches
        ppo_data = jax.tree_util.tree_map(lambda x: x[D:], data) if D else data

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(jax.random.fold_in(k_perm, dev), E - D)
            mbs = jax.tree_util.tree_map(lambda x: x[perm].reshape((nmb, (E - D) // nmb) + x.shape[1:]), ppo_data)
            if D:  # the student and estimator minibatches draw from every env, the DAgger ones included
                perm_all = jax.random.permutation(jax.random.fold_in(jax.random.fold_in(k_perm, dev), 1), E)
                aux = jax.tree_util.tree_map(lambda x: x[perm_all].reshape((nmb, E // nmb) + x.shape[1:]),
                                             data.observation)
            else:
                aux = mbs.observation
            return jax.lax.scan(minibatch, (params, opt_state, key), (mbs, aux))

        (params, opt_state, _), loss_metrics = jax.lax.scan(
            epoch, (state.params, state.opt_state, k_sgd), None, length=pc.num_epochs)
        loss_metrics = {k: jnp.mean(v) for k, v in loss_metrics.items()}
        loss_metrics["learning_rate"] = opt_state["ppo"][1].hyperparams["learning_rate"]

        # ---------------- curricula
        iteration = state.iteration + 1
        cur = self.schedule(iteration, env_metrics["tracking_lin_vel"], state.curriculum)
        metrics = {**{f"env/{k}": v for k, v in env_metrics.items()},
                   **{f"loss/{k}": v for k, v in loss_metrics.items()},
                   **{f"student/{k}": v for k, v in student_metrics.items()},
                   "curriculum/penalty_scale": state.curriculum["penalty_scale"],
                   "curriculum/cmd_progress": state.curriculum["cmd_progress"]}
        new = TrainState(params=params, opt_state=opt_state, normalizer=norm, curriculum=cur, env_state=env_state,
                         ep_return=ep_return, ep_length=ep_length, rng=rng, iteration=iteration)
        return new, metrics


    # ------------------------------------------------------------------ compiled step, cached
    def compiled_step(self, state):
        """The step compiled ahead of time for ``state``'s shapes (once per Trainer)."""
        if self._compiled is None:
            self._compiled = self.step.lower(state).compile()
        return self._compiled

    def learner_state(self, state: TrainState) -> TrainState:
        """``state`` without the per-env parts (env state, running episode statistics).

        What a checkpoint must carry to continue learning on another machine or with another
        env count, and what a shipped policy needs: a few MB instead of ~17 kB per env.
        """
        return state.replace(env_state=None, ep_return=None, ep_length=None)

    def terrain_counts(self, state: TrainState) -> list[list[int]] | None:
        """Envs per terrain-curriculum tile (levels x types) in ``state``, None off the terrain grid.

        The part of the terrain curriculum a learner checkpoint keeps (in its meta): the per-env
        state does not travel, and without it every chunk of a run moved between machines would
        start again at the initial levels (up to ``max_init_level``).
        """
        if not self.env.use_curriculum or state.env_state is None:
            return None
        info = jax.device_get({k: state.env_state.info[k] for k in ("terrain_level", "terrain_type")})
        counts = np.zeros((self.env.terrain.grid_levels, self.env.terrain.grid_types), np.int64)
        np.add.at(counts, (np.asarray(info["terrain_level"]).ravel(), np.asarray(info["terrain_type"]).ravel()), 1)
        return counts.tolist()

    def _envs_on_tiles(self, counts, k_env, seed: int) -> Any | None:
        """Fresh envs spread over the tiles as ``counts`` says (exactly when the env count is the
        same, sampled in proportion otherwise); None, with a warning, if ``counts`` is for another grid."""
        L, T = self.env.terrain.grid_levels, self.env.terrain.grid_types
        try:
            counts = np.asarray(counts, np.int64)
        except (TypeError, ValueError):  # a hand-edited or damaged meta.json
            counts = np.zeros((0,), np.int64)
        if counts.shape != (L, T) or counts.min() < 0 or counts.sum() == 0:
            print(f"terrain curriculum: the checkpoint's tile counts {list(counts.shape)} do not fit this "
                  f"grid ({L} levels x {T} types); envs start at the initial levels", file=sys.stderr)
            return None
        E = self.cfg.num_envs
        gen = np.random.default_rng(seed)
        probs = self.env.terrain_type_probs
        if probs is not None:
            counts = reweighted_tile_counts(counts, probs, E, self.env.cfg.max_init_level)
        flat = counts.ravel()
        if flat.sum() == E:
            tiles = gen.permutation(np.repeat(np.arange(flat.size), flat))
        else:
            tiles = gen.choice(flat.size, size=E, p=flat / flat.sum())
        level, ttype = jnp.asarray(tiles // T, jnp.int32), jnp.asarray(tiles % T, jnp.int32)
        level = jnp.maximum(level, self.env.level_floor(ttype))  # EnvConfig.terrain_min_level
        if self._reset_on_tile is None:
            # one jitted function for every resume: a fresh jax.jit(jax.vmap(...)) per call retraces and
            # recompiles (5 s a call on the 2-core CPU's terrain grid)
            self._reset_on_tile = jax.jit(jax.vmap(self.env.reset_on_tile))
        return self._reset_on_tile(jax.random.split(k_env, E), level, ttype)

    def from_learner(self, learner: TrainState, seed: int | None = None, terrain_counts=None) -> TrainState:
        """A full state: ``learner``'s parameters, optimisers, normaliser, curricula, RNG and
        iteration with freshly reset envs (set to the learner's curriculum values), spread over the
        terrain grid's tiles as ``terrain_counts`` (``terrain_counts()`` of the run it came from) says."""
        on_tiles = None  # envs on the recorded tiles, else init's reset (one reset either way)
        if terrain_counts is not None and self.env.use_curriculum:
            s = self.cfg.seed if seed is None else seed
            k_env = jax.random.split(jax.random.PRNGKey(s), 3)[2]  # init's env key
            on_tiles = self._envs_on_tiles(terrain_counts, k_env, s)
        fresh = self.init(seed=seed, shard=False, env_state=on_tiles)
        env_state = self.env.set_curriculum(fresh.env_state, **learner.curriculum)
        state = learner.replace(env_state=env_state, ep_return=fresh.ep_return, ep_length=fresh.ep_length)
        return self.shard(_tree_asarray(state))

    def abstract_state(self):
        """Shapes and dtypes of ``init()``'s state without running (or compiling) it: restore templates."""
        return jax.eval_shape(lambda: self.init(shard=False))


def reweighted_tile_counts(counts: np.ndarray, type_probs: np.ndarray, num_envs: int,
                           max_init_level: int) -> np.ndarray:
    """``counts`` (levels x types) moved to ``num_envs`` envs whose types follow ``type_probs``, each
    type keeping its own level histogram (the initial levels 0..max_init_level, evenly, for a type
    ``counts`` has no env on). Largest-remainder rounding twice, first of the types' shares, then of
    each type's levels, so the types get their shares within one env and the total is ``num_envs``."""
    def split(total: int, share: np.ndarray) -> np.ndarray:
        quota = share / share.sum() * total
        n = np.floor(quota).astype(np.int64)
        n[np.argsort(n - quota, kind="stable")[:total - n.sum()]] += 1
        return n

    counts = np.asarray(counts, np.float64)
    L = counts.shape[0]
    init = np.zeros(L)
    init[:min(max_init_level, L - 1) + 1] = 1.0
    out = np.zeros(counts.shape, np.int64)
    for t, n_t in enumerate(split(num_envs, np.asarray(type_probs, np.float64))):
        out[:, t] = split(int(n_t), counts[:, t] if counts[:, t].sum() > 0 else init)
    return out


def restart_commands(learner: TrainState, curriculum) -> TrainState:
    """``learner`` with its command curriculum back at ``curriculum.cmd_start`` (the rest kept)."""
    cur = dict(learner.curriculum)
    cur["cmd_progress"] = jnp.asarray(curriculum.cmd_start, jnp.float32)
    return learner.replace(curriculum=cur)


def checkpoint_meta(trainer: Trainer, state: TrainState, base: dict) -> dict:
    """``base`` plus what of the per-env state a checkpoint's meta keeps: the terrain tile counts."""
    counts = trainer.terrain_counts(state)
    return base if counts is None else {**base, "terrain_counts": counts}


def start_from_learner(trainer: Trainer, init_from, fresh_commands: bool = False):
    """``run``'s ``init_from`` start: the learner part of checkpoint ``init_from`` (full or learner-only)
    with fresh envs, on the terrain tiles its meta records. Returns (state, meta, description, path)."""
    from wbcl_jax.rl import checkpoint
    from wbcl_jax.rl.policy import resolve

    src = resolve(init_from)
    learner, meta = checkpoint.restore(src, trainer.learner_state(trainer.abstract_state()), allow_extra=True)
    if fresh_commands:
        learner = restart_commands(learner, trainer.cfg.curriculum)
    counts = meta.get("terrain_counts")  # absent in checkpoints written before 2026-12-22
    state = trainer.from_learner(learner, terrain_counts=counts)
    carried = trainer.terrain_counts(state) if counts is not None else None
    text = (f"{src} (learner; fresh envs{'; commands from cmd_start' if fresh_commands else ''}"
            + (f"; terrain levels carried, mean {_mean_level(carried):.2f}" if carried else "")
            + ("; envs per terrain type re-weighted" if carried and trainer.env.terrain_type_probs is not None else "")
            + ")")
    return state, meta, text, src


def terrain_level_metrics(counts, names) -> dict[str, float]:
    """Mean terrain level per grid column (``terrain/level_<name>``) from ``terrain_counts``: which
    terrain holds the curriculum back, which the env's mean ``env/terrain_level`` hides."""
    c = np.asarray(counts, np.float64)
    lv = np.arange(c.shape[0])
    n = c.sum(0)
    return {f"terrain/level_{name}": float((lv * c[:, t]).sum() / n[t]) for t, name in enumerate(names) if n[t] > 0}


def _mean_level(counts) -> float:
    c = np.asarray(counts, np.float64)
    return float((c.sum(1) * np.arange(c.shape[0])).sum() / max(c.sum(), 1))


def host_metrics(metrics) -> dict[str, float]:
    return {k: float(v) for k, v in jax.device_get(metrics).items()}


_TRAINERS = CompiledCache(maxsize=4)
_LOOP_ONLY = ("name", "total_steps", "log_every", "checkpoint_every", "keep_checkpoints")


def get_trainer(cfg: TrainConfig, devices: int | None = None) -> Trainer:
    """One Trainer (and so one compile) per distinct config in a process."""
    # Fields that only steer the host loop do not change the compiled step.
    d = {k: v for k, v in cfg.to_dict().items() if k not in _LOOP_ONLY}
    key = (json.dumps(d, sort_keys=True, default=str), devices or 1)
    return _TRAINERS.get(key, lambda: Trainer(cfg, devices=devices))


def run(cfg: TrainConfig, out_dir, *, resume: bool = False, chunk_minutes: float | None = None,
        progress: bool = True, devices: int | None = None, tensorboard: bool = True,
        init_from=None, learner_out=None, fresh_commands: bool = False) -> dict:
    """Trains ``cfg`` into ``out_dir`` (checkpoints/, tb/, metrics.jsonl, status.json, config.json).

    With ``resume`` the latest checkpoint in ``out_dir/checkpoints`` is continued exactly. With
    ``chunk_minutes`` the run stops cleanly (checkpoint written) once that much wall time has
    passed, so a long run spans several time-limited commands: rerun with ``resume``.
    ``init_from`` (a checkpoint, full or learner-only; used when there is nothing to resume)
    continues learning from its parameters, optimisers, normaliser, curricula and iteration with
    fresh envs: the way to carry a run between machines when the per-env state is too big to move.
    ``fresh_commands`` (with ``init_from``) restarts the command curriculum at
    ``curriculum.cmd_start`` instead of the checkpoint's range: a policy moved to another follower
    relearns at low speeds first, where tracking can pay, rather than at the full range, where
    standing still is the safest answer.
    ``learner_out`` also writes the final state's learner part there (``Trainer.learner_state``).
    Returns the final status dict.
    """
    from wbcl_jax.rl import checkpoint
    from wbcl_jax.rl.logging import TrainLogger

    t_begin = time.time()
    out = pathlib.Path(out_dir)
    ckpt_dir = out / "checkpoints"
    out.mkdir(parents=True, exist_ok=True)
    trainer = get_trainer(cfg, devices)
    meta_base = {"config": meta_dict(cfg), "schedule": trainer.schedule_description(),
                 "devices": trainer.n_devices}
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1, default=str))

    last = checkpoint.latest(ckpt_dir) if resume else None
    if last is not None:
        template = trainer.abstract_state()
        state, meta = checkpoint.restore(last, template)
        state = trainer.shard(state)
        resumed_from = str(last)
        if fresh_commands:
            print(f"--fresh-commands: ignored, resuming {last} exactly", file=sys.stderr)
    elif init_from is not None:
        state, meta, resumed_from, last = start_from_learner(trainer, init_from, fresh_commands)
    else:
        if resume:
            print(f"--resume: no checkpoint in {ckpt_dir}; starting fresh", file=sys.stderr)
        state = trainer.init()
        resumed_from = None
    it = int(state.iteration)
    total = cfg.num_iterations
    logger = TrainLogger(out, total, initial=it, progress=progress, tensorboard=tensorboard)
    logger.text("schedule", json.dumps(meta_base["schedule"], indent=1))
    logger.text("config", json.dumps(cfg.to_dict(), indent=1, default=str))
    t0 = time.time()
    # Env steps are counted from the loaded checkpoint's own count: a run continued with another batch
    # size (e.g. a GPU run fine-tuned on a CPU) must not report iterations x today's batch.
    it0 = it
    steps0 = int(meta.get("env_steps", it0 * cfg.steps_per_iteration)) if last is not None else 0

    def env_steps(i):
        return steps0 + (i - it0) * cfg.steps_per_iteration

    step = trainer.compiled_step(state)
    compile_s = time.time() - t0
    logger.message(f"compiled the training step in {compile_s:.1f} s "
                   f"({cfg.num_envs} envs x {cfg.unroll_length} steps = {cfg.steps_per_iteration} env steps/it, "
                   f"{total} iterations, follower {cfg.follower!r})")

    def save_meta(i):
        return checkpoint_meta(trainer, state, {**meta_base, "env_steps": env_steps(i)})

    def save(i):
        return checkpoint.save(ckpt_dir, state, i, keep=cfg.keep_checkpoints, meta=save_meta(i))

    chunk_stopped = False
    saved_at = it
    train_s = 0.0
    try:
        while it < total:
            t_it = time.time()
            state, metrics = step(state)
            m = host_metrics(metrics)  # waits for the step
            dt = time.time() - t_it
            train_s += dt
            it += 1
            m["perf/env_steps_per_s"] = cfg.steps_per_iteration / dt
            m["perf/iteration_s"] = dt
            if it % cfg.log_every == 0 or it == total:
                counts = trainer.terrain_counts(state)
                if counts is not None:
                    m.update(terrain_level_metrics(counts, trainer.env.grid_type_names))
                logger.log(it, env_steps(it), m)
            logger.advance()
            if not all(np.isfinite(v) for k, v in m.items() if k.startswith("loss/")):
                bad = sorted(k for k, v in m.items() if k.startswith("loss/") and not np.isfinite(v))
                raise FloatingPointError(f"non-finite losses at iteration {it}: {bad}")
            if it % cfg.checkpoint_every == 0 and it < total:
                save(it)
                saved_at = it
            if chunk_minutes is not None and time.time() - t_begin > 60 * chunk_minutes and it < total:
                chunk_stopped = True
                break
    finally:
        logger.close()
    path = save(it) if (it != saved_at or last is None or checkpoint.latest(ckpt_dir) is None) \
        else checkpoint.latest(ckpt_dir)
    learner_path = None
    if learner_out is not None:
        learner_path = checkpoint.save(learner_out, trainer.learner_state(state), it, keep=1,
                                       meta={**save_meta(it), "kind": "learner"})
    status = {"iteration": it, "total_iterations": total, "env_steps": env_steps(it),
              "finished": it >= total, "chunk_stopped": chunk_stopped, "checkpoint": str(path),
              "resumed_from": resumed_from, "learner_checkpoint": str(learner_path) if learner_path else None,
              "compile_s": compile_s, "train_s": train_s,
              "env_steps_per_s": (env_steps(it) - steps0) / max(train_s, 1e-9)}
    (out / "status.json").write_text(json.dumps(status, indent=1))
    if status["finished"]:
        (out / "DONE").write_text(str(path) + "\n")
    return status
