"""The XLA CPU work-around (wbcl_jax/_xla_cpu.py): when it adds its flag, and when it must not."""

from __future__ import annotations

import os

import pytest

from wbcl_jax import _xla_cpu


def test_import_set_the_flag_in_this_process():
    # conftest imports jax but starts no backend before wbcl_jax is imported.
    if _xla_cpu._jaxlib_version() in _xla_cpu.KNOWN_VERSIONS:
        assert _xla_cpu.FLAG in os.environ.get("XLA_FLAGS", "").split()


@pytest.fixture
def fresh(monkeypatch):
    """apply() as in a process whose backends have not started, on a known jaxlib."""
    from jax._src import xla_bridge

    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
    monkeypatch.setattr(_xla_cpu, "_jaxlib_version", lambda: _xla_cpu.KNOWN_VERSIONS[0])
    return monkeypatch


def test_adds_flag_and_keeps_other_flags(fresh):
    fresh.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    assert _xla_cpu.apply()
    assert os.environ["XLA_FLAGS"].split() == ["--xla_cpu_multi_thread_eigen=false", _xla_cpu.FLAG]
    assert _xla_cpu.apply()                                  # idempotent
    assert os.environ["XLA_FLAGS"].count(_xla_cpu.FLAG_NAME) == 1


def test_users_own_setting_stands(fresh):
    fresh.setenv("XLA_FLAGS", f"--{_xla_cpu.FLAG_NAME}=true")
    assert not _xla_cpu.apply()
    assert os.environ["XLA_FLAGS"] == f"--{_xla_cpu.FLAG_NAME}=true"


def test_unknown_jaxlib_gets_no_flag(fresh):
    # An unknown name in XLA_FLAGS aborts the process: only versions known to have the flag get it.
    fresh.setattr(_xla_cpu, "_jaxlib_version", lambda: (9, 99))
    fresh.delenv("XLA_FLAGS", raising=False)
    assert not _xla_cpu.apply()
    assert "XLA_FLAGS" not in os.environ


def test_started_backend_warns_instead(fresh):
    from jax._src import xla_bridge

    fresh.setattr(xla_bridge, "backends_are_initialized", lambda: True)
    fresh.delenv("XLA_FLAGS", raising=False)
    with pytest.warns(RuntimeWarning, match="could not be set"):
        assert not _xla_cpu.apply()
    assert "XLA_FLAGS" not in os.environ


def test_compiled_programs_are_released_when_memory_maps_run_high(monkeypatch):
    """conftest's guard against vm.max_map_count: it drops JAX's executables above the threshold."""
    import gc
    import sys

    import conftest
    import jax
    import jax.numpy as jnp
    import numpy as np

    if sys.platform.startswith("linux"):
        assert conftest.MAP_LIMIT > 0
    fns = [jax.jit(lambda x, k=k: jnp.sin(x) * k + x @ x) for k in range(1, 21)]
    x = jnp.eye(3)
    jax.clear_caches()  # a baseline free of earlier modules' executables, which gc may drop meanwhile
    gc.collect()
    before = conftest._map_count()
    for f in fns:
        f(x).block_until_ready()
    held = conftest._map_count()
    assert held - before >= 40  # each executable's kernels sit in mappings of their own
    monkeypatch.setattr(conftest, "MAP_LIMIT", 100 * held)
    assert not conftest.release_compiled_if_over(0.5)  # far below: nothing dropped
    monkeypatch.setattr(conftest, "MAP_LIMIT", held)
    assert conftest.release_compiled_if_over(0.5)
    assert conftest._map_count() < held - 20
    np.testing.assert_allclose(fns[3](x), np.sin(np.eye(3)) * 4 + np.eye(3), rtol=1e-6)  # recompiles


def test_compiled_cache_is_lru_and_eviction_frees_the_executable():
    """The package's process-level caches of compiled programs are bounded (``_compiled_cache``):
    the least recently used entry goes first, and once evicted its executable's mappings go too."""
    import gc
    import sys

    import conftest
    import jax
    import jax.numpy as jnp

    from wbcl_jax._compiled_cache import CompiledCache

    with pytest.raises(ValueError, match="maxsize"):
        CompiledCache(0)
    made = []
    cache = CompiledCache(maxsize=2)

    def maker(k):
        return lambda: made.append(k) or f"v{k}"

    assert cache.get("a", maker("a")) == "va" and cache.get("b", maker("b")) == "vb"
    assert cache.get("a", maker("a")) == "va"  # a hit: "a" is now the most recent
    cache.get("c", maker("c"))  # evicts "b", the least recently used
    assert made == ["a", "b", "c"] and "a" in cache and "b" not in cache and len(cache) == 2
    cache.get("b", maker("b"))
    assert made[-1] == "b" and "a" not in cache

    if not sys.platform.startswith("linux"):
        return
    x = jnp.eye(3)
    progs = CompiledCache(maxsize=1)
    jax.clear_caches()
    gc.collect()
    before = conftest._map_count()
    progs.get(1, lambda: jax.jit(lambda v: jnp.cos(v) @ v + 1.0))(x).block_until_ready()
    held = conftest._map_count()
    assert held > before
    # A new entry evicts the old jitted function; with it gone its executable is released
    # (jax.jit's own cache is keyed weakly on the function).
    progs.get(2, lambda: (lambda v: v))
    gc.collect()
    assert conftest._map_count() < held
