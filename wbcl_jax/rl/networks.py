"""The paper's Table I networks (flax linen), ELU throughout.

  phi    MLP [128, 64] -> 20     d_t                     -> z_t        (teacher encoder)
  sigma  TCN                     o_[t-k : t-1]           -> z_hat_t    (student encoder)
  pi_b   MLP [512, 256, 128]     (o_t, z or z_hat, e_hat) -> action distribution parameters
  pi_e   TCN                     o_[t-k : t]             -> e_hat_t = [v (3), contact logits (6), mu (1)]
  value  MLP [512, 256, 128]     critic observation      -> V

All modules accept any number of leading batch dimensions (rollout [E], loss [T, B]).
``Networks`` bundles the modules with the observation normaliser and Brax's action
distribution, and exposes the ``apply`` functions Brax's PPO loss expects.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.linen as nn
from numpy import expm1 as np_expm1
from numpy import log as np_log
import jax
import jax.numpy as jnp
from brax.training import distribution
from brax.training.acme import running_statistics

from wbcl_jax.envs.hexapod import EST_SIZE, OBS_COMMAND, OBS_SIZE, PRIV_SIZE

CRITIC_SIZE = OBS_SIZE + PRIV_SIZE + EST_SIZE
ACTION_SIZE = 18
N_CONTACTS = 6


class MLP(nn.Module):
    layers: Sequence[int]
    out: int
    out_scale: float = 1.0  # small last-layer init for policy heads: actions start near the default pose

    @nn.compact
    def __call__(self, x):
        for i, h in enumerate(self.layers):
            x = nn.elu(nn.Dense(h, name=f"hidden_{i}")(x))
        init = nn.initializers.variance_scaling(self.out_scale, "fan_avg", "uniform")
        return nn.Dense(self.out, kernel_init=init, name="out")(x)


class CausalConv(nn.Module):
    """Dilated causal 1-D convolution over (..., T, C) written as shifted copies and one matmul.

    Same function as ``nn.Conv(kernel_dilation=d, padding=[((k-1) d, 0)])``, but XLA's dilated
    convolutions were the training step's bottleneck (CPU: 10 s of a 20 s iteration at k = 32;
    GPU: the whole step ran at 16k env steps/s); a matmul over stacked taps is fast everywhere.
    """

    features: int
    kernel: int
    dilation: int

    @nn.compact
    def __call__(self, x):
        t, c = x.shape[-2], x.shape[-1]
        pad = (self.kernel - 1) * self.dilation
        xp = jnp.pad(x, [(0, 0)] * (x.ndim - 2) + [(pad, 0), (0, 0)])
        # tap j looks j * dilation steps back; taps ordered oldest first as in nn.Conv
        taps = [xp[..., pad - (self.kernel - 1 - j) * self.dilation: pad - (self.kernel - 1 - j) * self.dilation + t, :]
                for j in range(self.kernel)]
        w = self.param("kernel", nn.initializers.lecun_normal(), (self.kernel, c, self.features))
        b = self.param("bias", nn.initializers.zeros, (self.features,))
        return jnp.einsum("...tkc,kcf->...tf", jnp.stack(taps, axis=-2), w) + b


class TCN(nn.Module):
    """Temporal convolution over (..., T, F), oldest first: causal dilated residual blocks.

    Dilations double until the receptive field spans the window, so the last time step sees the
    whole history; its features go through a linear head.
    """

    out: int
    channels: int = 32
    kernel: int = 3

    @nn.compact
    def __call__(self, x):
        t = x.shape[-2]
        h = nn.elu(nn.Dense(self.channels, name="embed")(x))
        dilation, field, i = 1, 1, 0
        while field < t:
            pad = (self.kernel - 1) * dilation  # left padding only: causal
            y = CausalConv(self.channels, self.kernel, dilation, name=f"conv_{i}")(h)
            h = h + nn.elu(y)
            field += pad
            dilation *= 2
            i += 1
        return nn.Dense(self.out, name="head")(h[..., -1, :])


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    encoder_layers: tuple[int, ...] = (128, 64)
    latent_size: int = 20
    policy_layers: tuple[int, ...] = (512, 256, 128)
    value_layers: tuple[int, ...] = (512, 256, 128)
    tcn_channels: int = 32
    tcn_kernel: int = 3
    # What the body policy sees besides o_t. 'wbcl': z (teacher) or z_hat (student) and e_hat;
    # 'rma': z / z_hat only; 'e2e': o_t only (no teacher-student, no estimator).
    method: str = "wbcl"
    # 'tanh_normal' (Brax's default, actions bounded to [-1, 1] before the env's 0.5 scale) or 'normal'.
    action_distribution: str = "tanh_normal"
    policy_init_scale: float = 0.01
    # Initial action std (pre-squash): the std logits are offset so softplus gives this at init.
    # Smaller than Brax's implicit ~0.69 because jerky exploration is what Table II's joint-motion
    # and jerk penalties punish hardest.
    init_std: float = 0.5
    # Whether pi_e sees the command columns of its history. The command is not a measurement: an
    # estimator that reads it pulls e_hat towards the command, and a policy that tracks e_hat then
    # overshoots (docs/design.md). Checkpoints from before this option load with True
    # (``LEGACY_NETWORK_DEFAULTS``), as they were trained.
    estimator_sees_command: bool = False

    def __post_init__(self):
        if self.method not in ("wbcl", "rma", "e2e"):
            raise ValueError(f"networks.method must be 'wbcl', 'rma' or 'e2e', got {self.method!r}")
        if self.action_distribution not in ("tanh_normal", "normal"):
            raise ValueError(f"networks.action_distribution must be 'tanh_normal' or 'normal', "
                             f"got {self.action_distribution!r}")

    @property
    def uses_latent(self) -> bool:
        return self.method in ("wbcl", "rma")

    @property
    def uses_estimator(self) -> bool:
        # The estimator is trained for every method (the WBC follower needs contacts and friction at
        # deployment); only 'wbcl' feeds e_hat to the policy.
        return self.method == "wbcl"


# Fields a checkpoint's config may lack, with the value it was trained with (the default changed since).
LEGACY_NETWORK_DEFAULTS = {"estimator_sees_command": True}


class _NormalStd(distribution.NormalDistribution):
    """Brax's Normal with the std as softplus of the second half of the logits (state-dependent)."""

    def __init__(self, event_size, min_std=1e-3):
        super().__init__(event_size)
        self.param_size = 2 * event_size
        self._min_std = min_std

    def create_dist(self, parameters):
        loc, scale = jnp.split(parameters, 2, axis=-1)
        return distribution._NormalDistribution(loc=loc, scale=jax.nn.softplus(scale) + self._min_std)


