# As cap_accuracy.py, but warm-started: both followers start from the converged solve's working sets
# of the same states at targets 0.02 rad away (about one control step's change of the policy's targets).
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
dx = standing_data(m, spec, n)
conv = WholeBodyFollower(spec, dataclasses.replace(cfg, block_rank=True, max_iter=60, batch_stop=0.0))
capd = WholeBodyFollower(spec, dataclasses.replace(cfg, block_rank=True))
inp0 = make_inputs(spec, conv, n, 0.3)
rng = np.random.default_rng(5)
inp1 = inp0.replace(target=inp0.target + jnp.asarray(0.02 * rng.uniform(-1, 1, (n, 18)), jnp.float32))
fs = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), conv.init_state())
fc = jax.jit(jax.vmap(lambda d, i, s: conv(mx, d, i, s)))
fk = jax.jit(jax.vmap(lambda d, i, s: capd(mx, d, i, s)))
_, s1 = fc(dx, inp0, fs)
tc, sc = fc(dx, inp1, s1)
tk, sk = fk(dx, inp1, s1)
d = np.abs(np.asarray(tk) - np.asarray(tc))
print("warm: max |dtau|", d.max(), "median", np.median(d), "p90 per env max", np.percentile(d.max(1), 90),
      "envs with >1 N m", int((d.max(1) > 1).sum()), "of", n)
for k, st in (("capped", sk), ("converged", sc)):
    print(k, "iterations mean", np.asarray(st.info.iterations).mean(), "status", np.bincount(np.asarray(st.info.status), minlength=3))
