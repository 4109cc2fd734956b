"""A work-around for a deadlock in XLA's CPU runtime, applied when ``wbcl_jax`` is imported.

With jaxlib 0.10.2, the jitted and vmapped float64 program of the HQP's primal-dual fast path
(``hqp.fast.guessed_cascade``) hangs on the CPU: every thread waits in ``block_until_ready``,
usually on the first call after the compiling one (``benchmarks/wip/pdas_deadlock_repro.py``).
XLA's concurrency-optimised scheduler is the cause: with it off the same program ran 60 calls
clean for K = 1, 2, 3, where with it on it hung every time. XLA reads ``XLA_FLAGS`` once, before
its first compile, so the flag is added to the environment here, at import, unless the user set
the flag themselves (their choice stands) or a backend already started (then a warning says so).

An unknown name in ``XLA_FLAGS`` aborts the process, so the flag is added only for jaxlib
versions known to have it (checked: 0.10).
"""

from __future__ import annotations

import os
import warnings

FLAG_NAME = "xla_cpu_enable_concurrency_optimized_scheduler"
FLAG = f"--{FLAG_NAME}=false"
KNOWN_VERSIONS = ((0, 10),)


def _jaxlib_version():
    try:
        import jaxlib
        return tuple(int(p) for p in jaxlib.__version__.split(".")[:2])
    except Exception:   # noqa: BLE001 -- no jaxlib, or an odd version string: do nothing
        return None


def apply() -> bool:
    """Add ``FLAG`` to ``XLA_FLAGS`` where it is safe and still takes effect; True if it is in
    force (added now, or already there) as far as this process can tell."""
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG_NAME in flags:
        return FLAG in flags.split()
    if _jaxlib_version() not in KNOWN_VERSIONS:
        return False
    try:
        from jax._src import xla_bridge
        started = xla_bridge.backends_are_initialized()
    except Exception:   # noqa: BLE001 -- private API moved: assume not started
        started = False
    if started:
        warnings.warn(
            f"wbcl_jax was imported after JAX started its backends, so {FLAG} could not be set; "
            "batched float64 HQP solves with fast_iters > 0 may hang on the CPU. Import wbcl_jax "
            f"first, or set XLA_FLAGS={FLAG} yourself.", RuntimeWarning, stacklevel=3)
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + FLAG).strip()
    return True
