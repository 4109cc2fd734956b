"""Convex MPC on the single-rigid-body (centroidal) model, after Di Carlo et al. (IROS 2018).

State x = [Theta (roll, pitch, yaw), p (CoM, world), omega (world), v (CoM, world), g] (13),
input u_k = the six world-frame foot forces (18) at step k. Linearised about the reference yaw
with small roll and pitch:

    Theta' = Rz(yaw)^T omega,   p' = v,   omega' = I_w^-1 sum_i r_i x f_i,   v' = sum_i f_i / m - g e_z

with I_w = Rz I_body Rz^T and r_i the foot position relative to the CoM along the reference. The
continuous A is nilpotent (A^3 = 0), so the zero-order-hold discretisation is exact in closed
form: A_d = I + A dt + A^2 dt^2 / 2, B_d = B dt + A B dt^2 / 2.

Condensed QP over U = [u_0 .. u_{N-1}] (forces scaled by ``force_scale``):

    min  sum_k |x_{k+1} - x_ref,k+1|_Q^2 + |u_k|_R^2      x = Phi x0 + Gamma U
    s.t. per stance foot: |f_x|, |f_y| <= sqrt(2)/2 mu f_z (the inscribed pyramid of the follower's
         T6, terramechanics.force_bound_rows on hard ground), 0 <= f_z <= f_z,max;
         swing feet: their columns of Gamma are zero (the force cannot act), so R drives them to 0.

It is solved by :func:`solve_box_qp`, a small dense primal-dual interior-point method
(Mehrotra predictor-corrector) written for this problem: the inequality rows are block-diagonal
per (step, foot), so the Newton matrix is H + a block-diagonal of 3x3 blocks and one Cholesky of
size 18N a iteration. ``wbcl_jax.hqp`` is tested to ~60 variables; this QP has 18N (216 at N = 12).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from wbcl_jax import terramechanics as tm
from wbcl_jax.baselines import gait as G

NS = 13  # state size
NU = 18  # six feet x 3 forces
GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    horizon: int = 12  # steps N
    dt: float = 0.025  # s per step (horizon 0.3 s)
    mu: float = 0.6  # the predefined friction coefficient (no estimator in this baseline)
    fz_max: float = 250.0  # N, the follower's hard-ground T6 cap (terramechanics SOILS["hard"])
    # State weights (Q diagonal): roll pitch yaw, CoM position, world angular velocity, CoM velocity.
    w_rpy: tuple[float, float, float] = (50.0, 50.0, 10.0)
    w_pos: tuple[float, float, float] = (0.0, 0.0, 200.0)
    w_omega: tuple[float, float, float] = (1.0, 1.0, 1.0)
    w_vel: tuple[float, float, float] = (5.0, 5.0, 5.0)
    w_force: float = 1e-5  # R per N^2
    force_scale: float = 100.0  # N per QP unit (keeps the QP's entries near 1)
    ipm_iters: int = 40  # interior-point iteration bound
    ipm_tol: float = 1e-9  # relative residual and complementarity tolerance

    def q_diag(self):
        return np.array([*self.w_rpy, *self.w_pos, *self.w_omega, *self.w_vel, 0.0])


class SRBParams(NamedTuple):
    """Single rigid body (a pytree): total mass [kg] and inertia about the CoM, trunk frame [kg m^2]."""

    mass: jax.Array  # ()
    inertia: jax.Array  # (3, 3)


class QPResult(NamedTuple):
    x: jax.Array  # (n,) primal solution
    z: jax.Array  # (P, r) multipliers of the block rows (0 on masked rows)
    s: jax.Array  # (P, r) slacks
    iterations: jax.Array  # ()
    converged: jax.Array  # () bool


class QPProblem(NamedTuple):
    """min 1/2 x^T H x + g^T x s.t. Gb[p] x[p] <= hb[p] (x in units of force_scale)."""

    H: jax.Array  # (n, n)
    g: jax.Array  # (n,)
    Gb: jax.Array  # (P, r, 3)
    hb: jax.Array  # (P, r)


class MPCResult(NamedTuple):
    forces: jax.Array  # (N, 6, 3) world-frame foot forces [N]
    states: jax.Array  # (N, 13) predicted x_1 .. x_N
    ref: jax.Array  # (N, 13) reference x_1 .. x_N
    qp: QPResult
    problem: QPProblem  # the QP that was solved (for checks; cheap to return)
    stance: jax.Array  # (N, 6) bool schedule the plan assumed
    feet: jax.Array  # (N, 6, 3) foot positions it assumed


def skew(v):
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


def rpy_from_rot(R):
    """ZYX Euler angles (roll, pitch, yaw) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    roll = jnp.arctan2(R[2, 1], R[2, 2])
    pitch = -jnp.arcsin(jnp.clip(R[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(R[1, 0], R[0, 0])
    return jnp.stack([roll, pitch, yaw])


def reference(cfg: MPCConfig, x0, cmd, z_des, plane=None, tilt=None):
    """(N, 13) reference x_1..x_N: from the current yaw and xy, at the commanded body-frame velocity
    (vx, vy) and yaw rate; CoM ``z_des`` above the ground plane z = a + b x + c y (``plane`` =
    (a, b, c), default level at 0); roll and pitch ``tilt`` (default 0: a level trunk)."""
    k = jnp.arange(1, cfg.horizon + 1, dtype=x0.dtype)
    t = k * cfg.dt
    yaw = x0[2] + cmd[2] * t
    # xy by summing each step's velocity at its yaw (the discrete integral the model itself uses)
    yaw_mid = x0[2] + cmd[2] * (k - 0.5) * cfg.dt
    c, s = jnp.cos(yaw_mid), jnp.sin(yaw_mid)
    dx = (c * cmd[0] - s * cmd[1]) * cfg.dt
    dy = (s * cmd[0] + c * cmd[1]) * cfg.dt
    px, py = x0[3] + jnp.cumsum(dx), x0[4] + jnp.cumsum(dy)
    vx = jnp.cos(yaw) * cmd[0] - jnp.sin(yaw) * cmd[1]
    vy = jnp.sin(yaw) * cmd[0] + jnp.cos(yaw) * cmd[1]
    z = jnp.zeros_like(t)
    pz = jnp.full_like(t, z_des)
    if plane is not None:
        pz = pz + plane[0] + plane[1] * px + plane[2] * py
    roll, pitch = (z, z) if tilt is None else (jnp.full_like(t, tilt[0]), jnp.full_like(t, tilt[1]))
    return jnp.stack([roll, pitch, yaw, px, py, pz, z, z, jnp.full_like(t, cmd[2]),
                      vx, vy, z, jnp.full_like(t, GRAVITY)], axis=-1)


def step_matrices(cfg: MPCConfig, srb: SRBParams, yaw, r, stance):
    """Discrete (A_d (13,13), B_d (13,18)) at reference yaw, foot levers r (6, 3), stance (6,)."""
    dt = cfg.dt
    dtype = r.dtype
    Rz = G.yaw_rot(yaw).astype(dtype)
    Iw_inv = Rz @ jnp.linalg.inv(jnp.asarray(srb.inertia, dtype)) @ Rz.T
    A = jnp.zeros((NS, NS), dtype)
    A = A.at[0:3, 6:9].set(Rz.T)
    A = A.at[3:6, 9:12].set(jnp.eye(3, dtype=dtype))
    A = A.at[11, 12].set(-1.0)
    col = stance.astype(dtype)
    Bw = jnp.einsum("ij,fjk->fik", Iw_inv, skew(r)) * col[:, None, None]  # (6, 3, 3)
    Bv = jnp.eye(3, dtype=dtype)[None] / srb.mass * col[:, None, None]
    B = jnp.zeros((NS, NU), dtype)
    B = B.at[6:9].set(jnp.transpose(Bw, (1, 0, 2)).reshape(3, NU))
    B = B.at[9:12].set(jnp.transpose(Bv, (1, 0, 2)).reshape(3, NU))
    I = jnp.eye(NS, dtype=dtype)
    Ad = I + A * dt + A @ A * (dt**2 / 2)
    Bd = B * dt + A @ B * (dt**2 / 2)
    return Ad, Bd


def condense(cfg: MPCConfig, srb: SRBParams, ref, feet, stance):
    """X = Phi x0 + Gamma U (U in newtons): Phi (N, 13, 13), Gamma (N, 13, 18N).

    ``feet`` (N, 6, 3) world foot positions during each step, ``stance`` (N, 6) bool.
    """
    N = cfg.horizon
    dtype = ref.dtype
    com = jnp.concatenate([ref[:1, 3:6], ref[:-1, 3:6]])  # CoM at the start of each step (ref)
    yaw = jnp.concatenate([ref[:1, 2] - ref[0, 8] * cfg.dt, ref[:-1, 2]])
    Ad, Bd = jax.vmap(lambda y, r, s: step_matrices(cfg, srb, y, r, s))(yaw, feet - com[:, None, :], stance)

    def body(carry, k):
        Phi, Gam = carry
        Phi = Ad[k] @ Phi
        Gam = Ad[k] @ Gam
        Gam = jax.lax.dynamic_update_slice(Gam, Bd[k], (0, k * NU))
        return (Phi, Gam), (Phi, Gam)

    init = (jnp.eye(NS, dtype=dtype), jnp.zeros((NS, N * NU), dtype))
    _, (Phi, Gam) = jax.lax.scan(body, init, jnp.arange(N))
    return Phi, Gam


def force_blocks(cfg: MPCConfig, stance, dtype):
    """Inequality rows per (step, foot) in QP units: Gb (6N, 6, 3), hb (6N, 6), mask (6N, 6)."""
    coeffs = tm.bound_coeffs(tm.get_soil("hard"), 0.02, 0.02, fz_cap=cfg.fz_max)
    S, f, _ = tm.force_bound_rows(coeffs, cfg.mu, jnp.ones(6, bool))
    blk = S[:6, :3].astype(dtype)  # one foot's rows (+Fx, -Fx, +Fy, -Fy, -Fz, +Fz)
    f1 = f[:6].astype(dtype) / cfg.force_scale
    P = stance.size
    mask = jnp.repeat(stance.reshape(P, 1), 6, axis=1)
    Gb = jnp.where(mask[..., None], blk[None], 0.0)
    hb = jnp.where(mask, f1[None], 1.0)  # masked rows: 0 <= 1, never active
    return Gb, hb, mask


def build_qp(cfg: MPCConfig, srb: SRBParams, x0, ref, feet, stance):
    """(H, g, Gb, hb, mask) of 1/2 U^T H U + g^T U s.t. block rows, U in units of force_scale."""
    Phi, Gam = condense(cfg, srb, ref, feet, stance)
    dtype = x0.dtype
    Gam = Gam * cfg.force_scale
    Q = jnp.asarray(cfg.q_diag(), dtype)
    Gf = Gam.reshape(cfg.horizon * NS, -1)
    err = (jnp.einsum("kij,j->ki", Phi, x0) - ref).reshape(-1)
    Qf = jnp.tile(Q, cfg.horizon)
    H = Gf.T @ (Qf[:, None] * Gf) + cfg.w_force * cfg.force_scale**2 * jnp.eye(Gf.shape[1], dtype=dtype)
    g = Gf.T @ (Qf * err)
    Gb, hb, mask = force_blocks(cfg, stance.reshape(-1), dtype)
    return H, g, Gb, hb, mask, Phi, Gam


def _bmul(Gb, u):
    return jnp.einsum("pri,pi->pr", Gb, u.reshape(Gb.shape[0], Gb.shape[2]))


def _bmulT(Gb, z):
    return jnp.einsum("pri,pr->pi", Gb, z).reshape(-1)


def solve_box_qp(H, g, Gb, hb, iters: int = 40, tol: float = 1e-9) -> QPResult:
    """min 1/2 x^T H x + g^T x  s.t.  Gb[p] x[p] <= hb[p] for each block p (x[p]: 3 entries).

    Primal-dual interior point, Mehrotra predictor-corrector, infeasible start (x = 0, s = z = 1).
    Newton system reduced to (H + G^T (z/s) G) dx = ..., whose G^T D G part is block-diagonal (3x3
    per block); one Cholesky per iteration serves both the predictor and the corrector. Stops when
    the stationarity and feasibility residuals and every complementarity product s_i z_i are below
    ``tol`` (relative to 1 + max|g|, 1 + max|h|), or after ``iters`` iterations (``converged`` False).
    """
    n = H.shape[0]
    P, r, b = Gb.shape
    dtype = H.dtype
    sc_d = 1.0 + jnp.max(jnp.abs(g))
    sc_p = 1.0 + jnp.max(jnp.abs(hb))
    idx = jnp.arange(P)

    def residuals(x, s, z):
        rd = H @ x + g + _bmulT(Gb, z)
        rp = _bmul(Gb, x) + s - hb
        return rd, rp

    def cond(st):
        x, s, z, it, done = st
        return (it < iters) & ~done

    def step(st):
        x, s, z, it, _ = st
        rd, rp = residuals(x, s, z)
        mu = jnp.sum(s * z) / (P * r)
        D = z / s
        blocks = jnp.einsum("pr,pri,prj->pij", D, Gb, Gb)
        K = H.reshape(P, b, P, b).at[idx, :, idx, :].add(blocks).reshape(n, n)
        L = jnp.linalg.cholesky(K)

        def direction(rc):
            rhs = -rd - _bmulT(Gb, D * rp - rc / s)
            dx = jsl.cho_solve((L, True), rhs)
            dz = D * (_bmul(Gb, dx) + rp) - rc / s
            ds = -(rc + s * dz) / z
            return dx, ds, dz

        def max_step(v, dv):
            ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
            return jnp.minimum(1.0, jnp.min(ratio))

        # predictor (affine scaling)
        dx_a, ds_a, dz_a = direction(s * z)
        a_aff = jnp.minimum(max_step(s, ds_a), max_step(z, dz_a))
        mu_aff = jnp.sum((s + a_aff * ds_a) * (z + a_aff * dz_a)) / (P * r)
        sigma = (mu_aff / mu) ** 3
        # corrector
        dx, ds, dz = direction(s * z + ds_a * dz_a - sigma * mu)
        a = 0.99 * jnp.minimum(max_step(s, ds), max_step(z, dz))
        x, s, z = x + a * dx, s + a * ds, z + a * dz
        rd, rp = residuals(x, s, z)
        done = (jnp.max(jnp.abs(rd)) < tol * sc_d) & (jnp.max(jnp.abs(rp)) < tol * sc_p) \
            & (jnp.max(s * z) < tol * sc_d)
        return x, s, z, it + 1, done

    x0 = jnp.zeros(n, dtype)
    s0 = jnp.ones((P, r), dtype)
    z0 = jnp.ones((P, r), dtype)
    x, s, z, it, done = jax.lax.while_loop(cond, step, (x0, s0, z0, jnp.zeros((), jnp.int32), jnp.zeros((), bool)))
    return QPResult(x=x, z=z, s=s, iterations=it, converged=done)


def kkt_residuals(H, g, Gb, hb, qp: QPResult):
    """Optimality of a ``solve_box_qp`` result: (stationarity |H x + g + G^T z|_inf,
    primal violation max(G x - h, 0), dual violation max(-z, 0), complementarity max |z (h - G x)|)."""
    gx = _bmul(Gb, qp.x)
    stat = jnp.max(jnp.abs(H @ qp.x + g + _bmulT(Gb, qp.z)))
    prim = jnp.max(jnp.maximum(gx - hb, 0.0))
    dual = jnp.max(jnp.maximum(-qp.z, 0.0))
    comp = jnp.max(jnp.abs(qp.z * (hb - gx)))
    return stat, prim, dual, comp


def solve_mpc(cfg: MPCConfig, srb: SRBParams, x0, cmd, z_des, feet, stance, plane=None, tilt=None) -> MPCResult:
    """One MPC solve. x0 (13,) current state, cmd (3,) = (vx, vy, yaw rate) in the yaw frame,
    ``feet`` (N, 6, 3) world foot positions along the horizon, ``stance`` (N, 6) bool."""
    ref = reference(cfg, x0, cmd, z_des, plane, tilt)
    H, g, Gb, hb, mask, Phi, Gam = build_qp(cfg, srb, x0, ref, feet, stance)
    qp = solve_box_qp(H, g, Gb, hb, cfg.ipm_iters, cfg.ipm_tol)
    U = qp.x * cfg.force_scale
    states = jnp.einsum("kij,j->ki", Phi, x0) + jnp.einsum("kij,j->ki", Gam, qp.x)
    return MPCResult(forces=U.reshape(cfg.horizon, 6, 3), states=states, ref=ref,
                     qp=qp._replace(z=jnp.where(mask, qp.z, 0.0)), problem=QPProblem(H, g, Gb, hb),
                     stance=stance, feet=feet)


def horizon_feet(gcfg: G.GaitConfig, mcfg: MPCConfig, t_gait, walking, feet_now, footholds, k=1.0):
    """Stance schedule (N, 6) and foot positions (N, 6, 3) at the start of each MPC step
    (``t_gait`` in nominal gait seconds, ``k`` the cycle's time scale: real = k nominal).

    A foot keeps its current position until its next lift-off; after it (or already now, for a
    swinging foot) it stands on its next foothold (one touch-down per foot fits in a horizon no
    longer than the gait cycle)."""
    tau = jnp.arange(mcfg.horizon) * mcfg.dt  # step start, relative to now
    st = G.stance(gcfg, t_gait + tau / k, walking)  # (N, 6)
    swing_now = ~G.stance(gcfg, t_gait, walking)
    lifted = (k * G.next_liftoff(gcfg, t_gait)[None, :] < tau[:, None] + 1e-9) | swing_now[None, :]
    lifted = lifted & jnp.asarray(walking)
    feet = jnp.where(lifted[..., None], footholds[None], feet_now[None])
    return st, feet
