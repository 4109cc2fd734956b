"""Renders docs/media/ours_stairs_steered.gif: checkpoints/rough_air_stairs (student + estimator, whole-body
follower of experiments/deploy/flat_stiff.toml, 20 N m cap) on the 12 cm stairs at 0.5 m/s, steered by the
eval's operator, until it reaches the table's goal (x >= 3.45 m, the top) or 15 s. C engine. It is Table IV's
second stairs trial (seed 1, its start 0-0.3 m aside and off heading); the first (seed 0, the spawn) falls at the
first riser, as 3 of the 10 do.

    python docs/media/make_ours_stairs_gif.py
"""
from wbcl_jax import robot, viz
from wbcl_jax.deploy import config as cfg_lib
from wbcl_jax.deploy.controllers import PolicyController
from wbcl_jax.deploy.interface import run_episode
from wbcl_jax.deploy.operator import Operator
from wbcl_jax.eval.experiments import goal_reached, goal_x, step_command, trial_init
from wbcl_jax.rl.policy import Policy

spec = robot.robot_spec(robot.load_model("flat"))
cfg = cfg_lib.load_deploy_config("experiments/deploy/flat_stiff.toml", spec=spec)
ctrl = PolicyController.from_config(Policy.from_checkpoint("checkpoints/rough_air_stairs"), cfg)
log = run_episode(ctrl, "stairs", step_command((0.5, 0.0, 0.0), 0.5), 15.0, seed=1, init=trial_init(0, 1), steer=Operator(),
                  stop_when=goal_reached(goal_x("stairs")), control_dt=cfg.control_dt, plant=cfg.plant_options(),
                  noise=cfg.noise)
print("fell", log.fell, "end", log.t[-1], "x", log.base_pos[-1, 0])
m = robot.load_model("stairs")
print(viz.save_episode_video(log, m, "docs/media/ours_stairs_steered.gif", every=80, width=256, height=192))  # 6.25 fps
