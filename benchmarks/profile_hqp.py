"""Sequential-op profile of one HQP solve on the follower's own problem (CPU, no GPU needed).

On the GPU every batched kernel costs ~60-100 us at 4096 problems however small (FACTS.md), so
the number of kernels one solve issues in sequence sets the floor. This script walks the jaxpr of
one solve and counts primitives per loop body, multiplied by the loop's trip count (static for
fori/scan; for while loops the mean iteration count measured on the same problems). "heavy"
counts the ops XLA cannot fuse into a neighbour (dot, Cholesky, triangular solve, reductions,
gathers/scatters, sorts, argmin/max); elementwise ops mostly fuse, so heavy is the GPU proxy.

    python benchmarks/profile_hqp.py            # training stack (T1 eliminated), 36 variables
    python benchmarks/profile_hqp.py --n 20 --json out.json
    python benchmarks/profile_hqp.py --stack deployment --batch 8
    python benchmarks/profile_hqp.py --block-rank off     # equality rows by Gram-Schmidt (the CPU's default)

Two builds are counted: unbatched (what a single robot runs: each level keeps its last
factorisation while the working set and hinge pattern stay the same, a ``lax.cond``) and batched
(``vmap`` over ``--batch`` problems, what the GPU runs: no cond, refactorise every step). For the
unbatched build a cond counts as its refactorising branch weighted by the measured share of
lookups that missed (factorisations counted at run time with a callback), the rest as the cheap
branch; "unbatched, every lookup missing" is the upper bound. Batched while loops use the same
mean trip counts (under vmap a loop runs to the batch's slowest member, so the real GPU count is
higher; the comparison between code versions is what this is for).

Also prints the CPU float64 latency per solve, cold and warm-started from the previous step.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time

# One thread: the deployment loop's setting, and timings that survive a shared, loaded machine
# (XLA's CPU thread pool turns contention into 100x latency spikes).
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import jax
import jax.extend  # noqa: F401  (jax.extend.core, for the jaxpr walk)
import jax.numpy as jnp
import numpy as np

HEAVY = {
    "dot_general", "cholesky", "triangular_solve", "reduce_sum", "reduce_max", "reduce_min",
    "reduce_and", "reduce_or", "argmin", "argmax", "gather", "scatter", "scatter-add", "scatter_add",
    "scatter-max", "scatter_max", "sort", "cumsum", "cumlogsumexp", "cummax", "dynamic_slice",
    "dynamic_update_slice", "lu", "qr", "svd", "eigh", "householder_product", "reduce_precision",
}


# linalg.append_rows_block's Gram-Schmidt completion (a cond): counted as taken this often. Measured
# on the follower's problems (20 pairs of perturbed stances, float32, 120 level updates): never.
GS_COMPLETION_SHARE = 0.0


def _sub_jaxprs(eqn):
    for v in eqn.params.values():
        if isinstance(v, jax.extend.core.ClosedJaxpr):
            yield v.jaxpr
        elif isinstance(v, jax.extend.core.Jaxpr):
            yield v
        elif isinstance(v, (tuple, list)):
            for u in v:
                if isinstance(u, jax.extend.core.ClosedJaxpr):
                    yield u.jaxpr
                elif isinstance(u, jax.extend.core.Jaxpr):
                    yield u


def count(jaxpr, while_trips, path="", report=None, depth=0, cond_weight=None):
    """(total, heavy) primitive count of ``jaxpr`` with loops multiplied out. ``while_trips``:
    a list consumed in order of appearance of while loops (their mean trip counts).
    ``cond_weight``: None counts a cond as its most expensive branch; a number w in [0, 1] as
    w x the most expensive + (1 - w) x the cheapest (w: the share of executions that took it)."""
    tot = heavy = 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "while":
            bt, bh = count(eqn.params["body_jaxpr"].jaxpr, while_trips, path + "/while", report, depth + 1, cond_weight)
            ct, ch = count(eqn.params["cond_jaxpr"].jaxpr, while_trips, path + "/while.cond", None, depth + 1, cond_weight)
            n = while_trips.pop(0) if while_trips else 1.0
            if report is not None:
                report.append((depth, f"while (trips {n:.1f})", bt + ct, bh + ch, n))
            tot += n * (bt + ct); heavy += n * (bh + ch)
        elif name == "scan":
            bt, bh = count(eqn.params["jaxpr"].jaxpr, while_trips, path + "/scan", report, depth + 1, cond_weight)
            n = eqn.params["length"]
            if report is not None:
                report.append((depth, f"scan (length {n})", bt, bh, n))
            tot += n * bt; heavy += n * bh
        elif name == "cond":
            cs = [count(br.jaxpr, list(while_trips), path + "/cond", None, depth + 1, cond_weight)
                  for br in eqn.params["branches"]]
            hi, lo = max(cs), min(cs)
            w = 1.0 if cond_weight is None else cond_weight
            if "gs_completion" in str(eqn.source_info.name_stack):
                w = GS_COMPLETION_SHARE
            tot += w * hi[0] + (1 - w) * lo[0]; heavy += w * hi[1] + (1 - w) * lo[1]
        else:
            subs = list(_sub_jaxprs(eqn))
            if subs:
                for s in subs:
                    t, h = count(s, while_trips, path + "/" + name, report, depth, cond_weight)
                    tot += t; heavy += h
            else:
                tot += 1; heavy += int(name in HEAVY)
    return tot, heavy


def _count_whiles(jaxpr):
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name == "while"
        if "gs_completion" in str(eqn.source_info.name_stack):
            continue  # not taken (GS_COMPLETION_SHARE); its loop gets no trip count
        for sub in _sub_jaxprs(eqn):  # while bodies, scan bodies, cond branches
            n += _count_whiles(sub)
    return n


# ----------------------------------------------------------------------------- the problem

def follower_levels(n, seed=0, stack="training"):
    """``n`` instances of the follower's own HQP levels (numpy float64 tuples per level), from
    MuJoCo's C engine at randomly perturbed standing poses."""
    import dataclasses
    import mujoco
    from wbcl_jax import dynamics as dyn
    from wbcl_jax.follower.base import FollowerInput
    from wbcl_jax.follower.config import DEPLOYMENT_CONFIG, TRAINING_CONFIG
    from wbcl_jax.follower.wbc import WholeBodyFollower
    from wbcl_jax.robot import load_model, robot_spec

    m = load_model("flat")
    spec = robot_spec(m)
    base = TRAINING_CONFIG if stack == "training" else dataclasses.replace(DEPLOYMENT_CONFIG, control_dt=0.02)
    wbc = WholeBodyFollower(spec, base)
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    out = []
    build = jax.jit(lambda t, i: wbc.build_levels(t, i)[0])

    def levels_at(q, qd, tgt, contact):
        d.qpos[:] = 0
        d.qpos[spec.qpos_adr] = q
        d.qpos[3] = 1.0
        mujoco.mj_kinematics(m, d)
        d.qpos[2] -= d.site_xpos[spec.foot_site_ids][:, 2].min() - spec.foot_radius
        d.qvel[:] = qd
        mujoco.mj_forward(m, d)
        terms = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), dyn.terms_mujoco(m, d, spec))
        inp = FollowerInput(target=jnp.asarray(tgt), kp=jnp.full(18, wbc.kp), kd=jnp.full(18, wbc.kd),
                            contact=jnp.asarray(contact), friction=jnp.asarray(0.8))
        return [tuple(None if a is None else np.asarray(a) for a in t) for t in build(terms, inp)]

    for _ in range(n):
        q = spec.default_pose + 0.05 * rng.standard_normal(18)
        qd = 0.1 * rng.standard_normal(m.nv)
        tgt = spec.default_pose + 0.3 * rng.uniform(-1, 1, 18)
        contact = (rng.random(6) < 0.7).astype(np.float64)
        # The next control step (0.02 s later): slightly moved pose, same contacts and target.
        dq = 0.02 * qd[6:] + 1e-3 * rng.standard_normal(18)
        out.append((levels_at(q, qd, tgt, contact), levels_at(q + dq, qd, tgt, contact)))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20, help="problem instances for the timing")
    ap.add_argument("--stack", default="training", choices=["training", "deployment"])
    ap.add_argument("--batch", type=int, default=8, help="problems in the vmapped (batched) build counted")
    ap.add_argument("--json", default=None)
    ap.add_argument("--block-rank", choices=("on", "off", "auto"), default="on",
                    help="hqp.solve's block_rank: 'on' (default) profiles the GPU's build; 'auto' what this "
                         "backend gets")
    args = ap.parse_args()
    block = {"on": True, "off": False, "auto": None}[args.block_rank]
    jax.config.update("jax_enable_x64", True)
    from wbcl_jax.hqp import HQPWarmStart, Task, solve

    pairs = follower_levels(args.n + 1, stack=args.stack)
    probs = [p for p, _ in pairs]
    to_tasks = lambda lv: [Task(*[None if a is None else jnp.asarray(a) for a in t]) for t in lv]
    shapes = [(t[0].shape, t[2].shape) for t in probs[0]]
    cold = jax.jit(lambda lv: solve(to_tasks(lv), block_rank=block))
    warm = jax.jit(lambda lv, ws: solve(to_tasks(lv), warm_start=ws, block_rank=block))

    t0 = time.perf_counter(); r = cold(probs[0]); jax.block_until_ready(r); c_cold = time.perf_counter() - t0
    t0 = time.perf_counter(); jax.block_until_ready(warm(pairs[0][1], r.warm)); c_warm = time.perf_counter() - t0
    tc, tw, itc, itw, stc, stw = [], [], [], [], [], []
    def best(fn, *a):
        ts = []
        for _ in range(3):
            t1 = time.perf_counter(); out = fn(*a); jax.block_until_ready(out); ts.append(time.perf_counter() - t1)
        return min(ts), out

    for lv, nxt in pairs[1:]:
        # warm: the next control step, started from this step's solution (as the follower does)
        rc = cold(lv)
        t, rc2 = best(cold, nxt); tc.append(t)
        t, rw = best(warm, nxt, rc.warm); tw.append(t)
        rc = rc2
        itc.append(np.append(np.asarray(rc.iterations), np.asarray(rc.final_iterations)))
        itw.append(np.append(np.asarray(rw.iterations), np.asarray(rw.final_iterations)))
        stc.append(int(rc.status)); stw.append(int(rw.status))
    itc, itw = np.mean(itc, 0), np.mean(itw, 0)

    # Factorisations and Newton solves per solve (unbatched build), counted at run time.
    from unittest import mock
    from wbcl_jax.hqp import active_set
    calls = {"factor": 0, "solve": 0}

    def counted(name, fn):
        def wrapped(*a, **k):
            jax.debug.callback(lambda: calls.__setitem__(name, calls[name] + 1))
            return fn(*a, **k)
        return wrapped

    n_lv = len(probs[0]) + 1
    fact = {}
    if hasattr(active_set, "eqp_factor"):
        patches = (mock.patch.object(active_set, "eqp_factor", counted("factor", active_set.eqp_factor)),
                   mock.patch.object(active_set, "eqp_solve", counted("solve", active_set.eqp_solve)))
    else:  # before the factor/solve split: every Newton step factorised
        patches = (mock.patch.object(active_set, "eqp_step",
                                     counted("factor", counted("solve", active_set.eqp_step))), contextlib.nullcontext())
    with patches[0], patches[1]:
        cold_c = jax.jit(lambda lv: solve(to_tasks(lv), block_rank=block))
        warm_c = jax.jit(lambda lv, ws: solve(to_tasks(lv), warm_start=ws, block_rank=block))
        for label in ("cold", "warm"):
            f_ = s_ = 0.0
            for lv, nxt in pairs[1:]:
                rc = cold(lv)                      # the uncounted build: the warm start only
                jax.block_until_ready(rc)
                jax.effects_barrier()
                c0 = dict(calls)
                jax.block_until_ready(cold_c(nxt) if label == "cold" else warm_c(nxt, rc.warm))
                jax.effects_barrier()
                f_ += calls["factor"] - c0["factor"]; s_ += calls["solve"] - c0["solve"]
            # attempt 0 of each level's warm jump factorises unconditionally; every other
            # factorisation is a cache lookup that missed
            n = len(pairs) - 1
            f_, s_ = f_ / n, s_ / n
            fixed = n_lv if label == "warm" else 0
            fact[label] = dict(factorisations=f_, newton_solves=s_,
                               miss_share=max(0.0, (f_ - fixed) / max(s_ - fixed, 1e-9)))
    res = dict(jax=jax.__version__, block_rank=args.block_rank, fact=fact, levels=[dict(A=list(a), D=list(d)) for a, d in shapes],
               cold_ms=1e3 * float(np.median(tc)), warm_ms=1e3 * float(np.median(tw)),
               compile_s=dict(cold=c_cold, warm=c_warm), iters_cold=itc.tolist(), iters_warm=itw.tolist(),
               status_cold=stc, status_warm=stw, profile={})
    for label, fn, args_, its in (("cold", cold, (probs[1],), itc), ("warm", warm, (pairs[0][1], r.warm), itw)):
        jxp = jax.make_jaxpr(fn)(*args_).jaxpr
        rep = []
        # while loops appear once in the level scan body (one trip count for all levels: the
        # mean over levels) and once in the minimum-norm level.
        # In the level body: the active-set while loop, then the Gram-Schmidt loop over the
        # working-set slots (only at levels that add rank: estimated by the number of active hard
        # rows at the end, an upper bound); with --block-rank off also one over the level's rows
        # (up to the last live row) before it.
        live = [max([i + 1 for i, on in enumerate(np.asarray(t[4]) if t[4] is not None else np.ones(t[0].shape[0], bool)) if on], default=0)
                for t in probs[1]]
        n_act = float(sum(np.sum(a) for a in r.active))
        slots_trips = float(np.mean([n_act if l else 0.0 for l in live]))
        if _count_whiles(jxp) >= 4:  # row-by-row build: a Gram-Schmidt loop over the level's rows
            trips = [float(np.mean(its[:-1])), float(np.mean(live)), slots_trips, float(its[-1])]
        else:
            trips = [float(np.mean(its[:-1])), slots_trips, float(its[-1])]
        tot, hv = count(jxp, list(trips), report=rep, cond_weight=fact[label]["miss_share"])
        tot_u, hv_u = count(jxp, list(trips))
        # batched: vmap over --batch copies (the batching rule's build; same trip counts)
        bat = lambda a: jnp.broadcast_to(a, (args.batch,) + a.shape)  # noqa: E731
        bargs = jax.tree_util.tree_map(bat, args_)
        jb = jax.make_jaxpr(jax.vmap(fn))(*bargs).jaxpr
        tot_b, hv_b = count(jb, list(trips))
        res["profile"][label] = dict(total=tot, heavy=hv, total_all_miss=tot_u, heavy_all_miss=hv_u,
                                     batched_total=tot_b, batched_heavy=hv_b,
                                     loops=[dict(depth=d, loop=s, body_total=t, body_heavy=h)
                                            for d, s, t, h, _ in rep])
    print(f"follower HQP ({args.stack} stack), levels (A, D) shapes: {shapes}")
    print(f"CPU float64, jax {jax.__version__}: cold {res['cold_ms']:.2f} ms, warm {res['warm_ms']:.2f} ms "
          f"(median over {len(tc)} problems of the best of 3); compile {c_cold:.1f} s / {c_warm:.1f} s")
    print(f"iterations per level (+ min-norm) cold {np.round(itc, 1).tolist()}, warm {np.round(itw, 1).tolist()}")
    print(f"status cold {np.bincount(stc, minlength=3).tolist()}, warm {np.bincount(stw, minlength=3).tolist()}")
    for label in ("cold", "warm"):
        p, fc = res["profile"][label], res["fact"][label]
        print(f"\n{label}: factorisations per solve (unbatched) {fc['factorisations']:.1f} for "
              f"{fc['newton_solves']:.1f} Newton solves (share of cache lookups that missed {fc['miss_share']:.2f})")
        print(f"{label}: sequential ops per solve, unbatched: {p['total']:.0f} total, {p['heavy']:.0f} heavy "
              f"(every lookup missing: {p['total_all_miss']:.0f} / {p['heavy_all_miss']:.0f}); "
              f"batched (vmap {args.batch}): {p['batched_total']:.0f} / {p['batched_heavy']:.0f}")
        for l in p["loops"]:
            print(f"  {'  ' * l['depth']}{l['loop']}: body {l['body_total']:.0f} ops ({l['body_heavy']:.0f} heavy)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
