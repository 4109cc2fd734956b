"""The batch's iteration tail of the training follower, and what ``batch_stop`` / ``max_iter`` buy (CPU).

On the GPU a level of the vmapped active-set solve costs its slowest env's iteration count, so the
cost proxy here is, per batch, the sum over levels of the largest iteration count in the batch.
Step 1 records the follower's HQP problems from an MJX rollout of a shipped policy under the
training stack (the follower's own inputs, at every policy step); step 2 solves them again in
batches of ``--batch`` with each (max_iter, batch_stop) pair and compares with an uncapped,
unstopped solve of the same problems:

    python benchmarks/batch_stop_study.py --checkpoint checkpoints/flat_pd --kp 1000 --kd 60 \\
        --horizon-periods 1 --command 0.2 --envs 128 --steps 40 --batch 512 \\
        --variants 12,0 12,0.02 12,0.05 24,0.05

Columns: batch-max iterations per level (P0 ... min-norm) and their sum (the GPU cost proxy), the
share of solves with a level stopped (cap or batch stop; status 1), and how much worse the T4
(level 1) and tie-break (level 2) residual norms and the P0 violation come out than uncapped.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from wbcl_jax import hqp  # noqa: E402
from wbcl_jax.follower.config import TRAINING_CONFIG  # noqa: E402


def record(a) -> list:
    """The follower's HQP levels at every policy step of a rollout: per level (A, b, D, f, em, im),
    each stacked over (steps x envs)."""
    from wbcl_jax import robot as robot_lib
    from wbcl_jax import viz
    from wbcl_jax.envs import HexapodEnv
    from wbcl_jax.envs.config import replace
    from wbcl_jax.follower import wbc as wbc_mod
    from wbcl_jax.rl.policy import Policy

    rec = []
    orig = wbc_mod.hqp.solve

    def solve(tasks, *args, **kw):
        leaves = [(t.A, t.b, t.D, t.f, *t.masks()) for t in tasks]
        jax.debug.callback(lambda lv: rec.append(jax.tree_util.tree_map(np.asarray, lv)), leaves)
        return orig(tasks, *args, **kw)

    pol = Policy.from_checkpoint(a.checkpoint)
    cfg = replace(pol.cfg.env_config(), commands={"fixed": (a.command, 0.0, 0.0)})
    spec = robot_lib.robot_spec(robot_lib.load_model("flat"))
    fcfg = dataclasses.replace(TRAINING_CONFIG, kp=a.kp, kd=a.kd, horizon_periods=a.horizon_periods)
    env = HexapodEnv(cfg, follower=wbc_mod.WholeBodyFollower(spec, fcfg))
    wbc_mod.hqp.solve = solve  # the module attribute the follower calls; restored below
    try:
        viz.rollout(env, a.steps, num_envs=a.envs, act_fn=viz.policy_act_fn(pol))
    finally:
        wbc_mod.hqp.solve = orig
    L = len(rec[0])
    return [[np.stack([p[k][i] for p in rec]) for i in range(6)] for k in range(L)]


def solver(max_iter, batch_stop):
    def one(lv):
        tasks = [hqp.Task(*l) for l in lv]
        # The follower's cold start: an all-false warm start (FollowerConfig.warm_start False).
        warm = hqp.empty_warm_start([t.nin for t in tasks])
        r = hqp.solve(tasks, warm_start=warm, max_iter=max_iter, fast_path=True,
                      compact=TRAINING_CONFIG.compact, batch_stop=batch_stop)
        return (r.iterations, r.final_iterations, r.status, jnp.stack([jnp.linalg.norm(w) for w in r.w]),
                jnp.stack([jnp.linalg.norm(v) for v in r.v]))
    return jax.jit(jax.vmap(one))


def run(probs, batch, max_iter, batch_stop):
    fn = solver(max_iter, batch_stop)
    n = probs[0][0].shape[0] // batch * batch
    outs = []
    for s in range(0, n, batch):
        outs.append(jax.tree_util.tree_map(np.asarray, fn([[jnp.asarray(x[s:s + batch]) for x in lvl] for lvl in probs])))
    it, fi, st, w, v = (np.concatenate([o[i] for o in outs]) for i in range(5))
    per = np.concatenate([it, fi[:, None]], 1).reshape(-1, batch, it.shape[1] + 1)
    return dict(batch_max=per.max(1).mean(0), stopped=float(np.mean(st == 1)), numerical=float(np.mean(st == 2)), w=w, v=v)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default="checkpoints/flat_pd")
    p.add_argument("--kp", type=float, default=1000.0)
    p.add_argument("--kd", type=float, default=60.0)
    p.add_argument("--horizon-periods", type=int, default=1)
    p.add_argument("--command", type=float, default=0.2, help="fixed forward command [m/s]")
    p.add_argument("--envs", type=int, default=128)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--batch", type=int, default=512, help="problems per vmapped solve (the GPU's is 4096)")
    p.add_argument("--reference-iter", type=int, default=100, help="max_iter of the uncapped reference")
    p.add_argument("--variants", nargs="+", default=["12,0", "12,0.02", "12,0.05", "24,0.05"],
                   help="max_iter,batch_stop pairs")
    a = p.parse_args(argv)
    t0 = time.time()
    probs = record(a)
    print(f"recorded {probs[0][0].shape[0]} follower problems ({a.envs} envs x {a.steps} steps, {a.checkpoint}, "
          f"kp {a.kp} kd {a.kd}, T2 horizon {a.horizon_periods}, {a.command} m/s) in {time.time() - t0:.0f} s", flush=True)
    ref = run(probs, a.batch, a.reference_iter, 0.0)
    rows = [("uncapped", a.reference_iter, 0.0, ref)]
    for v in a.variants:
        cap, stop = v.split(",")
        rows.append((v, int(cap), float(stop), run(probs, a.batch, int(cap), float(stop))))
    print(f"\n| max_iter, batch_stop | batch-max iterations per level | sum | stopped solves | numerical | "
          f"T4 residual excess mean / p99 | tie-break excess mean / p99 | P0 violation excess max |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, cap, stop, r in rows:
        dw, dv = r["w"] - ref["w"], r["v"] - ref["v"]
        print(f"| {cap}, {stop:g} | {' / '.join(f'{x:.1f}' for x in r['batch_max'])} | {r['batch_max'].sum():.1f} | "
              f"{100 * r['stopped']:.1f} % | {100 * r['numerical']:.2f} % | {dw[:, 1].mean():.2f} / {np.percentile(dw[:, 1], 99):.2f} | "
              f"{dw[:, 2].mean():.2f} / {np.percentile(dw[:, 2], 99):.2f} | {dv[:, 0].max():.3g} |")
    print(f"(reference residual norms, mean: T4 {ref['w'][:, 1].mean():.2f}, tie-break {ref['w'][:, 2].mean():.2f}, "
          f"P0 violation {ref['v'][:, 0].mean():.3g}; {time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
