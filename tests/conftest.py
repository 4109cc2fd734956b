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
# XLA's older loop / reduction emitters for the CPU fusions, again unless the caller chose: they
# compile faster (2026-12-22, AMD EPYC 2 vCPU, jaxlib 0.10.2, -O0, fresh processes: the 2-env
# step of the flat env 15.1 -> 9.5 s, the batched follower solve 22.6 -> 19.2 s, run times alike).
# An unknown name in XLA_FLAGS aborts the process, so only for the jaxlib checked (0.10).
EMITTER_FLAG = "--xla_cpu_use_fusion_emitters"
if EMITTER_FLAG not in os.environ["XLA_FLAGS"]:
    from importlib import metadata  # not jax: it reads its environment settings on import

    if metadata.version("jaxlib").split(".")[:2] == ["0", "10"]:
        os.environ["XLA_FLAGS"] = f"{os.environ['XLA_FLAGS']} {EMITTER_FLAG}=false"

# A persistent compilation cache for the session, shared with the notebooks' kernels and the CLI
# subprocesses (they inherit the environment), so that a program compiled again (same HLO, same
# options: another test's own jit of it, or a recompile after the map-count guard below drops the
# in-memory caches) is read back: notebook 03's training step for test_rl.py, a few others (design.md,
# Tests; the tests' programs mostly differ). Fresh per session, so the suite's time is what a clean clone sees; name a
# directory in JAX_COMPILATION_CACHE_DIR to keep one.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    _cache_dir = tempfile.mkdtemp(prefix="wbcl_jax_test_cache_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache_dir
    atexit.register(shutil.rmtree, _cache_dir, ignore_errors=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import gc  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

N_ENVS = 2  # every test that uses the compiled env functions uses this batch size


# XLA's CPU runtime keeps each compiled kernel in memory mappings of its own (~3 per kernel, ~1000
# for one env-step program), and the executables stay alive in JAX's caches. Over the suite's
# ~1400 compiles one process reached Linux's default vm.max_map_count (65530) and the next compile
# segfaulted (2026-12-18, CI and a fresh clone, in test_rl after test_notebooks; 63.9k maps there).
# So: between modules, once the process holds more than half the limit, drop JAX's compiled
# executables (later modules recompile what they reuse); within a module only when close to it.
def _map_count() -> int:
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux: no such limit to guard
        return 0


def _map_limit() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 0


MAP_LIMIT = _map_limit()


def release_compiled_if_over(fraction: float) -> bool:
    """Clears JAX's caches (compiled executables included) if the process's memory mappings
    exceed ``fraction`` of vm.max_map_count. Returns whether it did."""
    if not MAP_LIMIT or _map_count() <= fraction * MAP_LIMIT:
        return False
    jax.clear_caches()
    gc.collect()
    return True


@pytest.fixture(autouse=True, scope="module")
def _bound_memory_maps_between_modules():
    yield
    release_compiled_if_over(0.5)


@pytest.fixture(autouse=True)
def _bound_memory_maps_within_a_module():
    yield
    release_compiled_if_over(0.85)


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


# What the persistent cache above saves, counted in this process (the notebook kernels and CLI
# subprocesses count their own hits, not here), printed at the end of the run.
_CACHE_STATS = {"hits": 0, "saved_s": 0.0}


def _on_event(event, **kwargs):
    if event == "/jax/compilation_cache/cache_hits":
        _CACHE_STATS["hits"] += 1


def _on_duration(event, duration, **kwargs):
    if event == "/jax/compilation_cache/compile_time_saved_sec":
        _CACHE_STATS["saved_s"] += duration


jax.monitoring.register_event_listener(_on_event)
jax.monitoring.register_event_duration_secs_listener(_on_duration)


def pytest_terminal_summary(terminalreporter):
    terminalreporter.write_line(
        f"persistent compilation cache (pytest process): {_CACHE_STATS['hits']} hits, "
        f"{_CACHE_STATS['saved_s']:.0f} s of compile time saved")
