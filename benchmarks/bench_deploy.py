"""Deployment loop on the CPU: follower tick latency and whether the loop keeps 500 Hz in real time.

    python benchmarks/bench_deploy.py                       # untrained policy (cpu_small networks), 1 s
    python benchmarks/bench_deploy.py --checkpoint runs/flat --seconds 5 --out bench_deploy.json
    python benchmarks/bench_deploy.py --threads default     # XLA's own thread pool instead of one thread
    python benchmarks/bench_deploy.py --cpu 1               # the whole process pinned to core 1
    python benchmarks/bench_deploy.py --checkpoint checkpoints/flat_pd --cpu 1 --command 0.8 0 0 --seconds 3 \
        --realtime-seconds 1 --follower-set kp=2000 --follower-set kd=90 --follower-set torque_cap=20 \
        --sweep 'iter_budget=[5, null, 8]'               # one WBC follower field swept (null: the default)

Rows (wall time per call, closed loop on the MuJoCo plant, flat ground, standing/stepping in place):
  * "C-engine terms": dynamics.terms_mujoco on the controller's internal model (mj_fwdPosition,
    mj_fwdVelocity, M, J, Jdot qdot), alone;
  * "WBC follower tick": one follower tick of PolicyController (internal state from sensors, terms,
    jitted HQP solve of the deployment stack, conversion) - the 500 Hz budget is 2 ms, target p99 < 0.5 ms;
  * the same split by whether the active-set solver iterated (a tick the checked equality cascade
    answers needs none; the rest run the active set, mostly the landing transient after spawn);
  * "PD follower tick", "policy tick (50 Hz)": the other parts, for scale;
  * "controller tick": everything the controller does in a tick (follower + the policy on every 10th),
    as wall time and as the process's CPU time (on a shared machine the wall time mostly measures
    the other processes; the CPU time is what the tick costs);
  * ``--stand-time S``: each episode starts after S s of a PD stand (the robot standing on loaded
    feet) instead of at the env's spawn 5 mm above the ground;
  * real time: the same loop paced to wall time (run_episode(realtime=True)), overrunning ticks
    counted, and the rate it achieved;
  * the walk: mean forward speed over the second half, lowest trunk height, largest |tau|, fell,
    share of ticks at solver status 1, active-set iterations a tick;
  * ``--sweep KEY=[v, ...]``: only the WBC follower, once per value of one FollowerConfig field (on
    top of ``--follower-set``; ``null`` leaves the field at its default): tick percentiles, the walk
    and the real-time rate per value, one row each (docs/deploy.md, "An iteration budget a tick").
"""

from __future__ import annotations

import argparse
import os
import sys

if "--threads" not in sys.argv or sys.argv[sys.argv.index("--threads") + 1] != "default":
    # Same as python -m wbcl_jax.deploy: one XLA thread (see wbcl_jax/deploy/__main__.py).
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

if "--cpu" in sys.argv:
    # Before jax is imported: XLA's CPU client sizes its thread pool from the affinity (one thread).
    os.sched_setaffinity(0, {int(sys.argv[sys.argv.index("--cpu") + 1])})

import json  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from wbcl_jax import dynamics  # noqa: E402
from wbcl_jax.deploy.controllers import PolicyController  # noqa: E402
from wbcl_jax.deploy.loop import PlantOptions, run_episode  # noqa: E402
from wbcl_jax.deploy.monitor import _stats  # noqa: E402
from common import machine, markdown_table, write_json  # noqa: E402  (benchmarks/ is on sys.path)

REPO = pathlib.Path(__file__).resolve().parents[1]


def make_policy(checkpoint):
    from wbcl_jax.rl import config as config_lib
    from wbcl_jax.rl.networks import Networks
    from wbcl_jax.rl.policy import Policy

    if checkpoint:
        return Policy.from_checkpoint(checkpoint)
    cfg = config_lib.from_dict(json.loads((REPO / "experiments" / "cpu_small.json").read_text()))
    nets = Networks(cfg.networks)
    params = nets.init(jax.random.PRNGKey(0), cfg.env_config().history_length)
    norm = jax.tree_util.tree_map(jax.numpy.asarray, nets.init_normalizer())
    return Policy(cfg, params, norm, {"note": "untrained (benchmark)"})


