"""Shared, session-scoped fixtures: compile each expensive function once for the whole suite."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# XLA's CPU backend at LLVM optimisation level 0 for the whole session, unless the caller chose a
# level: compiling is most of the suite's time and -O0 roughly halves it for the env and follower
# programs (2026-12-17, AMD EPYC 2 vCPU: the 50 Hz-follower env rollout compiles in 48 s instead of
# 91 s and runs 3.4 s instead of 1.0 s; the suite without test_hqp 1531 -> 1129 s). Same HLO, so the
# same semantics; test_hqp compares against an oracle at 1e-9 in float64 and asks for the default
# level per jit (HQP_JIT there). Read once, before the first compile.
OPT_FLAG = "--xla_backend_optimization_level"
if OPT_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {OPT_FLAG}=0".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

N_ENVS = 2  # every test that uses the compiled env functions uses this batch size


@pytest.fixture(scope="session")
def flat_env():
    from wbcl_jax.envs import EnvConfig, HexapodEnv
    from wbcl_jax.envs.config import replace

    cfg = replace(EnvConfig(scene="flat", history_length=4, episode_length=400),
                  randomization={"enabled": False})
    return HexapodEnv(cfg)


@pytest.fixture(scope="session")
def flat_fns(flat_env):
    """(reset, step) jitted and vmapped over N_ENVS envs."""
    return jax.jit(jax.vmap(flat_env.reset)), jax.jit(jax.vmap(flat_env.step))
