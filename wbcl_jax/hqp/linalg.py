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


def broadcast_unbatched(axis_size, in_batched, args):
    """The arguments of a ``custom_vmap`` rule with the unbatched ones broadcast to the batch."""
    return [a if bt else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)) for a, bt in zip(args, in_batched)]


def append_rows_block(Q, rank, rows, mask, tau):
    """``append_rows`` for a whole level at once: same ``(Q, rank)`` result (up to the basis
    chosen inside the new span), one ``eigh`` instead of one Gram-Schmidt step per row (on the
    GPU ~10 sequential kernels each). ``Q`` must have at least ``rank + rows.shape[0]`` columns
    (the cascade pads it to nx + m), so the new block never lands on held columns.

    Rows are scaled to unit norm (the span does not change) and projected out of span(Q); the
    directions of their Gram with eigenvalue above ``max(tau^2, 100 eps)`` are orthonormalised
    against Q and among themselves by two rounds of block Gram-Schmidt with CholeskyQR (BCGS2,
    "twice is enough", so float32 keeps Q orthonormal to working precision). The Gram squares
    each component, so its test resolves less than Gram-Schmidt's (float32: a component ratio of
    ~3.5e-3, not ``tau`` = 1e-3), and its best-fit span can spread such a component over several
    nearly dependent rows: if any live row keeps more than ``tau / 10`` of its norm outside the
    new span, the level is redone by Gram-Schmidt row by row from the held ``Q`` (``lax.cond``;
    under ``vmap`` decided once per batch, see ``_append_block``'s batching rule), so the rank
    decision is Gram-Schmidt's wherever the two could differ.
    """
    tau = jnp.asarray(tau, Q.dtype)
    return _append_block(Q, rank, rows, mask, tau)


def _orthonormal_block(Q, U, keep):
    """U's ``keep`` columns made orthonormal and orthogonal to Q's (one BCGS round)."""
    dtype = U.dtype
    U = U - Q @ (Q.T @ U)
    C = jnp.linalg.cholesky(U.T @ U + jnp.diag(jnp.where(keep, 0.0, 1.0).astype(dtype)))
    return solve_triangular(C, U.T, lower=True).T * keep


def _append_block_main(Q, rank, rows, mask, tau):
    dtype = Q.dtype
    tiny = jnp.finfo(dtype).tiny
    a = rows * mask[:, None]
    na = jnp.linalg.norm(a, axis=-1)
    an = a / jnp.where(na > tiny, na, 1.0)[:, None]
    B = an - (an @ Q) @ Q.T                                                 # (m, nx): outside span(Q)
    lam, V = jnp.linalg.eigh(B @ B.T)                                       # ascending: kept ones last
    lam, V = lam[::-1], V[:, ::-1]                                          # kept ones first
    keep = lam > jnp.maximum(tau * tau, 100.0 * jnp.finfo(dtype).eps)
    s = jnp.where(keep, jax.lax.rsqrt(jnp.where(keep, lam, 1.0)), 0.0)
    U = B.T @ (V * s)                                                       # (nx, m), ~orthonormal
    U = _orthonormal_block(Q, _orthonormal_block(Q, U, keep), keep)
    added = jnp.sum(keep).astype(rank.dtype)
    # Columns >= rank are zero: the block's zero (dropped) columns overwrite zeros.
    Q = jax.lax.dynamic_update_slice(Q, U.astype(dtype), (jnp.zeros((), rank.dtype), rank))
    # Rows not clearly inside the new span: the Gram's best-fit span can spread a component that
    # Gram-Schmidt would keep (above tau, in row order) over several nearly dependent rows, each
    # left with less than tau; a tenth of tau separates those from rounding (float32 ~1e-6).
    left = jnp.linalg.norm(an - (an @ Q) @ Q.T, axis=-1)
    need = jnp.any(mask & (na > tiny) & (left > 0.1 * tau))
    return Q, rank + added, need


def _append_rows_gs(Q, rank, rows, mask, tau):
    Q, rank, _ = append_rows(Q, rank, rows, mask, tau)
    return Q, rank


@jax.custom_batching.custom_vmap
def _append_block(Q, rank, rows, mask, tau):
    Qb, rb, need = _append_block_main(Q, rank, rows, mask, tau)
    with jax.named_scope("gs_completion"):  # benchmarks/profile_hqp.py counts this cond apart
        return jax.lax.cond(need, lambda: _append_rows_gs(Q, rank, rows, mask, tau), lambda: (Qb, rb))


@_append_block.def_vmap
def _append_block_vmap(axis_size, in_batched, Q, rank, rows, mask, tau):
    Q, rank, rows, mask, tau = broadcast_unbatched(axis_size, in_batched, (Q, rank, rows, mask, tau))
    Qb, rb, need = jax.vmap(_append_block_main)(Q, rank, rows, mask, tau)
    # One decision for the batch (a select would run the Gram-Schmidt loop for every problem);
    # the problems that did not need it keep the block's answer.
    def gs():
        Qg, rg = jax.vmap(_append_rows_gs)(Q, rank, rows, mask, tau)
        return jnp.where(need[:, None, None], Qg, Qb), jnp.where(need, rg, rb)
    with jax.named_scope("gs_completion"):
        out = jax.lax.cond(jnp.any(need), gs, lambda: (Qb, rb))
    return out, (True, True)
