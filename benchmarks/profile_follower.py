"""The batched follower's cost against the batch size, and a profiler trace of one batch.

    python benchmarks/profile_follower.py --experiment experiments/rough_air_stairs_high.json \
        --envs 1024,4096,16384 --trace-envs 4096 --trace-dir $OUT/trace --out $OUT/profile_follower.json

Rows: the follower alone (assembly + HQP, jitted and vmapped, as ``bench_follower.py --only-follower``)
at each batch size, same standing states and targets, written after every row. If a batch of 4x the
envs costs much less than 4x the time, the sequential kernel count (not the arithmetic) sets the cost,
and more envs per batch is the training lever. The trace (``--trace-envs``) is summarised by
``trace_summary.py``: device busy time against wall time, and the kernels that take it.
"""

from __future__ import annotations

import argparse
import time

import jax

from bench_follower import base_config, batched_follower, timeit, _solver_summary
from common import machine, write_json
import trace_summary
from wbcl_jax.follower.wbc import WholeBodyFollower
from wbcl_jax.robot import load_model, robot_spec


def batch(m, spec, wbc, n, spread):
    """A no-argument call of the jitted, vmapped follower on ``n`` standing states and targets."""
    _, dx, inp, fs, f = batched_follower(m, spec, wbc, n, spread)
    return lambda: f(dx, inp, fs)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--experiment", default=None, help="training config JSON whose follower is profiled")
    ap.add_argument("--envs", default="1024,4096,16384", help="comma list of batch sizes")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--target-spread", type=float, default=0.3)
    ap.add_argument("--trace-envs", type=int, default=0, help="batch size to trace (0: no trace)")
    ap.add_argument("--trace-calls", type=int, default=3)
    ap.add_argument("--trace-dir", default="trace")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    m = load_model("flat")
    spec = robot_spec(m)
    cfg = base_config("training", a.experiment)
    wbc = WholeBodyFollower(spec, cfg)
    res = dict(machine(), experiment=a.experiment, kp=cfg.kp, kd=cfg.kd, torque_cap=cfg.torque_cap,
               max_iter=cfg.max_iter, batch_stop=cfg.batch_stop, target_spread=a.target_spread, rows=[])
    sizes = [int(v) for v in a.envs.split(",") if v]
    if a.trace_envs and a.trace_envs not in sizes:
        sizes.append(a.trace_envs)
    for n in sizes:
        call = batch(m, spec, wbc, n, a.target_spread)
        t0 = time.perf_counter()
        _, st = jax.block_until_ready(call())
        compile_s = time.perf_counter() - t0
        t = timeit(call, a.reps)
        row = dict(envs=n, follower_ms=t * 1e3, us_per_env=t * 1e6 / n, compile_s=compile_s, **_solver_summary(st))
        res["rows"].append(row)
        print(f"envs {n:6d}: follower {t * 1e3:8.2f} ms ({t * 1e6 / n:.2f} us/env), mean iterations "
              f"{row['mean_iterations']:.1f}, status {row['status_counts']}, compile {compile_s:.0f} s", flush=True)
        write_json(a.out, res)
        if n == a.trace_envs:
            with jax.profiler.trace(a.trace_dir, create_perfetto_trace=True):
                for _ in range(a.trace_calls):
                    jax.block_until_ready(call())
            s = trace_summary.summarise(a.trace_dir, top=40)
            s["calls"] = a.trace_calls
            s["envs"] = n
            res["trace"] = s
            write_json(a.out, res)
            busy = max((r["busy_ms"] for r in s["threads"] if "gpu" in r["process"].lower()), default=float("nan"))
            print(f"trace at {n} envs, {a.trace_calls} calls: {s['device_events']} device events "
                  f"({s['device_events'] / a.trace_calls:.0f} a call), busiest device thread {busy:.1f} ms", flush=True)
            for r in s["threads"][:8]:
                print(f"  {r['process']} / {r['thread']}: {r['events']} events, busy {r['busy_ms']:.1f} ms, "
                      f"span {r['span_ms']:.1f} ms")
            for r in s["top_ops"][:25]:
                print(f"  {r['total_ms']:8.2f} ms {r['count']:6d} x {r['mean_us']:7.1f} us  {r['name'][:80]}")


if __name__ == "__main__":
    main()
