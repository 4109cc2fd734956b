"""In-program cost of the batched small linear-algebra kernels the HQP issues, per kernel.

    python benchmarks/bench_linalg_kernels.py --batch 4096 --n 36 --out kernels.json

FACTS.md's table times one jitted call per batch, so each entry includes a dispatch and a sync.
Here each op runs ``--chain`` times in sequence inside one ``fori_loop`` of one program (each step
depends on the last, so nothing overlaps or is hoisted), and the time per step is what one such
op costs inside the follower's program, plus the elementwise update that feeds the next step. The
same chain of that kind of update alone (a fused rank-one update of the (batch, n, n) array) is the
baseline: what a step costs when it is a single fused kernel.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from common import machine, timeit, write_json

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "wip"))  # Pallas prototypes


def _wip(name):
    """A Pallas prototype of wip/ (pallas_chol: one Triton program a matrix; pallas_lanes: the batch across a
    program's lanes), imported only when one of its ops is timed."""
    return importlib.import_module(name)


# Unrolled straight-line kernels: at n = 36 Triton did not finish compiling them in minutes (docs/benchmarks.md),
# so they run only when --ops names them.
UNROLLED = ("lanes_cholesky", "lanes_cholesky64", "lanes_trsv", "lanes_cholesky+cho_solve_vec", "lanes_trsm")


def chain(step, k):
    return jax.jit(lambda x: jax.lax.fori_loop(0, k, lambda i, x: step(x), x))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", default="4096,16384")
    ap.add_argument("--n", default="18,36")
    ap.add_argument("--chain", type=int, default=50)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--ops", default=None,
                    help="comma-separated subset of the ops, in this order (default: all but the unrolled Pallas ones)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    dt = jnp.dtype(a.dtype)
    interp = jax.default_backend() == "cpu"  # Pallas kernels run in its interpreter on the CPU
    chol, lanes = (lambda: _wip("pallas_chol")), (lambda: _wip("pallas_lanes"))
    res = dict(machine(), chain=a.chain, dtype=a.dtype, rows=[])
    for B in [int(v) for v in a.batch.split(",")]:
        for n in [int(v) for v in a.n.split(",")]:
            key = jax.random.PRNGKey(0)
            M = jax.random.normal(key, (B, n, n), dt) / jnp.sqrt(n)
            S = M @ jnp.swapaxes(M, -1, -2) + n * jnp.eye(n, dtype=dt)  # SPD, well conditioned
            eye = jnp.eye(n, dtype=dt)
            # Each step maps an SPD matrix to an SPD matrix of the same scale, so the chain stays finite.
            ops = {
                "rank1_fused": lambda S: S + 1e-3 * (S[..., :, :1] * S[..., :1, :]) / S[..., :1, :1] - 1e-3 * S,
                "matmul": lambda S: 0.5 * (S @ S) / n + 0.5 * S,
                "matvec": lambda S: S + 1e-6 * jnp.einsum("bij,bj->bi", S, S[..., 0])[..., None],
                "cholesky": lambda S: S + 1e-6 * jnp.linalg.cholesky(S),
                "trsm": lambda S: S + 1e-6 * solve_triangular(jnp.tril(S) + n * eye, S, lower=True),
                "cholesky+2trsv": lambda S: S + 1e-6 * jax.scipy.linalg.cho_solve(
                    (jnp.linalg.cholesky(S), True), S[..., :1]),
                "pallas_cholesky": lambda S: S + 1e-6 * chol().cholesky(S, interp),
                "pallas_trsm": lambda S: S + 1e-6 * chol().solve_lower(jnp.tril(S) + n * eye, S, interp),
                "trsv": lambda S: S + 1e-6 * solve_triangular(jnp.tril(S) + n * eye, S[..., :1], lower=True),
                "2trsv": lambda S: S + 1e-6 * jax.scipy.linalg.cho_solve((jnp.tril(S) + n * eye, True), S[..., :1]),
                "rows_2trsv": lambda S: S + 1e-6 * lanes().cho_solve_vec_rows(
                    jnp.tril(S) + n * eye, S[..., 0], interp)[..., None],
                "lanes_cholesky": lambda S: S + 1e-6 * lanes().cholesky(S, interp),
                "lanes_cholesky64": lambda S: S + 1e-6 * lanes().cholesky(S, interp, 64),
                "lanes_trsv": lambda S: S + 1e-6 * lanes().solve_lower(jnp.tril(S) + n * eye, S[..., :1], False, interp),
                "lanes_cholesky+cho_solve_vec": lambda S: S + 1e-6 * lanes().cho_solve_vec(
                    lanes().cholesky(S, interp), S[..., 0], interp)[..., None],
                "lanes_trsm": lambda S: S + 1e-6 * lanes().solve_lower(jnp.tril(S) + n * eye, S, False, interp),
                "eigh": lambda S: S + 1e-6 * jnp.linalg.eigh(S)[1],
                "argmin+gather": lambda S: S + 1e-6 * jnp.take_along_axis(
                    S, jnp.argmin(S[..., 0], -1)[:, None, None] * jnp.ones((1, 1, n), jnp.int32), 1),
            }
            names = [o for o in ops if o not in UNROLLED] if a.ops is None else a.ops.split(",")
            for name in names:
                op = ops[name]
                try:
                    t, c = timeit(chain(op, a.chain), S, repeats=5)
                except Exception as e:  # noqa: BLE001 - a kernel that does not lower: record and go on
                    print(f"batch {B} n {n} {name}: failed {type(e).__name__}: {e}", flush=True)
                    continue
                row = dict(batch=B, n=n, op=name, us_per_kernel=t * 1e6 / a.chain, compile_s=c)
                res["rows"].append(row)
                print(f"batch {B:6d} n {n:3d} {name:16s} {row['us_per_kernel']:9.1f} us a step", flush=True)
                write_json(a.out, res)


if __name__ == "__main__":
    main()
