"""Renders one episode of a method on a scene as a GIF (C engine), for the README's pictures.

The README's GIFs, each one command:

    python docs/media/make_gif.py flat_pd --checkpoint checkpoints/flat_pd --scene flat --walk 5 --every 40 \
        --size 320 240 --out docs/media/flat_pd_walk_0p5.gif
    python docs/media/make_gif.py rma --checkpoint checkpoints/rma --scene slope \
        --out docs/media/rma_slope_steered.gif
    python docs/media/make_gif.py ours --checkpoint checkpoints/rough_air_dagger --scene slope \
        --follower-config experiments/deploy/flat_stiff.toml --out docs/media/ours_slope_steered.gif
    python docs/media/make_gif.py ours --checkpoint checkpoints/rough_air_stairs_high --scene stairs --duration 15 \
        --trial 1 --follower-config experiments/deploy/flat_stiff.toml --out docs/media/ours_stairs_steered.gif

Without ``--walk`` the episode is a Table IV course trial: stand 0.5 s, then 0.5 m/s steered by the eval's
operator until the trunk reaches the course's goal (``goal_x``) or ``--duration`` runs out; ``--trial N``
starts where the table's trial N (eval seed 0) starts. ``--walk S`` instead walks straight at 0.5 m/s from
the spawn for S seconds, unsteered.
"""
from __future__ import annotations

import argparse


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("method", choices=("ours", "rma", "e2e", "flat_pd"),
                   help="flat_pd: a flat-ground learner with the PD follower")
    p.add_argument("--checkpoint", required=True, metavar="DIR")
    p.add_argument("--scene", required=True, help="flat, slope, stairs, rough, low_friction")
    p.add_argument("--follower-config", metavar="TOML",
                   help="ours: the deployment config whose whole-body follower and plant to use")
    p.add_argument("--duration", type=float, default=20.0, metavar="S")
    p.add_argument("--trial", type=int, default=0, help="start pose of Table IV's trial N (0 = the spawn)")
    p.add_argument("--walk", type=float, metavar="S", help="walk straight for S seconds instead of a course trial")
    p.add_argument("--every", type=int, default=80, help="one frame per this many 5 ms physics steps")
    p.add_argument("--size", type=int, nargs=2, default=(256, 192), metavar=("W", "H"))
    p.add_argument("--out", required=True, metavar="FILE.gif")
    a = p.parse_args(argv)
    if a.follower_config and a.method != "ours":
        p.error("--follower-config is the whole-body follower's: only with method 'ours'")
    return a


def readme_commands() -> list[list[str]]:
    """The argument lists of the commands in this docstring (tests check they still parse)."""
    import shlex

    text = __doc__.replace("\\\n", " ")
    return [shlex.split(line.strip())[2:] for line in text.splitlines()
            if line.strip().startswith("python docs/media/make_gif.py")]


def main(argv=None):
    a = parse_args(argv)
    from wbcl_jax import robot, viz
    from wbcl_jax.baselines import make_controller, policy_controller
    from wbcl_jax.deploy.interface import run_episode
    from wbcl_jax.deploy.operator import Operator
    from wbcl_jax.eval.experiments import course_trial
    from wbcl_jax.rl.policy import Policy

    plant = {}
    if a.follower_config:
        from wbcl_jax.deploy import config as cfg_lib
        from wbcl_jax.deploy.controllers import PolicyController

        spec = robot.robot_spec(robot.load_model("flat"))
        cfg = cfg_lib.load_deploy_config(a.follower_config, spec=spec)
        ctrl = PolicyController.from_config(Policy.from_checkpoint(a.checkpoint), cfg)
        plant = dict(control_dt=cfg.control_dt, plant=cfg.plant_options(), noise=cfg.noise)
    elif a.method == "flat_pd":
        ctrl = policy_controller(Policy.from_checkpoint(a.checkpoint), "pd", "flat_pd")
    else:
        ctrl = make_controller(a.method, a.checkpoint)

    if a.walk is not None:
        log = run_episode(ctrl, a.scene, (0.5, 0.0, 0.0), a.walk, seed=0, **plant)
    else:
        kw = course_trial(a.scene, a.trial, operator=Operator())
        log = run_episode(ctrl, a.scene, kw.pop("command"), a.duration, **kw, **plant)
    print(f"fell {log.fell}  end {log.t[-1]:.2f} s  x {log.base_pos[-1, 0]:.2f} m")
    print(viz.save_episode_video(log, robot.load_model(a.scene), a.out, every=a.every,
                                 width=a.size[0], height=a.size[1]))


if __name__ == "__main__":
    main()
