"""Baseline E2E (paper Sec. V-B): legged_gym-style end-to-end policy, unconstrained.

The policy acts on o_t alone (``networks.method = "e2e"``: no latent, no e_hat input), was
trained with the PD follower on the terrain curriculum (``experiments/e2e.json``) and is
deployed the same way: the PD follower (training gains 80 / 2, torques clipped to the motor
limit), no whole-body constraints. The estimator is still trained and run, only for logging.
"""

from __future__ import annotations

METHOD = "e2e"
CONFIG = "experiments/e2e.json"
FOLLOWER = "pd"


def make_controller(checkpoint_dir, **overrides):
    """A PolicyController of the E2E checkpoint with the PD follower.

    ``overrides`` are PolicyController keyword arguments (e.g. ``follower_config``,
    ``overrides`` for a reduced joint range, which the PD follower honours by clipping targets).
    """
    from wbcl_jax.baselines import load_policy, policy_controller

    return policy_controller(load_policy(checkpoint_dir, METHOD), FOLLOWER, METHOD, **overrides)
