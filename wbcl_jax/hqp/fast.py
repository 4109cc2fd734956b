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
    feas_tol, stat_tol, rank_floor = check_tolerances(dtype)
    eps = jnp.finfo(dtype).eps
    thr = max(rank_tol * rank_tol, 100.0 * float(eps), rank_floor)
    x = jnp.zeros(nx, dtype)
    N = jnp.eye(nx, dtype=dtype)
    Ns = []
    rank = jnp.zeros((), jnp.int32)
    eq_levels = [k for k in range(L) if neqs is None or neqs[k] > 0]
    for k in range(L):  # static, L <= a handful
        Ak, bk = A[k], b[k]
        Ns.append(N)
        if k not in eq_levels:
            continue
        B = Ak @ N                                          # (me, nx), rows in the free space
        lam, V = jnp.linalg.eigh(B @ B.T)
        # Relative to the rows' own scale before projection (as Gram-Schmidt's per-row test), not
        # to lam's maximum: a level fixed entirely by the levels above has only rounding left.
        scale = jnp.max(jnp.sum(Ak * Ak, axis=-1))
        keep = lam > thr * jnp.maximum(scale, jnp.finfo(dtype).tiny)
        inv = jnp.where(keep, 1.0 / jnp.where(keep, lam, 1.0), 0.0)
        # pinv(B) = B^T V diag(inv) V^T; N B^T = B^T since N is the projector B was formed with.
        P = B.T @ (V * inv) @ V.T                           # (nx, me)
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
        w = A[k] @ x - b[k]
        g = Ns[k] @ (A[k].T @ w)
        an = jnp.linalg.norm(A[k])
        scale = an * (an * xn + jnp.linalg.norm(b[k])) + jnp.finfo(dtype).tiny
        stationary = stationary & (jnp.linalg.norm(g) <= stat_tol * scale)
    # Minimum norm: nothing left in the remaining free space.
    minimal = jnp.linalg.norm(N @ x) <= stat_tol * (xn + jnp.finfo(dtype).tiny)
    ok = feasible & stationary & minimal & jnp.all(jnp.isfinite(x))
    return x, ok, rank
