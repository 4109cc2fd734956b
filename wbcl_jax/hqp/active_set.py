"""One level of the cascade: a bounded primal active-set method in ``jax.lax``.

Level problem (v eliminated, higher levels held):

    minimise  1/2 |A x - b|^2 + 1/2 |max(0, D x - f)|^2
    s.t.      x - x_start in null(E)      (higher equalities, residuals held; projector N)
              G x <= h                    (higher inequalities relaxed by their frozen slacks)

The objective is a convex, C^1, piecewise quadratic: the level's own inequality rows are a
squared hinge, so they need no slack variables and no working set. Each iteration takes a
(semismooth) Newton step on the current piece, restricted to the working set of hard rows,
followed by an exact line search over the hinge breakpoints and a ratio test over the hard
rows. x stays feasible for the hard rows and the objective never increases, so stopping at
the iteration bound still returns the best iterate found. Each step is a proximal
(Levenberg-Marquardt) step: ``eps/2 |p|^2`` with ``eps`` tiny and relative to the level's scale
makes every sub-problem strictly convex without biasing the optimum (the proximal centre moves
with x); the minimum-norm level at the end of the cascade decides the directions no level sees.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .linalg import EQPFactor, eqp_factor, eqp_solve

STATUS_OK = 0
STATUS_MAX_ITER = 1
STATUS_NUMERICAL = 2


class LevelParams(NamedTuple):
    perturb: float    # relative relaxation of frozen bounds (anti-degeneracy, see cascade.py)
    max_iter: int
    tol: float        # stationarity: predicted decrease <= tol^2 (1 + initial objective)
    reg: float        # proximal weight relative to the level's scale
    dep_tol: float    # a hard row blocks only if G_i p > dep_tol |p| (keeps the working set independent)
    lam_tol: float    # multipliers above -lam_tol (1 + |g|) count as non-negative
    # Keep the last step's factorisation and reuse it (lax.cond) while the working set and the
    # hinge pattern are unchanged. Exact (the same factor would be recomputed), and a saving only
    # where cond runs one branch: unbatched. Under vmap a batched cond runs both, so the batched
    # solver leaves it off (cascade.solve picks the variant per call; see there).
    reuse: bool = False
    # Batched builds only (set by cascade.solve on the vmapped copy): the name of the vmap axis
    # over the batch, and the fraction of the batch that may still be iterating when the level
    # stops. Under vmap a level otherwise runs as long as its slowest member; with ``batch_stop``
    # it stops once at most floor(batch_stop * batch) members are still running, and those return
    # their current iterate (feasible for the hard rows, status 1, as at the iteration cap).
    batch_axis: str | None = None
    batch_stop: float = 0.0


def _objective(A, b, D, f, x):
    r = A @ x - b
    s = jnp.maximum(D @ x - f, 0.0)
    return 0.5 * (r @ r + s @ s)


def _line_search(a0, c0, s, q, t_max):
    """Exact minimiser over [0, t_max] of phi(t) = phi(0) + t a0 + t^2 c0 / 2 + hinge changes, where
    phi'(t) = a0 + t c0 + sum q_i (max(0, s_i + t q_i) - max(0, s_i)). phi' is continuous, piecewise
    linear and non-decreasing, so the root lies in the one breakpoint interval where phi' changes
    sign; all breakpoints are tested at once (m x m)."""
    dtype = s.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    qnz = q != 0
    bp = jnp.where(qnz, -s / jnp.where(qnz, q, 1.0), inf)
    bp = jnp.where((bp > 0) & (bp < t_max), bp, inf)
    fin = jnp.isfinite(bp)
    bp_f = jnp.where(fin, bp, 0.0)
    s0 = jnp.maximum(s, 0.0)

    def dphi(t):
        return a0 + t * c0 + jnp.sum(q * (jnp.maximum(s + t * q, 0.0) - s0))

    d_at = a0 + bp_f * c0 + (jnp.maximum(s[None, :] + bp_f[:, None] * q[None, :], 0.0) - s0[None, :]) @ q
    t_lo = jnp.max(jnp.where(fin & (d_at <= 0), bp, 0.0), initial=0.0)
    t_hi = jnp.minimum(jnp.min(jnp.where(fin & (d_at > 0), bp, inf), initial=inf), t_max)
    # No breakpoint lies strictly inside (t_lo, t_hi): the hinge pattern there is read at any
    # interior point, and phi' is affine on the interval.
    t_mid = jnp.where(jnp.isfinite(t_hi), 0.5 * (t_lo + t_hi), t_lo + 1.0)
    on = (s + t_mid * q) > 0
    slope = c0 + jnp.sum(jnp.where(on, q * q, 0.0))
    t = t_lo - dphi(t_lo) / jnp.maximum(slope, jnp.finfo(dtype).tiny)
    return jnp.clip(t, t_lo, t_hi)


def _lambda_max(H, steps=8):
    """Largest eigenvalue of a PSD matrix to a factor ~1.1, by power iteration (a few matvecs)."""
    v = jnp.ones(H.shape[0], H.dtype) / jnp.sqrt(H.shape[0])
    def body(_, v):
        w = H @ v
        return w / jnp.maximum(jnp.linalg.norm(w), jnp.finfo(H.dtype).tiny)
    v = jax.lax.fori_loop(0, steps, body, v)
    # The Frobenius norm bounds lambda_max from above; the power estimate from below.
    return jnp.maximum(v @ (H @ v), jnp.sqrt(jnp.sum(H * H)) / jnp.sqrt(H.shape[0]))


class LevelState(NamedTuple):
    x: jnp.ndarray
    slots: jnp.ndarray      # (ns,) int32, hard-row index per working-set slot, -1 when empty
    it: jnp.ndarray
    done: jnp.ndarray
    status: jnp.ndarray
    stall: jnp.ndarray
    key: jnp.ndarray        # () uint32: hash of the working set (``_set_hash``), kept incrementally
    seen: jnp.ndarray       # (CYCLE_MEMORY,) uint32: working-set hashes since x last moved (0: unused)
    strong: jnp.ndarray     # (ns,) bool: slots whose multiplier was clearly positive at the last step
    cache: object = None    # params.reuse: ((H, EQPFactor), slots, soft) of the last factorisation, else None


def solve_level(x, N, G, h, hmask, slots, A, b, D, f, params: LevelParams, warm=None, weight=None, budget=None):
    """Solve one level from the feasible point ``x``.

    ``N``: projector onto null(E) of the held equalities. ``G`` (m, nx) unit-norm hard rows,
    ``h`` their bounds, ``hmask`` which are hard at this level. ``slots``: initial working set
    (independent hard rows tight at ``x``). ``A, b, D, f``: this level, masked rows zeroed.
    ``warm``: optional ``(slots0, soft0)``: a guessed working set and hinge pattern, tried once as
    a jump and kept only if it is feasible, well posed and does not increase the objective.
    ``weight`` (``params.batch_stop`` only): whether this member counts towards the batch's
    fraction (a padded sub-batch's fillers do not); None: it does. ``budget`` (a traced int or
    None): the solve's iteration budget left to this level, a bound on top of ``params.max_iter``
    (status 1 when it ends the level, as at that bound).
    Returns ``(x, slots, iterations, status, strong)``; ``strong`` (ns,) bool marks the slots
    whose multiplier is clearly positive at the returned x (meaningful where status is 0): the
    part of the working set worth carrying as a warm start (see cascade.HQPResult.warm).
    """
    dtype = x.dtype
    nx = x.shape[0]
    eye = jnp.eye(nx, dtype=dtype)
    # Scale-relative tolerances: eps against the largest eigenvalue of the level's Gauss-Newton
    # Hessian (the rounding of P H P grows with it), and the residual scale rho for the rounding
    # floor of the objective.
    if params.reg == 0.0:
        # No proximal term (the minimum-norm level): eps is exactly 0 whatever lambda_max is,
        # so the power iteration is skipped.
        eps = jnp.zeros((), dtype)
    else:
        HA = A.T @ A
        lmax = _lambda_max(HA + D.T @ D)
        eps = params.reg * jnp.where(lmax > 0, lmax, 1.0)
    phi0 = _objective(A, b, D, f, x)
    u = jnp.finfo(dtype).eps
    nA, nD, nb, nf = (jnp.sqrt(jnp.sum(M * M)) for M in (A, D, b, f))

    def rounding(x, phi):
        # Rounding of phi = |r|^2/2: r is computed to ~u (|A||x| + |b|), so phi to ~u rho |r|.
        xn = jnp.linalg.norm(x)
        rho = (nA + nD) * xn + nb + nf
        return 0.1 * u * rho * (jnp.sqrt(2.0 * phi) + u * rho)

    # One stacked matrix for every product with x or p: [A; D; G]. An iteration then needs two
    # matvecs for all residuals, and the objective at x + t p follows from them without another.
    me, mi = A.shape[0], D.shape[0]
    Z = jnp.concatenate([A, D, G])
    zt = jnp.concatenate([b, f, h])
    M = Z[: me + mi]
    ones_e = jnp.ones(me, dtype)

    def weights(slots, soft):
        return (slots >= 0).astype(dtype), jnp.concatenate([ones_e, soft.astype(dtype)])

    def hessian(wts):
        return (M * wts[:, None]).T @ M + eps * eye

    def factor(slots, soft, occ_wts=None, H=None):
        # Everything of a Newton step that depends only on the working set and the hinge pattern.
        occ, wts = weights(slots, soft) if occ_wts is None else occ_wts
        C = G[jnp.maximum(slots, 0)]
        H = hessian(wts) if H is None else H
        return H, eqp_factor(H, N, C, occ)

    def newton(x, slots, soft, zx=None, F=None):
        occ, wts = weights(slots, soft)
        H, fac = factor(slots, soft, (occ, wts)) if F is None else F
        zx = Z @ x - zt if zx is None else zx
        g = M.T @ (zx[: me + mi] * wts)
        dh = -zx[me + mi:][jnp.maximum(slots, 0)]
        return (g, H) + eqp_solve(fac, H, g, occ, dh, eps)

    def cached_factor(cache, slots, soft):
        # (unbatched only) the cached factor if its key is this (slots, soft), else a new one;
        # its Hessian is kept where only the working set changed (the common step: one row
        # added or dropped), since H depends on the hinge pattern alone.
        F, k_slots, k_soft = cache
        same_soft = jnp.all(k_soft == soft) & jnp.all(k_slots >= -1)  # not the empty cache's key
        same = jnp.all(k_slots == slots) & same_soft

        def refactor():
            ow = weights(slots, soft)
            H = jax.lax.cond(same_soft, lambda: F[0], lambda: hessian(ow[1]))
            return factor(slots, soft, ow, H=H)

        return jax.lax.cond(same, lambda: F, refactor)

    def empty_cache():
        # A key no working set matches (slots are >= -1): the first lookup factorises.
        z = jnp.zeros((nx, nx), dtype)
        F = (z, EQPFactor(z, jnp.zeros((slots.shape[0], nx), dtype), z, jnp.zeros((), dtype)))
        return F, jnp.full(slots.shape, -2, slots.dtype), jnp.zeros(mi, bool)

    def in_working_set(slots):
        return jnp.zeros(G.shape[0], bool).at[jnp.maximum(slots, 0)].max(slots >= 0)

    cache = empty_cache() if params.reuse else None
    if warm is not None:
        # Jump to the guessed solution; the iteration below then starts from it. When the jump
        # lands outside a hard row not in the guess (the targets moved and one more row binds),
        # the violated rows join the guess and the jump is tried once more: on the follower
        # this turns most rejected jumps (~1 in 4) into accepted ones.
        slots0, soft0 = warm
        slots_try = slots0
        # The grown set is not independent by construction (duplicated rows are violated
        # together): its Gram factor's smallest pivot must clear the floor that the factor's own
        # regularisation puts under exactly dependent rows (sqrt(1e2 eps)) by a wide margin.
        grow_piv = max(1e-3, 30.0 * math.sqrt(1e2 * float(jnp.finfo(dtype).eps)))
        for attempt in range(2):
            F = None
            if cache is not None:
                # The second try repeats the first's working set where the first was accepted
                # (a refinement step from its end point): the factor is the first's.
                F = factor(slots_try, soft0) if attempt == 0 else cached_factor(cache, slots_try, soft0)
                cache = (F, slots_try, soft0)
            _, _, p, _, piv, _ = newton(x, slots_try, soft0, F=F)
            xj = x + p
            inW = in_working_set(slots_try)
            gap = jnp.where(hmask & ~inW, G @ xj - h, -jnp.inf)
            tol_v = params.dep_tol * (1.0 + jnp.linalg.norm(p))
            ok = (
                jnp.all(jnp.isfinite(p))
                & (jnp.max(gap, initial=-jnp.inf) <= tol_v)
                & (piv > (params.dep_tol if attempt == 0 else grow_piv))
                & (_objective(A, b, D, f, xj) <= phi0)
            )
            x = jnp.where(ok, xj, x)
            slots = jnp.where(ok, slots_try, slots)
            if attempt == 0:
                grown = jnp.nonzero(inW | (gap > tol_v), size=slots.shape[0], fill_value=-1)[0]
                retry = ~ok & jnp.any(gap > tol_v)
                # A second try only where the first failed; elsewhere it repeats the accepted jump
                # from its own end point (a zero step), which changes nothing.
                slots_try = jnp.where(retry, grown.astype(slots.dtype), slots)
                phi0 = jnp.where(ok, _objective(A, b, D, f, x), phi0)

    def cond(st):
        go = (~st.done) & (st.it < params.max_iter)
        return go if budget is None else go & (st.it < budget)

    def body(st):
        x, slots = st.x, st.slots
        zx = Z @ x - zt
        r, sx, gx = zx[:me], zx[me: me + mi], zx[me + mi:]
        soft = sx > 0
        F = None
        if params.reuse:
            F = cached_factor(st.cache, slots, soft)
        g, H, p, lam, _, gp = newton(x, slots, soft, zx, F)
        occ = slots >= 0
        # The projected gradient, not g, against p: g's large component along the held rows would
        # otherwise swamp the directional derivative with rounding.
        dec = -(gp @ p)
        phi = 0.5 * (jnp.sum(r ** 2) + jnp.sum(jnp.maximum(sx, 0.0) ** 2))
        finite = jnp.all(jnp.isfinite(p)) & jnp.all(jnp.isfinite(jnp.where(occ, lam, 0.0)))
        # Stationary: the predicted decrease is below tol^2 of the objective or at the rounding
        # floor, or the last unblocked step could not decrease the objective any more.
        floor = rounding(x, phi)
        stationary = (dec <= params.tol ** 2 * phi + u * floor) | st.stall
        lam_m = jnp.where(occ, lam, jnp.inf)
        lam_thr = params.lam_tol * (1.0 + jnp.linalg.norm(g))
        neg = lam_m < -lam_thr
        j_drop = jnp.argmin(lam_m)
        drop = stationary & neg[j_drop]

        # Ratio test over hard rows outside the working set.
        pn = jnp.linalg.norm(p)
        zp = Z @ p
        Ap, Dp, Gp = zp[:me], zp[me: me + mi], zp[me + mi:]
        cand = hmask & ~in_working_set(slots) & (Gp > params.dep_tol * pn)
        t_row = jnp.where(cand, jnp.maximum(-gx, 0.0) / jnp.where(cand, Gp, 1.0), jnp.inf)
        j_blk = jnp.argmin(t_row)
        t_blk = t_row[j_blk]
        t = _line_search(-dec, Ap @ Ap + eps * (p @ p), sx, Dp, t_blk)
        blocked = jnp.isfinite(t_blk) & (t >= t_blk)
        free = slots < 0
        j_free = jnp.argmax(free)
        step = ~stationary & finite

        x_new = jnp.where(step, x + t * p, x)
        ts = jnp.where(step, t, 0.0)
        phi_new = 0.5 * (jnp.sum((r + ts * Ap) ** 2) + jnp.sum(jnp.maximum(sx + ts * Dp, 0.0) ** 2))
        stall = step & ~blocked & (phi - phi_new <= floor)
        slots_add = jnp.where(blocked & free[j_free], slots.at[j_free].set(j_blk.astype(slots.dtype)), slots)
        slots_drop = slots.at[j_drop].set(-1)
        slots_new = jnp.where(drop, slots_drop, jnp.where(step, slots_add, slots))
        full = step & blocked & ~free[j_free]          # more active rows than slots: cannot happen in exact arithmetic
        # Cycling: returning, at the same x, to a working set already tried there. Exact
        # arithmetic rules it out; at a degenerate vertex the rounded multipliers' signs do it
        # (zero-length steps: add row a, drop b, add b, drop a, ...), and the loop then runs to
        # max_iter, holding a whole vmapped batch with it. It ends the level at x (feasible,
        # status 1, as at the bound).
        added = ~drop & step & blocked & free[j_free]
        key = st.key + jnp.where(added, _row_hash(j_blk), 0) - jnp.where(drop, _row_hash(slots[j_drop]), 0)
        moved = ts > 0
        cycle = (drop | added) & ~moved & jnp.any(st.seen == key)
        seen = jnp.where(moved, jnp.zeros_like(st.seen), st.seen)
        seen = jnp.concatenate([key[None], seen[:-1]])
        done = ~finite | (stationary & ~drop) | full | cycle
        # Rows held with a (near-)zero multiplier are not needed at this x; carried into the next
        # solve's jump they would be forced tight there (docs/hqp.md, "Warm start").
        strong = occ & (lam_m > lam_thr)
        status = jnp.where(~finite | full, STATUS_NUMERICAL, jnp.where(cycle, STATUS_MAX_ITER, st.status))
        return LevelState(x_new, slots_new, st.it + 1, done, status, stall & ~drop, key, seen, strong,
                          None if F is None else (F, slots, soft))

    key0 = _set_hash(slots)
    seen0 = jnp.zeros(CYCLE_MEMORY, jnp.uint32).at[0].set(key0)
    st = LevelState(x, slots, jnp.zeros((), jnp.int32), jnp.zeros((), bool), jnp.zeros((), jnp.int32),
                    jnp.zeros((), bool), key0, seen0, slots >= 0, cache)
    if params.batch_axis is not None and params.batch_stop > 0.0:
        st = _batch_while(cond, body, st, params.batch_axis, params.batch_stop, weight)
    else:
        st = jax.lax.while_loop(cond, body, st)
    status = jnp.where(st.done, st.status, STATUS_MAX_ITER)
    return st.x, st.slots, st.it, status, st.strong


CYCLE_MEMORY = 8  # working sets remembered at one x: detects cycles of up to this period


def _row_hash(row):
    """uint32 mix of a row index (murmur3's finaliser); a set's hash is the sum (mod 2^32) of its
    rows', so adding or dropping one row updates it in O(1), with no reduction in the iteration."""
    h = jnp.asarray(row).astype(jnp.uint32) + jnp.uint32(0x9E3779B9)
    h = (h ^ (h >> 16)) * jnp.uint32(0x85EBCA6B)
    h = (h ^ (h >> 13)) * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def _set_hash(slots):
    """() uint32: an order-independent hash of the set of rows in ``slots`` (-1 = empty), offset
    by 1 so that the empty set differs from the 0 of an unused memory entry."""
    h = jnp.where(slots >= 0, _row_hash(jnp.maximum(slots, 0)), 0)
    return jnp.sum(h, dtype=jnp.uint32) + jnp.uint32(1)


def _batch_while(cond, body, st, axis, stop, weight=None):
    """``lax.while_loop(cond, body, st)`` for one member of a batch vmapped over ``axis``, except
    that the loop ends for the whole batch once at most ``floor(stop * n)`` of the ``n`` counted
    members (``weight``; None: all) still satisfy ``cond``. Uncounted members run while a counted
    one does. The predicate is the same for every member (a ``psum``), so each member's body
    applies only while its own ``cond`` holds: what ``vmap`` of a while loop does itself."""
    w = jnp.ones((), jnp.int32) if weight is None else jnp.asarray(weight).astype(jnp.int32)
    allowed = jnp.floor(stop * jax.lax.psum(w, axis)).astype(jnp.int32)

    def go(st):
        return jax.lax.psum(cond(st).astype(jnp.int32) * w, axis) > allowed

    def step(st):
        run = cond(st)
        new = body(st)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(run, a, b), new, st)

    return jax.lax.while_loop(go, step, st)
