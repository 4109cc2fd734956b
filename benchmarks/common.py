"""Shared benchmark plumbing: timing, machine description, Markdown/JSON output."""

from __future__ import annotations

import datetime
import json
import os
import platform
import time

import jax


def machine() -> dict:
    import mujoco

    dev = jax.devices()[0]
    out = {"date": datetime.date.today().isoformat(), "platform": dev.platform,
           "device": getattr(dev, "device_kind", str(dev)), "n_devices": jax.device_count(),
           "python": platform.python_version(), "jax": jax.__version__, "mujoco": mujoco.__version__,
           "cpu": platform.processor() or platform.machine()}
    try:
        import mujoco.mjx as _  # noqa: F401
        from importlib.metadata import version

        out["mujoco_mjx"] = version("mujoco-mjx")
        out["brax"] = version("brax")
    except Exception:  # noqa: BLE001 - the description is best effort
        pass
    return out


def timeit(fn, *args, repeats: int = 5, warmup: int = 1):
    """Median wall time of ``fn(*args)`` (blocked), after warm-up calls; returns (median_s, compile_s)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    for _ in range(warmup - 1):
        jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return ts[len(ts) // 2], compile_s


def markdown_table(rows: list[dict], cols: list[str]) -> str:
    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |")
    return "\n".join(lines)


def _fmt(v):
    if isinstance(v, float):
        return f"{v:,.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return str(v)


def write_json(path: str | None, payload: dict) -> None:
    """Write atomically (a temporary file renamed into place): a run killed mid-write keeps the last file."""
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        tmp = f"{path}.tmp"
        try:
            with open(tmp, "w") as fh:
                json.dump(payload, fh, indent=2)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
