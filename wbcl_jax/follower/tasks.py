"""The paper's tasks T1..T7 as ``hqp.Task``s over x = [qdd (24), F (18), tau (18)] (nx = 60).

Conventions (docs/follower.md): qdd in MuJoCo's velocity coordinates (free joint: world-frame
linear acceleration of the trunk origin, then body-frame angular acceleration, then the 18
joints); F: world-frame force of the terrain on each foot, feet RF, RM, RB, LF, LM, LB; tau: the
18 joint torques. Every builder returns fixed shapes; rows that do not apply (swing feet) are
switched off by masks.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from wbcl_jax import terramechanics as tm
from wbcl_jax.dynamics import DynamicsTerms
from wbcl_jax.hqp import Task

NV, NF, NJ = 24, 18, 18
NX = NV + NF + NJ
QDD = slice(0, NV)
FRC = slice(NV, NV + NF)
TAU = slice(NV + NF, NX)
QDD_J = slice(NV - NJ, NV)  # the joints' accelerations (the base's 6 come first)


@dataclasses.dataclass(frozen=True)
class Limits:
    """Static numbers the tasks need (numpy; from config + robot spec)."""

    q_min: np.ndarray  # (18,)
    q_max: np.ndarray
    qd_max: np.ndarray  # (18,)
    tau_max: np.ndarray  # (18,)
    horizon: float  # Delta t of T2 [s]
    control_dt: float  # [s]
    use_velocity_limit: bool
    force: tm.ForceBoundCoeffs  # T6 constants


def _sel(n_rows, cols: slice, dtype):
    S = jnp.zeros((n_rows, NX), dtype)
    return S.at[:, cols].set(jnp.eye(n_rows, dtype=dtype))


def _empty(dtype):
    return jnp.zeros((0, NX), dtype), jnp.zeros((0,), dtype)


def t1_dynamics(t: DynamicsTerms, stance, swing_rows: bool = True) -> Task:
    """[M, -J^T, -S^T] x = -h; plus F_i = 0 for swing feet (rows masked on stance feet)."""
    dt = t.M.dtype
    S_T = jnp.zeros((NV, NJ), dt).at[6:, :].set(jnp.eye(NJ, dtype=dt))
    A = jnp.concatenate([t.M, -t.J.T, -S_T], axis=1)
    b = -t.h
    mask = None
    if swing_rows:
        A = jnp.concatenate([A, _sel(NF, FRC, dt)], axis=0)
        b = jnp.concatenate([b, jnp.zeros(NF, dt)])
        mask = jnp.concatenate([jnp.ones(NV, bool), ~jnp.repeat(stance, 3)])
    D, f = _empty(dt)
    return Task(A, b, D, f, mask, None)


def t2_bounds(t: DynamicsTerms, lim: Limits):
    """Joint-acceleration box from the position limits over the horizon Dt (and the velocity limit).

    q + qd Dt + qdd Dt^2 / 2 <= q_max  <=>  qdd <= 2 (q_max - q - qd Dt) / Dt^2
    q + qd Dt + qdd Dt^2 / 2 >= q_min  <=>  qdd >= 2 (q_min - q - qd Dt) / Dt^2
    |qd + qdd dt| <= qd_max            <=>  (-qd_max - qd)/dt <= qdd <= (qd_max - qd)/dt
    """
    H = lim.horizon
    dt = t.q.dtype
    up = 2.0 * (jnp.asarray(lim.q_max, dt) - t.q - t.qd * H) / H**2
    lo = 2.0 * (jnp.asarray(lim.q_min, dt) - t.q - t.qd * H) / H**2
    if lim.use_velocity_limit:
        vm = jnp.asarray(lim.qd_max, dt)
        up = jnp.minimum(up, (vm - t.qd) / lim.control_dt)
        lo = jnp.maximum(lo, (-vm - t.qd) / lim.control_dt)
    return lo, up


def t2_kinematic_limits(t: DynamicsTerms, lim: Limits) -> Task:
    """[S_j; -S_j] qdd <= [qdd_max; -qdd_min]."""
    dt = t.M.dtype
    lo, up = t2_bounds(t, lim)
    S = _sel(NJ, QDD_J, dt)
    A, b = _empty(dt)
    return Task(A, b, jnp.concatenate([S, -S]), jnp.concatenate([up, -lo]))


def t3_torque_limits(t: DynamicsTerms, lim: Limits, band=None) -> Task:
    """-tau_max <= tau <= tau_max, or within ``band`` = (lo, hi) (per joint, inside the limits) when given."""
    dt = t.M.dtype
    S = _sel(NJ, TAU, dt)
    tm_ = jnp.asarray(lim.tau_max, dt)
    lo, hi = (-tm_, tm_) if band is None else (jnp.asarray(band[0], dt), jnp.asarray(band[1], dt))
    A, b = _empty(dt)
    return Task(A, b, jnp.concatenate([S, -S]), jnp.concatenate([hi, -lo]))


def t4_tracking(t: DynamicsTerms, target, kp, kd) -> Task:
    """S_j qdd = qdd* = kp (a - q) - kd qd."""
    dt = t.M.dtype
    qdd_star = kp * (target - t.q) - kd * t.qd
    D, f = _empty(dt)
    return Task(_sel(NJ, QDD_J, dt), qdd_star.astype(dt), D, f)


def t5_contact_motion(t: DynamicsTerms, stance) -> Task:
    """J qdd = -Jdot qdot for stance feet."""
    dt = t.M.dtype
    A = jnp.zeros((NF, NX), dt).at[:, QDD].set(t.J)
    D, f = _empty(dt)
    return Task(A, -t.Jdqd, D, f, jnp.repeat(stance, 3), None)


def t6_force_bounds(t: DynamicsTerms, lim: Limits, stance, mu) -> Task:
    """Paper eq. for T6, linear per stance foot (see terramechanics.force_bound_rows)."""
    dt = t.M.dtype
    S, f, mask = tm.force_bound_rows(lim.force, mu, stance)
    D = jnp.zeros((S.shape[0], NX), dt).at[:, FRC].set(S.astype(dt))
    A, b = _empty(dt)
    return Task(A, b, D, f.astype(dt), None, mask)


def t7_body_stabilisation(t: DynamicsTerms) -> Task:
    """Trunk vertical, roll and pitch accelerations = 0: qdd[2] (world z of the trunk origin),
    qdd[3], qdd[4] (body-frame angular acceleration about the trunk's x and y axes)."""
    dt = t.M.dtype
    A = jnp.zeros((3, NX), dt).at[jnp.arange(3), jnp.array([2, 3, 4])].set(1.0)
    D, f = _empty(dt)
    return Task(A, jnp.zeros(3, dt), D, f)


def build_tasks(names, t: DynamicsTerms, lim: Limits, target, kp, kd, stance, mu,
                swing_rows: bool = True, tau_band=None) -> dict:
    """The named tasks, each an x-space ``Task``; ``tau_band``: T3's (lo, hi) instead of the limits."""
    out = {}
    for n in names:
        if n == "T1":
            out[n] = t1_dynamics(t, stance, swing_rows)
        elif n == "T2":
            out[n] = t2_kinematic_limits(t, lim)
        elif n == "T3":
            out[n] = t3_torque_limits(t, lim, tau_band)
        elif n == "T4":
            out[n] = t4_tracking(t, target, kp, kd)
        elif n == "T5":
            out[n] = t5_contact_motion(t, stance)
        elif n == "T6":
            out[n] = t6_force_bounds(t, lim, stance, mu)
        elif n == "T7":
            out[n] = t7_body_stabilisation(t)
        else:
            raise ValueError(f"unknown task {n!r}")
    return out


def merge(tasks) -> Task:
    """One priority level from several tasks: rows stacked, masks kept."""
    tasks = list(tasks)
    em = [t.masks()[0] for t in tasks]
    im = [t.masks()[1] for t in tasks]
    return Task(jnp.concatenate([t.A for t in tasks]), jnp.concatenate([t.b for t in tasks]),
                jnp.concatenate([t.D for t in tasks]), jnp.concatenate([t.f for t in tasks]),
                jnp.concatenate(em), jnp.concatenate(im))


@dataclasses.dataclass(frozen=True)
class Reduction:
    """x = x0 + N u with u = [qdd_joints (18); F / force_scale (18)]: T1 holds for every u."""

    N: jnp.ndarray  # (60, 36)
    x0: jnp.ndarray  # (60,)


def eliminate_dynamics(t: DynamicsTerms, stance, force_scale: float) -> Reduction:
    """Closed-form null space of T1 (base rows through a 6x6 Cholesky, joint rows give tau).

    M_bb qdd_b + M_bj qdd_j - J_b^T F + h_b = 0    ->  qdd_b = a0 + Bq qdd_j + Bf F
    tau = M_jb qdd_b + M_jj qdd_j - J_j^T F + h_j  ->  tau   = t0 + Tq qdd_j + Tf F
    Swing feet's force columns are zeroed, so their force is 0 for every u.
    """
    dt = t.M.dtype
    P = jnp.repeat(stance, 3).astype(dt) * force_scale  # F = P * u_F
    Mbb, Mbj, Mjj = t.M[:6, :6], t.M[:6, 6:], t.M[6:, 6:]
    Jb, Jj = t.J[:, :6], t.J[:, 6:]
    L = jnp.linalg.cholesky(Mbb)
    rhs = jnp.concatenate([-t.h[:6, None], -Mbj, Jb.T * P[None, :]], axis=1)  # (6, 1+18+18)
    sol = jsl.cho_solve((L, True), rhs)
    a0, Bq, Bf = sol[:, 0], sol[:, 1:1 + NJ], sol[:, 1 + NJ:]
    Mjb = Mbj.T
    t0 = Mjb @ a0 + t.h[6:]
    Tq = Mjb @ Bq + Mjj
    Tf = Mjb @ Bf - Jj.T * P[None, :]
    I = jnp.eye(NJ, dtype=dt)
    Z = jnp.zeros((NJ, NJ), dt)
    N = jnp.concatenate([
        jnp.concatenate([Bq, Bf], axis=1),
        jnp.concatenate([I, Z], axis=1),
        jnp.concatenate([Z, jnp.diag(P)], axis=1),
        jnp.concatenate([Tq, Tf], axis=1),
    ])
    x0 = jnp.concatenate([a0, jnp.zeros(NJ, dt), jnp.zeros(NF, dt), t0])
    return Reduction(N, x0)


def reduce_task(task: Task, red: Reduction) -> Task:
    """The task in u: A N u = b - A x0, D N u <= f - D x0."""
    return Task(task.A @ red.N, task.b - task.A @ red.x0, task.D @ red.N, task.f - task.D @ red.x0,
                task.eq_mask, task.ineq_mask)
