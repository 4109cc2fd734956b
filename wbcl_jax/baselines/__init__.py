"""The methods of the paper's comparison (Table IV), each built as a deployment Controller.

    from wbcl_jax.baselines import make_controller
    ctrl = make_controller("ours", "checkpoints/rough_air_stairs_high")     # policy + WBC deployment stack
    ctrl = make_controller("ours", "checkpoints/flat", overrides={"fixed_friction": 0.2})
    ctrl = make_controller("e2e", "checkpoints/e2e")                     # policy + PD follower
    ctrl = make_controller("mpc_wbc")                                    # model-based, no checkpoint

| method | policy (``networks.method``) | follower at deployment | constraints |
| --- | --- | --- | --- |
| ours | wbcl: pi_b(o_t, z_hat, e_hat), teacher-student + estimator | whole-body (T1-T7, friction from e_hat) | yes |
| e2e | e2e: pi_b(o_t), legged_gym-style | PD (training gains) | no |
| rma | rma: pi_b(o_t, z_hat), teacher-student | PD (training gains) | no |
| mpc_wbc | none: convex MPC + WBC (baselines/mpc_wbc.py) | its own WBC, friction predefined | yes |

A checkpoint is a training run directory, its ``checkpoints/`` or one ``step_*`` directory.
Default locations are ``checkpoints/<name>`` under the repository (``DEFAULT_CHECKPOINTS``).
"""

from __future__ import annotations

import functools
import pathlib

METHODS = ("ours", "e2e", "rma", "mpc_wbc")
# The networks.method each learned method's checkpoint must have been trained with.
POLICY_METHOD = {"ours": "wbcl", "e2e": "e2e", "rma": "rma"}
REPO = pathlib.Path(__file__).resolve().parents[2]
# ours: the shipped rough-terrain policy that climbs the 20 deg slope and the 12 cm stairs (checkpoints/README.md).
DEFAULT_CHECKPOINTS = {"ours": "checkpoints/rough_air_stairs_high", "e2e": "checkpoints/e2e", "rma": "checkpoints/rma"}


class MissingCheckpoint(FileNotFoundError):
    """A learned method was asked for but its checkpoint is not there (message names both)."""


def needs_checkpoint(method: str) -> bool:
    _check_method(method)
    return method in POLICY_METHOD


def _check_method(method):
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {METHODS}")


def default_checkpoint(method: str) -> pathlib.Path | None:
    _check_method(method)
    d = DEFAULT_CHECKPOINTS.get(method)
    return REPO / d if d else None


def checkpoint_path(method: str, checkpoint_dir=None) -> pathlib.Path:
    """The step directory a method's checkpoint resolves to; MissingCheckpoint if there is none."""
    from wbcl_jax.rl.checkpoint import CheckpointError
    from wbcl_jax.rl.policy import resolve

    p = pathlib.Path(checkpoint_dir) if checkpoint_dir is not None else default_checkpoint(method)
    try:
        return resolve(p)
    except CheckpointError as e:
        raise MissingCheckpoint(f"method {method!r}: no checkpoint at {p} ({e}); train one "
                                f"(python -m wbcl_jax.train) or pass its directory") from None


@functools.lru_cache(maxsize=8)
def _load(step_dir: str):
    from wbcl_jax.rl.policy import Policy

    return Policy.from_checkpoint(step_dir)  # one Policy per checkpoint: controllers share its compile


def load_policy(checkpoint_dir, method: str):
    """The Policy of ``method``'s checkpoint, refusing one trained as another method."""
    path = checkpoint_path(method, checkpoint_dir)
    pol = _load(str(path))
    found = pol.cfg.networks.method
    if found != POLICY_METHOD[method]:
        raise ValueError(f"method {method!r}: the checkpoint {path} was trained as networks.method={found!r}, "
                         f"expected {POLICY_METHOD[method]!r}")
    return pol


def policy_controller(policy, default_follower: str, default_name: str, **kwargs):
    """PolicyController with this method's follower and name unless ``kwargs`` choose others."""
    from wbcl_jax.deploy.controllers import PolicyController

    kwargs.setdefault("follower", default_follower)
    kwargs.setdefault("name", default_name)
    return PolicyController(policy, **kwargs)


def make_controller(method: str, checkpoint_dir=None, **overrides):
    """A Controller (wbcl_jax.deploy.interface) for ``method``.

    Learned methods load ``checkpoint_dir`` (default ``DEFAULT_CHECKPOINTS``); ``overrides`` go
    to :class:`wbcl_jax.deploy.controllers.PolicyController` (``follower``, ``follower_config``,
    ``overrides`` = FollowerConfig fields such as ``fixed_friction``, ``stack``, ``joint_range``;
    ``contact_source``, ``friction_range``, ``name``). For ``mpc_wbc`` they go to
    :class:`wbcl_jax.baselines.mpc_wbc.MPCWBCController` and the checkpoint is ignored.
    """
    _check_method(method)
    if method == "ours":
        return policy_controller(load_policy(checkpoint_dir, "ours"), "wbc", "ours", **overrides)
    if method == "e2e":
        from wbcl_jax.baselines import e2e

        return e2e.make_controller(checkpoint_dir, **overrides)
    if method == "rma":
        from wbcl_jax.baselines import rma

        return rma.make_controller(checkpoint_dir, **overrides)
    try:  # written separately; imported only when asked for
        from wbcl_jax.baselines.mpc_wbc import MPCWBCController
    except ImportError as e:
        raise ImportError(f"method 'mpc_wbc' needs wbcl_jax.baselines.mpc_wbc.MPCWBCController: {e}") from e
    return MPCWBCController(**overrides)


__all__ = ["METHODS", "POLICY_METHOD", "DEFAULT_CHECKPOINTS", "MissingCheckpoint", "make_controller",
           "load_policy", "checkpoint_path", "default_checkpoint", "needs_checkpoint"]