def estimate_to_features(e_raw):
    """Estimator head -> e_hat as the policy and follower see it: contacts as probabilities."""
    v, c, mu = e_raw[..., :3], e_raw[..., 3:3 + N_CONTACTS], e_raw[..., 3 + N_CONTACTS:]
    return jnp.concatenate([v, jax.nn.sigmoid(c), mu], axis=-1)


def normalize_obs(norm, obs: dict, key: str):
    """Normalises obs[key] with the running statistics; history uses the o_t statistics per step.

    Clipped at 10 std so a rare outlier (a push, a fall) cannot saturate the networks.
    """
    stat = "state" if key == "history" else key
    mean_std = running_statistics.NestedMeanStd(mean=norm.mean[stat], std=norm.std[stat])
    return running_statistics.normalize(obs[key], mean_std, max_abs_value=10.0)


NORM_KEYS = ("state", "privileged", "critic")


class Networks:
    """Modules, parameter initialisation and the apply functions of every head.

    Parameters are a dict {'policy': {'phi', 'pi_b'}, 'value', 'student': sigma, 'estimator': pi_e}.
    Observation dicts carry the env's keys plus 'e_hat' (the estimator's output at rollout time,
    an input the teacher sees but does not differentiate through).
    """

    def __init__(self, cfg: NetworkConfig):
        self.cfg = cfg
        if cfg.action_distribution == "tanh_normal":
            self.dist = distribution.NormalTanhDistribution(event_size=ACTION_SIZE)
        else:
            self.dist = _NormalStd(ACTION_SIZE)
        self.phi = MLP(cfg.encoder_layers, cfg.latent_size)
        self.pi_b = MLP(cfg.policy_layers, self.dist.param_size, out_scale=cfg.policy_init_scale)
        self.value = MLP(cfg.value_layers, 1)
        self.sigma = TCN(cfg.latent_size, cfg.tcn_channels, cfg.tcn_kernel)
        self.pi_e = TCN(EST_SIZE, cfg.tcn_channels, cfg.tcn_kernel)

    # ---------------------------------------------------------------- init
    def init(self, rng, history_length: int):
        k = history_length
        ks = jax.random.split(rng, 5)
        pin = OBS_SIZE + (self.cfg.latent_size if self.cfg.uses_latent else 0) + (
            EST_SIZE if self.cfg.uses_estimator else 0)
        params = {
            "policy": {"pi_b": self.pi_b.init(ks[0], jnp.zeros((1, pin)))},
            "value": self.value.init(ks[1], jnp.zeros((1, CRITIC_SIZE))),
            "estimator": self.pi_e.init(ks[2], jnp.zeros((1, k + 1, OBS_SIZE))),
        }
        if self.cfg.uses_latent:
            params["policy"]["phi"] = self.phi.init(ks[3], jnp.zeros((1, PRIV_SIZE)))
            params["student"] = self.sigma.init(ks[4], jnp.zeros((1, k, OBS_SIZE)))
        return params

    @staticmethod
    def init_normalizer():
        spec = {"state": jnp.zeros(OBS_SIZE), "privileged": jnp.zeros(PRIV_SIZE), "critic": jnp.zeros(CRITIC_SIZE)}
        return running_statistics.init_state(spec)

    # ---------------------------------------------------------------- heads
    def latent(self, norm, policy_params, obs):
        return self.phi.apply(policy_params["phi"], normalize_obs(norm, obs, "privileged"))

    def student_latent(self, norm, student_params, obs):
        hist = normalize_obs(norm, obs, "history")[..., :-1, :]  # o_[t-k : t-1]
        return self.sigma.apply(student_params, hist)

    def estimate_raw(self, norm, estimator_params, obs):
        hist = normalize_obs(norm, obs, "history")
        if not self.cfg.estimator_sees_command:
            hist = hist.at[..., OBS_COMMAND].set(0.0)  # the normalised mean command, whatever was commanded
        return self.pi_e.apply(estimator_params, hist)

    def body(self, norm, policy_params, obs, z, e_hat):
        parts = [normalize_obs(norm, obs, "state")]
        if self.cfg.uses_latent:
            parts.append(z)
        if self.cfg.uses_estimator:
            parts.append(jax.lax.stop_gradient(e_hat))
        logits = self.pi_b.apply(policy_params["pi_b"], jnp.concatenate(parts, axis=-1))
        return logits + self._std_offset

    @property
    def _std_offset(self):
        # Zeros on the means, softplus^-1(init_std) - softplus^-1(softplus(0)) on the std logits.
        off = float(np_log(np_expm1(self.cfg.init_std))) - float(np_log(np_expm1(np_log(2.0))))
        return jnp.concatenate([jnp.zeros(ACTION_SIZE), jnp.full(ACTION_SIZE, off)])

    def teacher_logits(self, norm, policy_params, obs):
        z = self.latent(norm, policy_params, obs) if self.cfg.uses_latent else None
        return self.body(norm, policy_params, obs, z, obs.get("e_hat"))

    def student_logits(self, norm, policy_params, student_params, obs):
        z_hat = self.student_latent(norm, student_params, obs) if self.cfg.uses_latent else None
        return self.body(norm, policy_params, obs, z_hat, obs.get("e_hat"))

    def value_fn(self, norm, value_params, obs):
        return jnp.squeeze(self.value.apply(value_params, normalize_obs(norm, obs, "critic")), -1)

    # ---------------------------------------------------------------- Brax PPO adapter
    def ppo_networks(self):
        """A ``brax.training.agents.ppo.networks.PPONetworks`` whose apply functions are the teacher's."""
        from brax.training import networks as brax_networks
        from brax.training.agents.ppo import networks as ppo_networks

        policy = brax_networks.FeedForwardNetwork(init=None, apply=self.teacher_logits)
        value = brax_networks.FeedForwardNetwork(init=None, apply=self.value_fn)
        return ppo_networks.PPONetworks(policy_network=policy, value_network=value,
                                        parametric_action_distribution=self.dist)


def param_count(tree: Any) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))
