"""Environment configuration: frozen dataclasses, validated at construction."""

from __future__ import annotations

import dataclasses
import math

# Table II of the paper: (weight, in units of the policy period dt). The reward is sum_i w_i dt r_i.
PAPER_REWARD_WEIGHTS = {
    "tracking_lin_vel": 5.5,
    "tracking_ang_vel": 3.5,
    "joint_motion": 0.001,
    "energy": 0.0008,
    "lin_vel_z": 5.0,
    "action_rate": 0.001,
    "action_jerk": 0.0002,
}
# Terms beyond the paper's Table II, off (weight 0) by default so the paper's rewards stay the default.
# feet_air_time (legged_gym's): pays each foot's swing time minus air_time_target at touch-down, so
# low commands are walked with steps rather than by sliding the feet (docs/training.md).
# feet_clearance: penalises feet moving sideways below clearance_target (scuffing swings, sliding stances).
EXTRA_REWARD_WEIGHTS = {"feet_air_time": 0.0, "feet_clearance": 0.0}
# Terms the reward curriculum scales (penalties start small, reach the paper's weights).
PENALTY_TERMS = ("joint_motion", "energy", "lin_vel_z", "action_rate", "action_jerk")


@dataclasses.dataclass(frozen=True)
class CommandConfig:
    # Ranges grow from `start` to `max` as the command curriculum progresses (info['cmd_progress'] 0 -> 1).
    lin_x_start: float = 1.0
    lin_y_start: float = 0.3
    yaw_start: float = 1.0
    lin_x_max: float = 2.3  # the paper's top speeds
    lin_y_max: float = 0.6
    yaw_max: float = 2.6
    resample_s: float = 10.0
    # Zero commands for this share of episodes, so standing still is learned too.
    still_fraction: float = 0.05
    # If set, every episode uses this command (vx, vy, yaw rate): evaluation.
    fixed: tuple[float, float, float] | None = None


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    enabled: bool = True
    friction: tuple[float, float] = (0.3, 1.25)
    added_mass: tuple[float, float] = (-3.0, 5.0)  # kg on the trunk
    com_offset: float = 0.04  # m, uniform in a cube on the trunk CoM
    gain_scale: tuple[float, float] = (0.9, 1.1)  # per joint, on the follower's kp and kd
    push_interval_s: float = 15.0
    push_velocity: float = 1.0  # m/s, added to the base's xy velocity
    init_joint_noise: float = 0.1  # rad


