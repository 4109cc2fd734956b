"""Rollouts behind the follower choices in docs/design.md and docs/training.md (CPU is enough).

  # falls of randomised spawns in the training env (design.md, "Between solves")
  python benchmarks/follower_rollouts.py stand --follower wbc --action-std 0
  python benchmarks/follower_rollouts.py stand --follower wbc --action-std 0 --hold-gains 0 0 --no-clearance
  # a shipped policy under the 50 Hz follower with other T4 gains (training.md, "T4 gains")
  python benchmarks/follower_rollouts.py policy --checkpoint checkpoints/flat_pd --kp 100 --kd 20

``stand``: 16 envs, 60 policy steps (``--envs``, ``--steps``), Gaussian actions of ``--action-std`` (policy units), every
randomisation on unless ``--no-randomization``; prints terminations and the final trunk heights.
``policy``: 32 envs, 100 steps, the deterministic student at a fixed forward command (``--command``, 0.5 m/s); prints
terminations, velocity error, active-set iterations per solve and the share answered by the fast path.
``--follower pd`` (or ``--kp 0`` in ``policy``) uses the PD follower.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from wbcl_jax import robot as robot_lib  # noqa: E402
from wbcl_jax import viz  # noqa: E402
from wbcl_jax.envs import EnvConfig, HexapodEnv  # noqa: E402
from wbcl_jax.envs.config import replace  # noqa: E402
from wbcl_jax.follower.config import TRAINING_CONFIG  # noqa: E402
from wbcl_jax.follower.wbc import WholeBodyFollower  # noqa: E402


def follower(kind, tie_break=None, base=None, **overrides):
    """The env's follower: None (PD) or the training-config WBC (``base``: another FollowerConfig)
    with ``overrides``; ``tie_break`` (the --tie-break list) replaces the config's tie-break level
    unless None."""
    if kind == "pd":
        return None  # the env's default PD follower
    if tie_break is not None:
        overrides["tie_break"] = tuple(tie_break)
    spec = robot_lib.robot_spec(robot_lib.load_model("flat"))
    return WholeBodyFollower(spec, dataclasses.replace(base or TRAINING_CONFIG, **overrides))


def stand(a):
    cfg = replace(EnvConfig(scene="flat", history_length=4), randomization={"enabled": not a.no_randomization},
                  spawn_clearance=None if a.no_clearance else EnvConfig.spawn_clearance)
    hold = {} if a.hold_gains is None else dict(hold_kp=a.hold_gains[0], hold_kd=a.hold_gains[1])
    env = HexapodEnv(cfg, follower=follower(a.follower, a.tie_break, **hold), solves_per_step=a.solves_per_step)
    act = (lambda obs, key: a.action_std * jax.random.normal(key, obs["state"].shape[:-1] + (18,)))
    t0 = time.time()
    r = viz.rollout(env, a.steps, num_envs=a.envs, act_fn=act, rng=0)
    term, it = r.metrics["terminated"], r.metrics["follower_iterations"]
    print(f"stand {a.follower} std {a.action_std} hold {a.hold_gains} clearance {not a.no_clearance} "
          f"tie-break {env.follower.config.tie_break if a.follower == 'wbc' else '-'}: "
          f"terminations {term.sum():.0f}, envs that fell {int((term.sum(0) > 0).sum())} of {a.envs}, "
          f"iterations mean {it.mean():.2f} max {it.max():.0f}, "
          f"final z min {r.qpos[-1, :, 2].min():.3f} median {np.median(r.qpos[-1, :, 2]):.3f}, {time.time() - t0:.0f} s")


def policy(a):
    from wbcl_jax.rl.policy import Policy

    pol = Policy.from_checkpoint(a.checkpoint)
    cfg = replace(pol.cfg.env_config(), commands={"fixed": (a.command, 0.0, 0.0)})
    base = None
    if a.experiment:
        from wbcl_jax.rl import config as rl_config

        base = rl_config.load(a.experiment).follower_config()
    # Options left unset keep the base config's value (TRAINING_CONFIG's, or the experiment's).
    given = dict(kp=a.kp, kd=a.kd, horizon_periods=a.horizon_periods, fast_iters=a.fast_iters,
                 warm_start=a.warm_start, max_iter=a.max_iter, batch_stop=a.batch_stop)
    env = HexapodEnv(cfg, follower=follower("pd" if a.kp == 0 else "wbc", a.tie_break, base,
                                            **{k: v for k, v in given.items() if v is not None}))
    t0 = time.time()
    m = viz.rollout(env, 100, num_envs=32, act_fn=viz.policy_act_fn(pol)).metrics
    it = m["follower_iterations"]
    fc = env.follower.config if a.kp != 0 else None
    desc = "PD follower" if fc is None else (
        f"kp {fc.kp} kd {fc.kd} cap {fc.torque_cap} T2 horizon {fc.horizon_periods} periods, fast_iters {fc.fast_iters}, "
        f"warm start {fc.warm_start}, max_iter {fc.max_iter}, batch_stop {fc.batch_stop}, tie-break {fc.tie_break}")
    print(f"{a.checkpoint} command {a.command} m/s, {desc}: terminations {m['terminated'].sum():.0f}, "
          f"velocity error (2nd half) {m['lin_vel_error'][50:].mean():.3f} m/s, iterations mean {it.mean():.2f} "
          f"p90 {np.percentile(it, 90):.0f} max {it.max():.0f}, fast path {np.mean(it == 0):.2f}, "
          f"mean max torque {m['max_torque'].mean():.1f} N m, {time.time() - t0:.0f} s")
    return m


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="mode", required=True)
    s = sub.add_parser("stand")
    s.add_argument("--follower", choices=("wbc", "pd"), default="wbc")
    s.add_argument("--action-std", type=float, default=0.0)
    s.add_argument("--no-randomization", action="store_true")
    s.add_argument("--solves-per-step", type=int, default=None, help="default: 1 for the WBC (50 Hz)")
    s.add_argument("--hold-gains", type=float, nargs=2, default=None, metavar=("KP", "KD"),
                   help="FollowerConfig.hold_kp/hold_kd (default: the config's; 0 0: pure hold)")
    s.add_argument("--no-clearance", action="store_true", help="spawn the trunk at spawn_height as is")
    s.add_argument("--envs", type=int, default=16)
    s.add_argument("--steps", type=int, default=60, help="policy steps (50 Hz)")
    q = sub.add_parser("policy")
    q.add_argument("--checkpoint", required=True)
    q.add_argument("--experiment", default=None,
                   help="training config JSON whose follower (gains, torque cap, tie-break) the overrides start from")
    q.add_argument("--kp", type=float, default=None, help="T4 gain [1/s^2] (default: the config's); 0: PD follower")
    q.add_argument("--kd", type=float, default=None)
    q.add_argument("--command", type=float, default=0.5, help="forward velocity command [m/s]")
    q.add_argument("--horizon-periods", type=int, default=None,
                   help="T2's deceleration horizon in follower periods (flat_stiff.json: 1)")
    q.add_argument("--fast-iters", type=int, default=None,
                   help="FollowerConfig.fast_iters: primal-dual guess steps per level (0: off)")
    q.add_argument("--warm-start", action="store_const", const=True, default=None,
                   help="FollowerConfig.warm_start: carry the working sets from one solve to the next")
    q.add_argument("--max-iter", type=int, default=None,
                   help="FollowerConfig.max_iter: active-set iterations per level (capped: a feasible iterate)")
    q.add_argument("--batch-stop", type=float, default=None,
                   help="FollowerConfig.batch_stop: a level of the batch ends once at most this fraction iterates")
    for sp in (s, q):
        sp.add_argument("--tie-break", nargs="*", default=None, metavar="TASK",
                        help="FollowerConfig.tie_break (default: the config's; none: off)")
    a = p.parse_args(argv)
    (stand if a.mode == "stand" else policy)(a)


if __name__ == "__main__":
    main()
