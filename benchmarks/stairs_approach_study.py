"""Table IV's stairs trials started nearer the first riser: does the flat run-up decide the climb?

The course's first 12 cm riser is at x = 1 m and its trials start at x = 0. Each trial here is the
table's trial N (wbcl_jax.eval.experiments.course_trial: same seed, lateral offset, heading, operator
and goal) with only the start x changed. Used for design.md's "Stairs landing" (session 37).

    python benchmarks/stairs_approach_study.py --checkpoint checkpoints/rough_air_stairs \\
        --follower-config experiments/deploy/flat_stiff.toml --starts 0.0 0.4 0.7 --trials 5
"""
from __future__ import annotations

import argparse


def main(argv=None):
    from wbcl_jax.baselines import DEFAULT_CHECKPOINTS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINTS["ours"])
    p.add_argument("--follower-config", default="experiments/deploy/flat_stiff.toml")
    p.add_argument("--starts", type=float, nargs="+", default=[0.0, 0.7], help="start x of the trunk [m]")
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--first", type=int, default=0, help="first trial index (Table IV's trials are 0-9)")
    p.add_argument("--duration", type=float, default=15.0)
    a = p.parse_args(argv)

    from wbcl_jax import robot
    from wbcl_jax.deploy import config as cfg_lib
    from wbcl_jax.deploy.controllers import PolicyController
    from wbcl_jax.deploy.interface import run_episode
    from wbcl_jax.deploy.operator import Operator
    from wbcl_jax.eval.experiments import course_trial, goal_x
    from wbcl_jax.eval.metrics import success
    from wbcl_jax.rl.policy import Policy

    cfg = cfg_lib.load_deploy_config(a.follower_config, spec=robot.robot_spec(robot.load_model("flat")))
    ctrl = PolicyController.from_config(Policy.from_checkpoint(a.checkpoint), cfg)
    print("| start x (m) | trial | reached the top | fell (s) | highest x (m) |\n| --- | --- | --- | --- | --- |")
    lines = []
    for x0 in a.starts:
        tops = []
        for trial in range(a.first, a.first + a.trials):
            kw = course_trial("stairs", trial, operator=Operator())
            init = kw["init"] or {"xy": (0.0, 0.0), "yaw": 0.0}
            kw["init"] = {**init, "xy": (x0, init["xy"][1])}
            log = run_episode(ctrl, "stairs", duration=a.duration, control_dt=cfg.control_dt,
                              plant=cfg.plant_options(), noise=cfg.noise, **kw)
            top = success(log, goal_x("stairs"))  # Table IV's rule
            fell = f"{log.fall_time:.2f}" if log.fell else "-"
            print(f"| {x0:.2f} | {trial} | {'yes' if top else 'no'} | {fell} | {log.base_pos[:, 0].max():.2f} |", flush=True)
            tops.append(top)
        lines.append(summary_line(x0, tops))
    print("", *lines, sep="\n")


def summary_line(x0: float, tops) -> str:
    """'start x 0.00 m: 19 of 30 reached the top, 63 % (46-78)', the interval Table IV's (Wilson, 95 %)."""
    from wbcl_jax.eval.metrics import wilson_interval

    k, n = int(sum(bool(t) for t in tops)), len(tops)
    lo, hi = wilson_interval(k, n)
    return f"start x {x0:.2f} m: {k} of {n} reached the top, {100 * k / n:.0f} % ({100 * lo:.0f}-{100 * hi:.0f})"


if __name__ == "__main__":
    main()
