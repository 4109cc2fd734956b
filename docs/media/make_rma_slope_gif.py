"""Renders docs/media/rma_slope_steered.gif: checkpoints/rma (student, PD follower) on the 20 deg slope
at 0.5 m/s, steered by the eval's operator, until it reaches the table's goal (x >= 6.85 m). C engine.

    python docs/media/make_rma_slope_gif.py
"""
from wbcl_jax import robot, viz
from wbcl_jax.baselines import make_controller
from wbcl_jax.deploy.interface import run_episode
from wbcl_jax.deploy.operator import Operator
from wbcl_jax.eval.experiments import goal_reached, goal_x, step_command

ctrl = make_controller("rma", "checkpoints/rma")
log = run_episode(ctrl, "slope", step_command((0.5, 0.0, 0.0), 0.5), 20.0, seed=0, steer=Operator(),
                  stop_when=goal_reached(goal_x("slope")))
print("fell", log.fell, "end", log.t[-1], "x", log.base_pos[-1, 0])
m = robot.load_model("slope")
print(viz.save_episode_video(log, m, "docs/media/rma_slope_steered.gif", every=80, width=256, height=192))  # 6.25 fps
