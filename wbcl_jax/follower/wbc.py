"""The whole-body follower: the paper's HQP (tasks T1..T7) on MJX dynamics, as a ``Follower``.

    wbc = WholeBodyFollower(spec)                      # training stack, 50 Hz
    wbc = WholeBodyFollower(spec, DEPLOYMENT_CONFIG)   # deployment stack, 500 Hz
    fstate = wbc.init_state()
    tau, fstate = wbc(mjx_model, mjx_data, FollowerInput(...), fstate)

Per call: dynamics terms from the current qpos/qvel (dynamics.terms_mjx recomputes the smooth
stages, so data straight after ``mjx.step`` is fine), the tasks of the configured stack, one HQP
solve warm-started from the previous active sets, and the torques x[tau]. With
``eliminate_dynamics`` (default) T1 is substituted in closed form (tasks.eliminate_dynamics) and
the HQP sees 36 variables u = [qdd_joints; F / force_scale] instead of 60.

Guards: if the solver reports a numerical failure (status 2) or x is not finite, the torques
fall back to PD (config.fallback_kp/kd, the PD follower's law) and ``state.info.fallbacks``
counts it; the warm start is then cleared. Whatever the source, the returned torques are clipped
to the configured torque limits (the QP already satisfies them up to its tolerance; the clip only
removes that tolerance).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from wbcl_jax import hqp
from wbcl_jax import terramechanics as tm
from wbcl_jax.dynamics import DynamicsTerms, terms_mjx
from wbcl_jax.follower import tasks as T
from wbcl_jax.follower.base import FollowerInput
from wbcl_jax.follower.config import (TRAINING_CONFIG, FollowerConfig, joint_limits, torque_limits,
                                      velocity_limits)
from wbcl_jax.robot import RobotSpec

_INEQ_ROWS = {"T1": 0, "T2": 2 * T.NJ, "T3": 2 * T.NJ, "T4": 0, "T5": 0, "T6": 6 * 6, "T7": 0}


@struct.dataclass
class WBCInfo:
    status: jax.Array  # () int32: the last solve's status (0 ok, 1 iteration bound, 2 numerical)
    iterations: jax.Array  # () int32: active-set iterations of the last solve (all levels)
    fallback: jax.Array  # () bool: the last call used the PD fallback
    fallbacks: jax.Array  # () int32: PD fallbacks since init_state()
    solves: jax.Array  # () int32: calls since init_state()


@struct.dataclass
class WBCState:
    warm: hqp.HQPWarmStart  # previous active sets, per level (warm start)
    info: WBCInfo
    ref: jax.Array  # (3, 18) the last solve's joint q, qd and qdd: the reference held between solves
    tau: jax.Array  # (18,) the last solve's returned torque (config.torque_rate's reference)


@struct.dataclass
class WBCSolution:
    """Everything one solve produced (for tests, logging and the deployment path)."""

    x: jax.Array  # (60,) [qdd, F, tau] before the final clip
    tau: jax.Array  # (18,) returned torques
    stance: jax.Array  # (6,) bool
    mu: jax.Array  # () friction used
    result: hqp.HQPResult


@dataclasses.dataclass(frozen=True, eq=False)
class WholeBodyFollower:
    spec: RobotSpec
    config: FollowerConfig = TRAINING_CONFIG
    name: str = "wbc"

    def __post_init__(self):
        c = self.config.validate(self.spec)
        rng = joint_limits(c, self.spec)
        soil = tm.get_soil(c.soil)
        lim = T.Limits(
            q_min=rng[:, 0], q_max=rng[:, 1], qd_max=velocity_limits(c, self.spec),
            tau_max=torque_limits(c, self.spec), horizon=c.horizon, control_dt=c.control_dt,
            use_velocity_limit=c.use_velocity_limit,
            force=tm.bound_coeffs(soil, self.spec.foot_radius, c.slip_max, c.sinkage_max, c.fz_cap))
        object.__setattr__(self, "limits", lim)
        object.__setattr__(self, "soil", soil)
        levels = c.levels
        elim = c.eliminate_dynamics and "T1" in levels[0]
        if elim:  # T1 holds by construction; drop it (and a level it leaves empty)
            levels = tuple(tuple(n for n in lvl if n != "T1") for lvl in levels)
            levels = tuple(lvl for lvl in levels if lvl)
        object.__setattr__(self, "eliminated", elim)
        object.__setattr__(self, "qp_levels", levels)

    # Follower protocol -------------------------------------------------------------------
    @property
    def kp(self):
        return self.config.kp

    @property
    def kd(self):
        return self.config.kd

    def init_state(self) -> WBCState:
        nin = [sum(_INEQ_ROWS[n] for n in lvl) for lvl in self.qp_levels]
        z = jnp.zeros((), jnp.int32)
        return WBCState(hqp.empty_warm_start(nin),
                        WBCInfo(status=z, iterations=z, fallback=jnp.zeros((), bool), fallbacks=z, solves=z),
                        jnp.zeros((3, T.NJ), jnp.float32), jnp.zeros(T.NJ, jnp.float32))

    def __call__(self, model: mjx.Model, data: mjx.Data, inp: FollowerInput, state: WBCState):
        terms = terms_mjx(model, data, self.spec)
        tau, state, _ = self.solve_terms(terms, inp, state)
        return tau, state

    def hold_torque(self, tau: jax.Array, state: WBCState, q: jax.Array, qd: jax.Array, t) -> jax.Array:
        """Torque ``t`` seconds after the solve that returned ``tau`` (config.hold_kp/kd)."""
        c = self.config
        q0, qd0, qdd = state.ref[0], state.ref[1], state.ref[2]
        q_pred = q0 + qd0 * t + 0.5 * qdd * t * t
        qd_pred = qd0 + qdd * t
        out = tau + c.hold_kp * (q_pred - q) + c.hold_kd * (qd_pred - qd)
        lim = jnp.asarray(self.limits.tau_max, out.dtype)
        return jnp.clip(out, -lim, lim)

    # Core, on terms from either back end ---------------------------------------------------
    def friction(self, inp: FollowerInput):
        c = self.config
        if c.fixed_friction is not None:
            return jnp.asarray(c.fixed_friction, jnp.float32)
        if self.soil.mu is not None:
            return jnp.asarray(self.soil.mu, jnp.float32)
        return jnp.asarray(inp.friction)

    def torque_band(self, state: WBCState, dtype):
        """T3's (lo, hi) under ``config.torque_rate``: the last torque +- the rate, inside the limits
        (the limits alone before the first solve); None when the rate is off."""
        rate = self.config.torque_rate
        if rate is None:
            return None
        lim = jnp.asarray(self.limits.tau_max, dtype)
        prev = jnp.clip(state.tau.astype(dtype), -lim, lim)
        first = state.info.solves == 0
        return (jnp.where(first, -lim, jnp.maximum(-lim, prev - rate)),
                jnp.where(first, lim, jnp.minimum(lim, prev + rate)))

    def build_levels(self, terms: DynamicsTerms, inp: FollowerInput, tau_band=None):
        """The HQP levels (in u if T1 is eliminated, else in x) and the reduction (or None).
        ``tau_band``: T3's bounds from ``torque_band`` (None: the torque limits)."""
        c = self.config
        stance = jnp.asarray(inp.contact) > c.contact_threshold
        mu = self.friction(inp)
        names = {n for lvl in self.qp_levels for n in lvl} | ({"T1"} if not self.eliminated else set())
        tk = T.build_tasks(names, terms, self.limits, inp.target, inp.kp, inp.kd, stance, mu,
                           swing_rows=not self.eliminated, tau_band=tau_band)
        red = None
        if self.eliminated:
            red = T.eliminate_dynamics(terms, stance, c.force_scale)
            tk = {n: T.reduce_task(t, red) for n, t in tk.items()}
        levels = [T.merge([tk[n] for n in lvl]) for lvl in self.qp_levels]
        if not self.eliminated and "T1" not in {n for lvl in self.qp_levels for n in lvl}:
            levels = [tk["T1"]] + levels  # dynamics are never optional
        return levels, red, stance, mu

    def solve_terms(self, terms: DynamicsTerms, inp: FollowerInput, state: WBCState):
        """``(tau, new_state, WBCSolution)`` from dynamics terms (MJX or the C engine's)."""
        c = self.config
        levels, red, stance, mu = self.build_levels(terms, inp, self.torque_band(state, terms.M.dtype))
        warm = state.warm if len(state.warm.active) == len(levels) else None
        if warm is not None and not c.warm_start:
            # Same pytree, all false: the solver starts each level from the unconstrained step
            # and the rows it violates (see FollowerConfig.warm_start).
            warm = jax.tree_util.tree_map(jnp.zeros_like, warm)
        res = hqp.solve(levels, warm_start=warm, max_iter=c.max_iter, fast_path=c.fast_path,
                        compact=c.compact, fast_iters=c.fast_iters, block_rank=c.block_rank,
                        batch_stop=c.batch_stop, iter_budget=c.iter_budget)
        x = red.x0 + red.N @ res.x if red is not None else res.x
        tau_qp = x[T.TAU]
        ok = (res.status != hqp.STATUS_NUMERICAL) & jnp.all(jnp.isfinite(x))
        lim = jnp.asarray(self.limits.tau_max, tau_qp.dtype)
        pd = c.fallback_kp * (inp.target - terms.q) - c.fallback_kd * terms.qd
        tau = jnp.where(ok, jnp.nan_to_num(tau_qp), pd.astype(tau_qp.dtype))
        tau = jnp.clip(tau, -lim, lim)
        new_warm = res.warm
        if warm is None:
            new_warm = state.warm
        new_warm = jax.tree_util.tree_map(lambda a: a & ok, new_warm)
        info = WBCInfo(status=res.status.astype(jnp.int32), iterations=jnp.sum(res.iterations).astype(jnp.int32),
                       fallback=~ok, fallbacks=state.info.fallbacks + (~ok).astype(jnp.int32),
                       solves=state.info.solves + 1)
        qdd = jnp.where(ok, jnp.nan_to_num(x[T.QDD_J]), 0.0)
        ref = jnp.stack([terms.q, terms.qd, qdd]).astype(state.ref.dtype)
        return (tau, WBCState(new_warm, info, ref, tau.astype(state.tau.dtype)),
                WBCSolution(x=x, tau=tau, stance=stance, mu=mu, result=res))

    def solve_numpy(self, terms: DynamicsTerms, inp: FollowerInput, state: WBCState, dtype=jnp.float64):
        """Deployment path: terms from ``dynamics.terms_mujoco`` (numpy). Jit it once:
        ``core = jax.jit(wbc.solve_terms)``; this helper only converts the arrays."""
        terms = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), terms)
        return self.solve_terms(terms, inp, state)
