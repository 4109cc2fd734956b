"""python -m wbcl_jax.deploy: run a trained policy through the deployment loop on the MuJoCo plant.

Prints the hazard counts and the timing report at the end. See docs/deploy.md.
"""

from __future__ import annotations

import os

# One XLA thread: the follower is a long chain of tiny ops, and on a shared or busy CPU the intra-op
# thread pool's hand-offs cost far more than they save (measured: p99 tick 5-10x lower). Set before
# jax is imported; an XLA_FLAGS already in the environment wins.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402

EPILOG = """\
examples:
  python -m wbcl_jax.deploy --scene flat --checkpoint checkpoints/flat_pd --duration 10 --command 0.5 0 0
  python -m wbcl_jax.deploy --checkpoint runs/flat --config experiments/deploy/sand_reduced_range.toml --follower wbc
  python -m wbcl_jax.deploy --checkpoint checkpoints/flat_pd --stand-time 0.3 --cpu 1   # handed over standing
  python -m wbcl_jax.deploy --checkpoint runs/flat --export out/flat   # policy.zip + follower.zip, then runs them
  python -m wbcl_jax.deploy --checkpoint out/flat/policy.zip --follower out/flat/follower.zip --realtime
  python -m wbcl_jax.deploy --stand --duration 2                      # no policy: PD stand, checks the plant

The config file (TOML or JSON) holds every deployment setting: scene, duration, command, rates,
follower, contact source, sensor noise and [follower_config] overrides (fixed_friction, soil,
joint_range per joint or per joint type, stack / priorities, torque_cap). Command-line options
override the file. Unknown keys and out-of-range values are errors naming the field.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m wbcl_jax.deploy", description=__doc__.splitlines()[0],
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", metavar="PATH",
                   help="a training run dir, its checkpoints/ dir, a step_* dir, or a policy export file (.zip)")
    p.add_argument("--stand", action="store_true", help="no policy: hold the default pose with PD (plant check)")
    p.add_argument("--config", metavar="FILE", help="deployment config (.toml or .json), see docs/deploy.md")
    p.add_argument("--scene", help="flat, low_friction, slope, stairs, rough, terrain_grid or an .xml path")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default 10 or the config's)")
    p.add_argument("--command", type=float, nargs=3, metavar=("VX", "VY", "WZ"),
                   help="body velocity command: vx [m/s], vy [m/s], yaw rate [rad/s]")
    p.add_argument("--follower", metavar="wbc|pd|FILE",
                   help="'wbc' (deployment stack), 'pd' (training PD gains) or a follower export file")
    p.add_argument("--contact-source", choices=("estimator", "pressure", "fused"),
                   help="what tells the follower which feet are in stance (default fused)")
    p.add_argument("--seed", type=int, help="seed of the sensor noise")
    p.add_argument("--stand-time", type=float, metavar="S",
                   help="seconds of a PD stand before the controller takes over (default 0: start at the spawn)")
    p.add_argument("--realtime", action="store_true", help="pace ticks to wall time; overruns are counted, not fatal")
    p.add_argument("--operator", action="store_true",
                   help="an operator steers: the yaw-rate command holds the heading towards the line y = 0 "
                        "(wbcl_jax.deploy.operator, as the eval's slope and stairs trials)")
    p.add_argument("--export", metavar="DIR",
                   help="write DIR/policy.zip and DIR/follower.zip (jax.export), then run from those files")
    p.add_argument("--export-only", action="store_true", help="with --export: write the files and exit")
    p.add_argument("--log", metavar="FILE.npz", help="save the episode log (ground truth + controller info)")
    p.add_argument("--json", metavar="FILE", help="write the hazards and timing report as JSON")
    p.add_argument("--progress", action="store_true", help="print the robot's state every simulated second")
    p.add_argument("--cpu", type=int, metavar="N",
                   help="pin the process to CPU core N before JAX starts (its thread pool then has one "
                        "thread on that core: WBC tick about half the latency, docs/deploy.md)")
    return p


def pin_cpu(core: int) -> None:
    """Run this process on one CPU core. Must come before JAX's first computation: XLA's CPU client
    sizes its thread pool from the affinity when it starts, and its threads inherit the mask."""
    if not hasattr(os, "sched_setaffinity"):
        raise SystemExit("error: --cpu needs os.sched_setaffinity (Linux)")
    os.sched_setaffinity(0, {int(core)})


def resolve_config(args, spec):
    from wbcl_jax.deploy import config as cfg_lib

    base = cfg_lib.DeployConfig()
    cfg = cfg_lib.load_deploy_config(args.config, base, spec) if args.config else base
    over = {}
    if args.scene is not None:
        over["scene"] = args.scene
    if args.duration is not None:
        over["duration"] = args.duration
    if args.command is not None:
        over["command"] = tuple(args.command)
    if args.follower in ("wbc", "pd"):
        over["follower"] = args.follower
    if args.contact_source is not None:
        over["contact_source"] = args.contact_source
    if args.seed is not None:
        over["seed"] = args.seed
    if args.realtime:
        over["realtime"] = True
    if args.stand_time is not None:
        over["stand_time"] = args.stand_time
    return dataclasses.replace(cfg, **over) if over else cfg


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.cpu is not None:
        pin_cpu(args.cpu)
    if not args.stand and not args.checkpoint:
        print("error: give --checkpoint PATH (or --stand for a policy-free plant check)", file=sys.stderr)
        return 2
    if args.export_only and not args.export:
        print("error: --export-only needs --export DIR", file=sys.stderr)
        return 2

    import numpy as np

    from wbcl_jax import robot as robot_lib
    from wbcl_jax.deploy import config as cfg_lib
    from wbcl_jax.deploy.controllers import PolicyController, StandController
    from wbcl_jax.deploy.loop import run_episode
    from wbcl_jax.deploy.monitor import SafetyMonitor, format_report, timing_report
    from wbcl_jax.deploy.operator import Operator

    spec = robot_lib.robot_spec(robot_lib.load_model("flat"))
    try:
        cfg = resolve_config(args, spec)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    follower = args.follower if args.follower not in (None, "wbc", "pd") else cfg.follower

    if args.stand:
        controller = StandController(control_dt=cfg.control_dt)
    else:
        from wbcl_jax.deploy import export as export_lib

        policy = args.checkpoint
        if args.export:
            from wbcl_jax.follower.wbc import WholeBodyFollower
            from wbcl_jax.rl.policy import Policy

            out = pathlib.Path(args.export)
            pol = Policy.from_checkpoint(policy)
            p_file = export_lib.export_policy(pol, out / "policy.zip")
            f_file = export_lib.export_follower(WholeBodyFollower(spec, cfg.follower_config), out / "follower.zip")
            print(f"exported {p_file} and {f_file}")
            if args.export_only:
                return 0
            policy = p_file
            if cfg.follower == "wbc" and follower == "wbc":
                follower = f_file
        controller = PolicyController.from_config(policy, cfg, follower=follower)

    print(f"deploy: {controller.name} on {cfg.scene!r}, command {list(cfg.command)}, {cfg.duration} s, "
          f"follower tick {1e3 * cfg.control_dt:.1f} ms, plant step {1e3 * cfg.plant_dt:.1f} ms"
          + (", realtime" if cfg.realtime else ""), flush=True)
    monitor = SafetyMonitor(spec, control_dt=cfg.control_dt)
    log = run_episode(controller, cfg.scene, np.asarray(cfg.command), cfg.duration, seed=cfg.seed,
                      control_dt=cfg.control_dt, realtime=cfg.realtime, monitor=monitor, progress=args.progress,
                      plant=cfg.plant_options(), noise=cfg.noise, steer=Operator() if args.operator else None)
    print(format_report(log, cfg.control_dt))
    if len(log) > 1:
        v = log.base_lin_vel_body[len(log) // 2:]
        print(f"mean body velocity over the second half: vx {v[:, 0].mean():+.3f} m/s, vy {v[:, 1].mean():+.3f} m/s")
    if "follower_fallback" in log.info:
        kinds, counts = np.unique(log.info["follower_status"], return_counts=True)
        print(f"follower: {int(np.sum(log.info['follower_fallback']))} PD fallbacks, "
              f"status counts {dict(zip(kinds.tolist(), counts.tolist()))} (0 ok, 1 iteration cap, 2 numerical)")
    if args.log:
        arrays = {k: getattr(log, k) for k in ("t", "base_pos", "base_quat", "base_lin_vel_world", "base_lin_vel_body",
                                               "base_ang_vel_body", "q", "qd", "tau", "foot_pos", "foot_contact",
                                               "foot_force", "command", "tick_time")}
        arrays.update({f"info_{k}": v for k, v in log.info.items()})
        np.savez_compressed(args.log, fell=log.fell, fall_time=np.nan if log.fall_time is None else log.fall_time,
                            **arrays)
        print(f"wrote {args.log}")
    if args.json:
        rep = {"config": cfg_lib.to_dict(cfg), "controller": controller.name, "fell": log.fell,
               "fall_time": log.fall_time, "hazards": log.hazards, "timing": timing_report(log, cfg.control_dt)}
        pathlib.Path(args.json).write_text(json.dumps(rep, indent=1, default=str))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
