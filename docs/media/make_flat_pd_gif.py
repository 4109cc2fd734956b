"""Renders docs/media/flat_pd_walk_0p5.gif: checkpoints/flat_pd, PD follower, 0.5 m/s, 5 s, C engine.

    python docs/media/make_flat_pd_gif.py
"""
from wbcl_jax import robot, viz
from wbcl_jax.baselines import policy_controller
from wbcl_jax.deploy.interface import run_episode
from wbcl_jax.rl.policy import Policy
from wbcl_jax.eval import metrics
ctrl = policy_controller(Policy.from_checkpoint("checkpoints/flat_pd"), "pd", "flat_pd")
log = run_episode(ctrl, "flat", (0.5, 0.0, 0.0), 5.0, seed=0)
print("fell", log.fell, "sse", metrics.steady_state_error(log, start_s=2.5))
m = robot.load_model("flat")
print(viz.save_episode_video(log, m, "docs/media/flat_pd_walk_0p5.gif", every=40, width=320, height=240))  # 12.5 fps
