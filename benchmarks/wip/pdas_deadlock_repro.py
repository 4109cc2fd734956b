"""Repro of the XLA CPU deadlock (jaxlib 0.10.2) that wbcl_jax/_xla_cpu.py works around.

    XLA_FLAGS=--xla_cpu_enable_concurrency_optimized_scheduler=true python benchmarks/wip/pdas_deadlock_repro.py g 1
hangs on the second call (faulthandler dumps the threads after 120 s); without that setting
(wbcl_jax then turns the scheduler off at import) it runs all 60 calls.
"""
import sys, functools, time, faulthandler
faulthandler.dump_traceback_later(120, exit=True)
sys.path.insert(0, "tests")
import numpy as np, jax
jax.config.update("jax_enable_x64", True)
from test_hqp import make_set, pad, SMALL
from wbcl_jax.hqp import fast as F
from wbcl_jax.hqp.cascade import default_params
import jax.numpy as jnp
probs = [pad(nx, lv, SMALL) for nx, lv in make_set(0, 40, SMALL)]
args = [np.stack([p[j] for p in probs]) for j in range(6)]
A, b, D, f, em, im = args
A = A * em[..., None]; b = b * em; D = D * im[..., None]; f = f * im
params, rank_tol = default_params(jnp.float64, SMALL[1])
mode = sys.argv[1]
if mode == "g":
    fn = jax.jit(jax.vmap(lambda A, b, D, f, im: F.guessed_cascade(A, b, D, f, im, rank_tol, params, int(sys.argv[2]) if len(sys.argv) > 2 else 3)[:2]))
else:
    fn = jax.jit(jax.vmap(lambda A, b, D, f, im: F.equality_cascade(A, b, D, f, im, rank_tol)[:2]))
for i in range(60):
    r = jax.block_until_ready(fn(A, b, D, f, im))
print("ok: 60 calls, answered", int(np.sum(r[1])))
