import sys, functools, time, faulthandler
faulthandler.dump_traceback_later(400, exit=True)
sys.path.insert(0, "tests")
import numpy as np, jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from test_hqp import make_set, pad, SMALL, _one
from wbcl_jax.hqp import Task, solve
dt = sys.argv[1] if len(sys.argv) > 1 else "f64"
K = int(sys.argv[2]) if len(sys.argv) > 2 else 3
npdt = np.float64 if dt == "f64" else np.float32
probs = [pad(nx, lv, SMALL) for nx, lv in make_set(int(sys.argv[4]) if len(sys.argv)>4 else 0, int(sys.argv[3]) if len(sys.argv)>3 else 40, SMALL)]
args = [np.stack([p[j] for p in probs]) for j in range(6)]
args = [a.astype(npdt) if a.dtype != bool else a for a in args]
def one(A, b, D, f, em, im, fast, iters):
    tasks = [Task(A[k], b[k], D[k], f[k], em[k], im[k]) for k in range(A.shape[0])]
    return solve(tasks, fast_path=fast, fast_iters=iters)
def tm(fn, name):
    t=time.time(); r = jax.block_until_ready(fn(*args)); print(name, time.time()-t, flush=True); return r
ref = tm(jax.jit(jax.vmap(functools.partial(one, fast=False, iters=0))), "ref")
old = tm(jax.jit(jax.vmap(functools.partial(one, fast=True, iters=0))), "old")
new = tm(jax.jit(jax.vmap(functools.partial(one, fast=True, iters=K))), "new")
ans = lambda r: np.asarray((r.iterations.sum(1) == 0) & (r.final_iterations == 0))
an, ao = ans(new), ans(old)
err = np.abs(np.asarray(new.x) - np.asarray(ref.x)).max(1) / (1 + np.abs(np.asarray(ref.x)).max(1))
print(dt, "K", K, "answered old", ao.sum(), "new", an.sum(), "of", len(probs), "max rel err", err.max(), "worst answered", err[an].max())
bad = np.flatnonzero(err > (1e-8 if dt == "f64" else 2e-3))
print("bad", bad[:20], err[bad][:10])
