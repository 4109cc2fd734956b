"""CPU: the training follower's capped torques (the stairs run's: max_iter 5, batch_stop 0.05) against a
converged solve (max_iter 60, no batch_stop) on the same float32 stress problems (bench_follower's: 48
standing states, targets up to 0.3 rad off the pose). docs/hqp.md, "How far the capped training follower
lands from the HQP's answer".

    python benchmarks/wip/cap_accuracy.py          # both from a cold start
    python benchmarks/wip/cap_accuracy.py --warm   # both from the converged solve's working sets of the
                                                   # same states at targets 0.02 rad away
    python benchmarks/wip/cap_accuracy.py --perturb 1e-6   # also: each against itself at targets moved
                                                           # by U(-1e-6, 1e-6) rad (rounding-sized inputs)
"""
import argparse
import dataclasses
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench_follower import base_config, batched_follower  # noqa: E402
from wbcl_jax.follower.wbc import WholeBodyFollower  # noqa: E402
from wbcl_jax.robot import load_model, robot_spec  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--warm", action="store_true")
ap.add_argument("--envs", type=int, default=48)
ap.add_argument("--spread", type=float, default=0.3)
ap.add_argument("--perturb", type=float, default=0.0)
a = ap.parse_args()
m = load_model("flat")
spec = robot_spec(m)
cfg = base_config("training", str(pathlib.Path(__file__).resolve().parents[2] / "experiments" / "rough_air_stairs_high.json"))
conv = WholeBodyFollower(spec, dataclasses.replace(cfg, block_rank=True, max_iter=60, batch_stop=0.0))
capd = WholeBodyFollower(spec, dataclasses.replace(cfg, block_rank=True))
_, dx, inp, fs, fc = batched_follower(m, spec, conv, a.envs, a.spread)
fk = batched_follower(m, spec, capd, a.envs, a.spread)[-1]  # same states, targets and initial states
if a.warm:
    _, fs = fc(dx, inp, fs)
    rng = np.random.default_rng(5)
    inp = inp.replace(target=inp.target + jnp.asarray(0.02 * rng.uniform(-1, 1, inp.target.shape), jnp.float32))
out = {name: f(dx, inp, fs) for name, f in (("capped", fk), ("converged", fc))}
d = np.abs(np.asarray(out["capped"][0]) - np.asarray(out["converged"][0]))
print(f"{'warm' if a.warm else 'cold'}: max |dtau| {d.max():.2f}, median {np.median(d):.2f}, p90 of the per-env max "
      f"{np.percentile(d.max(1), 90):.2f} N m; envs with a joint > 1 N m apart: {int((d.max(1) > 1).sum())} of {a.envs}")
for name, (_, st) in out.items():
    print(name, "iterations mean", np.asarray(st.info.iterations).mean(),
          "status", np.bincount(np.asarray(st.info.status), minlength=3))
if a.perturb:
    moved = inp.replace(target=inp.target + jnp.asarray(
        a.perturb * np.random.default_rng(7).uniform(-1, 1, inp.target.shape), jnp.float32))
    for name, f in (("capped", fk), ("converged", fc)):
        tau_m, st_m = f(dx, moved, fs)
        dp = np.abs(np.asarray(tau_m) - np.asarray(out[name][0]))
        print(f"{name} against itself at targets +-{a.perturb:g} rad: max |dtau| {dp.max():.3g}, median {np.median(dp):.3g} "
              f"N m; envs with a joint > 0.1 N m apart: {int((dp.max(1) > 0.1).sum())} of {a.envs}")
        if name == "converged":
            # Where the jumps come from: the first level whose final active or violated rows changed.
            w0, w1 = out[name][1].warm, st_m.warm
            first = np.full(a.envs, -1)
            for k in range(len(w0.active) - 1, -1, -1):
                ch = np.any(np.asarray(w0.active[k]) != np.asarray(w1.active[k]), -1) | np.any(
                    np.asarray(w0.violated[k]) != np.asarray(w1.violated[k]), -1)
                first = np.where(ch, k, first)
            jump = dp.max(1) > 0.1
            for lab, sel in (("jumped", jump), ("did not", ~jump)):
                print(f"  {lab} ({int(sel.sum())}): first level with changed active/violated rows "
                      f"{dict(zip(*np.unique(first[sel], return_counts=True)))} (-1: none)")