def bench_terms(ctrl: PolicyController, n: int) -> np.ndarray:
    m, d, spec = ctrl.model, ctrl.data, ctrl.spec
    d.qpos[3] = 1.0
    d.qpos[spec.qpos_adr] = spec.default_pose
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        dynamics.terms_mujoco(m, d, spec)
        ts.append(time.perf_counter() - t0)
    return np.asarray(ts)


def row(name, x, budget_ms=2.0):
    s = _stats(x)
    return {"what": name, "n": s["n"], "p50 ms": s["p50_ms"], "p99 ms": s["p99_ms"], "max ms": s["max_ms"],
            "over 2 ms": f"{100 * float(np.mean(np.asarray(x) * 1e3 > budget_ms)):.1f} %"}


def walk_summary(log) -> dict:
    """What the robot did in a measured WBC episode, beside what the follower cost."""
    ft = np.asarray(log.info["follower_time"]) * 1e3
    n = len(log.base_lin_vel_body)
    return {"vx_second_half": float(log.base_lin_vel_body[n // 2:, 0].mean()),
            "trunk_z_min": float(log.base_pos[:, 2].min()), "tau_abs_max": float(np.abs(log.tau).max()),
            "fell": bool(log.fell), "status1_share": float(np.mean(np.asarray(log.info["follower_status"]) == 1)),
            "iterations_mean": float(np.mean(log.info["follower_iterations"])),
            "over_2ms_share": float(np.mean(ft > 2.0))}


def sweep(policy, cmd, plant, a, base, key, values) -> list:
    """The WBC follower once per value of ``key``: tick percentiles, the walk, real time."""
    out = []
    for v in values:
        ov = dict(base or {})
        if v is not None:
            ov[key] = v
        ctrl = PolicyController(policy, "wbc", overrides=ov or None)
        run_episode(ctrl, "flat", cmd, 0.02, plant=plant)  # compile
        log = run_episode(ctrl, "flat", cmd, a.seconds, plant=plant)
        s = _stats(log.info["follower_time"])
        t0 = time.perf_counter()
        rt = run_episode(ctrl, "flat", cmd, a.realtime_seconds, realtime=True, plant=plant)
        wall = time.perf_counter() - t0
        out.append({key: v, "p50 ms": s["p50_ms"], "p99 ms": s["p99_ms"], "max ms": s["max_ms"],
                    **walk_summary(log), "realtime Hz": len(rt) / wall, "realtime overruns": rt.overruns})
        print(" ".join(f"{k} {x:.3f}" if isinstance(x, float) else f"{k} {x}" for k, x in out[-1].items()),
              flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", help="a trained policy (default: untrained cpu_small networks)")
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per measured episode")
    ap.add_argument("--realtime-seconds", type=float, default=0.5, help="simulated seconds of the real-time runs")
    ap.add_argument("--command", type=float, nargs=3, default=(0.3, 0.0, 0.0))
    ap.add_argument("--threads", choices=("one", "default"), default="one", help="XLA CPU threads")
    ap.add_argument("--cpu", type=int, metavar="N", help="pin the process to CPU core N (set before jax starts)")
    ap.add_argument("--stand-time", type=float, default=0.0, metavar="S",
                    help="seconds of a PD stand before each episode's controller takes over (PlantOptions.stand_time); "
                         "0: start at the env's spawn, 5 mm above the ground (the landing transient is then measured too)")
    ap.add_argument("--out", help="write the results as JSON")
    ap.add_argument("--follower-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a deployment FollowerConfig override (VALUE as JSON), e.g. fast_iters=3; repeatable")
    ap.add_argument("--sweep", metavar="KEY=[V, ...]",
                    help="WBC only: repeat the measured and real-time episodes for each value (JSON list) of one "
                         "FollowerConfig field")
    a = ap.parse_args(argv)

    policy = make_policy(a.checkpoint)
    cmd = np.asarray(a.command)
    res = {"machine": machine(), "threads": a.threads, "seconds": a.seconds, "command": list(cmd),
           "checkpoint": a.checkpoint or "untrained cpu_small networks", "load_avg_start": os.getloadavg(),
           "cpu_affinity": sorted(os.sched_getaffinity(0)), "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "stand_time": a.stand_time}
    plant = PlantOptions(stand_time=a.stand_time)

    t0 = time.perf_counter()
    overrides = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in a.follower_set)} or None
    res["follower_overrides"] = overrides
    if a.sweep:
        key, values = a.sweep.split("=", 1)
        values = json.loads(values)
        if not isinstance(values, list):
            ap.error(f"--sweep: the values must be a JSON list, got {values!r}")
        res["sweep"] = sweep(policy, cmd, plant, a, overrides, key, values)
        print(markdown_table(res["sweep"], list(res["sweep"][0])))
        write_json(a.out, res)
        return
    wbc = PolicyController(policy, "wbc", overrides=overrides)
    log_w = run_episode(wbc, "flat", cmd, 0.02, plant=plant)  # warm-up: compiles (in reset) and a few ticks
    res["wbc_compile_and_warmup_s"] = time.perf_counter() - t0
    log_w = run_episode(wbc, "flat", cmd, a.seconds, plant=plant)
    pd = PolicyController(policy, "pd")
    run_episode(pd, "flat", cmd, 0.02, plant=plant)
    log_p = run_episode(pd, "flat", cmd, a.seconds, plant=plant)
    terms = bench_terms(wbc, 2000)
    iw, ip = log_w.info, log_p.info
    rows = [row("C-engine terms (terms_mujoco)", terms),
            row("WBC follower tick (deployment stack)", iw["follower_time"]),
            row("WBC follower tick, ticks without active-set iterations",
                np.asarray(iw["follower_time"])[np.asarray(iw["follower_iterations"]) == 0]),
            row("WBC follower tick, ticks with active-set iterations",
                np.asarray(iw["follower_time"])[np.asarray(iw["follower_iterations"]) > 0]),
            row("PD follower tick", ip["follower_time"]),
            row("policy tick (50 Hz, student + estimator)", np.asarray(iw["policy_time"])[iw["policy_tick"]]),
            row("controller tick, WBC", log_w.tick_time),
            row("controller tick, PD", log_p.tick_time),
            row("controller tick, WBC: process CPU time", iw["tick_cpu_time"]),
            row("controller tick, PD: process CPU time", ip["tick_cpu_time"])]
    res["rows"] = rows
    res["wbc_solver"] = {"status_counts": {int(k): int(v) for k, v in zip(*np.unique(iw["follower_status"],
                                                                                      return_counts=True))},
                         "iterations_mean": float(np.mean(iw["follower_iterations"])),
                         "fallbacks": int(np.sum(iw["follower_fallback"])), "fell": bool(log_w.fell)}
    res["walk"] = walk_summary(log_w)

    rt = []
    for name, ctrl in (("WBC", wbc), ("PD", pd)):
        t0 = time.perf_counter()
        log = run_episode(ctrl, "flat", cmd, a.realtime_seconds, realtime=True, plant=plant)
        wall = time.perf_counter() - t0
        n = len(log)
        rt.append({"follower": name, "ticks": n, "simulated s": n * 0.002, "wall s": wall,
                   "achieved Hz": n / wall, "overrun ticks": log.overruns,
                   "keeps 500 Hz": "yes" if log.overruns <= 0.01 * n else "no"})
    res["realtime"] = rt
    res["load_avg_end"] = os.getloadavg()

    print(f"## Deployment loop on the CPU ({res['machine']['date']}, jax {jax.__version__}, mujoco "
          f"{mujoco.__version__}, XLA threads: {a.threads}, CPUs {res['cpu_affinity']}, load avg {res['load_avg_start'][0]:.1f}, "
          f"PD stand before hand-over {a.stand_time:g} s)\n")
    print(markdown_table(rows, ["what", "n", "p50 ms", "p99 ms", "max ms", "over 2 ms"]))
    print(f"\nWBC solver over the episode: {res['wbc_solver']}; "
          f"compile + warm-up {res['wbc_compile_and_warmup_s']:.1f} s")
    p99 = rows[1]["p99 ms"]
    first = np.nonzero(np.asarray(iw["follower_iterations"]) > 0)[0]
    res["wbc_solver"]["ticks_with_iterations"] = first.tolist()
    print(f"ticks with active-set iterations: {len(first)} of {len(iw['follower_iterations'])}, at ticks "
          f"{first.tolist()[:20]}{' ...' if len(first) > 20 else ''}")
    print(f"\nfollower tick p99 {p99:.3f} ms against the 0.5 ms target: {'met' if p99 < 0.5 else 'NOT met'}\n")
    print(markdown_table(rt, ["follower", "ticks", "simulated s", "wall s", "achieved Hz", "overrun ticks",
                              "keeps 500 Hz"]))
    write_json(a.out, res)


if __name__ == "__main__":
    main()
