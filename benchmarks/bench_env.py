"""Environment throughput: physics + PD follower (no learning) beside bare ``mjx.step``, same run.

Bare physics: a jitted ``lax.scan`` of ``mjx.step`` vmapped over envs, on the same model.
Env: ``HexapodEnv.step`` (PD follower every substep, 4 substeps, observations, rewards, hazards,
in-place auto-reset) vmapped and scanned the same way. Both report physics steps per second.
"""

from __future__ import annotations

import argparse
import functools
import sys
import pathlib

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from mujoco import mjx  # noqa: E402

from common import machine, markdown_table, timeit, write_json  # noqa: E402
from wbcl_jax.envs import EnvConfig, HexapodEnv  # noqa: E402


def bench(n_envs: int, scene: str, steps: int, auto_reset: bool = True) -> dict:
    env = HexapodEnv(EnvConfig(scene=scene), auto_reset=auto_reset)
    mx = env.mx
    keys = jax.random.split(jax.random.PRNGKey(0), n_envs)
    state = jax.jit(jax.vmap(env.reset))(keys)
    n_sub = env.solves_per_step * env.substeps_per_solve

    @functools.partial(jax.jit, donate_argnums=0)
    def physics(data):
        def body(d, _):
            return jax.vmap(lambda x: mjx.step(mx, x))(d), None
        return jax.lax.scan(body, data, None, length=steps * n_sub)[0]

    @jax.jit
    def env_steps(state):
        def body(s, _):
            return jax.vmap(env.step)(s, jnp.zeros((n_envs, 18))), None
        return jax.lax.scan(body, state, None, length=steps)[0]

    data = state.pipeline_state
    t_phys, c_phys = timeit(lambda d: physics(jax.tree_util.tree_map(jnp.copy, d)), data, repeats=3)
    t_env, c_env = timeit(env_steps, state, repeats=3)
    phys_sps = n_envs * steps * n_sub / t_phys
    env_sps = n_envs * steps * n_sub / t_env
    return {"envs": n_envs, "scene": scene, "auto_reset": auto_reset, "bare_physics_steps_per_s": phys_sps,
            "env_physics_steps_per_s": env_sps, "env_policy_steps_per_s": env_sps / n_sub,
            "ratio": env_sps / phys_sps, "compile_env_s": c_env, "compile_physics_s": c_phys}


def _efc_rows(d) -> int | None:
    """Constraint rows MJX allocates (contacts and limits): what its solver's cost scales with."""
    impl = getattr(d, "_impl", d)
    efc = getattr(impl, "efc_J", None)
    return None if efc is None else int(efc.shape[0])


def bare_variants(n_envs: int, steps: int, ids=None) -> list[dict]:
    """Bare physics of model variants, to see what sets the physics cost: foot bodies fused into the
    shanks (as MuJoCo's URDF import does), elliptic instead of pyramidal friction cones, joint-limit
    constraints off, the matmul precision, and the MJCF's IMU sensors on (the env disables them)."""
    import mujoco

    from wbcl_jax import robot

    # (fused feet, cone, joint limits, precision, sensors, armature scale). The two never measured on
    # a GPU (joint limits off, armature 0 on our own model) come right after the baseline, so a run
    # cut by its time cap still answers them.
    variants = [
        (False, "pyramidal", True, "highest", False, 1.0), (False, "pyramidal", False, "highest", False, 1.0),
        (False, "pyramidal", True, "highest", False, 0.0), (False, "pyramidal", False, "highest", False, 0.0),
        (False, "pyramidal", True, "highest", True, 1.0), (False, "pyramidal", True, "default", False, 1.0),
        (True, "pyramidal", True, "highest", False, 1.0), (True, "elliptic", True, "highest", False, 1.0),
        (True, "pyramidal", False, "highest", False, 1.0),
    ]
    rows = []
    for fuse, cone, limits, precision, sensors, armature in [variants[i] for i in (ids or range(len(variants)))]:
        spec = mujoco.MjSpec.from_file(str(robot.scene_path("flat")))
        if not sensors:  # as the env steps it (envs/hexapod.py, mjx_model)
            spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        spec.compiler.fusestatic = fuse
        if cone == "elliptic":
            spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        for j in spec.joints:
            if not limits:
                j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
            j.armature = j.armature * armature
        m = spec.compile()
        mx = mjx.put_model(m)
        d0 = mjx.make_data(mx).replace(qpos=jnp.asarray(m.qpos0).at[2].set(0.19))
        data = jax.vmap(lambda _: d0)(jnp.arange(n_envs))

        @jax.jit
        def physics(data, mx=mx):
            def body(d, _):
                return jax.vmap(lambda x: mjx.step(mx, x))(d), None
            return jax.lax.scan(body, data, None, length=steps)[0]

        with jax.default_matmul_precision(precision):
            t, c = timeit(physics, data, repeats=3)
        rows.append({"envs": n_envs, "fused_feet": fuse, "cone": cone, "joint_limits": limits, "sensors": sensors,
                     "armature_scale": armature, "efc_rows": _efc_rows(d0),
                     "nbody": m.nbody,
                     "precision": precision, "bare_physics_steps_per_s": n_envs * steps / t, "compile_s": c})
        print(rows[-1], flush=True)
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--envs", type=int, nargs="+", default=[1024, 4096, 8192])
    p.add_argument("--scenes", nargs="+", default=["flat"])
    p.add_argument("--steps", type=int, default=50, help="policy steps per timed call")
    p.add_argument("--quick", action="store_true", help="tiny CPU run")
    p.add_argument("--no-reset-variant", action="store_true", help="also time the env without auto-reset")
    p.add_argument("--variants", action="store_true", help="only bare physics of model/precision variants")
    p.add_argument("--variant-envs", type=int, default=4096, help="batch of the --variants rows")
    p.add_argument("--variant-ids", default=None, help="comma-separated indices into the --variants list")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    if a.variants:
        ids = None if a.variant_ids is None else [int(i) for i in a.variant_ids.split(",")]
        rows = bare_variants(a.variant_envs if not a.quick else 8, 100 if not a.quick else 5, ids)
        print(markdown_table(rows, ["envs", "fused_feet", "cone", "joint_limits", "sensors", "armature_scale",
                                    "efc_rows", "nbody", "precision", "bare_physics_steps_per_s"]))
        write_json(a.out, {"machine": machine(), "rows": rows})
        return
    if a.quick:
        a.envs, a.steps = [8], 5
    rows = []
    for scene in a.scenes:
        for n in a.envs:
            rows.append(bench(n, scene, a.steps))
            if a.no_reset_variant:
                rows.append(bench(n, scene, a.steps, auto_reset=False))
            print(rows[-1], flush=True)
    m = machine()
    print(f"\nMachine: {m}\n")
    print(markdown_table(rows, ["scene", "envs", "auto_reset", "bare_physics_steps_per_s", "env_physics_steps_per_s",
                                "env_policy_steps_per_s", "ratio", "compile_env_s"]))
    write_json(a.out, {"machine": m, "rows": rows})


if __name__ == "__main__":
    main()
