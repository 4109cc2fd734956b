"""``python -m wbcl_jax.eval``: the paper's evaluation in MuJoCo's C engine, follower at 500 Hz.

    python -m wbcl_jax.eval --experiment table --trials 10 --out runs/eval
    python -m wbcl_jax.eval --experiment friction --checkpoint checkpoints/flat
    python -m wbcl_jax.eval --experiment all --checkpoint ours=runs/rough e2e=runs/e2e rma=runs/rma
    python -m wbcl_jax.eval --experiment table --quick --methods ours e2e    # smoke run

Writes OUT/<experiment>.md, .csv, _episodes.csv, .json and PNG plots; prints each table at the end.
Checkpoints: ``METHOD=DIR`` (ours, e2e, rma; ``policy`` for the one policy of friction / rom /
followers), or a bare DIR for ``ours`` and ``policy``. Defaults: checkpoints/rough_air_stairs_high (ours),
checkpoints/e2e, checkpoints/rma; the single-policy experiments use checkpoints/flat, else ours'.
A method without a checkpoint is skipped with a warning, unless ``--methods`` names it: then it is
an error (exit status 2).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

from wbcl_jax.eval import experiments as E


def parse_checkpoints(entries) -> tuple[tuple[str, str], ...]:
    from wbcl_jax.baselines import METHODS, POLICY_METHOD

    out = []
    for e in entries or ():
        key, sep, path = e.partition("=")
        if sep and key in (*METHODS, "policy"):
            if key not in (*POLICY_METHOD, "policy"):
                raise E.EvalError(f"--checkpoint {e}: method {key!r} takes no checkpoint")
            out.append((key, path))
        elif sep and not pathlib.Path(e).exists():
            raise E.EvalError(f"--checkpoint {e}: {key!r} is not a method; use METHOD=DIR with METHOD in "
                              f"{(*POLICY_METHOD, 'policy')}, or a directory")
        else:
            out += [("ours", e), ("policy", e)]
    return tuple(out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m wbcl_jax.eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("--experiment", choices=(*E.EXPERIMENTS, "all"), default="all")
    p.add_argument("--checkpoint", nargs="+", metavar="[METHOD=]DIR", help="checkpoint directories (see below)")
    p.add_argument("--methods", nargs="+", metavar="METHOD", help="table: methods to run (ours e2e rma mpc_wbc)")
    p.add_argument("--trials", type=int, default=None, help="trials per course in the table (10; --quick: 1)")
    p.add_argument("--duration", type=float, default=None, help="seconds per episode, every episode (overrides)")
    p.add_argument("--out", default="runs/eval", help="output directory (default runs/eval)")
    p.add_argument("--quick", action="store_true",
                   help="smoke test: tiny durations, 1 trial; friction: T6 off and the estimate; rom: 15 deg")
    p.add_argument("--follower-config", metavar="FILE",
                   help="TOML/JSON of FollowerConfig fields (a deploy config's [follower_config] table, or a file "
                        "with one) for every whole-body follower of ours; variants' own fields win")
    p.add_argument("--seed", type=int, default=0, help="trial perturbations (spawn offset and heading)")
    p.add_argument("--plant-noslip", type=int, default=None, metavar="N",
                   help="MuJoCo noslip_iterations in the plant (default: the MJCF's 0, whose soft friction lets "
                        "loaded feet creep on the slope; docs/deploy.md)")
    p.add_argument("--plant-impratio", type=float, default=None, metavar="R",
                   help="MuJoCo impratio in the plant (default: the MJCF's 1; 100 stiffens friction, less creep)")
    p.add_argument("--video", action="store_true",
                   help="also write a GIF of each scenario's first trial to OUT (MuJoCo's offscreen renderer)")
    p.add_argument("--no-operator", action="store_true",
                   help="table: no operator steering the slope and stairs trials (the command alone)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def wbc_overrides(path) -> tuple:
    """The --follower-config file's fields, validated now (not hours into a run)."""
    if path is None:
        return ()
    from wbcl_jax import robot as R
    from wbcl_jax.deploy.config import follower_config_from_dict, read_file

    try:
        d = read_file(path)
        d = d.get("follower_config", d)
        follower_config_from_dict(d, spec=R.robot_spec(R.load_model("flat")))
    except ValueError as e:
        raise E.EvalError(f"--follower-config: {e}") from e
    return tuple(d.items())


def options(args) -> E.EvalOptions:
    trials = args.trials if args.trials is not None else (1 if args.quick else 10)
    if trials < 1:
        raise E.EvalError(f"--trials must be >= 1, got {trials}")
    if args.plant_noslip is not None and args.plant_noslip < 0:
        raise E.EvalError(f"--plant-noslip must be >= 0, got {args.plant_noslip}")
    if args.plant_impratio is not None and not (math.isfinite(args.plant_impratio) and args.plant_impratio > 0):
        raise E.EvalError(f"--plant-impratio must be positive, got {args.plant_impratio}")
    if args.duration is not None and not args.duration > 0:
        raise E.EvalError(f"--duration must be positive, got {args.duration}")
    durations = (E.QUICK if args.quick else E.FULL).with_all(args.duration)
    if durations.settle >= min(durations.speed, durations.rom, durations.followers):
        durations = E.dataclasses.replace(durations, settle=0.25 * args.duration)
    # --quick: one variant beside the default config each (every follower config is one more compile).
    quick = {"friction_mus": (), "rom_deg": (15.0,), "rom_no_t2": False} if args.quick else {}
    return E.EvalOptions(checkpoints=parse_checkpoints(args.checkpoint), wbc_overrides=wbc_overrides(args.follower_config),
                         methods=tuple(args.methods) if args.methods else None, trials=trials, durations=durations,
                         seed=args.seed, progress=not args.no_progress,
                         operator=None if args.no_operator else E.Operator(),
                         video_dir=args.out if args.video else None, plant_noslip_iterations=args.plant_noslip,
                         plant_impratio=args.plant_impratio,
                         **quick)


def main(argv=None) -> int:
    from wbcl_jax.baselines import MissingCheckpoint
    from wbcl_jax.eval import report

    args = build_parser().parse_args(argv)
    try:
        opts = options(args)
        names = E.EXPERIMENTS if args.experiment == "all" else (args.experiment,)
        if args.experiment not in ("table", "all") and args.methods:
            print("note: --methods applies to the table only", file=sys.stderr)
        for name in names:  # every checkpoint is checked before hours of simulation start
            E.preflight(name, opts)
        written = []
        for name in names:
            res = E.RUNNERS[name](opts)
            if opts.plant_noslip_iterations is not None:
                res.notes.append(f"plant: MuJoCo noslip_iterations = {opts.plant_noslip_iterations} (no friction creep)")
            if opts.plant_impratio is not None:
                res.notes.append(f"plant: MuJoCo impratio = {opts.plant_impratio}")
            if opts.wbc_overrides:
                shared = [k for k, _ in opts.wbc_overrides if k in E.SHARED_CONSTRAINTS]
                res.notes.append(f"whole-body follower overrides ({args.follower_config}): {dict(opts.wbc_overrides)}"
                                 + (f"; mpc_wbc's follower takes {shared}" if shared and "mpc_wbc" in res.checkpoints else ""))
            paths = report.write(res, pathlib.Path(args.out), argv=["python -m wbcl_jax.eval", *(argv or sys.argv[1:])])
            written.append((res, paths))
    except (E.EvalError, MissingCheckpoint) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for res, paths in written:
        print(f"\n## {res.title}\n\n{report.markdown_table(res)}\n\n(written: {paths['md']}, {paths['csv']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
