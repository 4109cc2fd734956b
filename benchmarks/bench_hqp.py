"""Benchmark of the pure-JAX HQP (wbcl_jax.hqp) on the follower-sized problem.

x = [qdd (24), F (18), tau (18)] in R^60, four levels as in the paper's Table III (training +
deployment set-up):
  P0: 24 dynamics equalities [M, -J^T, -S^T] x = -h; 36 torque-limit and 36 joint-acceleration
      limit inequality rows.
  P1: 18 joint-acceleration tracking equalities.
  P2: up to 18 contact-motion equalities (stance feet; swing feet masked) and 24 foot-force
      inequality rows (friction pyramid, 4 per foot; swing feet masked).
  P3: 3 body equalities (roll, pitch, z acceleration = 0).
Random but physically scaled instances (SPD mass matrix, random contact Jacobians, random gait).

Measures: (1) batched throughput at 1024/4096/16384 problems, cold and warm-started (on whatever
device JAX has; run it on the GPU for the numbers that matter); (2) single-problem latency on the
CPU in float64, compiled, beside a DAQP level-by-level cascade on the same problems in the same
run; (3) float32 against float64 on the same problems. Prints a Markdown table; --out FILE.json
writes the numbers. --quick: small batches and few problems (CPU smoke run).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
from common import write_json  # benchmarks/ is on sys.path when a script here runs


def follower_problem(rng, n_stance=None):
    """One random follower-sized hierarchy as numpy float64 arrays (A, b, D, f, em, im) per level."""
    nv, nj, nf = 24, 18, 18
    nx = nv + nf + nj
    Lm = rng.normal(size=(nv, nv)) * 0.3
    M = Lm @ Lm.T + np.diag(np.concatenate([np.full(3, 30.0), np.full(3, 1.0), rng.uniform(0.02, 0.5, nj)]))
    J = rng.normal(size=(nf, nv)) * 0.3
    J[:, :3] = np.tile(np.eye(3), (6, 1))                  # feet move with the base
    S = np.zeros((nj, nv)); S[:, 6:] = np.eye(nj)
    h = rng.normal(size=nv) * 5.0; h[2] += 300.0           # gravity on the base z row
    A0 = np.hstack([M, -J.T, -S.T]); b0 = -h
    tau_max = 26.8
    Dt = np.zeros((2 * nj, nx)); Dt[:nj, nv + nf:] = np.eye(nj); Dt[nj:, nv + nf:] = -np.eye(nj)
    ft = np.full(2 * nj, tau_max)
    qdd_max = rng.uniform(20, 200, nj); qdd_min = -rng.uniform(20, 200, nj)
    Da = np.zeros((2 * nj, nx)); Da[:nj, 6:nv] = np.eye(nj); Da[nj:, 6:nv] = -np.eye(nj)
    fa = np.concatenate([qdd_max, -qdd_min])
    lv0 = (A0, b0, np.vstack([Dt, Da]), np.concatenate([ft, fa]), np.ones(nv, bool), np.ones(4 * nj, bool))
    A1 = np.zeros((nj, nx)); A1[:, 6:nv] = np.eye(nj)
    lv1 = (A1, rng.normal(size=nj) * 40.0, np.zeros((0, nx)), np.zeros(0), np.ones(nj, bool), np.zeros(0, bool))
    stance = rng.random(6) < 0.6 if n_stance is None else np.arange(6) < n_stance
    A2 = np.zeros((nf, nx)); A2[:, :nv] = J
    mu = 0.6
    D2 = np.zeros((24, nx)); f2 = np.zeros(24)
    for i in range(6):
        c = nv + 3 * i
        for r, (ax, sgn) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1)]):
            D2[4 * i + r, c + ax] = sgn; D2[4 * i + r, c + 2] = -mu / np.sqrt(2)
    em2 = np.repeat(stance, 3); im2 = np.repeat(stance, 4)
    lv2 = (A2, rng.normal(size=nf), D2, f2, em2, im2)
    A3 = np.zeros((3, nx)); A3[0, 2] = 1; A3[1, 3] = 1; A3[2, 4] = 1
    lv3 = (A3, np.zeros(3), np.zeros((0, nx)), np.zeros(0), np.ones(3, bool), np.zeros(0, bool))
    return [lv0, lv1, lv2, lv3]


def perturb(levels, rng, scale=1e-2):
    """The next control step: same structure, slightly different targets and bounds."""
    out = []
    for A, b, D, f, em, im in levels:
        out.append((A, b + scale * rng.normal(size=b.shape) * (1 + np.abs(b)), D, f + scale * rng.normal(size=f.shape) * (1 + np.abs(f)) * (f != 0), em, im))
    return out


def stack(problems):
    """List of problems -> per-level tuples of batched arrays."""
    L = len(problems[0])
    return [tuple(np.stack([p[k][j] for p in problems]) for j in range(6)) for k in range(L)]


def as_float32(levels):
    """Per-level (A, b, D, f, em, im) numpy tuples as JAX arrays, floats in float32, masks kept bool."""
    import jax.numpy as jnp
    return [tuple(jnp.asarray(a) if a.dtype == bool else jnp.asarray(a, jnp.float32) for a in lv) for lv in levels]


def make_solver(jax, warm):
    from wbcl_jax.hqp import Task, solve

    def one(levels, ws=None):
        return solve([Task(*lv) for lv in levels], warm_start=ws)

    if warm:
        return jax.jit(jax.vmap(lambda lv, ws: one(lv, ws)))
    return jax.jit(jax.vmap(lambda lv: one(lv)))


def timeit(fn, *args, reps=5, budget_s=5.0):
    """Median of up to ``reps`` timed calls after one untimed call, stopping once ``budget_s`` is
    spent (a slow configuration must not stall the whole run)."""
    import jax
    t0 = time.perf_counter(); out = fn(*args); jax.block_until_ready(out); first = time.perf_counter() - t0
    ts = []
    spent = 0.0
    for _ in range(reps):
        t0 = time.perf_counter(); out = fn(*args); jax.block_until_ready(out); ts.append(time.perf_counter() - t0)
        spent += ts[-1]
        if spent + ts[-1] > budget_s:
            break
    return float(np.median(ts)), out


# ----------------------------------------------------------------------------- DAQP cascade (CPU)

def daqp_cascade(levels):
    """Level-by-level slack freezing with DAQP: x = x0 + Z z in the null space of the higher
    equalities (SVD, numpy), higher inequalities relaxed by frozen slacks."""
    import daqp
    nx = levels[0][0].shape[1]
    x = np.zeros(nx); Z = np.eye(nx); G = np.zeros((0, nx)); h = np.zeros(0)
    for A, b, D, f, em, im in levels:
        A, b, D, f = A[em], b[em], D[im], f[im]
        nz, m = Z.shape[1], D.shape[0]
        if nz:
            AZ = A @ Z
            H = np.zeros((nz + m, nz + m)); H[:nz, :nz] = AZ.T @ AZ; H[nz:, nz:] = np.eye(m)
            H += 1e-9 * np.eye(nz + m)
            c = np.concatenate([AZ.T @ (A @ x - b), np.zeros(m)])
            C = np.block([[D @ Z, -np.eye(m)], [G @ Z, np.zeros((len(h), m))]])
            u = np.concatenate([f - D @ x, np.maximum(h - G @ x, 0) + 1e-9])
            if len(u):
                y, _, flag, _ = daqp.solve(H, c, np.ascontiguousarray(C), u, np.full(len(u), -1e30), np.zeros(len(u), np.int32))
            else:
                y = -np.linalg.solve(H, c)
            x = x + Z @ np.asarray(y)[:nz]
        G = np.vstack([G, D]); h = np.concatenate([h, np.maximum(f, D @ x)])
        if len(b) and Z.shape[1]:
            _, s, vt = np.linalg.svd(A @ Z)
            Z = Z @ vt[int(np.sum(s > 1e-9 * max(1.0, s.max()))):].T
    return x


def slack_norms(levels, x):
    out = []
    for A, b, D, f, em, im in levels:
        w = (A @ x - b)[em]; v = np.maximum(D @ x - f, 0)[im]
        out.append(float(np.sqrt(w @ w + v @ v)))
    return np.array(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes (run small to large)")
    ap.add_argument("--budget", type=float, default=45.0,
                    help="seconds for the batched part: larger batches are skipped once it is spent")
    ap.add_argument("--n-lat", type=int, default=None, help="problems for the CPU latency rows")
    args = ap.parse_args()

    import wbcl_jax  # noqa: F401  (first: it sets its XLA CPU flag before JAX starts a backend)
    import jax
    import jax.numpy as jnp
    rng = np.random.default_rng(0)
    batches = [int(b) for b in args.batches.split(",")] if args.batches else ([64, 256] if args.quick else [1024, 4096, 16384])
    batches = sorted(batches)
    n_lat = args.n_lat or (20 if args.quick else 50)
    reps = 2 if args.quick else 5
    dev = jax.devices()[0]
    info = dict(device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", jax=jax.__version__,
                machine=platform.machine(), processor=platform.processor(), cpus=__import__("os").cpu_count())
    rows, res = [], dict(info=info, throughput=[], latency={}, accuracy={})

    # (1) batched throughput, float32 (the dtype the env runs), cold and warm. Each row is
    # printed as soon as it is measured; once the budget is spent the larger batches are skipped.
    cold_fn, warm_fn = make_solver(jax, False), make_solver(jax, True)
    print(f"\n### HQP benchmark ({info['device']}, jax {info['jax']}, {info['cpus']} CPUs)\n", flush=True)
    print("| batch | cold ms | warm ms | cold solves/s | warm solves/s | iters cold/warm (mean) | status ok cold/warm | first call s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |", flush=True)
    t0 = time.perf_counter()
    last = None                                            # (batch, seconds) of the previous row
    for B in batches:
        spent = time.perf_counter() - t0
        predicted = 0.0 if last is None else last[1] * B / last[0]
        if spent + predicted > args.budget:
            print(f"| {B} | skipped: {spent:.0f} s spent + ~{predicted:.0f} s predicted > budget {args.budget:.0f} s | | | | | | |", flush=True)
            continue
        tb = time.perf_counter()
        prev = [follower_problem(rng) for _ in range(B)]
        nxt = [perturb(p, rng) for p in prev]
        lp, ln = as_float32(stack(prev)), as_float32(stack(nxt))
        tc0 = time.perf_counter(); r_prev = cold_fn(lp); jax.block_until_ready(r_prev); first = time.perf_counter() - tc0
        t_cold, r_cold = timeit(cold_fn, ln, reps=reps)
        ws = r_prev.warm
        t_warm, r_warm = timeit(warm_fn, ln, ws, reps=reps)
        it_c = float(np.mean(np.asarray(r_cold.iterations).sum(1) + np.asarray(r_cold.final_iterations)))
        it_w = float(np.mean(np.asarray(r_warm.iterations).sum(1) + np.asarray(r_warm.final_iterations)))
        ok_c = float(np.mean(np.asarray(r_cold.status) == 0)); ok_w = float(np.mean(np.asarray(r_warm.status) == 0))
        e = dict(batch=B, first_call_s=first, cold_ms=t_cold * 1e3, warm_ms=t_warm * 1e3,
                 cold_solves_per_s=B / t_cold, warm_solves_per_s=B / t_warm,
                 mean_iters_cold=it_c, mean_iters_warm=it_w, status_ok_cold=ok_c, status_ok_warm=ok_w,
                 max_iters_cold=int(np.max(np.asarray(r_cold.iterations).sum(1))), max_iters_warm=int(np.max(np.asarray(r_warm.iterations).sum(1))))
        res["throughput"].append(e)
        last = (B, time.perf_counter() - tb)
        print(f"| {e['batch']} | {e['cold_ms']:.1f} | {e['warm_ms']:.1f} | {e['cold_solves_per_s']:.3g} | {e['warm_solves_per_s']:.3g} | "
              f"{e['mean_iters_cold']:.1f} / {e['mean_iters_warm']:.1f} | {e['status_ok_cold']:.3f} / {e['status_ok_warm']:.3f} | {e['first_call_s']:.1f} |",
              flush=True)
    res["throughput_total_s"] = time.perf_counter() - t0
    write_json(args.out, res)  # the GPU table survives a failure below

    # (2) CPU single-problem float64 latency, beside DAQP; (3) float32 vs float64 accuracy
    cpu = jax.devices("cpu")[0]
    probs = [follower_problem(rng) for _ in range(n_lat)]
    with jax.enable_x64(True), jax.default_device(cpu):
        from wbcl_jax.hqp import Task, solve
        f64 = jax.jit(lambda lv: solve([Task(*l) for l in lv]))
        args64 = [[tuple(jnp.asarray(a) for a in lv) for lv in p] for p in probs]
        r = f64(args64[0]); jax.block_until_ready(r)
        ts, xs64 = [], []
        for a in args64:
            t1 = time.perf_counter(); r = f64(a); jax.block_until_ready(r); ts.append(time.perf_counter() - t1)
            xs64.append(np.asarray(r.x))
        f32 = jax.jit(lambda lv: solve([Task(*l) for l in lv]))
        args32 = [as_float32(p) for p in probs]
        xs32 = [np.asarray(f32(a).x, np.float64) for a in args32]
        f32(args32[0]); ts32 = []
        for a in args32:
            t1 = time.perf_counter(); r = f32(a); jax.block_until_ready(r); ts32.append(time.perf_counter() - t1)
    res["latency"] = dict(n=n_lat, jax_f64_median_us=1e6 * float(np.median(ts)), jax_f64_p90_us=1e6 * float(np.percentile(ts, 90)),
                          jax_f32_median_us=1e6 * float(np.median(ts32)))
    try:
        import daqp  # noqa: F401  (a test extra; the GPU machine lacks it)
    except ImportError:
        L = res["latency"]
        print("\nDAQP not installed: the comparison with it skipped "
              f"(wbcl_jax.hqp float64 median {L['jax_f64_median_us']:.0f} us, float32 {L['jax_f32_median_us']:.0f} us)")
        res["latency"]["daqp"] = "not installed"
        write_json(args.out, res)
        return
    td, xsd = [], []
    for p in probs:
        t1 = time.perf_counter(); xd = daqp_cascade(p); td.append(time.perf_counter() - t1); xsd.append(xd)
    n64 = np.array([slack_norms(p, x) for p, x in zip(probs, xs64)])
    n32 = np.array([slack_norms(p, x) for p, x in zip(probs, xs32)])
    nd = np.array([slack_norms(p, x) for p, x in zip(probs, xsd)])
    res["latency"].update(daqp_cascade_median_us=1e6 * float(np.median(td)), daqp_cascade_p90_us=1e6 * float(np.percentile(td, 90)))
    # Lexicographic order decides which answer is better: at the first level where the two differ
    # (by more than 1e-7 relative), the lower slack norm. The DAQP cascade's regularisation and
    # slack margins (1e-9) can buy a lower slack further down for a higher one above.
    ours_first = daqp_first = 0
    for a, b in zip(n64, nd):
        d = np.nonzero(np.abs(a - b) > 1e-7 * (1 + b))[0]
        if len(d):
            ours_first += int(a[d[0]] < b[d[0]]); daqp_first += int(a[d[0]] > b[d[0]])
    res["accuracy"] = dict(
        f64_vs_daqp_max_rel=float(np.max(np.abs(n64 - nd) / (1 + nd))),
        f64_vs_daqp_first_difference_lower=dict(ours=ours_first, daqp=daqp_first, of=len(n64)),
        f32_vs_f64_max_rel=float(np.max(np.abs(n32 - n64) / (1 + n64))),
        f32_vs_f64_x_max_rel=float(max(np.max(np.abs(a - b)) / (1 + np.max(np.abs(b))) for a, b in zip(xs32, xs64))),
        mean_level_norms_f64=n64.mean(0).tolist())

    L = res["latency"]; A = res["accuracy"]
    print("\n| CPU single problem (n=%d) | median us | p90 us |" % L["n"])
    print("| --- | --- | --- |")
    print(f"| wbcl_jax.hqp float64 (jit) | {L['jax_f64_median_us']:.0f} | {L['jax_f64_p90_us']:.0f} |")
    print(f"| wbcl_jax.hqp float32 (jit) | {L['jax_f32_median_us']:.0f} | |")
    print(f"| DAQP cascade (numpy glue) | {L['daqp_cascade_median_us']:.0f} | {L['daqp_cascade_p90_us']:.0f} |")
    print("\n| accuracy (level slack norms, max relative) | value |")
    print("| --- | --- |")
    print(f"| float64 vs DAQP cascade | {A['f64_vs_daqp_max_rel']:.2e} |")
    lo = A["f64_vs_daqp_first_difference_lower"]
    print(f"| first level that differs (> 1e-7 rel.): lower slack ours / DAQP's, of {lo['of']} | {lo['ours']} / {lo['daqp']} |")
    print(f"| float32 vs float64 | {A['f32_vs_f64_max_rel']:.2e} |")
    print(f"| float32 vs float64, x (max abs / (1+max abs)) | {A['f32_vs_f64_x_max_rel']:.2e} |")
    write_json(args.out, res)


if __name__ == "__main__":
    main()
