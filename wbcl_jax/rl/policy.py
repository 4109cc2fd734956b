"""Inference for evaluation and deployment, loadable from a training checkpoint.

  pol = Policy.from_checkpoint("runs/flat")          # a run dir, its checkpoints/ dir, or a step_* dir
  act = pol.student_fn()                              # jitted; no privileged information
  action, aux = act(obs)                              # obs: {'state': (64,), 'history': (k+1, 64)} (+ batch dims)
  aux['e_hat'] = {'velocity': (3,), 'contact': (6,) probabilities, 'friction': ()}  -> for the follower

``teacher_fn()`` acts with phi(d_t) (needs 'privileged' too): the upper bound the student is
compared against. Actions are deterministic (the distribution's mode) unless a key is passed;
they are in the env's action units (the env scales them by its action_scale around the default
pose).
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp

from wbcl_jax.rl import checkpoint
from wbcl_jax.rl import config as config_lib
from wbcl_jax.rl.networks import N_CONTACTS, Networks, estimate_to_features


def _subtree(leaves: dict, prefix: str, template, where):
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for p, t in flat:
        key = prefix + jax.tree_util.keystr(p)
        if key not in leaves:
            raise checkpoint.CheckpointError(f"{where}: incompatible checkpoint: {key} missing")
        x = leaves[key]
        if tuple(x.shape) != tuple(jnp.shape(t)):
            raise checkpoint.CheckpointError(f"{where}: incompatible checkpoint: {key} has shape {x.shape}, "
                                             f"expected {jnp.shape(t)}")
        out.append(jnp.asarray(x))
    return jax.tree_util.tree_unflatten(treedef, out)


def resolve(path) -> pathlib.Path:
    """A step dir, or the latest checkpoint under a checkpoints dir or a run dir."""
    p = pathlib.Path(path)
    if (p / "meta.json").is_file():
        return p
    for d in (p, p / "checkpoints"):
        last = checkpoint.latest(d)
        if last is not None:
            return last
    raise checkpoint.CheckpointError(f"{p}: no checkpoint found (looked for meta.json, step_*/ and checkpoints/)")


def split_estimate(e_hat):
    return {"velocity": e_hat[..., :3], "contact": e_hat[..., 3:3 + N_CONTACTS], "friction": e_hat[..., -1]}


def _with_legacy_defaults(config: dict) -> dict:
    """A checkpoint's config with the network and env fields it predates set as it was trained."""
    from wbcl_jax.envs.config import LEGACY_ENV_DEFAULTS
    from wbcl_jax.rl.networks import LEGACY_NETWORK_DEFAULTS

    nets = {**LEGACY_NETWORK_DEFAULTS, **(config.get("networks") or {})}
    env = {**LEGACY_ENV_DEFAULTS, **(config.get("env") or {})}
    return {**config, "networks": nets, "env": env}


class Policy:
    def __init__(self, cfg: config_lib.TrainConfig, params: dict, normalizer, meta: dict | None = None):
        self.cfg = cfg
        self.nets = Networks(cfg.networks)
        self.params = params
        self.normalizer = normalizer
        self.meta = meta or {}
        self.history_length = cfg.env_config().history_length

    @classmethod
    def from_checkpoint(cls, path) -> "Policy":
        path = resolve(path)
        leaves, meta = checkpoint.restore_leaves(path)
        try:
            cfg = config_lib.from_dict(_with_legacy_defaults(meta["config"]), where=f"{path}/meta.json config")
        except (KeyError, ValueError) as e:
            raise checkpoint.CheckpointError(f"{path}: incompatible checkpoint: its config does not load ({e})") from e
        nets = Networks(cfg.networks)
        k = cfg.env_config().history_length
        params = _subtree(leaves, ".params", nets.init(jax.random.PRNGKey(0), k), path)
        norm = _subtree(leaves, ".normalizer", jax.tree_util.tree_map(jnp.asarray, nets.init_normalizer()), path)
        return cls(cfg, params, norm, meta)

    # ---------------------------------------------------------------- pieces
    def estimate(self, obs):
        """e_hat (features: contacts as probabilities) from the history o_[t-k:t]."""
        return estimate_to_features(self.nets.estimate_raw(self.normalizer, self.params["estimator"], obs))

    def _act(self, logits, key):
        if key is None:
            return self.nets.dist.mode(logits)
        return self.nets.dist.sample(logits, key)

    def student(self, obs, key=None):
        e_hat = self.estimate(obs)
        obs = dict(obs, e_hat=e_hat)
        if self.nets.cfg.uses_latent:
            logits = self.nets.student_logits(self.normalizer, self.params["policy"], self.params["student"], obs)
        else:  # E2E: the policy itself needs no privileged information
            logits = self.nets.teacher_logits(self.normalizer, self.params["policy"], obs)
        return self._act(logits, key), {"e_hat": split_estimate(e_hat), "e_hat_vector": e_hat}

    def teacher(self, obs, key=None):
        e_hat = self.estimate(obs)
        obs = dict(obs, e_hat=e_hat)
        logits = self.nets.teacher_logits(self.normalizer, self.params["policy"], obs)
        return self._act(logits, key), {"e_hat": split_estimate(e_hat), "e_hat_vector": e_hat}

    # ---------------------------------------------------------------- jitted entry points
    def student_fn(self):
        return jax.jit(self.student)

    def teacher_fn(self):
        return jax.jit(self.teacher)
