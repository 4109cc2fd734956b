"""Whole-body follower configuration: the task stack as data, gains, limits and deployment overrides.

A config is a frozen dataclass (hashable, so it can be a static argument of jit). ``load_config``
reads JSON (``.json``) or TOML (``.toml``, stdlib ``tomllib``) and validates every field; an
unknown key or a bad value raises ``ValueError`` naming the field.

Example (TOML)::

    stack = [["T1", "T2", "T3"], ["T4"], ["T5", "T6"], ["T7"]]
    control_dt = 0.002
    fixed_friction = 0.4
    soil = "dry_sand"
    torque_cap = 26.8
    [joint_range]
    RF_KFE = [0.0, 2.5]
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import tomllib
from typing import Any, Mapping

import numpy as np

from wbcl_jax.robot import JOINT_KD, JOINT_KP, JOINT_NAMES, RobotSpec
from wbcl_jax.terramechanics import SOILS

TASKS = ("T1", "T2", "T3", "T4", "T5", "T6", "T7")
TASK_TITLES = {
    "T1": "dynamic consistency", "T2": "kinematic limits", "T3": "torque limits",
    "T4": "joint-space tracking", "T5": "contact motion", "T6": "foot-terrain force bounds",
    "T7": "body roll/pitch/z stabilisation",
}
# The paper's Table III.
TRAINING_STACK: tuple[tuple[str, ...], ...] = (("T1", "T2", "T3"), ("T4",))
DEPLOYMENT_STACK: tuple[tuple[str, ...], ...] = (("T1", "T2", "T3"), ("T4",), ("T5", "T6"), ("T7",))


@dataclasses.dataclass(frozen=True)
class FollowerConfig:
    # Priority levels, highest first; each a tuple of task names.
    stack: tuple[tuple[str, ...], ...] = TRAINING_STACK
    # One level appended below the stack for the freedom it leaves (the contact forces and base
    # acceleration are not fixed by T1-T4: the training stack alone would pick the minimum-norm
    # force, 0, i.e. torques for a robot in free fall). A task already in the stack is skipped.
    # Being lowest, it cannot degrade any level of the stack. () turns it off. T6 with T5 keeps the
    # assumed forces pushing (and inside the friction cone): with T5 alone the solve may assume a
    # foot pulls on the ground, the foot lifts instead, and randomised spawns fell at zero action
    # (10 of 32 against 0 of 32, fewer active-set iterations too: docs/design.md).
    tie_break: tuple[str, ...] = ("T5", "T6")
    control_dt: float = 0.02  # follower period [s]: 50 Hz in training, 0.002 in deployment
    horizon_periods: int = 10  # T2's deceleration horizon Delta t = horizon_periods * control_dt
    kp: float = 400.0  # default acceleration gains of T4: qdd* = kp (a - q) - kd qd [1/s^2]
    kd: float = 40.0  # [1/s]
    torque_cap: float | None = None  # [N m] lower software cap (e.g. 26.8); None: motor limit 33.5
    # [N m] the most a joint's torque may change from one solve to the next: T3's band becomes
    # [tau_prev - rate, tau_prev + rate] within the cap (hard rows, same level). Bounds the chatter of
    # a strict hierarchy whose active sets switch (docs/deploy.md, "Torque chatter"). None: off.
    torque_rate: float | None = None
    velocity_limit: float | None = None  # [rad/s] None: the robot's (21)
    use_velocity_limit: bool = True  # T2 also keeps |qd + qdd control_dt| <= velocity limit
    # Reduced per-joint range of motion (deployment override): ((joint_name, lo, hi), ...)
    joint_range: tuple[tuple[str, float, float], ...] = ()
    fixed_friction: float | None = None  # overrides the friction input (estimate) when set
    soil: str = "hard"  # terramechanics preset for T6
    slip_max: float = 0.02  # xi_xy,max [m]
    sinkage_max: float | None = None  # delta_max [m]; None: the preset's
    fz_cap: float | None = None  # extra cap on F_z,max [N] (structure)
    contact_threshold: float = 0.5  # contact input > threshold -> stance
    eliminate_dynamics: bool = True  # substitute T1 (tau, qdd_base) in closed form: 36 variables
    force_scale: float = 50.0  # [N] F enters the reduced problem as F / force_scale (conditioning)
    # Active-set iterations per level. Under vmap every level runs as long as its slowest env, and
    # rollouts have a long tail (MJX env, random actions, 64 envs, uncapped: mean 14 iterations a
    # solve over all levels, batch max 63, worst 141); a capped level returns its best feasible
    # iterate (status 1), so hard rows still hold. None: the solver's default (3 nx + 10).
    max_iter: int | None = 12
    # Carry the previous solve's working sets into the next (HQP warm start). Off by default:
    # in rollouts at 50 Hz the active set moves so much between solves that starting from the
    # unconstrained step plus every row it violates needs fewer iterations (mean 13.7 vs 18.5,
    # batch max 63 vs 75 in the run above).
    warm_start: bool = False
    # First try the HQP's checked closed-form equality cascade (exact whenever no limit binds;
    # hqp/fast.py); the active-set solve runs only when the check fails (per batch under vmap).
    fast_path: bool = True
    # Under vmap, when at most this fraction of the batch needs the active set, only those are
    # solved, as a sub-batch of that size (H100, 4096 envs: full solve 65 ms on the whole batch,
    # 27 ms for fast path + a quarter-batch full solve). Each entry compiles one more solver copy.
    compact: tuple[float, ...] = (0.25, 0.5)
    # Where the equality cascade's check fails, this many primal-dual active-set steps per level,
    # checked against each level's KKT conditions (hqp.fast.guessed_cascade: exact where it
    # answers, binding torque and joint limits included) before the active-set solve; 0: off.
    fast_iters: int = 0
    # Held equalities of the active-set solve added a level at a time (one Gram eigh; hqp.solve's
    # block_rank: ~25 % fewer sequential GPU kernels) or row by row (Gram-Schmidt); None: the
    # block off the CPU, row by row on it (not faster there, docs/hqp.md).
    block_rank: bool | None = None
    # Under vmap (training), end each level's active-set loop once at most this fraction of the
    # batch is still iterating; those envs keep their current iterate (feasible for the levels
    # above, status 1, as at max_iter). A level's GPU time is its slowest env's iteration count,
    # and the count has a long tail (flat_pd under kp 1000 / kd 60, 5120 solves, 512 a batch,
    # max_iter 12: 42.9 batch-max iterations a solve over the levels, 30.4 with 0.05; docs/hqp.md).
    # 0: every env runs to convergence or max_iter. Single solves (deployment) ignore it.
    batch_stop: float = 0.0
    # At most this many active-set iterations a solve, over all levels in priority order (each
    # still at most max_iter): bounds a real-time tick's cost. The levels reached with the budget
    # spent are skipped (status 1); the levels above, the hard limits first, are solved as without
    # it. None: no budget (docs/deploy.md, "An iteration budget a tick").
    iter_budget: int | None = None
    # Joint impedance around the solve's own predicted motion while its torque is held between
    # solves (the env's physics substeps): tau_k = tau + hold_kp (q_pred - q) + hold_kd (qd_pred - qd),
    # q_pred/qd_pred integrated from the solve's state and joint accelerations, clipped to the torque
    # limits. The real robot's joint drives do this (feed-forward torque plus PD on the reference).
    # Without it, a 50 Hz torque hold lets transients grow for 20 ms: with randomised spawns
    # (0.1 rad joint noise) 7 of 16 envs fell within 1.2 s at zero action, 3 with it, 1 with it and
    # EnvConfig.spawn_clearance (docs/design.md, benchmarks/follower_rollouts.py).
    # 0, 0: pure zero-order hold.
    hold_kp: float = JOINT_KP  # [N m/rad]
    hold_kd: float = JOINT_KD  # [N m s/rad]
    fallback_kp: float = JOINT_KP  # PD torque gains used if the QP fails [N m/rad]
    fallback_kd: float = JOINT_KD  # [N m s/rad]

    @property
    def horizon(self) -> float:
        return self.horizon_periods * self.control_dt

    @property
    def levels(self) -> tuple[tuple[str, ...], ...]:
        """The stack with the tie-break level appended (empty levels removed)."""
        used = {t for lvl in self.stack for t in lvl}
        extra = tuple(t for t in self.tie_break if t not in used)
        lv = tuple(lvl for lvl in self.stack if lvl)
        return lv + ((extra,) if extra else ())

    def uses(self, task: str) -> bool:
        return any(task in lvl for lvl in self.levels)

    def validate(self, spec: RobotSpec | None = None) -> "FollowerConfig":
        _validate(self, spec)
        return self


TRAINING_CONFIG = FollowerConfig()
# At 500 Hz consecutive problems are close, and carrying the working sets pays (deployment loop,
# untrained policy, 1 s on this CPU: mean active-set iterations a tick 1.77 -> 1.25, tick p99
# 20.8 -> 13.3 ms), unlike at 50 Hz in training (see warm_start above).
DEPLOYMENT_CONFIG = FollowerConfig(stack=DEPLOYMENT_STACK, control_dt=0.002, warm_start=True)


def _err(field, msg):
    raise ValueError(f"follower config field {field!r}: {msg}")


def _validate(c: FollowerConfig, spec: RobotSpec | None):
    seen = set()
    if not c.stack:
        _err("stack", "needs at least one level")
    for i, lvl in enumerate(c.stack):
        for t in lvl:
            if t not in TASKS:
                _err("stack", f"unknown task {t!r} at level {i}; known: {TASKS}")
            if t in seen:
                _err("stack", f"task {t!r} appears twice")
            seen.add(t)
    for t in c.tie_break:
        if t not in TASKS:
            _err("tie_break", f"unknown task {t!r}")
    for f in ("control_dt", "kp", "slip_max", "force_scale", "contact_threshold"):
        v = getattr(c, f)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            _err(f, f"must be a positive number, got {v!r}")
    for f in ("kd", "hold_kp", "hold_kd"):
        v = getattr(c, f)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            _err(f, f"must be a number >= 0, got {v!r}")
    if not isinstance(c.horizon_periods, int) or c.horizon_periods < 1:
        _err("horizon_periods", f"must be an integer >= 1, got {c.horizon_periods!r}")
    for f in ("torque_cap", "torque_rate", "velocity_limit", "sinkage_max", "fz_cap"):
        v = getattr(c, f)
        if v is not None and not (math.isfinite(v) and v > 0):
            _err(f, f"must be positive, got {v!r}")
    if c.fixed_friction is not None and not (math.isfinite(c.fixed_friction) and c.fixed_friction >= 0):
        _err("fixed_friction", f"friction must be >= 0, got {c.fixed_friction!r}")
    if c.soil not in SOILS:
        _err("soil", f"unknown soil preset {c.soil!r}; known: {sorted(SOILS)}")
    if c.max_iter is not None and c.max_iter < 1:
        _err("max_iter", f"must be >= 1, got {c.max_iter}")
    if c.iter_budget is not None and (isinstance(c.iter_budget, bool) or not isinstance(c.iter_budget, int)
                                      or c.iter_budget < 1):
        _err("iter_budget", f"must be an integer >= 1 or null, got {c.iter_budget!r}")
    if not isinstance(c.fast_iters, int) or isinstance(c.fast_iters, bool) or c.fast_iters < 0:
        _err("fast_iters", f"must be an integer >= 0, got {c.fast_iters!r}")
    if c.block_rank is not None and not isinstance(c.block_rank, bool):
        _err("block_rank", f"must be true, false or absent (auto), got {c.block_rank!r}")
    if not (isinstance(c.batch_stop, (int, float)) and not isinstance(c.batch_stop, bool)
            and 0.0 <= c.batch_stop < 1.0):
        _err("batch_stop", f"must be a fraction in [0, 1), got {c.batch_stop!r}")
    if not isinstance(c.compact, tuple) or not all(isinstance(v, (int, float)) and 0 < v < 1 for v in c.compact):
        _err("compact", f"must be a list of fractions in (0, 1), got {c.compact!r}")
    names = set()
    for entry in c.joint_range:
        if len(entry) != 3:
            _err("joint_range", f"entries are (joint, lo, hi), got {entry!r}")
        n, lo, hi = entry
        if n not in JOINT_NAMES:
            _err("joint_range", f"unknown joint {n!r}")
        if n in names:
            _err("joint_range", f"joint {n!r} given twice")
        names.add(n)
        if not lo < hi:
            _err("joint_range", f"{n}: lower bound {lo} must be below upper {hi}")
        if spec is not None:
            j = spec.joint_names.index(n)
            mlo, mhi = spec.joint_range[j]
            if lo < mlo - 1e-9 or hi > mhi + 1e-9:
                _err("joint_range", f"{n}: [{lo}, {hi}] is outside the mechanical range [{mlo}, {mhi}]")
    if spec is not None and c.torque_cap is not None and c.torque_cap > float(np.min(spec.torque_limit)) + 1e-9:
        _err("torque_cap", f"{c.torque_cap} exceeds the motor limit {float(np.min(spec.torque_limit))}")


def joint_limits(c: FollowerConfig, spec: RobotSpec) -> np.ndarray:
    """(18, 2) position limits the follower enforces: mechanical, narrowed by ``joint_range``."""
    rng = np.array(spec.joint_range, dtype=float).copy()
    for n, lo, hi in c.joint_range:
        j = spec.joint_names.index(n)
        rng[j] = (lo, hi)
    return rng


def torque_limits(c: FollowerConfig, spec: RobotSpec) -> np.ndarray:
    lim = np.array(spec.torque_limit, dtype=float)
    return np.minimum(lim, c.torque_cap) if c.torque_cap is not None else lim


def velocity_limits(c: FollowerConfig, spec: RobotSpec) -> np.ndarray:
    return np.full(18, c.velocity_limit) if c.velocity_limit is not None else np.array(spec.velocity_limit, float)


INT_FIELDS = ("horizon_periods", "max_iter", "fast_iters", "iter_budget")


def config_from_dict(d: Mapping[str, Any], base: FollowerConfig = TRAINING_CONFIG,
                     spec: RobotSpec | None = None) -> FollowerConfig:
    """Overrides ``base`` with ``d``; lists become tuples; ``joint_range`` may be a mapping."""
    fields = {f.name for f in dataclasses.fields(FollowerConfig)}
    kw = {}
    for k, v in d.items():
        if k not in fields:
            _err(k, f"unknown key; known: {sorted(fields)}")
        if k == "stack":
            if not isinstance(v, (list, tuple)) or not all(isinstance(l, (list, tuple)) for l in v):
                _err(k, "must be a list of levels, each a list of task names")
            v = tuple(tuple(l) for l in v)
        elif k in ("tie_break", "compact"):
            v = tuple(v) if isinstance(v, (list, tuple)) else v
        elif k == "joint_range":
            if isinstance(v, Mapping):
                items = []
                for n, lohi in v.items():
                    if not isinstance(lohi, (list, tuple)) or len(lohi) != 2:
                        _err(k, f"{n}: expected [lo, hi], got {lohi!r}")
                    items.append((n, float(lohi[0]), float(lohi[1])))
                v = tuple(items)
            else:
                v = tuple(tuple(e) for e in v)
        elif k in INT_FIELDS and isinstance(v, float) and v.is_integer():
            v = int(v)
        elif isinstance(v, int) and not isinstance(v, bool) and k not in INT_FIELDS:
            v = float(v)
        kw[k] = v
    c = dataclasses.replace(base, **kw)
    _validate(c, spec)
    return c


def load_config(path, spec: RobotSpec | None = None, base: FollowerConfig = TRAINING_CONFIG) -> FollowerConfig:
    """Read a JSON or TOML file of overrides of ``base``. ``base`` may be named in the file as
    ``base = "training" | "deployment"``. With ``spec`` the joint ranges are checked against the
    mechanical ones."""
    p = pathlib.Path(path)
    if p.suffix == ".json":
        d = json.loads(p.read_text())
    elif p.suffix == ".toml":
        d = tomllib.loads(p.read_text())
    else:
        raise ValueError(f"follower config {p}: use a .json or .toml file")
    if not isinstance(d, dict):
        raise ValueError(f"follower config {p}: top level must be a table/object")
    d = dict(d)
    b = d.pop("base", None)
    if b is not None:
        if b not in ("training", "deployment"):
            _err("base", f"must be 'training' or 'deployment', got {b!r}")
        base = TRAINING_CONFIG if b == "training" else DEPLOYMENT_CONFIG
    return config_from_dict(d, base, spec)
