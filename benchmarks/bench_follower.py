"""Whole-body follower cost: batched (GPU, 4096 envs) beside the physics it controls, and
single-robot latency on the CPU (the 500 Hz deployment loop).

    python benchmarks/bench_follower.py                 # batched at 4096 envs + single robot
    python benchmarks/bench_follower.py --quick         # small CPU run
    python benchmarks/bench_follower.py --out bench.json --stack deployment --no-eliminate

Batched rows, per control step (one follower call = assembly + HQP solve, then 4 physics
substeps of 0.005 s with the torques held), timed in the same run: "follower", "physics x4",
"control step" (both, one jit). Single-robot rows: the follower core on terms from MuJoCo's C
engine (the deployment path: terms_mujoco + one jitted solve), and the whole MJX follower
call for one env.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from wbcl_jax import dynamics as dyn
from wbcl_jax.follower.base import FollowerInput
from wbcl_jax.follower.config import DEPLOYMENT_CONFIG, TRAINING_CONFIG
from wbcl_jax.follower.wbc import WholeBodyFollower
from wbcl_jax.robot import load_model, robot_spec
from common import machine, write_json  # benchmarks/ is on sys.path when a script here runs


def timeit(fn, reps, warm=2):
    for _ in range(warm):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def standing_data(m, spec, n, seed=0):
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    d.qpos[spec.qpos_adr] = spec.default_pose
    mujoco.mj_kinematics(m, d)
    d.qpos[2] -= d.site_xpos[spec.foot_site_ids][:, 2].min() - spec.foot_radius
    mujoco.mj_forward(m, d)
    dx = mjx.put_data(m, d)
    noise = jnp.asarray(0.05 * rng.standard_normal((n, 18)), jnp.float32)
    qpos = jnp.broadcast_to(dx.qpos, (n,) + dx.qpos.shape).at[:, 7:].add(noise)
    return jax.vmap(lambda q: dx.replace(qpos=q))(qpos)


def make_inputs(spec, wbc, n, spread=0.3, seed=1):
    """Targets = default pose + U(-spread, spread) rad (0.3: limits bind often; 0.02: near the pose)."""
    rng = np.random.default_rng(seed)
    tgt = spec.default_pose + spread * rng.uniform(-1, 1, (n, 18))
    return FollowerInput(target=jnp.asarray(tgt, jnp.float32), kp=jnp.full((n, 18), wbc.kp, jnp.float32),
                         kd=jnp.full((n, 18), wbc.kd, jnp.float32), contact=jnp.ones((n, 6), jnp.float32),
                         friction=jnp.full((n,), 0.8, jnp.float32))


def _solver_summary(st):
    it = np.asarray(st.info.iterations)
    return dict(fallbacks=int(np.asarray(st.info.fallbacks).sum()), mean_iterations=float(it.mean()),
                fast_accepted=float(np.mean(it == 0)),
                status_counts=np.bincount(np.asarray(st.info.status), minlength=3).tolist())


def batched_follower(m, spec, wbc, n, spread=0.3):
    """``(mx, dx, inp, fs, follower)``: ``n`` standing states, their targets (``make_inputs``), the initial
    follower states, and the follower jitted and vmapped over them: ``follower(dx, inp, fs)``."""
    mx = mjx.put_model(m)
    dx = standing_data(m, spec, n)
    inp = make_inputs(spec, wbc, n, spread)
    fs = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), wbc.init_state())
    return mx, dx, inp, fs, jax.jit(jax.vmap(lambda d, i, s: wbc(mx, d, i, s)))


def bench_batched(m, spec, wbc, n, reps, spread=0.3, only_follower=False):
    mx, dx, inp, fs, follower = batched_follower(m, spec, wbc, n, spread)

    def phys1(d, tau):
        d = d.replace(ctrl=tau)
        for _ in range(4):
            d = mjx.step(mx, d)
        return d

    physics = jax.jit(jax.vmap(phys1))

    def ctrl1(d, i, s):
        tau, s = wbc(mx, d, i, s)
        return phys1(d, tau), s

    control = jax.jit(jax.vmap(ctrl1))
    tau0 = jnp.zeros((n, 18), jnp.float32)
    t0 = time.perf_counter()
    jax.block_until_ready(follower(dx, inp, fs))
    c_f = time.perf_counter() - t0
    if only_follower:  # skip the physics and control-step compiles (short device calls)
        tf = timeit(lambda: follower(dx, inp, fs), reps)
        _, st = follower(dx, inp, fs)
        nan = float("nan")
        return dict(envs=n, follower_ms=tf * 1e3, physics4_ms=nan, control_step_ms=nan, follower_over_physics=nan,
                    compile_s=dict(follower=c_f), **_solver_summary(st))
    t0 = time.perf_counter()
    jax.block_until_ready(physics(dx, tau0))
    c_p = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(control(dx, inp, fs))
    c_c = time.perf_counter() - t0
    tf = timeit(lambda: follower(dx, inp, fs), reps)
    tp = timeit(lambda: physics(dx, tau0), reps)
    tc = timeit(lambda: control(dx, inp, fs), reps)
    _, st = follower(dx, inp, fs)
    return dict(envs=n, follower_ms=tf * 1e3, physics4_ms=tp * 1e3, control_step_ms=tc * 1e3,
                follower_over_physics=tf / tp, compile_s=dict(follower=c_f, physics=c_p, control=c_c),
                **_solver_summary(st))


def bench_single(m, spec, wbc, reps, spread=0.3):
    d = mujoco.MjData(m)
    d.qpos[spec.qpos_adr] = spec.default_pose
    mujoco.mj_kinematics(m, d)
    d.qpos[2] -= d.site_xpos[spec.foot_site_ids][:, 2].min() - spec.foot_radius
    mujoco.mj_forward(m, d)
    inp = jax.tree_util.tree_map(lambda a: a[0], make_inputs(spec, wbc, 1, spread))
    core = jax.jit(wbc.solve_terms)
    to32 = lambda t: jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), t)
    state = wbc.init_state()
    terms = to32(dyn.terms_mujoco(m, d, spec))
    jax.block_until_ready(core(terms, inp, state))
    out = {}
    # C-engine terms alone
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        dyn.terms_mujoco(m, d, spec)
        ts.append(time.perf_counter() - t0)
    out["c_terms_ms"] = statistics.median(ts) * 1e3
    # jitted core (assembly + HQP) on those terms, warm-started like the 500 Hz loop
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        tau, state, _ = core(terms, inp, state)
        jax.block_until_ready(tau)
        ts.append(time.perf_counter() - t0)
    out["core_ms"] = statistics.median(ts) * 1e3
    # full deployment step: C terms + transfer + core
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        tau, state, _ = core(to32(dyn.terms_mujoco(m, d, spec)), inp, state)
        np.asarray(tau)
        ts.append(time.perf_counter() - t0)
    out["deploy_step_ms"] = statistics.median(ts) * 1e3
    # what the 500 Hz loop runs: the deployment controller's own follower (deploy.controllers:
    # C terms packed into one buffer, the packed jitted tick, its output vector decoded). The row
    # above converts every term to a device array separately, which costs more than the solve.
    from wbcl_jax.deploy.controllers import _LiveWBC
    live = _LiveWBC(spec, wbc.config)
    args = tuple(np.asarray(a) for a in (inp.target, inp.kp, inp.kd, inp.contact, inp.friction))
    pst = live.init_state()
    for _ in range(3):
        *_, pst = live.step(dyn.terms_mujoco(m, d, spec), *args, pst)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        *_, pst = live.step(dyn.terms_mujoco(m, d, spec), *args, pst)
        ts.append(time.perf_counter() - t0)
    out["packed_tick_ms"] = statistics.median(ts) * 1e3
    out["packed_tick_p99_ms"] = float(np.percentile(ts, 99)) * 1e3
    # the MJX follower for one env
    mx = mjx.put_model(m)
    dx = mjx.put_data(m, d)
    f1 = jax.jit(lambda d_, i, s: wbc(mx, d_, i, s))
    s0 = wbc.init_state()
    out["mjx_follower_ms"] = timeit(lambda: f1(dx, inp, s0), reps) * 1e3
    return out


def base_config(stack: str, experiment: str | None = None):
    """The follower benchmarked: a training config's (TRAINING_CONFIG with its 'wbc' applied), else the stack's
    default (the deployment stack at the training's 50 Hz, so both stacks see the same problems)."""
    if experiment:
        from wbcl_jax.rl import config as rl_config

        return rl_config.load(experiment).follower_config()
    return TRAINING_CONFIG if stack == "training" else dataclasses.replace(DEPLOYMENT_CONFIG, control_dt=0.02)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", type=int, default=4096)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--stack", choices=["training", "deployment"], default="training")
    ap.add_argument("--no-eliminate", action="store_true", help="solve the 60-variable problem with T1 inside")
    ap.add_argument("--target-spread", type=float, default=0.3,
                    help="targets = default pose + U(-s, s) rad (0.3: limits bind often; 0.02: near the pose)")
    ap.add_argument("--fast-path", choices=("on", "off"), default="on", help="the HQP's checked equality cascade")
    ap.add_argument("--block-rank", choices=("on", "off", "auto"), default="auto",
                    help="FollowerConfig.block_rank (auto: the block off the CPU)")
    ap.add_argument("--quick", action="store_true", help="2 envs, few reps (CPU smoke run)")
    ap.add_argument("--no-single", action="store_true")
    ap.add_argument("--only-follower", action="store_true", help="batched: time the follower alone")
    ap.add_argument("--max-iter", default=None,
                    help="comma list of active-set caps per level to time in turn (batched only), e.g. 12,6,4")
    ap.add_argument("--batch-stop", default=None,
                    help="comma list of FollowerConfig.batch_stop fractions to time in turn (batched only), "
                         "e.g. 0,0.02,0.05; with --max-iter, every pair")
    ap.add_argument("--experiment", default=None,
                    help="training config JSON: start from its follower (TRAINING_CONFIG with its 'wbc' applied: "
                         "gains, torque cap, caps) instead of TRAINING_CONFIG; training stack only")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    if a.experiment and a.stack != "training":
        ap.error("--experiment gives a training follower; it needs --stack training")
    if a.quick:
        a.envs, a.reps = 2, 5
    m = load_model("flat")
    spec = robot_spec(m)
    cfg = dataclasses.replace(base_config(a.stack, a.experiment), eliminate_dynamics=not a.no_eliminate,
                              fast_path=a.fast_path == "on",
                              block_rank={"on": True, "off": False, "auto": None}[a.block_rank])
    followed = dict(experiment=a.experiment, kp=cfg.kp, kd=cfg.kd, torque_cap=cfg.torque_cap)  # recorded in the JSON
    if a.max_iter or a.batch_stop:
        # One batched row per (cap, stop), same states and targets, same process (the speed/accuracy trade).
        caps = [int(v) for v in a.max_iter.split(",")] if a.max_iter else [cfg.max_iter]
        stops = [float(v) for v in a.batch_stop.split(",")] if a.batch_stop else [cfg.batch_stop]
        rows = {}
        for cap in caps:
            for stop in stops:
                w = WholeBodyFollower(spec, dataclasses.replace(cfg, max_iter=cap, batch_stop=stop))
                b = bench_batched(m, spec, w, a.envs, a.reps, a.target_spread, a.only_follower)
                rows[f"{cap},{stop}"] = b
                print(f"max_iter {cap:3d} batch_stop {stop:.3f}: follower {b['follower_ms']:.3f} ms, mean iterations "
                      f"{b['mean_iterations']:.1f}, status {b['status_counts']}, fast path {100 * b['fast_accepted']:.0f} %",
                      flush=True)
                # after every row, so a run stopped by its time cap keeps the rows it finished
                write_json(a.out, dict(machine(), stack=a.stack, target_spread=a.target_spread, **followed, sweep=rows))
        return
    wbc = WholeBodyFollower(spec, cfg)
    dev = jax.devices()[0]
    res = dict(device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", jax=jax.__version__,
               machine=platform.processor() or platform.machine(), stack=a.stack,
               eliminate=not a.no_eliminate, fast_path=a.fast_path, block_rank=a.block_rank,
               target_spread=a.target_spread, **followed, max_iter=cfg.max_iter, batch_stop=cfg.batch_stop,
               qp_levels=[list(l) for l in wbc.qp_levels])
    res["batched"] = bench_batched(m, spec, wbc, a.envs, a.reps, a.target_spread, a.only_follower)
    if not a.no_single:
        res["single"] = bench_single(m, spec, wbc, max(a.reps, 50), a.target_spread)
    b = res["batched"]
    print(f"\n| {res['device']} | stack {a.stack} | eliminate {res['eliminate']} | fast path {a.fast_path} "
          f"| target spread {a.target_spread} rad | envs {b['envs']} |")
    print("| --- | --- |")
    print(f"| follower (assembly + HQP) per control step | {b['follower_ms']:.3f} ms |")
    print(f"| physics, 4 substeps | {b['physics4_ms']:.3f} ms |")
    print(f"| control step (both, one jit) | {b['control_step_ms']:.3f} ms |")
    print(f"| follower / physics | {b['follower_over_physics']:.2f} |")
    print(f"| mean active-set iterations, status counts | {b['mean_iterations']:.1f}, {b['status_counts']} |")
    print(f"| solves answered by the fast path | {100 * b['fast_accepted']:.0f} % |")
    if "single" in res:
        s = res["single"]
        print(f"| single robot: C-engine terms | {s['c_terms_ms']:.3f} ms |")
        print(f"| single robot: jitted core (assembly + HQP) | {s['core_ms']:.3f} ms |")
        print(f"| single robot: deployment step (terms + core) | {s['deploy_step_ms']:.3f} ms |")
        print(f"| single robot: packed deployment tick (terms + pack + core + decode), p50 / p99 | "
              f"{s['packed_tick_ms']:.3f} / {s['packed_tick_p99_ms']:.3f} ms |")
        print(f"| single robot: MJX follower call | {s['mjx_follower_ms']:.3f} ms |")
    write_json(a.out, res)


if __name__ == "__main__":
    main()
