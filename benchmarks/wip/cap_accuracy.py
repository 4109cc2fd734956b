# CPU: the training follower's capped torques (max_iter 5, batch_stop 0.05) against a converged solve
# (max_iter 60, no batch_stop) on the same float32 problems (bench_follower's stress problems).
import dataclasses, pathlib, sys
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import jax, jax.numpy as jnp, numpy as np
from bench_follower import base_config, make_inputs, standing_data
from wbcl_jax.follower.wbc import WholeBodyFollower
from wbcl_jax.robot import load_model, robot_spec
from mujoco import mjx
m = load_model("flat"); spec = robot_spec(m); mx = mjx.put_model(m)
cfg = base_config("training", str(pathlib.Path(__file__).resolve().parents[2] / "experiments" / "rough_air_stairs_high.json"))
n = 48
spread = float(sys.argv[1]) if len(sys.argv) > 1 else 0.3
dx = standing_data(m, spec, n); out = {}
for name, kw in (("capped", {}), ("converged", dict(max_iter=60, batch_stop=0.0))):
    w = WholeBodyFollower(spec, dataclasses.replace(cfg, block_rank=True, **kw))
    inp = make_inputs(spec, w, n, spread)
    fs = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), w.init_state())
    tau, st = jax.jit(jax.vmap(lambda d, i, s: w(mx, d, i, s)))(dx, inp, fs)
    out[name] = (np.asarray(tau), np.asarray(st.info.iterations), np.asarray(st.info.status))
d = np.abs(out["capped"][0] - out["converged"][0])
print("spread", spread, "max |dtau|", d.max(), "median", np.median(d), "p90 per env max", np.percentile(d.max(1), 90),
      "envs with >1 N m", int((d.max(1) > 1).sum()), "of", n)
for k, v in out.items():
    print(k, "iterations mean", v[1].mean(), "status", np.bincount(v[2], minlength=3))
