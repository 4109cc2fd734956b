"""Safety monitor and timing report of a deployment episode.

Hazards are the ones training and evaluation count, by the same function
(``wbcl_jax.envs.safety.update_hazards``, Table IV): a stance foot travelling more than 4 cm from
its touch-down point, |tau| > 20 N m on a joint, a joint within 0.01 rad of its mechanical limit,
each on its rising edge. The env evaluates them once per policy step (20 ms) with the largest
|tau| over that step's follower calls; the monitor does the same over windows of ``hazard_dt``
(default 20 ms = 10 follower ticks), so counts are comparable with training's. Contact is the
env's ground-truth rule (lowest foot point within 5 mm of the terrain). ``hazard_slip_loaded`` runs the
same slip counter with contact also needing ``loaded_force`` N of contact force on the foot (the
evaluation's "loaded slips", docs/results.md), which only the plant can tell.

The timing report gives p50 / p99 / max wall time of the controller per follower tick, of the
follower part alone, and of the policy ticks (when the controller reports them in its info), and
how many ticks overran ``control_dt``.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from wbcl_jax.envs.config import LOADED_FORCE, SafetyConfig

HAZARD_KEYS = ("hazard_slip", "hazard_torque", "hazard_collision", "hazard_slip_loaded")
_JITTED: dict = {}


class SafetyMonitor:
    """Counts hazards online; pass it to ``run_episode(monitor=...)``."""

    def __init__(self, spec, safety: SafetyConfig = SafetyConfig(), hazard_dt: float = 0.02,
                 control_dt: float = 0.002, loaded_force: float = LOADED_FORCE):
        import jax
        import jax.numpy as jnp

        from wbcl_jax.envs import safety as safety_lib

        ratio = hazard_dt / control_dt
        if not (math.isfinite(ratio) and ratio >= 1 and abs(ratio - round(ratio)) < 1e-6):
            raise ValueError(f"hazard_dt {hazard_dt} must be a whole multiple of control_dt {control_dt}")
        self.window = int(round(ratio))
        self.cfg = safety
        self.loaded_force = float(loaded_force)
        key = (safety, tuple(map(tuple, np.asarray(spec.joint_range).tolist())))
        if key not in _JITTED:  # one compile per hazard definition and robot, shared by all monitors
            # One counter per contact rule (the band; the band and loaded), stacked: one call a window.
            update = functools.partial(safety_lib.update_hazards,
                                       joint_range=jnp.asarray(spec.joint_range, jnp.float32), cfg=safety)
            _JITTED[key] = (jax.jit(jax.vmap(safety_lib.init_hazards, in_axes=(None, 0))),
                            jax.jit(jax.vmap(lambda h, foot_xy, contact, tau_abs_max, q: update(
                                h, foot_xy=foot_xy, contact=contact, tau_abs_max=tau_abs_max, q=q),
                                in_axes=(0, None, 0, None, None))))
        self._init, self._update = _JITTED[key]
        self._contact_rules = safety_lib.contact_rules  # kept: safety_lib is imported here, lazily (jax)
        self.reset_counts()

    def reset_counts(self):
        self.counts = {k: 0 for k in HAZARD_KEYS}
        self.max_slip = 0.0
        self.max_torque = 0.0
        self.windows = 0
        self._tau_max = np.zeros(18)
        self._n = 0
        self.events: list[tuple[float, str, int]] = []  # (t, hazard, how many)

    def reset(self, truth) -> None:
        self.reset_counts()
        xy = np.asarray(truth.foot_pos[:, :2], np.float32)
        self._h = self._init(xy, self._contacts(truth))

    def _contacts(self, truth) -> np.ndarray:
        return self._contact_rules(truth.foot_contact, truth.foot_force, self.loaded_force)

    def update(self, truth, tau) -> None:
        """One follower tick: ``truth`` the state the tick started from, ``tau`` the torques applied in it."""
        self._tau_max = np.maximum(self._tau_max, np.abs(tau))
        self._n += 1
        if self._n < self.window:
            return
        xy, tau_max, q = (np.asarray(truth.foot_pos[:, :2], np.float32), np.asarray(self._tau_max, np.float32),
                          np.asarray(truth.q, np.float32))
        self._h, both, slip = self._update(self._h, xy, self._contacts(truth), tau_max, q)
        counts = {**{k: v[0] for k, v in both.items()}, "hazard_slip_loaded": both["hazard_slip"][1]}
        slip = slip[0]
        for k in HAZARD_KEYS:
            c = int(round(float(counts[k])))
            if c:
                self.counts[k] += c
                self.events.append((float(truth.t), k, c))
        self.max_slip = max(self.max_slip, float(np.max(slip)))
        self.max_torque = max(self.max_torque, float(np.max(self._tau_max)))
        self.windows += 1
        self._tau_max = np.zeros(18)
        self._n = 0

    def summary(self) -> dict:
        return {**self.counts, "max_slip": self.max_slip, "max_torque": self.max_torque, "windows": self.windows}


def _stats(x) -> dict:
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return {"n": 0, "p50_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan")}
    return {"n": int(x.size), "p50_ms": 1e3 * float(np.percentile(x, 50)),
            "p99_ms": 1e3 * float(np.percentile(x, 99)), "max_ms": 1e3 * float(np.max(x))}


def timing_report(log, control_dt: float = 0.002) -> dict:
    """Wall-time statistics of an EpisodeLog (controller per tick; follower and policy parts if logged)."""
    out = {"tick": _stats(log.tick_time)}
    info = log.info or {}
    if "follower_time" in info:
        out["follower"] = _stats(info["follower_time"])
    if "tick_cpu_time" in info:
        out["tick_cpu"] = _stats(info["tick_cpu_time"])
    if "policy_tick" in info and "policy_time" in info:
        pt = np.asarray(info["policy_tick"], bool)
        out["policy"] = _stats(np.asarray(info["policy_time"])[pt])
    out["overrun_ticks"] = int(np.sum(np.asarray(log.tick_time) > control_dt))
    out["realtime_overruns"] = int(getattr(log, "overruns", 0))
    out["control_dt_ms"] = 1e3 * control_dt
    return out


def format_report(log, control_dt: float = 0.002) -> str:
    """Human-readable hazards and timing (what the CLI prints at the end)."""
    lines = []
    sim_t = float(log.t[-1] + control_dt) if len(log) else 0.0
    lines.append(f"episode: {len(log)} follower ticks, {sim_t:.2f} s simulated"
                 + (f", FELL at t = {log.fall_time:.2f} s" if log.fell else ", no fall"))
    if log.hazards:
        h = log.hazards
        lines.append(f"hazards: slip {h['hazard_slip']} ({h.get('hazard_slip_loaded', 0)} loaded), "
                     f"torque {h['hazard_torque']}, "
                     f"joint limit {h['hazard_collision']}  (max slip {100 * h['max_slip']:.1f} cm, "
                     f"max |tau| {h['max_torque']:.1f} N m, {h['windows']} windows)")
    rep = timing_report(log, control_dt)
    lines.append("wall time per tick [ms]     n      p50      p99      max")
    for k, label in (("tick", "controller (every tick)"), ("follower", "follower part"), ("policy", "policy ticks"),
                     ("tick_cpu", "controller, CPU time")):
        if k in rep:
            s = rep[k]
            lines.append(f"  {label:24s} {s['n']:6d} {s['p50_ms']:8.3f} {s['p99_ms']:8.3f} {s['max_ms']:8.3f}")
    lines.append(f"ticks over the {rep['control_dt_ms']:.1f} ms budget: {rep['overrun_ticks']}"
                 + (f"; realtime overruns: {rep['realtime_overruns']}" if rep["realtime_overruns"] else ""))
    return "\n".join(lines)


__all__ = ["SafetyMonitor", "timing_report", "format_report", "HAZARD_KEYS"]
