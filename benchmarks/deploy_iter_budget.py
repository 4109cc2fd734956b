"""Closed-loop deployment walk under iteration budgets: tick cost, real time, what the robot does.

    python benchmarks/deploy_iter_budget.py '[5, null, 8]' [COMMAND_VX] [OUT.json]

``flat_pd`` under stiff tracking (T4 kp 2000 / kd 90, 20 N m torque cap: the caps bind in most
ticks), flat, 3 s per budget (``null``: none), then 1 s paced to wall time; pinned to core 1.
Prints per budget: follower tick p50/p90/p99 [ms], share over 2 ms, share at status 1, active-set
iterations a tick, mean vx over the second half, lowest trunk height, largest |tau|, fell, the
real-time rate and overrun ticks (docs/deploy.md, "An iteration budget a tick").
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time

os.sched_setaffinity(0, {1})  # before JAX starts (docs/benchmarks.md, "CPU thread pool")
REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from bench_deploy import make_policy  # noqa: E402
from wbcl_jax.deploy.controllers import PolicyController  # noqa: E402
from wbcl_jax.deploy.loop import PlantOptions, run_episode  # noqa: E402

STIFF = dict(kp=2000.0, kd=90.0, torque_cap=20.0)  # experiments/deploy/stiff_tracking.toml


def measure(policy, budget, cmd) -> dict:
    ov = dict(STIFF) if budget is None else dict(STIFF, iter_budget=budget)
    ctrl = PolicyController(policy, "wbc", overrides=ov)
    plant = PlantOptions(stand_time=0.0)
    run_episode(ctrl, "flat", cmd, 0.02, plant=plant)  # compile
    log = run_episode(ctrl, "flat", cmd, 3.0, plant=plant)
    ft = np.asarray(log.info["follower_time"]) * 1e3
    st = np.asarray(log.info["follower_status"])
    it = np.asarray(log.info["follower_iterations"])
    t0 = time.perf_counter()
    rt = run_episode(ctrl, "flat", cmd, 1.0, realtime=True, plant=plant)
    wall = time.perf_counter() - t0
    n = len(log.base_lin_vel_body)
    return dict(p50=np.percentile(ft, 50), p90=np.percentile(ft, 90), p99=np.percentile(ft, 99),
                over2=float(np.mean(ft > 2.0)), status1=float(np.mean(st == 1)), it=float(it.mean()),
                vx=float(log.base_lin_vel_body[n // 2:, 0].mean()), zmin=float(log.base_pos[:, 2].min()),
                taumax=float(np.abs(log.tau).max()), fell=float(log.fell), rt_hz=500.0 / wall,
                rt_overruns=float(rt.overruns))


def main(argv):
    budgets = json.loads(argv[0])
    cmd = np.array([float(argv[1]) if len(argv) > 1 else 0.8, 0.0, 0.0])
    policy = make_policy(str(REPO / "checkpoints" / "flat_pd"))
    runs = []
    for b in budgets:
        res = measure(policy, b, cmd)
        runs.append(dict(iter_budget=b, **res))
        print(b, " ".join(f"{k} {v:.3f}" for k, v in res.items()), flush=True)
    if len(argv) > 2:
        pathlib.Path(argv[2]).write_text(json.dumps(runs, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
