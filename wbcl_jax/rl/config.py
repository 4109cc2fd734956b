"""Training configuration: frozen dataclasses, loaded from JSON files in ``experiments/``.

Unknown keys anywhere raise a ``ValueError`` naming the file and the dotted key, so a typo in a
config never silently trains something else. The env section is a dict of overrides of
:class:`wbcl_jax.envs.EnvConfig` (validated by the env's own ``replace``).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import typing
from typing import Any

from wbcl_jax.rl.networks import NetworkConfig


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    learning_rate: float = 3e-4
    # legged_gym's adaptive learning rate: scaled by 1/1.5 or 1.5 per minibatch to keep the KL
    # near this target; 0 disables it (constant learning_rate).
    desired_kl: float = 0.01
    min_learning_rate: float = 1e-5
    max_learning_rate: float = 1e-2
    entropy_cost: float = 0.01
    discounting: float = 0.99
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    vf_coefficient: float = 1.0
    num_epochs: int = 5
    num_minibatches: int = 4
    max_grad_norm: float = 1.0
    reward_scaling: float = 1.0
    normalize_advantage: bool = True


@dataclasses.dataclass(frozen=True)
class StudentConfig:
    learning_rate: float = 1e-3
    latent_coef: float = 1.0  # |z_hat - sg(z)|^2
    action_coef: float = 1.0  # |pi_b(o, z_hat) - sg(pi_b(o, z))|^2 on the action means: act like the teacher
    max_grad_norm: float = 1.0
    # DAgger (Lee et al. 2020, the paper's teacher-student reference): this fraction of the envs act
    # with the student's deterministic action during the rollout, so the student is also trained on
    # the states it drives itself into; those envs feed the student and estimator losses only (they
    # are off-policy for PPO). 0 = every env acts with the teacher (the checkpoints before 2026-12-23).
    dagger_fraction: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.dagger_fraction < 1.0:
            raise ValueError(f"student.dagger_fraction must be in [0, 1), got {self.dagger_fraction!r}")


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    learning_rate: float = 1e-3
    velocity_coef: float = 1.0  # MSE
    contact_coef: float = 1.0  # BCE on logits
    friction_coef: float = 1.0  # MSE
    max_grad_norm: float = 1.0


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    """Reward-weight and command-range curricula (terrain levels are the env's own)."""

    # Penalty weights (the env's PENALTY_TERMS) are multiplied by penalty_scale, which ramps
    # linearly from penalty_start to 1.0 (the paper's Table II weights) over penalty_ramp_iters.
    penalty_start: float = 0.1
    penalty_ramp_iters: int = 500
    # Command ranges: 'adaptive' grows cmd_progress by cmd_step whenever the mean linear-velocity
    # tracking kernel of an iteration exceeds cmd_threshold (legged_gym's rule); 'linear' ramps
    # it over cmd_ramp_iters; 'fixed' keeps cmd_start.
    cmd_mode: str = "adaptive"
    cmd_start: float = 0.0
    cmd_step: float = 0.05
    cmd_threshold: float = 0.7
    cmd_ramp_iters: int = 1000

    def __post_init__(self):
        if self.cmd_mode not in ("adaptive", "linear", "fixed"):
            raise ValueError(f"curriculum.cmd_mode must be adaptive|linear|fixed, got {self.cmd_mode!r}")
        if not (0.0 <= self.penalty_start <= 1.0 and 0.0 <= self.cmd_start <= 1.0):
            raise ValueError("curriculum.penalty_start and cmd_start must be in [0, 1]")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    name: str = "default"
    env: dict = dataclasses.field(default_factory=dict)  # EnvConfig overrides
    follower: str = "pd"  # 'pd' | 'wbc'
    # Overrides of the training follower's FollowerConfig (follower/config.py), e.g.
    # {"max_iter": 8, "fast_path": false}; validated like a follower config file.
    wbc: dict = dataclasses.field(default_factory=dict)
    num_envs: int = 16
    unroll_length: int = 24
    total_steps: int = 100_000  # env steps; rounded up to whole iterations
    seed: int = 0
    networks: NetworkConfig = NetworkConfig()
    ppo: PPOConfig = PPOConfig()
    student: StudentConfig = StudentConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    curriculum: CurriculumConfig = CurriculumConfig()
    log_every: int = 1  # iterations
    checkpoint_every: int = 50  # iterations
    keep_checkpoints: int = 3
    # jax_default_matmul_precision, applied by the CLI: 'default' keeps the backend's (TF32 on
    # recent GPUs); 'highest' gives full float32 (CPU parity), at a cost on GPU.
    matmul_precision: str = "default"

    def __post_init__(self):
        if self.follower not in ("pd", "wbc"):
            raise ValueError(f"follower must be 'pd' or 'wbc', got {self.follower!r}")
        self.follower_config()  # raises ValueError naming a bad key or value
        if self.num_envs < 1 or self.unroll_length < 1:
            raise ValueError("num_envs and unroll_length must be >= 1")
        if self.num_envs % self.ppo.num_minibatches:
            raise ValueError(f"num_envs ({self.num_envs}) must be divisible by ppo.num_minibatches "
                             f"({self.ppo.num_minibatches}): minibatches are whole env trajectories")
        if self.matmul_precision not in ("default", "high", "highest", "bfloat16", "tensorfloat32", "float32"):
            raise ValueError(f"matmul_precision: unknown value {self.matmul_precision!r}")

    @property
    def steps_per_iteration(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def num_iterations(self) -> int:
        return max(1, -(-self.total_steps // self.steps_per_iteration))

    def follower_config(self):
        """The whole-body follower's config for training: TRAINING_CONFIG with ``wbc`` applied."""
        from wbcl_jax.follower.config import config_from_dict

        try:
            return config_from_dict(self.wbc)
        except ValueError as e:
            raise ValueError(f"wbc: {e}") from e

    def env_config(self):
        from wbcl_jax.envs import EnvConfig
        from wbcl_jax.envs.config import replace

        return replace(EnvConfig(), **_tuples(EnvConfig(), self.env))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _tuples(cfg, d: dict) -> dict:
    """JSON lists -> tuples where the dataclass field holds a tuple (frozen, hashable configs)."""
    out = {}
    for k, v in d.items():
        cur = getattr(cfg, k, None)
        if isinstance(v, dict) and dataclasses.is_dataclass(cur):
            out[k] = _tuples(cur, v)
        elif isinstance(v, list):
            out[k] = tuple(v)
        else:
            out[k] = v
    return out


def _build(cls, data: dict, where: str):
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(fields)}")
    kw = {}
    for k, v in data.items():
        t = hints[k]
        if dataclasses.is_dataclass(t):
            kw[k] = _build(t, v, f"{where}.{k}")
        elif isinstance(v, list):
            kw[k] = tuple(v)
        else:
            kw[k] = v
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from e


def from_dict(data: dict, where: str = "config") -> TrainConfig:
    cfg = _build(TrainConfig, data, where)
    try:
        cfg.env_config()  # validate the env overrides now, not at the first jit
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}.env: {e}") from e
    return cfg


def load(path: str | pathlib.Path) -> TrainConfig:
    path = pathlib.Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"config file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON: {e}") from e
    return from_dict(data, where=str(path))


def meta_dict(cfg: TrainConfig) -> dict:
    """``cfg.to_dict()`` for a checkpoint's meta, with the env fields that have legacy defaults
    (``envs.config.LEGACY_ENV_DEFAULTS``) written out as they were in effect: a meta without them
    is read as a run from before they existed."""
    from wbcl_jax.envs.config import LEGACY_ENV_DEFAULTS

    d = cfg.to_dict()
    env = cfg.env_config()
    d["env"] = {**{k: getattr(env, k) for k in LEGACY_ENV_DEFAULTS}, **d["env"]}
    return d


def override(cfg: TrainConfig, **changes: Any) -> TrainConfig:
    """Replace top-level fields; dotted names (``ppo.learning_rate``) reach into sections."""
    d = cfg.to_dict()
    for key, value in changes.items():
        node = d
        parts = key.split(".")
        for p in parts[:-1]:
            if p not in node or not isinstance(node[p], dict):
                raise ValueError(f"override {key!r}: no section {p!r}")
            node = node[p]
        if parts[0] not in ("env", "wbc") and parts[-1] not in node:  # free-form override sections
            raise ValueError(f"override {key!r}: unknown key {parts[-1]!r}")
        node[parts[-1]] = value
    return from_dict(d, where="config (with overrides)")
