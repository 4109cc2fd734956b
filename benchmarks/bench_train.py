"""Training benchmark: env steps/s of the full training step, WBC vs PD follower, and wall time
to the flat-ground walking criterion.

  python benchmarks/bench_train.py                       # GPU: 4096 envs, both followers, time to walk
  python benchmarks/bench_train.py --quick               # CPU smoke: 16 envs, a few iterations
  python benchmarks/bench_train.py --out bench.json --walk-follower wbc --walk-minutes 10

Throughput: the jitted training step (rollout of unroll_length steps with the follower in the env
step + PPO/student/estimator updates) compiled first (reported apart), then timed over
``--iterations`` iterations; env steps/s = iterations x num_envs x unroll_length / time.
Both followers are measured in the same process, on the same device.

Time to walk: trains ``--walk-config`` (default experiments/flat.json) and every
``--eval-every`` iterations rolls out the deployable student (+ estimator, no privileged
information) with the command fixed at (0.5 m/s, 0, 0) on fresh envs; the criterion is a mean
planar velocity error below 0.1 m/s over the second half of the evaluation. Wall time counts
everything after the first compile (training, evaluations), and the compile is reported apart.
Prints Markdown; ``--out`` writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from wbcl_jax.rl import config as config_lib  # noqa: E402


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="CPU smoke sizes (16 envs, unroll 8, 2 iterations)")
    p.add_argument("--config", default="experiments/flat.json", help="config the throughput runs start from")
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--unroll-length", type=int, default=None)
    p.add_argument("--iterations", type=int, default=None, help="timed iterations per follower")
    p.add_argument("--followers", default="wbc,pd", help="comma list of followers to time")
    p.add_argument("--precision", default=None, help="jax_default_matmul_precision (default: the config's)")
    p.add_argument("--no-walk", action="store_true", help="skip the time-to-walk run")
    p.add_argument("--walk-config", default="experiments/flat.json")
    p.add_argument("--walk-follower", default=None, help="follower for the time-to-walk run (default: the first of --followers)")
    p.add_argument("--walk-minutes", type=float, default=None, help="give up after this much training")
    p.add_argument("--eval-every", type=int, default=None, help="iterations between walking evaluations")
    p.add_argument("--eval-envs", type=int, default=None)
    p.add_argument("--eval-steps", type=int, default=None, help="policy steps per evaluation (50 per second)")
    p.add_argument("--out", default=None, help="write results as JSON")
    return p.parse_args(argv)


def _cfg(path, args, follower=None, quick_iters=None):
    cfg = config_lib.load(path)
    ch = {}
    if args.quick:
        ch.update(num_envs=16, unroll_length=8, **{"ppo.num_minibatches": 2, "ppo.num_epochs": 2})
    if args.num_envs:
        ch["num_envs"] = args.num_envs
    if args.unroll_length:
        ch["unroll_length"] = args.unroll_length
    if follower:
        ch["follower"] = follower
    if args.precision:
        ch["matmul_precision"] = args.precision
    return config_lib.override(cfg, **ch) if ch else cfg


def available_followers(names):
    out = []
    for n in names:
        if n == "wbc":
            try:
                import wbcl_jax.follower.wbc  # noqa: F401
            except ImportError as e:
                print(f"skipping follower 'wbc': {e}", file=sys.stderr)
                continue
        out.append(n)
    return out


def time_training(cfg, iterations):
    from wbcl_jax.rl.train import Trainer

    t0 = time.time()
    trainer = Trainer(cfg)
    state = trainer.init()
    jax.block_until_ready(state)
    t_init = time.time() - t0
    t0 = time.time()
    step = trainer.compiled_step(state)
    t_compile = time.time() - t0
    state, m = step(state)  # warm-up (first execution allocates)
    jax.block_until_ready(m)
    t0 = time.time()
    for _ in range(iterations):
        state, m = step(state)
    jax.block_until_ready((state, m))
    dt = time.time() - t0
    steps = iterations * cfg.num_envs * cfg.unroll_length
    return {"follower": cfg.follower, "num_envs": cfg.num_envs, "unroll_length": cfg.unroll_length,
            "iterations": iterations, "seconds": dt, "env_steps_per_s": steps / dt,
            "iteration_s": dt / iterations, "compile_s": t_compile, "init_s": t_init,
            "losses_finite": bool(all(jnp.isfinite(v) for k, v in m.items() if k.startswith("loss/")))}


def make_walk_eval(trainer, n_envs, n_steps):
    """Jitted: params, normalizer, rng -> mean planar velocity error of the student at 0.5 m/s."""
    from wbcl_jax.envs import HexapodEnv
    from wbcl_jax.envs.config import replace
    from wbcl_jax.rl.policy import Policy

    env_cfg = replace(trainer.env_cfg, commands={"fixed": (0.5, 0.0, 0.0)},
                      episode_length=max(trainer.env_cfg.episode_length, n_steps + 1))
    env = HexapodEnv(env_cfg, follower=trainer.env.follower)

    @jax.jit
    def evaluate(params, normalizer, rng):
        pol = Policy(trainer.cfg, params, normalizer)
        s = jax.vmap(env.reset)(jax.random.split(rng, n_envs))
        s = env.set_curriculum(s, cmd_progress=1.0, penalty_scale=1.0)

        def body(s, _):
            a, _ = pol.student({"state": s.obs["state"], "history": s.obs["history"]})
            s = jax.vmap(env.step)(s, a)
            return s, (s.metrics["lin_vel_error"], s.metrics["terminated"])

        _, (err, term) = jax.lax.scan(body, s, None, length=n_steps)
        half = n_steps // 2
        return jnp.mean(err[half:]), jnp.mean(term)

    return evaluate


def time_to_walk(cfg, minutes, eval_every, eval_envs, eval_steps):
    from wbcl_jax.rl.train import Trainer

    trainer = Trainer(cfg)
    state = trainer.init()
    t0 = time.time()
    step = trainer.compiled_step(state)
    evaluate = make_walk_eval(trainer, eval_envs, eval_steps)
    err, _ = evaluate(state.params, state.normalizer, jax.random.PRNGKey(123))
    jax.block_until_ready(err)
    t_compile = time.time() - t0
    t_start = time.time()
    history = []
    it = 0
    reached = None
    while time.time() - t_start < 60 * minutes and it < cfg.num_iterations:
        for _ in range(eval_every):
            state, m = step(state)
            it += 1
        err, term = evaluate(state.params, state.normalizer, jax.random.PRNGKey(123))
        err, term = float(err), float(term)
        wall = time.time() - t_start
        history.append({"iteration": it, "env_steps": it * cfg.steps_per_iteration, "wall_s": wall,
                        "vel_error": err, "terminated": term})
        print(f"  it {it:5d}  {wall:7.1f} s  vel err {err:.3f} m/s  terminated/step {term:.4f}", file=sys.stderr)
        if err < 0.1:
            reached = history[-1]
            break
    return {"follower": cfg.follower, "num_envs": cfg.num_envs, "compile_s": t_compile,
            "criterion": "student at 0.5 m/s: mean planar velocity error < 0.1 m/s",
            "reached": reached is not None, "wall_s": reached["wall_s"] if reached else None,
            "env_steps": reached["env_steps"] if reached else None, "history": history}


def main(argv=None):
    args = parse(argv)
    iters = args.iterations or (2 if args.quick else 10)
    cfg0 = _cfg(args.config, args)
    if cfg0.matmul_precision != "default":
        jax.config.update("jax_default_matmul_precision", cfg0.matmul_precision)
    results = {"device": str(jax.devices()[0]), "backend": jax.default_backend(), "jax": jax.__version__,
               "matmul_precision": cfg0.matmul_precision, "throughput": []}
    followers = available_followers(args.followers.split(","))
    for f in followers:
        r = time_training(_cfg(args.config, args, follower=f), iters)
        results["throughput"].append(r)
        print(f"{f}: {r['env_steps_per_s']:.0f} env steps/s (compile {r['compile_s']:.1f} s)", file=sys.stderr)
    if not args.no_walk:
        wcfg = _cfg(args.walk_config, args, follower=args.walk_follower or (followers[0] if followers else None))
        minutes = args.walk_minutes or (0.5 if args.quick else 15)
        results["time_to_walk"] = time_to_walk(
            wcfg, minutes, args.eval_every or (2 if args.quick else 25), args.eval_envs or (8 if args.quick else 256),
            args.eval_steps or (50 if args.quick else 250))
    print(markdown(results))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(results, indent=1))


def markdown(r):
    lines = [f"Training benchmark on {r['device']} (jax {r['jax']}, matmul precision {r['matmul_precision']})", "",
             "| follower | envs | unroll | env steps/s | s/iteration | compile s |",
             "| --- | --- | --- | --- | --- | --- |"]
    for t in r["throughput"]:
        lines.append(f"| {t['follower']} | {t['num_envs']} | {t['unroll_length']} | {t['env_steps_per_s']:,.0f} | "
                     f"{t['iteration_s']:.3f} | {t['compile_s']:.1f} |")
    w = r.get("time_to_walk")
    if w:
        lines += ["", f"Time to walk ({w['criterion']}), follower {w['follower']}, {w['num_envs']} envs: "
                  + (f"**{w['wall_s']:.0f} s** ({w['env_steps']:,} env steps; compile {w['compile_s']:.0f} s apart)"
                     if w["reached"] else f"not reached within the budget "
                     f"(last error {w['history'][-1]['vel_error']:.3f} m/s)" if w["history"] else "not reached")]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
