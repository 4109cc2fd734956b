"""Command line: train a config from ``experiments/``.

  python -m wbcl_jax.train --config experiments/cpu_small.json --out runs/cpu_small
  python -m wbcl_jax.train --config experiments/flat.json --out runs/flat --chunk-minutes 9 --resume

Long runs go in chunks: ``--chunk-minutes M`` stops cleanly with a checkpoint after M minutes
(``status.json`` says whether the run finished); rerun the same command with ``--resume`` to
continue from the latest checkpoint, bit-identically to an uninterrupted run.
"""

from __future__ import annotations

import argparse
import json
import sys


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m wbcl_jax.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="JSON config (see experiments/ and docs/training.md)")
    p.add_argument("--out", default=None, help="run directory (default runs/<config name>)")
    p.add_argument("--steps", type=int, default=None, help="total env steps (overrides total_steps; "
                   "rounded up to whole iterations of num_envs x unroll_length)")
    p.add_argument("--iterations", type=int, default=None, help="total iterations (instead of --steps)")
    p.add_argument("--num-envs", type=int, default=None, help="parallel envs (overrides num_envs)")
    p.add_argument("--unroll-length", type=int, default=None, help="env steps per env per iteration")
    p.add_argument("--follower", choices=("pd", "wbc"), default=None, help="follower in the env step")
    p.add_argument("--seed", type=int, default=None, help="random seed (overrides seed)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in OUT/checkpoints")
    p.add_argument("--init-from", default=None, metavar="CKPT",
                   help="start from this checkpoint's parameters, optimisers, normaliser, curricula and "
                        "iteration with fresh envs (full or learner-only checkpoint; --resume wins if OUT has one)")
    p.add_argument("--learner-out", default=None, metavar="DIR",
                   help="also write the final learner-only checkpoint (no per-env state, a few MB) to DIR")
    p.add_argument("--fresh-commands", action="store_true",
                   help="with --init-from: restart the command curriculum at curriculum.cmd_start instead of "
                        "the checkpoint's range (moving a policy to another follower)")
    p.add_argument("--chunk-minutes", type=float, default=None,
                   help="stop cleanly with a checkpoint after this many minutes of wall time")
    p.add_argument("--checkpoint-every", type=int, default=None, help="iterations between checkpoints")
    p.add_argument("--keep", type=int, default=None, help="checkpoints to keep (newest)")
    p.add_argument("--log-every", type=int, default=None, help="iterations between log records")
    p.add_argument("--precision", default=None,
                   choices=("default", "high", "highest", "bfloat16", "tensorfloat32", "float32"),
                   help="jax_default_matmul_precision (GPU: 'default' is TF32; 'highest' is full float32)")
    p.add_argument("--devices", type=int, default=None,
                   help="data-parallel devices: envs split over the first N of jax.devices() (default 1)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="override any config key, dotted for sections, value as JSON: "
                        "--set ppo.learning_rate=1e-3 --set env.scene='\"rough\"' (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar (logs still written)")
    p.add_argument("--no-tensorboard", action="store_true", help="skip the TensorBoard event files")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    return p


def resolve_config(args):
    from wbcl_jax.rl import config as config_lib

    cfg = config_lib.load(args.config)
    changes = {}
    for item in args.set:
        if "=" not in item:
            raise SystemExit(f"--set expects KEY=JSON, got {item!r}")
        k, v = item.split("=", 1)
        try:
            changes[k] = json.loads(v)
        except json.JSONDecodeError:
            changes[k] = v  # bare strings
    for flag, key in (("num_envs", "num_envs"), ("unroll_length", "unroll_length"), ("follower", "follower"),
                      ("seed", "seed"), ("checkpoint_every", "checkpoint_every"), ("keep", "keep_checkpoints"),
                      ("log_every", "log_every"), ("precision", "matmul_precision"), ("steps", "total_steps")):
        if getattr(args, flag) is not None:
            changes[key] = getattr(args, flag)
    if changes:
        cfg = config_lib.override(cfg, **changes)
    if args.iterations is not None:
        cfg = config_lib.override(cfg, total_steps=args.iterations * cfg.steps_per_iteration)
    return cfg


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = resolve_config(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.fresh_commands and not args.init_from:
        print("error: --fresh-commands needs --init-from (it restarts the command range of the policy loaded there)",
              file=sys.stderr)
        return 2
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=1, default=str))
        return 0
    import jax

    # Applied here, not at import: TF32 on GPU unless the config asks for more (or less).
    if cfg.matmul_precision != "default":
        jax.config.update("jax_default_matmul_precision", cfg.matmul_precision)
    from wbcl_jax.rl.train import run

    out = args.out or f"runs/{cfg.name}"
    status = run(cfg, out, resume=args.resume, chunk_minutes=args.chunk_minutes, progress=not args.no_progress,
                 devices=args.devices, tensorboard=not args.no_tensorboard, init_from=args.init_from,
                 learner_out=args.learner_out, fresh_commands=args.fresh_commands)
    state = "finished" if status["finished"] else "stopped (chunk); rerun with --resume"
    print(f"{state}: iteration {status['iteration']}/{status['total_iterations']}, "
          f"{status['env_steps']} env steps, {status['env_steps_per_s']:.0f} env steps/s, "
          f"checkpoint {status['checkpoint']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
