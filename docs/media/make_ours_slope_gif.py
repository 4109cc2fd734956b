"""Renders docs/media/ours_slope_steered.gif: checkpoints/rough_air_dagger (student + estimator, whole-body
follower of experiments/deploy/flat_stiff.toml, 20 N m cap) on the 20 deg slope at 0.5 m/s, steered by
the eval's operator, until it reaches the table's goal (x >= 6.85 m). C engine.

    python docs/media/make_ours_slope_gif.py
"""
from wbcl_jax import robot, viz
from wbcl_jax.deploy import config as cfg_lib
from wbcl_jax.deploy.controllers import PolicyController
from wbcl_jax.deploy.interface import run_episode
from wbcl_jax.deploy.operator import Operator
from wbcl_jax.eval.experiments import goal_reached, goal_x, step_command
from wbcl_jax.rl.policy import Policy

spec = robot.robot_spec(robot.load_model("flat"))
cfg = cfg_lib.load_deploy_config("experiments/deploy/flat_stiff.toml", spec=spec)
ctrl = PolicyController.from_config(Policy.from_checkpoint("checkpoints/rough_air_dagger"), cfg)
log = run_episode(ctrl, "slope", step_command((0.5, 0.0, 0.0), 0.5), 20.0, seed=0, steer=Operator(),
                  stop_when=goal_reached(goal_x("slope")), control_dt=cfg.control_dt, plant=cfg.plant_options(),
                  noise=cfg.noise)
print("fell", log.fell, "end", log.t[-1], "x", log.base_pos[-1, 0])
m = robot.load_model("slope")
print(viz.save_episode_video(log, m, "docs/media/ours_slope_steered.gif", every=80, width=256, height=192))  # 6.25 fps
