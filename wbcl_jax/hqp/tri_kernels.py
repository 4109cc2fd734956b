"""Batched Cholesky solves with one right-hand vector as a Pallas kernel (the batched solver's option
``tri_kernel``; off by default, docs/hqp.md).

Under ``vmap`` on a GPU, ``jax.scipy.linalg.cho_solve`` with one right-hand column is two cuBLAS batched
triangular solves, each ~50 us at 4096 matrices of 36 x 36 on an H100, whatever the size of the work
(docs/benchmarks.md). Here one Triton program holds ``LANES`` problems, one a row of its tiles; each
substitution reads the factor's rows once (n row loads) and keeps the vector in registers, so both
substitutions are one kernel. Unbatched calls (the CPU deployment tick) use jax's solve; on the CPU the
batched kernel runs in Pallas' interpreter (tests only: slow).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve

LANES = 32


def _kernel(l_ref, b_ref, o_ref, *, n):
    lanes, NP = b_ref.shape
    col = jax.lax.broadcasted_iota(jnp.int32, (lanes, NP), 1)

    def pick(v, i):  # v[:, i] of a register tile (a masked row sum: tiles cannot be indexed)
        return jnp.sum(jnp.where(col == i, v, 0.0), axis=1)

    b = b_ref[...]

    def fwd(i, y):  # L y = b, row by row: y_i = (b_i - L[i, :i] . y[:i]) / L_ii (y is zero from i on)
        Li = l_ref[:, i, :]
        yi = (pick(b, i) - jnp.sum(Li * y, axis=1)) / pick(Li, i)
        return jnp.where(col == i, yi[:, None], y)

    y = jax.lax.fori_loop(0, n, fwd, jnp.zeros((lanes, NP), b.dtype))

    def bwd(t, c):  # L^T x = y by columns of L^T (rows of L): x_i = y_i / L_ii, then y -= x_i L[i, :i]
        y, x = c
        i = n - 1 - t
        Li = l_ref[:, i, :]
        xi = pick(y, i) / pick(Li, i)
        y = y - xi[:, None] * jnp.where(col < i, Li, 0.0)
        return y, jnp.where(col == i, xi[:, None], x)

    o_ref[...] = jax.lax.fori_loop(0, n, bwd, (y, jnp.zeros_like(y)))[1]


def cho_solve_vec_batched(L, b, lanes: int = LANES):
    """(L L^T)^{-1} b for a (batch, n, n) stack of lower factors and (batch, n) vectors, one Pallas call."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as pltriton

    B, n, _ = L.shape
    NP = max(16, 1 << (n - 1).bit_length())     # tiles are powers of two; the padding is zero
    Bp = -(-B // lanes) * lanes
    Lp = jnp.pad(L, ((0, Bp - B), (0, 0), (0, NP - n)))
    if Bp > B:                                  # padded problems: identity factors, finite answers
        eye = jnp.pad(jnp.eye(n, dtype=L.dtype), ((0, 0), (0, NP - n)))
        Lp = Lp.at[B:].set(eye)
    bp = jnp.pad(b, ((0, Bp - B), (0, NP - n)))
    interpret = jax.default_backend() == "cpu"
    x = pl.pallas_call(
        functools.partial(_kernel, n=n), grid=(Bp // lanes,),
        in_specs=[pl.BlockSpec((lanes, n, NP), lambda i: (i, 0, 0)), pl.BlockSpec((lanes, NP), lambda i: (i, 0))],
        out_specs=pl.BlockSpec((lanes, NP), lambda i: (i, 0)),
        out_shape=jax.ShapeDtypeStruct((Bp, NP), L.dtype), interpret=interpret,
        # one warp a program: each lane's row of a tile is one problem
        compiler_params=None if interpret else pltriton.CompilerParams(num_warps=max(1, lanes // 32), num_stages=1),
    )(Lp, bp)
    return x[:B, :n]


@jax.custom_batching.custom_vmap
def cho_solve_vec(L, b):
    """(L L^T)^{-1} b for one lower factor and vector; under ``vmap``, ``cho_solve_vec_batched``."""
    return cho_solve((L, True), b[:, None])[:, 0]


@cho_solve_vec.def_vmap
def _cho_solve_vec_vmap(axis_size, in_batched, L, b):
    L = L if in_batched[0] else jnp.broadcast_to(L, (axis_size,) + L.shape)
    b = b if in_batched[1] else jnp.broadcast_to(b, (axis_size,) + b.shape)
    return cho_solve_vec_batched(L, b), True
