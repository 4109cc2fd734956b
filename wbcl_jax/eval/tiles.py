"""``python -m wbcl_jax.eval.tiles``: a checkpoint on the training grid's tiles, level by level (MJX).

    python -m wbcl_jax.eval.tiles --checkpoint checkpoints/rough_air_dagger --type stairs_up --levels 3,5,7,8
    python -m wbcl_jax.eval.tiles --checkpoint DIR --type stairs_up --levels 1,2,3 --per 3 --env-commands \\
        --who teacher --seconds 20          # what the run's own curriculum does with these tiles

What the Table IV courses cannot say about a run in progress: which riser or slope the policy already
crosses on the tiles it trains on, and what its terrain curriculum (the checkpoint's own promotion and
demotion rules) would make of each episode. It runs the training env and follower (MJX, the policy at
50 Hz), not the deployment loop: the C-engine evaluation is ``python -m wbcl_jax.eval``.
Each episode starts at its tile's centre; a robot that falls stays where it fell. Per episode: fell and
when, distance from the spawn (over half a tile leaves the tile, which promotes), height gained, the
displacement its commands asked for, the first time it was off the tile, and the next level.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import pathlib
import sys

import numpy as np

from wbcl_jax.baselines import DEFAULT_CHECKPOINTS

COLUMNS = ("level", "fell", "fall_time_s", "walked_m", "climbed_m", "asked_m", "exit_time_s", "next_level")


def probe_tiles(policy, ttype: str, levels, *, per: int = 1, seconds: float = 8.0, command=(0.5, 0.0, 0.0),
                who: str = "student", torque_cap: float | None = None, seed: int = 0) -> dict[str, np.ndarray]:
    """``per`` episodes of ``seconds`` on each tile (``ttype``, level) of the training grid; ``command``
    (vx, vy, yaw rate) held fixed, or None for the env's own commands at full curriculum progress.
    Returns one array per name in ``COLUMNS`` (NaN times where nothing happened)."""
    import jax
    import jax.numpy as jnp

    from wbcl_jax.envs.config import replace
    from wbcl_jax.rl.train import make_env

    if who not in ("student", "teacher"):
        raise ValueError(f"who must be 'student' or 'teacher', got {who!r}")
    if per < 1 or not seconds > 0:
        raise ValueError(f"per must be >= 1 and seconds > 0, got {per}, {seconds}")
    cfg = policy.cfg
    if torque_cap is not None:
        if cfg.follower != "wbc":
            raise ValueError(f"torque_cap applies to the whole-body follower; this checkpoint trained with {cfg.follower!r}")
        cfg = dataclasses.replace(cfg, wbc={**cfg.wbc, "torque_cap": float(torque_cap)})
    ecfg = replace(cfg.env_config(), scene="terrain_grid", terrain_curriculum=True)
    if command is not None:
        ecfg = replace(ecfg, commands={"fixed": tuple(float(c) for c in command)})
    env = make_env(cfg, ecfg, auto_reset=False)
    if ttype not in env.grid_type_names:
        raise ValueError(f"unknown terrain type {ttype!r}; the grid's types: {', '.join(env.grid_type_names)}")
    levels = [int(v) for v in levels]
    top = env.terrain.grid_levels - 1
    if not levels or min(levels) < 0 or max(levels) > top:
        raise ValueError(f"levels must be in 0..{top}, got {levels}")

    lv = jnp.repeat(jnp.asarray(levels, jnp.int32), per)
    ty = jnp.full_like(lv, env.grid_type_names.index(ttype))
    n = max(int(round(seconds / ecfg.ctrl_dt)), 1)
    act = jax.vmap(lambda o: (policy.teacher if who == "teacher" else policy.student)(o)[0])
    half_tile = env.terrain.tile / 2

    def episode(keys, lv, ty):
        st = jax.vmap(env.reset_on_tile)(keys, lv, ty)
        st = st.replace(info={**st.info, "cmd_progress": jnp.ones_like(st.info["cmd_progress"])})

        def body(carry, _):
            s, dead = carry
            s2 = jax.vmap(env.step)(s, act(s.obs))
            # a robot that fell stays as it fell (the curriculum reads that state)
            s2 = jax.tree_util.tree_map(lambda a, b: jnp.where(dead.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), s, s2)
            walked = jnp.linalg.norm(s2.pipeline_state.qpos[:, :2] - s2.info["spawn_xy"], axis=1)
            dead = dead | (s2.metrics["terminated"] > 0)
            return (s2, dead), (walked, dead)

        (fin, dead), (walked_t, dead_t) = jax.lax.scan(body, (st, jnp.zeros(lv.shape, bool)), None, length=n)
        nxt = jax.vmap(env._next_level)(fin.info, fin.pipeline_state, dead)
        climbed = fin.pipeline_state.qpos[:, 2] - st.pipeline_state.qpos[:, 2]
        return dead, walked_t, dead_t, climbed, jnp.linalg.norm(fin.info["cmd_travel"], axis=1), nxt

    keys = jax.random.split(jax.random.PRNGKey(seed), lv.shape[0])
    dead, walked_t, dead_t, climbed, asked, nxt = map(np.asarray, jax.jit(episode)(keys, lv, ty))
    dt = ecfg.ctrl_dt

    def first(mask):  # time of the first True step per episode, NaN if none
        return np.where(mask.any(0), (np.argmax(mask, axis=0) + 1) * dt, math.nan)

    # a fallen robot's state is held, so the last step's distance is the one where it fell
    return {"level": np.asarray(lv), "fell": dead.astype(bool), "fall_time_s": first(dead_t),
            "walked_m": walked_t[-1], "climbed_m": climbed, "asked_m": asked,
            "exit_time_s": first(walked_t > half_tile), "next_level": nxt.astype(int)}


def format_table(result: dict, ttype: str) -> str:
    def cell(v):
        if isinstance(v, (bool, np.bool_)):
            return "yes" if v else "no"
        if isinstance(v, (float, np.floating)):
            return "-" if math.isnan(v) else f"{v:.2f}"
        return str(v)

    rows = [f"| {ttype} " + "".join(f"| {cell(result[c][i])} " for c in COLUMNS) + "|"
            for i in range(len(result["level"]))]
    head = "| type | " + " | ".join(COLUMNS) + " |"
    return "\n".join([head, "|" + " --- |" * (len(COLUMNS) + 1), *rows])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m wbcl_jax.eval.tiles",
                                description=__doc__.split("\n\n")[2].replace("\n", " "),
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINTS["ours"], help="checkpoint or learner directory")
    p.add_argument("--type", default="stairs_up", help="terrain type (a grid column)")
    p.add_argument("--levels", default="0,1,2,3,4,5,6,7,8,9", help="comma-separated levels")
    p.add_argument("--per", type=int, default=1, help="episodes per level")
    p.add_argument("--seconds", type=float, default=8.0, help="episode length")
    p.add_argument("--command", type=float, nargs=3, default=(0.5, 0.0, 0.0), metavar=("VX", "VY", "YAW"),
                   help="fixed command")
    p.add_argument("--env-commands", action="store_true",
                   help="the env's own commands (at full curriculum progress) instead of --command")
    p.add_argument("--who", choices=("student", "teacher"), default="student")
    p.add_argument("--torque-cap", type=float, default=None, help="T3 torque limit in N m (whole-body follower)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="directory for tiles.md and tiles.csv")
    a = p.parse_args(argv)
    try:
        levels = [int(v) for v in a.levels.split(",") if v.strip()]
    except ValueError:
        print(f"error: --levels must be comma-separated integers, got {a.levels!r}", file=sys.stderr)
        return 2
    from wbcl_jax.rl.checkpoint import CheckpointError
    from wbcl_jax.rl.policy import Policy

    try:
        policy = Policy.from_checkpoint(a.checkpoint)
        res = probe_tiles(policy, a.type, levels, per=a.per, seconds=a.seconds,
                          command=None if a.env_commands else a.command, who=a.who,
                          torque_cap=a.torque_cap, seed=a.seed)
    except (ValueError, CheckpointError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    table = format_table(res, a.type)
    print(table)
    if a.out:
        out = pathlib.Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "tiles.md").write_text(table + "\n")
        with open(out / "tiles.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(("type", *COLUMNS))
            for i in range(len(res["level"])):
                w.writerow((a.type, *(res[c][i].item() for c in COLUMNS)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
