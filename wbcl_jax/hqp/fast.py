"""The equality-only cascade: a closed-form fast path that is exact whenever no inequality binds.

If ``x_eq``, the minimum-norm point of the hierarchy with every inequality row removed, satisfies
every inequality row of every level, it is the HQP solution: by induction over the levels, each
level's optimal set with inequalities is the equality-only optimal set intersected with the
inequalities (``x_eq`` attains the equality-only optimum, with zero slacks, inside the smaller
set), and the minimum-norm point of a superset that lies in the subset is the subset's
minimum-norm point. So the fast path needs no active set and no iterations: per level one Gram
matrix, one small symmetric eigendecomposition (m x m, m = that level's equality rows, <= 32 so
the GPU's batched Jacobi kernel applies), and a few products. Its answer is *checked* (finite,
every inequality row met, every level stationary in the null space of the levels above, the final
point orthogonal to the remaining freedom); when the check fails the caller runs the full solver.

Rank decisions are made on the eigenvalues of ``B B^T`` (``B`` = the level's rows projected into
the remaining null space) relative to the largest squared row norm of the level before projection:
squared, so the threshold is ``max(rank_tol^2, 100 eps)``. A row that the full solver's Gram-Schmidt would keep with a relative
component between ``rank_tol`` and ``sqrt(100 eps)`` is dropped here; the stationarity check
then fails if that row mattered, and the full solver decides.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def check_tolerances(dtype):
    """(feasibility, stationarity, rank) relative tolerances for the fast path by precision."""
    if jnp.dtype(dtype) == jnp.float64:
        return 1e-9, 1e-8, 1e-18
    return 2e-5, 2e-3, 1e-10


def equality_cascade(A, b, D, f, im, rank_tol: float, neqs=None):
    """Padded, masked stack (A (L, me, nx) with masked rows zeroed, b (L, me), D (L, mi, nx),
    f (L, mi), im (L, mi) bool). Returns ``(x, ok, rank)``: the minimum-norm equality-cascade
    point, whether it passed the checks (so it is the HQP solution), and the held rank.
    ``neqs`` (static, per level): the real equality-row counts; levels with none are skipped."""
    L, me, nx = A.shape
    dtype = A.dtype
    feas_tol, stat_tol, _ = check_tolerances(dtype)
    x = jnp.zeros(nx, dtype)
    N = jnp.eye(nx, dtype=dtype)
    Ns = []
    rank = jnp.zeros((), jnp.int32)
    eq_levels = [k for k in range(L) if neqs is None or neqs[k] > 0]
    # Each level's own rows only (static slices): padding rows add nothing but size to the Gram's
    # eigh and the products (measured on the CPU deploy tick: no time change, docs/deploy.md).
    rows = [(A[k], b[k]) if neqs is None else (A[k, :neqs[k]], b[k, :neqs[k]]) for k in range(L)]
    for k in range(L):  # static, L <= a handful
        Ak, bk = rows[k]
        Ns.append(N)
        if k not in eq_levels:
            continue
        P, B, keep = _row_pinv(N, Ak, rank_tol, dtype)
        for _ in range(2):  # the second sweep refines x against the rounding of the first
            x = x + P @ (bk - Ak @ x)
        N = N - P @ B
        N = 0.5 * (N + N.T)
        rank = rank + jnp.sum(keep).astype(jnp.int32)
    x = x - N @ x                                           # minimum norm over the remaining freedom

    # Checks. Every inequality row met (relative to the row's scale at x):
    Dx = jnp.einsum("lmn,n->lm", D, x)
    dn = jnp.linalg.norm(D, axis=-1)
    xn = jnp.linalg.norm(x)
    feasible = jnp.all(~im | (Dx - f <= feas_tol * (1.0 + jnp.abs(f) + dn * xn)))
    # Every level stationary in the null space of the levels above: N_k A_k^T (A_k x - b_k) = 0.
    stationary = jnp.array(True)
    for k in eq_levels:
        Ak, bk = rows[k]
        w = Ak @ x - bk
        g = Ns[k] @ (Ak.T @ w)
        an = jnp.linalg.norm(Ak)
        scale = an * (an * xn + jnp.linalg.norm(bk)) + jnp.finfo(dtype).tiny
        stationary = stationary & (jnp.linalg.norm(g) <= stat_tol * scale)
    # Minimum norm: nothing left in the remaining free space.
    minimal = jnp.linalg.norm(N @ x) <= stat_tol * (xn + jnp.finfo(dtype).tiny)
    ok = feasible & stationary & minimal & jnp.all(jnp.isfinite(x))
    return x, ok, rank


def _row_pinv(N, Ak, rank_tol, dtype):
    """``(P, B, keep)``: ``B = Ak N`` (the rows in the free space), ``P = pinv(B)`` from one
    ``eigh`` of ``B B^T``, ``keep`` the eigen-directions held as independent."""
    _, _, rank_floor = check_tolerances(dtype)
    thr = max(rank_tol * rank_tol, 100.0 * float(jnp.finfo(dtype).eps), rank_floor)
    B = Ak @ N                                              # (me, nx)
    lam, V = jnp.linalg.eigh(B @ B.T)
    # Relative to the rows' own scale before projection (as Gram-Schmidt's per-row test), not
    # to lam's maximum: a level fixed entirely by the levels above has only rounding left.
    scale = jnp.max(jnp.sum(Ak * Ak, axis=-1))
    keep = lam > thr * jnp.maximum(scale, jnp.finfo(dtype).tiny)
    inv = jnp.where(keep, 1.0 / jnp.where(keep, lam, 1.0), 0.0)
    # pinv(B) = B^T V diag(inv) V^T; N B^T = B^T since N is the projector B was formed with.
    return B.T @ (V * inv) @ V.T, B, keep                  # P: (nx, me)


SWEEPS = 2  # refinement sweeps of each primal-dual step (eqp_solve)


def _project_out(N, Ak, rank_tol, dtype):
    """Projector update of the equality cascade: ``N`` minus the span of ``Ak N``."""
    P, B, keep = _row_pinv(N, Ak, rank_tol, dtype)
    N = N - P @ B
    return 0.5 * (N + N.T), jnp.sum(keep).astype(jnp.int32)


def guessed_cascade(A, b, D, f, im, rank_tol: float, params, iters: int, guess=None, neqs=None):
    """Checked primal-dual active-set cascade: exact where it answers, with binding inequalities.

    Per level (and for the minimum-norm level) ``iters`` primal-dual active-set (PDAS) steps, all
    dense and batched, no per-row loops: solve the level's equality-constrained sub-problem with
    a guessed working set W (hard rows of the levels above held at their bound) and hinge pattern
    S (own rows counted as violated), then W <- {held rows with multiplier >= 0} + {hard rows
    violated}, S <- {own rows violated}. The last step is then *checked* against the level's KKT
    conditions, which for a convex level are sufficient: every hard row outside W met, every
    multiplier of W non-negative, W independent (Gram pivot), S consistent (rows in S at or above
    their bound, the others at or below), and the projected gradient zero. A level that passes
    has the unique optimal slacks, so freezing them is what the active-set cascade does; a stack
    whose every level passes is the HQP solution (to the tolerances). Otherwise ``ok`` is false
    and the caller runs the active-set cascade.

    ``guess``: optional ``(working (L + 1, L mi), violated (L, mi))`` from a previous solve (the
    warm start); without it each level starts from the rows held by the level above plus the
    rows that level counted as violated (they are frozen at their bound and lower levels tend to
    push on them). Returns ``(x, ok, rank, working, violated)``.
    """
    from .linalg import eqp_factor, eqp_solve   # local: linalg imports nothing from here

    L, me, nx = A.shape
    mi = D.shape[1]
    dtype = A.dtype
    tiny = jnp.finfo(dtype).tiny
    feas_tol, stat_tol, _ = check_tolerances(dtype)
    lam_tol = params.lam_tol
    piv_min = max(1e-3, 30.0 * math.sqrt(1e2 * float(jnp.finfo(dtype).eps)))
    dn = jnp.linalg.norm(D, axis=-1)                                   # (L, mi)
    hard_ok = (im & (dn > 0)).reshape(L * mi)
    G = (D / jnp.where(dn > 0, dn, 1.0)[..., None]).reshape(L * mi, nx)
    ns = nx
    level_of = jnp.repeat(jnp.arange(L), mi)
    if guess is not None:
        g_work, g_vio = guess
    x = jnp.zeros(nx, dtype)
    N = jnp.eye(nx, dtype=dtype)
    h = jnp.zeros(L * mi, dtype)
    rank = jnp.zeros((), jnp.int32)
    ok = jnp.array(True)
    W = jnp.zeros(L * mi, bool)
    works, vios = [], []

    def pdas(x, N, W, S, M, t, hmask, eps, n_own):
        """``iters`` PDAS steps on min 1/2 |M x - t|^2 (first ``M.shape[0] - n_own`` rows always,
        the last ``n_own`` only where S) s.t. x in x + null(N's complement), G_W x = h_W."""
        for it in range(iters):
            W = W & hmask
            slots = jnp.nonzero(W, size=ns, fill_value=-1)[0].astype(jnp.int32)
            occ = slots >= 0
            W_used = jnp.zeros(L * mi, bool).at[jnp.maximum(slots, 0)].max(occ)
            wts = jnp.concatenate([jnp.ones(M.shape[0] - n_own, dtype), S.astype(dtype)])
            H = (M * wts[:, None]).T @ M + eps * jnp.eye(nx, dtype=dtype)
            C = G[jnp.maximum(slots, 0)]
            F = eqp_factor(H, N, C, occ)
            zx = M @ x - t
            g = M.T @ (zx * wts)
            dh = (h - G @ x)[jnp.maximum(slots, 0)]
            p, lam, piv, _ = eqp_solve(F, H, g, occ, dh, eps, sweeps=SWEEPS)
            x_new = x + p
            gnorm = jnp.linalg.norm(g)
            lam_full = jnp.zeros(L * mi, dtype).at[jnp.maximum(slots, 0)].add(jnp.where(occ, lam, 0.0))
            gap = G @ x_new - h
            xn = jnp.linalg.norm(x_new)
            viol = hmask & ~W_used & (gap > feas_tol * (1.0 + jnp.abs(h) + xn))
            keep_W = W_used & (lam_full >= -lam_tol * (1.0 + gnorm))
            r_own = (M @ x_new - t)[M.shape[0] - n_own:]
            if it == iters - 1:
                # KKT of the sub-problem just solved, at its solution.
                g_new = M.T @ ((M @ x_new - t) * wts)
                Mn = jnp.sqrt(jnp.sum(M * M))
                scale = Mn * (Mn * xn + jnp.linalg.norm(t)) + tiny
                rs = feas_tol * (1.0 + jnp.abs(t[M.shape[0] - n_own:]) + Mn * xn)
                passed = (
                    jnp.all(jnp.isfinite(x_new))
                    & ~jnp.any(viol)
                    & jnp.all(keep_W == W_used)
                    & ((piv > piv_min) | ~jnp.any(occ))
                    & jnp.all(jnp.where(S, r_own >= -rs, r_own <= rs))
                    & (jnp.linalg.norm(F.P @ g_new) <= stat_tol * scale)
                )
                return x_new, W_used, S, passed
            x, W, S = x_new, independent(keep_W | viol, N), (S if n_own == 0 else r_own > 0)
        raise AssertionError("iters >= 1")

    def independent(W, N):
        # Rows the held equalities imply (no component left in their null space) cannot be
        # held: their Gram pivot would be rounding, and the projector built on it garbage.
        return W & (jnp.linalg.norm(G @ N, axis=-1) > max(rank_tol, 1e3 * float(jnp.finfo(dtype).eps)))

    eq_levels = [k for k in range(L) if neqs is None or neqs[k] > 0]
    records = []
    for k in range(L):  # static
        hmask = hard_ok & (level_of < k)
        own = im[k]
        Sk = own & (D[k] @ x - f[k] > 0)
        if guess is not None:
            W = W | (g_work[k] & hmask)
            Sk = Sk | (g_vio[k] & own)
        M = jnp.concatenate([A[k], D[k]])
        t = jnp.concatenate([b[k], f[k]])
        lmax = jnp.sum(M * M)                   # trace of M^T M: bounds lambda_max within a factor nx
        eps = params.reg * jnp.where(lmax > 0, lmax, 1.0) / nx
        x, W, Sk, passed = pdas(x, N, W, Sk, M, t, hmask, eps, mi)
        ok = ok & passed
        records.append((A[k] @ x - b[k], jnp.linalg.norm(x)))
        works.append(W)
        vios.append(Sk & own)
        v = jnp.where(own, jnp.maximum(D[k] @ x - f[k], 0.0), 0.0)
        hk = jnp.where(hard_ok[k * mi:(k + 1) * mi], (f[k] + v) / jnp.where(dn[k] > 0, dn[k], 1.0), 0.0)
        h = jax.lax.dynamic_update_slice(h, hk, (k * mi,))
        # This level's violated rows now sit at their frozen bound: lower levels tend to hold them.
        W = W | jnp.zeros(L * mi, bool).at[k * mi + jnp.arange(mi)].set(Sk & hard_ok[k * mi:(k + 1) * mi])
        if k in eq_levels:
            N, rk = _project_out(N, A[k], rank_tol, dtype)
            rank = rank + rk
        W = independent(W, N)
    # Minimum-norm level: min |x|^2 over the optimal set.
    hmask = hard_ok
    if guess is not None:
        W = W | (g_work[L] & hmask)
    I = jnp.eye(nx, dtype=dtype)
    x, W, _, passed = pdas(x, N, W, jnp.zeros(0, bool), I, jnp.zeros(nx, dtype), hmask,
                           jnp.zeros((), dtype), 0)
    ok = ok & passed
    works.append(W)
    # Lower levels moved x only where the levels above allow: every equality residual is what its
    # level left and every frozen bound holds (a guard against a projector spoilt by rounding).
    xn = jnp.linalg.norm(x)
    for k, (wk, xk) in enumerate(records):
        an = jnp.sqrt(jnp.sum(A[k] * A[k]))
        # feas_tol, not stat_tol: a direction the eigen-rank test dropped but the level does fix
        # (weakly) shows up here as a residual change far above rounding.
        ok = ok & (jnp.linalg.norm(A[k] @ x - b[k] - wk) <= feas_tol * (1.0 + an * jnp.maximum(xn, xk)))
    gap = G @ x - h
    ok = ok & jnp.all(~hard_ok | (gap <= feas_tol * (1.0 + jnp.abs(h) + xn))) & jnp.all(jnp.isfinite(x))
    return x, ok, rank, jnp.stack(works), jnp.stack(vios)
