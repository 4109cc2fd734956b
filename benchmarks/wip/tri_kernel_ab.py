"""A/B of ``FollowerConfig.tri_kernel`` (the active-set steps' Cholesky solves as one Pallas kernel) on the
stairs run's training follower: same states, targets and initial states, times interleaved in one process,
and how far the torques land apart. docs/hqp.md.

    python benchmarks/wip/tri_kernel_ab.py --envs 4096 --reps 5 --out ab.json
"""
import argparse
import dataclasses
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from bench_follower import base_config, batched_follower  # noqa: E402
from common import machine, timeit, write_json  # noqa: E402
from wbcl_jax.follower.wbc import WholeBodyFollower  # noqa: E402
from wbcl_jax.robot import load_model, robot_spec  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--envs", type=int, default=8)
ap.add_argument("--reps", type=int, default=3)
ap.add_argument("--rounds", type=int, default=2)
ap.add_argument("--spread", type=float, default=0.3)
ap.add_argument("--out", default=None)
a = ap.parse_args()
m = load_model("flat")
spec = robot_spec(m)
cfg = base_config("training", str(pathlib.Path(__file__).resolve().parents[2] / "experiments" / "rough_air_stairs_high.json"))
res = dict(machine(), envs=a.envs, spread=a.spread, max_iter=cfg.max_iter, batch_stop=cfg.batch_stop, rows=[])
fns = {}
for on in (False, True):
    _, dx, inp, fs, f = batched_follower(m, spec, WholeBodyFollower(spec, dataclasses.replace(cfg, tri_kernel=on)),
                                         a.envs, a.spread)
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(dx, inp, fs))
    res[f"compile_s_{on}"] = time.perf_counter() - t0
    fns[on] = (f, out)
tau = {on: np.asarray(o[1][0]) for on, o in fns.items()}
# The baseline for "apart": the off build on targets moved by 1e-6 rad, i.e. how far rounding-sized changes
# carry through a capped active-set path.
jit_off = fns[False][0]
inp_p = inp.replace(target=inp.target + 1e-6 * np.random.default_rng(0).uniform(-1, 1, inp.target.shape).astype(np.float32))
dp = np.abs(np.asarray(jit_off(dx, inp_p, fs)[0]) - tau[False])
res.update(perturbed_max_dtau=float(dp.max()), perturbed_median_dtau=float(np.median(dp)),
           perturbed_envs_over_0p1=int((dp.max(1) > 0.1).sum()))
print(f"off vs off at targets +-1e-6 rad: |dtau| max {dp.max():.3g} median {np.median(dp):.3g} N m; envs > 0.1 N m apart "
      f"{res['perturbed_envs_over_0p1']} of {a.envs}", flush=True)
d = np.abs(tau[True] - tau[False])
res.update(max_dtau=float(d.max()), median_dtau=float(np.median(d)),
           envs_over_0p1=int((d.max(1) > 0.1).sum()),
           iterations={str(on): float(np.asarray(o[1][1].info.iterations).mean()) for on, o in fns.items()})
print(f"|dtau| max {d.max():.3g} median {np.median(d):.3g} N m; envs > 0.1 N m apart {res['envs_over_0p1']} of {a.envs}; "
      f"iterations {res['iterations']}", flush=True)
for r in range(a.rounds):
    for on in (False, True):
        t, _ = timeit(lambda: fns[on][0](dx, inp, fs), repeats=a.reps)
        res["rows"].append(dict(round=r, tri_kernel=on, follower_ms=t * 1e3))
        print(f"round {r} tri_kernel {on}: {t * 1e3:.2f} ms", flush=True)
        write_json(a.out, res)