# N: the evaluation's and the deploy monitor's "loaded slip" also needs this contact force on the foot
# (the plant's; MJX training uses the distance rule alone). ~2 % of the robot's weight: above the
# contact-force noise of a resting foot, far below a stance foot's 50-100 N (docs/design.md).
LOADED_FORCE = 5.0


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Hazard definitions of the paper's Table IV."""

    slip_distance: float = 0.04  # m of stance-foot travel
    torque: float = 20.0  # N m
    limit_margin: float = 0.01  # rad from a mechanical limit counts as reaching it
    contact_distance: float = 0.005  # m: a foot closer than this to the terrain is in contact


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    scene: str = "flat"
    ctrl_dt: float = 0.02  # 50 Hz policy
    episode_length: int = 1000  # policy steps (20 s)
    action_scale: float = 0.5
    history_length: int = 32  # k, the TCNs' past observations
    max_tilt: float = 1.0  # rad between the trunk's z and the world's z before termination
    reward_weights: dict = dataclasses.field(default_factory=lambda: {**PAPER_REWARD_WEIGHTS, **EXTRA_REWARD_WEIGHTS})
    tracking_sigma: float = 0.25  # g(x) = exp(-|x|^2 / sigma)
    air_time_target: float = 0.2  # s, feet_air_time's break-even swing (legged_gym: 0.5; design.md)
    clearance_target: float = 0.05  # m of sole height above the terrain at which feet_clearance stops charging
    commands: CommandConfig = CommandConfig()
    randomization: RandomizationConfig = RandomizationConfig()
    safety: SafetyConfig = SafetyConfig()
    terrain_curriculum: bool = True  # used on the terrain_grid scene
    max_init_level: int = 3
    # Share of envs per terrain-grid column, by the grid's type names ({"stairs_up": 3.0}; a type left
    # out weighs 1): how a run spends more of its batch on the tiles it lags on (docs/design.md).
    # Applies at reset and when a run resumes from a learner (Trainer.from_learner); ignored off the
    # grid. None: every type alike (the uniform draw, as every run before 2026-12-23).
    terrain_type_weights: dict | None = None
    # The lowest curriculum level per grid column, by type name ({"stairs_up": 6}; a type left out: 0):
    # envs on that column are drawn, demoted and sent back from the top no lower than it. Table IV's 12 cm
    # risers are stairs levels 7-8 (riser 2 + 12 * level / 9 cm), which the curriculum alone left with 0-2
    # of 1536 stairs-up envs (docs/training.md). None: every column from level 0.
    terrain_min_level: dict | None = None
    # Terrain demotion (design.md): "commanded" demotes a robot that fell or covered under half of
    # the displacement its commands asked for (integrated in the world frame along its own heading);
    # "legged_gym" (runs before 2026-12-23) demotes below half of |current command| x elapsed time,
    # which demotes a perfect tracker whenever resampled commands turn back on themselves.
    terrain_demotion: str = "commanded"
    # Terrain promotion: "half_tile" (legged_gym's) promotes a robot that ended over half a tile from its
    # spawn; "tracked" also promotes one that did not fall and covered at least promotion_tracked of the
    # displacement its commands asked for, when they asked for at least promotion_min_travel: commands
    # that turn back on themselves ask for less than half a tile, so perfect trackers never rose (design.md).
    terrain_promotion: str = "half_tile"
    promotion_tracked: float = 0.8
    promotion_min_travel: float = 1.0  # m
    # A robot that walks out of its tile (over half a tile from its spawn, the half-tile promotion) ends its
    # episode there, as a truncation (the value bootstraps) rather than a fall, and is promoted at once: a
    # robot can rise at most one level an episode, so 20 s episodes set the curriculum's pace (design.md).
    # False (every run before 2026-12-24): the episode runs on to its time limit.
    tile_exit_ends_episode: bool = False
    # From this terrain level up, tiles other than the grid's flat ones draw commands from the command
    # curriculum's start ranges (CommandConfig.*_start), not its grown ones: full-speed turns on stairs
    # kept the levels down (design.md). None (runs before 2026-12-23): the grown ranges on every tile.
    rough_command_level: int | None = 2
    spawn_height: float = 0.19  # m above the terrain; the default pose stands at ~0.175
    # The lowest foot starts this high above the terrain whatever the joint noise (then the trunk
    # height follows): a foot spawned inside the ground kicks the robot over (docs/design.md).
    # None: spawn_height for the trunk, as is.
    spawn_clearance: float | None = 0.005

    def __post_init__(self):
        known = {**PAPER_REWARD_WEIGHTS, **EXTRA_REWARD_WEIGHTS}
        unknown = set(self.reward_weights) - set(known)
        if unknown:
            raise ValueError(f"reward_weights: unknown terms {sorted(unknown)}; known {sorted(known)}")
        if self.air_time_target < 0:
            raise ValueError(f"air_time_target must be >= 0, got {self.air_time_target}")
        if not self.clearance_target > 0:
            raise ValueError(f"clearance_target must be > 0, got {self.clearance_target}")
        if self.ctrl_dt <= 0 or self.episode_length <= 0 or self.history_length < 1:
            raise ValueError("ctrl_dt, episode_length and history_length must be positive")
        if self.terrain_demotion not in ("commanded", "legged_gym"):
            raise ValueError(f"terrain_demotion must be 'commanded' or 'legged_gym', got {self.terrain_demotion!r}")
        if self.terrain_promotion not in ("half_tile", "tracked"):
            raise ValueError(f"terrain_promotion must be 'half_tile' or 'tracked', got {self.terrain_promotion!r}")
        if not isinstance(self.tile_exit_ends_episode, bool):
            raise ValueError(f"tile_exit_ends_episode must be true or false, got {self.tile_exit_ends_episode!r}")
        if not 0 < self.promotion_tracked <= 1 or not self.promotion_min_travel > 0:
            raise ValueError(f"promotion_tracked must be in (0, 1] and promotion_min_travel > 0, got "
                             f"{self.promotion_tracked}, {self.promotion_min_travel}")
        if self.rough_command_level is not None and (isinstance(self.rough_command_level, bool)
                                                     or not isinstance(self.rough_command_level, int)
                                                     or self.rough_command_level < 0):
            raise ValueError(f"rough_command_level must be an integer >= 0 or None, got {self.rough_command_level!r}")
        if self.terrain_min_level is not None:
            m = self.terrain_min_level
            if not isinstance(m, dict) or not all(isinstance(k, str) for k in m):
                raise ValueError(f"terrain_min_level must map terrain type names to levels, got {m!r}")
            bad = {k: v for k, v in m.items() if isinstance(v, bool) or not isinstance(v, int) or v < 0}
            if bad:
                raise ValueError(f"terrain_min_level: levels must be integers >= 0, got {bad}")
        if self.terrain_type_weights is not None:
            w = self.terrain_type_weights
            if not isinstance(w, dict) or not all(isinstance(k, str) for k in w):
                raise ValueError(f"terrain_type_weights must map terrain type names to weights, got {w!r}")
            bad = {k: v for k, v in w.items()
                   if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0)}
            if bad:
                raise ValueError(f"terrain_type_weights: weights must be finite numbers >= 0, got {bad}")
        lo, hi = self.randomization.friction
        if not 0 < lo <= hi:
            raise ValueError(f"randomization.friction must satisfy 0 < lo <= hi, got {self.randomization.friction}")


# Fields added after checkpoints were shipped: a checkpoint whose config lacks one was trained as here.
LEGACY_ENV_DEFAULTS = {"terrain_demotion": "legged_gym", "rough_command_level": None}


def replace(cfg, **changes):
    """dataclasses.replace that also accepts nested dicts for sub-configs."""
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    out = {}
    for k, v in changes.items():
        if k not in fields:
            raise ValueError(f"{type(cfg).__name__}: unknown field {k!r}; known {sorted(fields)}")
        cur = getattr(cfg, k)
        out[k] = replace(cur, **v) if dataclasses.is_dataclass(cur) and isinstance(v, dict) else v
    return dataclasses.replace(cfg, **out)
