"""Prototypes, not used by the package: a batched Cholesky and a lower triangular solve as Pallas kernels,
one Triton program per matrix (padded to a power of two with an identity block). Timed against cuSolver and
cuBLAS by ``benchmarks/bench_linalg_kernels.py`` (docs/benchmarks.md: slower at n = 36); ``interpret=True``
runs them on the CPU.
"""
import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl


def _padded(M, n, P, identity):
    """(batch, P, P) copy of the leading n x m block of M; with ``identity`` ones on the padded diagonal."""
    out = jnp.zeros((M.shape[0], P, P), M.dtype).at[:, :n, :M.shape[-1]].set(M)
    if identity:
        out = out + jnp.diag(jnp.where(jnp.arange(P) >= n, 1.0, 0.0)).astype(M.dtype)
    return out


def _chol_kernel(a_ref, o_ref, *, n):
    A = a_ref[...]
    P = A.shape[-1]
    ci = jax.lax.broadcasted_iota(jnp.int32, (P, P), 1)
    def step(k, c):
        A, L = c
        colmask = (ci == k)
        col = jnp.sum(jnp.where(colmask, A, 0.0), axis=1)          # A[:, k]
        rows = jax.lax.broadcasted_iota(jnp.int32, (P,), 0)
        akk = jnp.sum(jnp.where(rows == k, col, 0.0))
        l = jnp.where(rows >= k, col * jax.lax.rsqrt(akk), 0.0)
        L = L + jnp.where(colmask, l[:, None], 0.0)
        A = A - l[:, None] * l[None, :]
        return A, L
    _, L = jax.lax.fori_loop(0, n, step, (A, jnp.zeros_like(A)))
    o_ref[...] = L

def cholesky(A, interpret=False):
    B, n, _ = A.shape
    P = max(16, 1 << (n - 1).bit_length())
    Ap = _padded(A, n, P, identity=True)
    L = pl.pallas_call(functools.partial(_chol_kernel, n=n), grid=(B,),
        in_specs=[pl.BlockSpec((None, P, P), lambda b: (b, 0, 0))],
        out_specs=pl.BlockSpec((None, P, P), lambda b: (b, 0, 0)),
        out_shape=jax.ShapeDtypeStruct((B, P, P), A.dtype), interpret=interpret)(Ap)
    return L[:, :n, :n]

def _trsm_kernel(l_ref, b_ref, o_ref, *, n):
    """X = L^{-1} B by right-looking forward substitution (L lower, padded with identity)."""
    L = l_ref[...]
    B = b_ref[...]
    P = L.shape[-1]
    ci = jax.lax.broadcasted_iota(jnp.int32, (P, P), 1)
    ri = jax.lax.broadcasted_iota(jnp.int32, (P, P), 0)
    rows = jax.lax.broadcasted_iota(jnp.int32, (P,), 0)

    def step(k, c):
        B, X = c
        lcol = jnp.sum(jnp.where(ci == k, L, 0.0), axis=1)             # L[:, k]
        lkk = jnp.sum(jnp.where(rows == k, lcol, 0.0))
        bk = jnp.sum(jnp.where(ri == k, B, 0.0), axis=0) / lkk          # X[k, :]
        X = X + jnp.where(ri == k, bk[None, :], 0.0)
        B = B - jnp.where(rows > k, lcol, 0.0)[:, None] * bk[None, :]
        return B, X

    _, X = jax.lax.fori_loop(0, n, step, (B, jnp.zeros_like(B)))
    o_ref[...] = X


def solve_lower(L, B, interpret=False):
    """L^{-1} B for (batch, n, n) lower L and (batch, n, m) B, m <= padded n."""
    Bn, n, _ = L.shape
    m = B.shape[-1]
    P = max(16, 1 << (max(n, m) - 1).bit_length())
    Lp, Bp = _padded(L, n, P, identity=True), _padded(B, n, P, identity=False)
    spec = pl.BlockSpec((None, P, P), lambda b: (b, 0, 0))
    X = pl.pallas_call(functools.partial(_trsm_kernel, n=n), grid=(Bn,), in_specs=[spec, spec], out_specs=spec,
                       out_shape=jax.ShapeDtypeStruct((Bn, P, P), L.dtype), interpret=interpret)(Lp, Bp)
    return X[:, :n, :m]


if __name__ == "__main__":  # interpret-mode check against jax's own kernels
    from jax.scipy.linalg import solve_triangular

    M = jax.random.normal(jax.random.PRNGKey(0), (8, 36, 36))
    S = M @ jnp.swapaxes(M, -1, -2) + 36 * jnp.eye(36)
    L = jnp.linalg.cholesky(S)
    print(jnp.max(jnp.abs(cholesky(S, interpret=True) - L)),
          jnp.max(jnp.abs(solve_lower(L, M[:, :, :20], interpret=True) - solve_triangular(L, M[:, :, :20], lower=True))))
