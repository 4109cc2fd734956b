"""Losses: Brax's PPO loss for the teacher, distillation for the student, supervised estimator.

The teacher (phi + pi_b) and the value function use ``brax.training.agents.ppo.losses`` as is,
through the apply functions of :class:`wbcl_jax.rl.networks.Networks`. Brax has no auxiliary
losses, so the student and estimator losses are composed beside it and differentiated w.r.t.
their own parameters only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from brax.training.agents.ppo import losses as ppo_losses

from wbcl_jax.rl.config import EstimatorConfig, PPOConfig, StudentConfig
from wbcl_jax.rl.networks import N_CONTACTS, Networks

PPONetworkParams = ppo_losses.PPONetworkParams


def ppo_loss(ppo_params: PPONetworkParams, norm, data, rng, nets: Networks, cfg: PPOConfig):
    """Brax's clipped PPO loss (GAE, value, entropy) on data of shape [B, T]."""
    return ppo_losses.compute_ppo_loss(
        ppo_params, norm, data, rng, nets.ppo_networks(),
        entropy_cost=cfg.entropy_cost, discounting=cfg.discounting, reward_scaling=cfg.reward_scaling,
        gae_lambda=cfg.gae_lambda, clipping_epsilon=cfg.clipping_epsilon,
        normalize_advantage=cfg.normalize_advantage, vf_coefficient=cfg.vf_coefficient)


def student_loss(student_params, policy_params, norm, obs, nets: Networks, cfg: StudentConfig):
    """sigma learns z_hat -> sg(z) and, through the frozen pi_b, to act like the teacher.

    Gradients reach sigma only: the teacher's phi and pi_b are stop-gradient here, so the student
    inherits pi_b rather than pulling it towards itself.
    """
    policy_params = jax.lax.stop_gradient(policy_params)
    z = jax.lax.stop_gradient(nets.latent(norm, policy_params, obs))
    z_hat = nets.student_latent(norm, student_params, obs)
    latent = jnp.mean(jnp.sum(jnp.square(z_hat - z), axis=-1))
    teacher_a = jax.lax.stop_gradient(nets.dist.mode(nets.body(norm, policy_params, obs, z, obs.get("e_hat"))))
    student_a = nets.dist.mode(nets.body(norm, policy_params, obs, z_hat, obs.get("e_hat")))
    action = jnp.mean(jnp.sum(jnp.square(student_a - teacher_a), axis=-1))
    total = cfg.latent_coef * latent + cfg.action_coef * action
    return total, {"student_loss": total, "student_latent_loss": latent, "student_action_loss": action}


def estimator_loss(estimator_params, norm, obs, nets: Networks, cfg: EstimatorConfig):
    """MSE on body velocity and friction, binary cross-entropy on the 6 foot contacts."""
    raw = nets.estimate_raw(norm, estimator_params, obs)
    target = obs["estimator_target"]
    v_err = jnp.mean(jnp.sum(jnp.square(raw[..., :3] - target[..., :3]), axis=-1))
    logits = raw[..., 3:3 + N_CONTACTS]
    contact_t = target[..., 3:3 + N_CONTACTS]
    bce = jnp.mean(jnp.sum(optax.sigmoid_binary_cross_entropy(logits, contact_t), axis=-1))
    mu_err = jnp.mean(jnp.square(raw[..., -1] - target[..., -1]))
    total = cfg.velocity_coef * v_err + cfg.contact_coef * bce + cfg.friction_coef * mu_err
    acc = jnp.mean(((logits > 0) == (contact_t > 0.5)).astype(jnp.float32))
    return total, {"estimator_loss": total, "estimator_velocity_mse": v_err, "estimator_contact_bce": bce,
                   "estimator_friction_mse": mu_err, "estimator_contact_accuracy": acc}
