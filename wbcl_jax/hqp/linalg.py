"""Small dense kernels the cascade is built from: Cholesky solves and a rank-revealing
Gram-Schmidt for the row space of the held equalities. No SVD, no QR (both are slow batched
on GPUs, see ../shared/FACTS.md); everything is matmuls, Cholesky and short loops."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular


def cho_solve(L, B):
    """Solve (L L^T) X = B for lower-triangular L."""
    Y = solve_triangular(L, B, lower=True)
    return solve_triangular(L, Y, lower=True, trans=1)


def _gs_step(i, carry, rows, mask, tau):
    Q, rank, kept = carry
    nx = Q.shape[0]
    tiny = jnp.finfo(Q.dtype).tiny
    a = rows[i]
    na = jnp.linalg.norm(a)
    r = a - Q @ (Q.T @ a)
    r = r - Q @ (Q.T @ r)
    nr = jnp.linalg.norm(r)
    keep = mask[i] & (nr > tau * na) & (na > tiny) & (rank < nx)
    col = r / jnp.maximum(nr, tiny)
    Qn = jax.lax.dynamic_update_slice(Q, col[:, None], (jnp.zeros((), rank.dtype), jnp.minimum(rank, nx - 1)))
    Q = jnp.where(keep, Qn, Q)
    return Q, rank + keep.astype(rank.dtype), kept.at[i].set(keep)


def append_rows(Q, rank, rows, mask, tau, upto=None):
    """Grow the orthonormal basis ``Q`` (nx, nx; columns ``>= rank`` are zero) of a row space by
    ``rows`` (m, nx) where ``mask``. Returns ``(Q, rank, kept)``.

    Classical Gram-Schmidt applied twice ("twice is enough") per row, so the basis stays
    orthonormal to working precision in float32 too. A row whose component outside the current
    span is below ``tau`` times its own norm is dependent and dropped: that is the rank decision,
    relative to the row's scale, so duplicated rows, rows already fixed by higher levels and zero
    rows all fall out here.
    """
    init = (Q, rank, jnp.zeros(rows.shape[0], bool))
    # Only up to the last row that is switched on: padded and masked rows cost nothing (on the
    # GPU every step is ~10 sequential kernels; under vmap the batch runs to its longest member).
    idx = jnp.arange(rows.shape[0], dtype=jnp.int32)
    n = jnp.max(jnp.where(mask, idx + 1, 0), initial=0) if upto is None else upto
    return jax.lax.fori_loop(0, n, lambda i, c: _gs_step(i, c, rows, mask, tau), init)


def eqp_step(H, g, N, C, occ, dh, eps=0.0, sweeps=2):
    """Step of the equality-constrained sub-problem of an active-set iteration.

    minimise 1/2 p^T H p + g^T p  s.t.  p in null(E) (projector ``N``),  C p = dh on occupied
    slots ``occ``. The rows of ``C`` are independent inside null(E) by construction of the
    active set, so their Gram matrix (padded with ones on empty slots) is SPD and one Cholesky
    gives the projector P onto null(E) and null(C). The reduced Hessian P H P is made SPD on the
    complement by adding (I - P), which leaves the solution unchanged (it lives in range(P)).

    Returns the step, the multipliers of the slots (for ``min f s.t. C x <= h``: >= 0 at an
    optimum), the smallest pivot of the Gram factor (an independence check for warm starts) and
    the projected gradient P g.

    The same as ``eqp_solve(eqp_factor(H, N, C, occ), H, g, occ, dh, eps, sweeps)``: the factor
    depends only on (H, N, the working rows), so a caller whose working set and Hessian did not
    change since the last step can keep it and pay only the solve.
    """
    return eqp_solve(eqp_factor(H, N, C, occ), H, g, occ, dh, eps, sweeps)


class EQPFactor(NamedTuple):
    """What ``eqp_step`` factorises: the projector ``P`` onto null(E) and null(C), ``GCt`` =
    Gram^{-1} Ct (slots x nx), the Cholesky factor ``Lk`` of P H P + (I - P), and the smallest
    pivot ``piv`` of the working rows' Gram factor."""

    P: jnp.ndarray
    GCt: jnp.ndarray
    Lk: jnp.ndarray
    piv: jnp.ndarray


def eqp_factor(H, N, C, occ) -> EQPFactor:
    """The factorisations of ``eqp_step`` (everything that does not depend on g or dh)."""
    nx = H.shape[0]
    eye = jnp.eye(nx, dtype=H.dtype)
    ns = C.shape[0]
    Ct = (C * occ[:, None]) @ N
    # Orthonormal basis of the working rows by CholeskyQR2: Ct^T = U (L L2)^T with U orthonormal.
    # The second pass restores orthogonality lost to the Gram's squared condition number, which
    # float32 needs when working rows are nearly dependent.
    tiny_reg = 1e2 * jnp.finfo(H.dtype).eps * jnp.eye(ns, dtype=H.dtype)
    gram = Ct @ Ct.T + jnp.diag(1.0 - occ) + tiny_reg
    Lg = jnp.linalg.cholesky(gram)
    U1 = solve_triangular(Lg, Ct, lower=True).T * occ[None, :]            # (nx, ns)
    L2 = jnp.linalg.cholesky(U1.T @ U1 + jnp.diag(1.0 - occ) + tiny_reg)
    U = solve_triangular(L2, U1.T, lower=True).T * occ[None, :]
    P = N - U @ U.T
    P = 0.5 * (P + P.T)
    R = Lg @ L2                                                            # Ct = R U^T on occupied slots
    # Gram^{-1} Ct = R^{-T} U^T
    GCt = solve_triangular(R, U.T, lower=True, trans=1)
    K = P @ H @ P + (eye - P)
    Lk = jnp.linalg.cholesky(K)
    return EQPFactor(P, GCt, Lk, jnp.min(jnp.diag(Lg)))


def eqp_solve(F: EQPFactor, H, g, occ, dh, eps=0.0, sweeps=2):
    """``eqp_step`` on a factor from ``eqp_factor`` (same H, N and working rows)."""
    P, GCt, Lk = F.P, F.GCt, F.Lk
    ph = GCt.T @ (dh * occ)                      # min-norm step onto the slot targets
    rhs = -(P @ (g + H @ ph))
    py = cho_solve(Lk, rhs[:, None])[:, 0]
    # Iterative refinement towards the unregularised step (H - eps I), reusing the factor: each
    # sweep shrinks the proximal bias by eps / (sigma^2 + eps) along every direction.
    def sweep(_, py):
        # rhs - (P (H - eps I) py + (I - P) py), with one product by P
        res = rhs - (P @ ((H @ py) - (eps + 1.0) * py) + py)
        return py + cho_solve(Lk, res[:, None])[:, 0]
    py = jax.lax.fori_loop(0, sweeps, sweep, py)
    py = P @ py                                  # drop rounding outside range(P)
    p = ph + py
    lam = -(GCt @ (H @ p + g))
    return p, lam, F.piv, P @ g
