"""The paper's Table II reward terms, each a pure function of arrays (positive = good)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def tracking(err: jax.Array, sigma: float) -> jax.Array:
    """g(x) = exp(-|x|^2 / sigma), the paper's tracking kernel."""
    return jnp.exp(-jnp.sum(jnp.square(err), axis=-1) / sigma)


def reward_terms(*, cmd, v_body, w_body, qdd, qd, tau, actions, sigma) -> dict[str, jax.Array]:
    """Raw (unweighted) terms. ``actions`` = (a_t, a_{t-1}, a_{t-2}, a_{t-3}).

    Action rate is the first difference of actions and the whole-body acceleration rate their
    third difference a_t - 3a_{t-1} + 3a_{t-2} - a_{t-3}, both per policy step (not divided by dt),
    so the paper's weights stay O(1e-3).
    """
    a0, a1, a2, a3 = actions
    return {
        "tracking_lin_vel": tracking(cmd[:2] - v_body[:2], sigma),
        "tracking_ang_vel": tracking(cmd[2:3] - w_body[2:3], sigma),
        "joint_motion": -(jnp.sum(jnp.square(qdd)) + jnp.sum(jnp.square(qd))),
        "energy": -jnp.sum(jnp.square(tau)),
        "lin_vel_z": -jnp.square(v_body[2]),
        "action_rate": -jnp.sum(jnp.square(a0 - a1)),
        "action_jerk": -jnp.sum(jnp.square(a0 - 3 * a1 + 3 * a2 - a3)),
    }


def total_reward(terms: dict, weights: dict, dt: float, penalty_scale, penalty_terms) -> jax.Array:
    r = 0.0
    for k, v in terms.items():
        w = weights.get(k, 0.0) * dt
        if k in penalty_terms:
            w = w * penalty_scale
        r = r + w * v
    return r
