"""The paper's Table II reward terms and two optional extras, each a pure function of arrays (positive = good)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def tracking(err: jax.Array, sigma: float) -> jax.Array:
    """g(x) = exp(-|x|^2 / sigma), the paper's tracking kernel."""
    return jnp.exp(-jnp.sum(jnp.square(err), axis=-1) / sigma)


def reward_terms(*, cmd, v_body, w_body, dqd, qd, tau, actions, sigma) -> dict[str, jax.Array]:
    """Raw (unweighted) terms. ``actions`` = (a_t, a_{t-1}, a_{t-2}, a_{t-3}); ``dqd`` = qd_t - qd_{t-1}.

    Every rate is a difference per policy step, not divided by dt: the joint-motion term's
    acceleration is the joint-velocity change over one policy step (qdd dt), the action rate the
    first and the whole-body acceleration rate the third difference of actions
    (a_t - 3a_{t-1} + 3a_{t-2} - a_{t-3}). Taken per second, |qdd|^2 alone is ~1e6 while walking
    and the paper's weight 0.001 dt would bury the tracking terms (max 0.18 a step) by two orders of
    magnitude; per step, every Table II weight keeps its printed value.
    """
    a0, a1, a2, a3 = actions
    return {
        "tracking_lin_vel": tracking(cmd[:2] - v_body[:2], sigma),
        "tracking_ang_vel": tracking(cmd[2:3] - w_body[2:3], sigma),
        "joint_motion": -(jnp.sum(jnp.square(dqd)) + jnp.sum(jnp.square(qd))),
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


def feet_air_time(air_time, last_contact, contact, *, cmd, dt: float, target: float, min_command: float = 0.1):
    """legged_gym's feet air-time term, for foot contacts (6,) bool of this and the previous step.

    A foot counts as down while it touches now or touched one step ago (a bouncing foot lands
    once); ``air_time`` (6,) is the time it has been up. At touch-down it scores that time minus
    ``target``: swings longer than ``target`` pay, shuffles cost. Nothing while the planar command
    is below ``min_command`` (standing is not asked to step). Returns (new air_time, term)."""
    down = contact | last_contact
    landing = (air_time > 0) & down
    term = jnp.sum(jnp.where(landing, air_time - target, 0.0))
    term = jnp.where(jnp.linalg.norm(cmd[:2]) > min_command, term, 0.0)
    return jnp.where(down, 0.0, air_time + dt), term


def feet_clearance(foot_height, foot_xy, last_foot_xy, *, dt: float, target: float):
    """Penalty on feet moving sideways close to the ground: -sum_f (max(target - h_f, 0) / target)^2 |v_xy,f|.

    ``foot_height`` (6,) is each sole's height above the terrain under it, ``foot_xy`` / ``last_foot_xy``
    (6, 2) the feet now and one policy step ago. Every foot counts, in contact or not: a loaded foot
    that stays put costs nothing, one that slides costs its speed, and a swing foot pays for skimming
    the ground (the scuffing re-steps that the slip hazard counts; docs/results.md) until it is
    ``target`` up. In m/s; 0 for a gait that lifts its feet."""
    speed = jnp.linalg.norm(foot_xy - last_foot_xy, axis=-1) / dt
    low = jnp.clip((target - foot_height) / target, 0.0, 1.0)
    return -jnp.sum(jnp.square(low) * speed)
