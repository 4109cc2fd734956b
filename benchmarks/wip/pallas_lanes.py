"""Prototypes, not used by the package: batched small Cholesky and triangular solves as Pallas kernels with
the batch across a program's lanes (``LANES`` matrices a program, one matrix a thread), the arithmetic
unrolled at trace time into straight-line scalar code.

Why: cuSolver's batched ``potrf`` and cuBLAS's batched ``trsm`` cost ~170 us net a call at 4096 matrices of
36 x 36 on an H200 (docs/benchmarks.md, "Where the follower's GPU time goes"), for ~64 MFLOP of work, and the
first Pallas prototype (``pallas_chol.py``, one program a matrix, masked 64 x 64 tiles) was slower still.
Here no lane talks to another: no reductions across threads, no padding of the matrix size, the matrices read
in their (batch, n, n) layout. ``interpret=True`` runs them on the CPU.

Measured (docs/benchmarks.md, session 41): the unrolled kernels do not finish compiling at n = 36 within minutes;
``cho_solve_vec_rows`` (rows as tiles, loops not unrolled) compiles, but is slower than cuBLAS on an H200.
"""
import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

LANES = 32


def _params(lanes, interpret):
    # One warp per 32 lanes: each thread owns one matrix.
    return None if interpret else pltriton.CompilerParams(num_warps=max(1, lanes // 32), num_stages=1)


def _pad_batch(x, lanes, identity):
    """(batch rounded up to ``lanes``, ...) copy of x; padded matrices are the identity (finite factors)."""
    B = x.shape[0]
    Bp = -(-B // lanes) * lanes
    if Bp == B:
        return x
    fill = jnp.broadcast_to(jnp.eye(x.shape[1], x.shape[2], dtype=x.dtype) if identity else jnp.zeros(x.shape[1:], x.dtype),
                            (Bp - B,) + x.shape[1:])
    return jnp.concatenate([x, fill], axis=0)


def _chol_kernel(a_ref, o_ref, *, n):
    # Cholesky-Crout, column by column; every entry a (LANES,) vector, one matrix per lane.
    L = {}
    for j in range(n):
        s = a_ref[:, j, j]
        for k in range(j):
            s = s - L[j, k] * L[j, k]
        d = jnp.sqrt(s)  # NaN where not positive definite, as jnp.linalg.cholesky
        L[j, j] = d
        r = 1.0 / d
        for i in range(j + 1, n):
            s = 0.5 * (a_ref[:, i, j] + a_ref[:, j, i])  # jnp.linalg.cholesky symmetrises its input
            for k in range(j):
                s = s - L[i, k] * L[j, k]
            L[i, j] = s * r
    zero = jnp.zeros_like(L[0, 0])
    for i in range(n):
        for j in range(n):
            o_ref[:, i, j] = L[i, j] if j <= i else zero


def cholesky(A, interpret=False, lanes=LANES):
    """Lower Cholesky factors of a (batch, n, n) stack."""
    B, n, _ = A.shape
    Ap = _pad_batch(A, lanes, identity=True)
    spec = pl.BlockSpec((lanes, n, n), lambda b: (b, 0, 0))
    L = pl.pallas_call(functools.partial(_chol_kernel, n=n), grid=(Ap.shape[0] // lanes,), in_specs=[spec],
                       out_specs=spec, out_shape=jax.ShapeDtypeStruct(Ap.shape, A.dtype), interpret=interpret,
                       compiler_params=_params(lanes, interpret))(Ap)
    return L[:B]


def _trsm_kernel(l_ref, b_ref, o_ref, *, n, m, trans):
    # L (lower) read once; then each right-hand column by forward (L x = b) or back (L^T x = b) substitution.
    L = {(i, k): l_ref[:, i, k] for i in range(n) for k in range(i + 1)}
    inv = {i: 1.0 / L[i, i] for i in range(n)}
    for c in range(m):
        x = {}
        order = range(n) if not trans else range(n - 1, -1, -1)
        for i in order:
            s = b_ref[:, i, c]
            ks = range(i) if not trans else range(i + 1, n)
            for k in ks:
                s = s - (L[i, k] if not trans else L[k, i]) * x[k]
            x[i] = s * inv[i]
        for i in range(n):
            o_ref[:, i, c] = x[i]


def solve_lower(L, Bm, trans=False, interpret=False, lanes=LANES):
    """L^{-1} B (``trans``: L^{-T} B) for (batch, n, n) lower L and (batch, n, m) B."""
    Bn, n, _ = L.shape
    m = Bm.shape[-1]
    Lp, Bp = _pad_batch(L, lanes, identity=True), _pad_batch(Bm, lanes, identity=False)
    X = pl.pallas_call(functools.partial(_trsm_kernel, n=n, m=m, trans=trans), grid=(Lp.shape[0] // lanes,),
                       in_specs=[pl.BlockSpec((lanes, n, n), lambda b: (b, 0, 0)),
                                 pl.BlockSpec((lanes, n, m), lambda b: (b, 0, 0))],
                       out_specs=pl.BlockSpec((lanes, n, m), lambda b: (b, 0, 0)),
                       out_shape=jax.ShapeDtypeStruct(Bp.shape, L.dtype), interpret=interpret,
                       compiler_params=_params(lanes, interpret))(Lp, Bp)
    return X[:Bn]


def _cho_solve_vec_kernel(l_ref, b_ref, o_ref, *, n):
    # (L L^T) x = b for one right-hand vector: both substitutions in one kernel, y kept in registers.
    L = {(i, k): l_ref[:, i, k] for i in range(n) for k in range(i + 1)}
    inv = {i: 1.0 / L[i, i] for i in range(n)}
    y = {}
    for i in range(n):
        s = b_ref[:, i]
        for k in range(i):
            s = s - L[i, k] * y[k]
        y[i] = s * inv[i]
    x = {}
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k, i] * x[k]
        x[i] = s * inv[i]
    for i in range(n):
        o_ref[:, i] = x[i]


def cho_solve_vec(L, b, interpret=False, lanes=LANES):
    """(L L^T)^{-1} b for (batch, n, n) lower L and (batch, n) b."""
    Bn, n, _ = L.shape
    x = _vector_call(functools.partial(_cho_solve_vec_kernel, n=n), L, b, lanes, interpret)
    return x[:Bn]


def _vector_call(kernel, L, b, lanes, interpret):
    """``kernel`` over (batch, n, w) factors and (batch, w) vectors, the batch padded to ``lanes`` (identity factors)."""
    Lp = _pad_batch(L, lanes, identity=True)
    bp = _pad_batch(b[..., None], lanes, identity=False)[..., 0]
    w = bp.shape[1]
    return pl.pallas_call(kernel, grid=(Lp.shape[0] // lanes,),
                          in_specs=[pl.BlockSpec((lanes,) + Lp.shape[1:], lambda i: (i, 0, 0)),
                                    pl.BlockSpec((lanes, w), lambda i: (i, 0))],
                          out_specs=pl.BlockSpec((lanes, w), lambda i: (i, 0)),
                          out_shape=jax.ShapeDtypeStruct(bp.shape, L.dtype), interpret=interpret,
                          compiler_params=_params(lanes, interpret))(Lp, bp)


def _cho_solve_rows_kernel(l_ref, b_ref, o_ref, *, n):
    # The same with each matrix row as one (LANES, NP) tile: n row loads a substitution, no unrolling.
    lanes, NP = b_ref.shape
    col = jax.lax.broadcasted_iota(jnp.int32, (lanes, NP), 1)
    pick = lambda v, i: jnp.sum(jnp.where(col == i, v, 0.0), axis=1)  # v[:, i]

    def fwd(i, y):                       # L y = b: y_i = (b_i - L[i, :i] . y[:i]) / L_ii
        Li = l_ref[:, i, :]              # zero beyond column n (padded), y zero beyond i
        yi = (pick(b_ref[...], i) - jnp.sum(Li * y, axis=1)) / pick(Li, i)
        return jnp.where(col == i, yi[:, None], y)

    y = jax.lax.fori_loop(0, n, fwd, jnp.zeros((lanes, NP), b_ref.dtype))

    def bwd(t, c):                       # L^T x = y, right-looking: x_i = y_i / L_ii, then y -= x_i L[i, :i]
        y, x = c
        i = n - 1 - t
        Li = l_ref[:, i, :]
        xi = pick(y, i) / pick(Li, i)
        y = y - xi[:, None] * jnp.where(col < i, Li, 0.0)
        return y, jnp.where(col == i, xi[:, None], x)

    _, x = jax.lax.fori_loop(0, n, bwd, (y, jnp.zeros_like(y)))
    o_ref[...] = x


def cho_solve_vec_rows(L, b, interpret=False, lanes=LANES):
    """``cho_solve_vec`` with the rows as tiles (L padded to a power-of-two row length)."""
    Bn, n, _ = L.shape
    NP = max(16, 1 << (n - 1).bit_length())
    x = _vector_call(functools.partial(_cho_solve_rows_kernel, n=n), jnp.pad(L, ((0, 0), (0, 0), (0, NP - n))),
                     jnp.pad(b, ((0, 0), (0, NP - n))), lanes, interpret)
    return x[:Bn, :n]


def check(B=40, n=12, m=5, interpret=True):
    """Largest differences from jax's own kernels (interpret mode on the CPU)."""
    from jax.scipy.linalg import cho_solve, solve_triangular

    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    M = jax.random.normal(k1, (B, n, n)) / jnp.sqrt(n)
    S = M @ jnp.swapaxes(M, -1, -2) + jnp.eye(n)
    R = jax.random.normal(k2, (B, n, m))
    L = jnp.linalg.cholesky(S)
    ref_vec = cho_solve((L, True), R[..., :1])[..., 0]
    return dict(
        cholesky=float(jnp.max(jnp.abs(cholesky(S, interpret) - L))),
        trsm=float(jnp.max(jnp.abs(solve_lower(L, R, False, interpret) - solve_triangular(L, R, lower=True)))),
        trsm_t=float(jnp.max(jnp.abs(solve_lower(L, R, True, interpret) - solve_triangular(L, R, lower=True, trans=1)))),
        cho_solve_vec=float(jnp.max(jnp.abs(cho_solve_vec(L, R[..., 0], interpret) - ref_vec))),
        cho_solve_vec_rows=float(jnp.max(jnp.abs(cho_solve_vec_rows(L, R[..., 0], interpret) - ref_vec))),
    )


if __name__ == "__main__":
    print(check())
