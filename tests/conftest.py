"""Shared, session-scoped fixtures: compile each expensive function once for the whole suite."""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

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
