"""Evaluation metrics on the ground truth of one episode (:class:`wbcl_jax.deploy.EpisodeLog`).

Every function is a pure function of the log's arrays (numpy); definitions are in docs/results.md.
The hazards reuse :func:`wbcl_jax.envs.safety.update_hazards` (the training definitions), scanned
over the log at the policy rate, so training, deployment and evaluation count the same events.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from wbcl_jax.envs.config import LOADED_FORCE, SafetyConfig


@dataclasses.dataclass(frozen=True)
class MetricConfig:
    # Hazards are evaluated once per policy period, as in training (50 Hz, |tau| the maximum
    # over the period): at 500 Hz a torque hovering at the threshold would count every crossing.
    hazard_period_s: float = 0.02
    safety: SafetyConfig = SafetyConfig()
    # Contact debouncing for strides: drop-outs up to max_gap_s inside a stance are bridged
    # (touch-down bounces), and stance phases shorter than min_stance_s are ignored.
    max_gap_s: float = 0.01
    min_stance_s: float = 0.03
    rise_smooth_s: float = 0.1  # centred moving average before the rise-time threshold
    rise_fraction: float = 0.9  # rise time: first time the speed reaches this share of the command
    speed_smooth_s: float = 0.5  # centred moving average for the highest speed reached
    speed_tolerance: float = 0.2  # highest speed counts only where |v - cmd| <= tol * |cmd|
    # The "loaded" slip count: a foot is in contact only while the terrain also pushes on it with
    # more than this (N, norm of the contact force). The training rule (a 5 mm band) also counts
    # a foot that scuffs an unloaded re-step inside the band.
    loaded_force: float = LOADED_FORCE


DEFAULT = MetricConfig()


# ---------------------------------------------------------------------------- helpers
def control_dt(log) -> float:
    t = np.asarray(log.t, float)
    return float(np.median(np.diff(t))) if t.size > 1 else 0.002


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over n samples along axis 0; the window shrinks at the ends."""
    x = np.asarray(x, float)
    n = max(1, int(n))
    if n == 1 or x.shape[0] == 0:
        return x.copy()
    k = np.ones(n)
    lo = (n - 1) // 2
    flat = x.reshape(x.shape[0], -1)
    out = np.empty_like(flat)
    cnt = np.convolve(np.ones(x.shape[0]), k, mode="full")[lo:lo + x.shape[0]]
    for j in range(flat.shape[1]):
        out[:, j] = np.convolve(flat[:, j], k, mode="full")[lo:lo + x.shape[0]] / cnt
    return out.reshape(x.shape)


def euler_zyx(quat: np.ndarray) -> np.ndarray:
    """(..., 4) w,x,y,z -> (..., 3) roll, pitch, yaw (intrinsic z-y-x)."""
    w, x, y, z = np.moveaxis(np.asarray(quat, float), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], -1)


def _alive(log) -> np.ndarray:
    """Ticks before a fall (all ticks if the robot did not fall)."""
    t = np.asarray(log.t, float)
    if getattr(log, "fell", False) and log.fall_time is not None:
        return t < float(log.fall_time)
    return np.ones(t.shape, bool)


@functools.lru_cache(maxsize=1)
def mechanical_joint_range() -> np.ndarray:
    from wbcl_jax import robot

    return np.asarray(robot.robot_spec(robot.load_model("flat")).joint_range, float)


# ---------------------------------------------------------------------------- hazards
@functools.lru_cache(maxsize=8)  # bounded: live executables cost memory mappings (see _compiled_cache)
def _hazard_scan(cfg: SafetyConfig):
    import jax

    from wbcl_jax.envs import safety

    def run(xy0, contact0, foot_xy, contact, tau_abs_max, q, joint_range):
        h0 = safety.init_hazards(xy0, contact0)

        def body(h, x):
            h, counts, slip = safety.update_hazards(h, foot_xy=x[0], contact=x[1], tau_abs_max=x[2], q=x[3],
                                                    joint_range=joint_range, cfg=cfg)
            return h, (counts, slip)

        return jax.lax.scan(body, h0, (foot_xy, contact, tau_abs_max, q))[1]

    # One counter per contact rule (leading axis of contact0 / contact), the rest shared: one scan.
    return jax.jit(jax.vmap(run, in_axes=(None, 0, None, 0, None, None, None)))


def hazard_events(log, joint_range: np.ndarray | None = None, cfg: MetricConfig = DEFAULT) -> dict:
    """Per policy period: times (W,) and the new hazards {slip, torque, collision, slip_loaded} (W,) of each period.

    The counter starts from the first tick; the log is then cut into whole periods of
    ``hazard_period_s`` (a partial last one is dropped), each one step of the training hazard
    counter with the foot positions, contacts and joint angles of its last tick and the per-joint
    maximum |tau| over its ticks: what ``wbcl_jax.deploy.monitor.SafetyMonitor`` does online.
    Ticks after a fall (later than ``fall_time``) are left out.
    """
    t_all = np.asarray(log.t, float)
    alive = t_all <= float(log.fall_time) if getattr(log, "fell", False) and log.fall_time is not None \
        else np.ones(t_all.shape, bool)
    T = int(np.argmin(alive)) if not alive.all() else len(t_all)
    n = max(1, int(round(cfg.hazard_period_s / control_dt(log))))
    W = T // n
    if W == 0:
        z = np.zeros(0)
        return {"t": z, "slip": z, "slip_loaded": z, "torque": z, "collision": z, "slip_distance": np.zeros((0, 6))}
    starts = np.arange(W) * n
    last = starts + n - 1
    tau_max = np.maximum.reduceat(np.abs(np.asarray(log.tau, float)[:W * n]), starts, axis=0)
    pos = np.asarray(log.foot_pos, float)[:, :, :2]
    con = np.asarray(log.foot_contact, bool)
    q = np.asarray(log.q, float)[last]
    jr = mechanical_joint_range() if joint_range is None else np.asarray(joint_range, float)
    # Pad to a power of two by repeating the last period (which adds no rising edges): few compiles.
    P = 1 << max(0, (W - 1).bit_length())
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], P - W, axis=0)]) if P > W else a  # noqa: E731
    f32 = np.float32
    xy0, xy, tau_p, q_p, jr32 = (pos[0].astype(f32), pad(pos[last]).astype(f32), pad(tau_max).astype(f32),
                                 pad(q).astype(f32), jr.astype(f32))
    # Two contact rules: the band (the training rule), and in the band and loaded, under which a
    # lifted-but-close foot starts a new stance when it is loaded again, so a scuffing re-step is not
    # a slip; a loaded foot sliding is.
    from wbcl_jax.envs import safety  # jax-importing, so here rather than at module level

    rules = safety.contact_rules(con, log.foot_force, cfg.loaded_force)
    counts, slip = _hazard_scan(cfg.safety)(xy0, rules[:, 0], xy, np.stack([pad(c[last]) for c in rules]),
                                            tau_p, q_p, jr32)
    out = {"t": t_all[last]}
    for k in ("slip", "torque", "collision"):
        out[k] = np.asarray(counts[f"hazard_{k}"][0])[:W]
    out["slip_distance"] = np.asarray(slip[0])[:W]
    out["slip_loaded"] = np.asarray(counts["hazard_slip"][1])[:W]
    return out


def hazard_counts(log, joint_range: np.ndarray | None = None, cfg: MetricConfig = DEFAULT) -> dict[str, int]:
    """Hazards of one trial: {slip, torque, collision, slip_loaded} counts (rising edges, several per trial
    possible). ``slip`` is the training rule (contact = within 5 mm), ``slip_loaded`` the same rule with
    contact also requiring ``cfg.loaded_force`` (docs/results.md)."""
    ev = hazard_events(log, joint_range, cfg)
    return {k: int(round(float(np.sum(ev[k])))) for k in ("slip", "torque", "collision", "slip_loaded")}


# ---------------------------------------------------------------------------- strides
def stance_phases(contact: np.ndarray, dt: float, cfg: MetricConfig = DEFAULT,
                  open_end: bool = False) -> list[tuple[int, int]]:
    """[(start, end)) tick ranges of one foot's stance phases, debounced (see MetricConfig).

    A phase open at the start is dropped (its touch-down was not seen); one still open at the
    end is dropped too (its slip is not known yet) unless ``open_end`` (its touch-down is).
    """
    c = np.asarray(contact, bool).copy()
    gap = int(round(cfg.max_gap_s / dt))
    # Bridge short swing gaps between two contacts.
    if gap > 0:
        d = np.diff(np.concatenate([[0], c.astype(np.int8), [0]]))
        ups, downs = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        for dn, up in zip(downs[:-1], ups[1:]):
            if up - dn <= gap:
                c[dn:up] = True
    d = np.diff(np.concatenate([[0], c.astype(np.int8), [0]]))
    ups, downs = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    m = int(round(cfg.min_stance_s / dt))
    T = len(c)
    return [(int(u), int(e)) for u, e in zip(ups, downs)
            if u > 0 and ((e < T and e - u >= max(m, 1)) or (open_end and e == T))]


def strides(log, cfg: MetricConfig = DEFAULT, feet=None, start_s: float = 0.0) -> dict[str, np.ndarray]:
    """All complete strides of the given feet (default all six), as arrays over strides.

    A stride of a foot runs from one touch-down to its next touch-down. Per stride:
    ``slip`` [m], the largest horizontal distance of the foot from its touch-down point during
    the stance phase that opens the stride; ``step_length`` [m], the horizontal displacement
    between the two touch-down points, projected on the commanded direction of travel in the
    world (the planar command rotated by the trunk yaw at the first touch-down; the plain
    distance where the planar command is zero); ``foot``, ``t0``, ``t1``.
    """
    dt = control_dt(log)
    t = np.asarray(log.t, float)
    alive = _alive(log)
    n = int(np.argmin(alive)) if not alive.all() else len(t)  # a stance cut by the fall is not complete
    pos = np.asarray(log.foot_pos, float)
    yaw = euler_zyx(np.asarray(log.base_quat, float))[:, 2]
    cmd = np.asarray(log.command, float)
    feet = range(pos.shape[1]) if feet is None else feet
    rows = []
    for f in feet:
        # The last phase may be open: only its touch-down is used (as the end of the stride before).
        ph = [p for p in stance_phases(np.asarray(log.foot_contact, bool)[:n, f], dt, cfg, open_end=True)
              if t[p[0]] >= start_s]
        for (a, e), (b, _) in zip(ph[:-1], ph[1:]):
            xy = pos[a:e, f, :2]
            slip = float(np.max(np.linalg.norm(xy - xy[0], axis=-1)))
            disp = pos[b, f, :2] - pos[a, f, :2]
            c = cmd[a, :2]
            if np.linalg.norm(c) > 1e-6:
                cy, sy = np.cos(yaw[a]), np.sin(yaw[a])
                d = np.array([cy * c[0] - sy * c[1], sy * c[0] + cy * c[1]]) / np.linalg.norm(c)
                step = float(disp @ d)
            else:
                step = float(np.linalg.norm(disp))
            rows.append((f, t[a], t[b], slip, step))
    arr = np.array(rows, float).reshape(-1, 5)
    return {"foot": arr[:, 0].astype(int), "t0": arr[:, 1], "t1": arr[:, 2], "slip": arr[:, 3],
            "step_length": arr[:, 4]}


def slip_per_stride_mm(log, cfg: MetricConfig = DEFAULT, feet=None, start_s: float = 0.0) -> float:
    """Mean over strides of the stance slip, in mm (nan without a complete stride)."""
    s = strides(log, cfg, feet, start_s)["slip"]
    return float(np.mean(s) * 1000.0) if s.size else float("nan")


def step_length_per_stride(log, cfg: MetricConfig = DEFAULT, feet=None, start_s: float = 0.0) -> float:
    """Mean over strides of the effective step length, in m (nan without a complete stride)."""
    s = strides(log, cfg, feet, start_s)["step_length"]
    return float(np.mean(s)) if s.size else float("nan")


# ---------------------------------------------------------------------------- velocity tracking
def speed_along_command(log) -> np.ndarray:
    """(T,) body-frame planar velocity projected on the planar command's direction (body x where it is 0)."""
    v = np.asarray(log.base_lin_vel_body, float)[:, :2]
    c = np.asarray(log.command, float)[:, :2]
    n = np.linalg.norm(c, axis=-1, keepdims=True)
    d = np.where(n > 1e-6, c / np.maximum(n, 1e-12), np.array([1.0, 0.0]))
    return np.sum(v * d, axis=-1)


def _signal(log, kind: str):
    if kind == "linear":
        return speed_along_command(log), np.linalg.norm(np.asarray(log.command, float)[:, :2], axis=-1)
    if kind == "yaw":
        return np.asarray(log.base_ang_vel_body, float)[:, 2], np.asarray(log.command, float)[:, 2]
    raise ValueError(f"kind must be 'linear' or 'yaw', got {kind!r}")


def rise_time(log, cfg: MetricConfig = DEFAULT, kind: str = "linear", t0: float | None = None,
              target: float | None = None) -> float:
    """Seconds from the command onset ``t0`` until the smoothed speed first reaches rise_fraction x target.

    ``t0``: the first tick with a non-zero command unless given; ``target``: the command at the
    last tick unless given. nan if never reached (or the robot fell first).
    """
    v, c = _signal(log, kind)
    t = np.asarray(log.t, float)
    if t0 is None:
        nz = np.flatnonzero(np.abs(c) > 1e-6)
        if not nz.size:
            return float("nan")
        t0 = float(t[nz[0]])
    target = float(c[-1]) if target is None else float(target)
    vs = moving_average(v, round(cfg.rise_smooth_s / control_dt(log)))
    ok = (t >= t0) & _alive(log) & (np.sign(target) * vs >= cfg.rise_fraction * abs(target))
    idx = np.flatnonzero(ok)
    return float(t[idx[0]] - t0) if idx.size else float("nan")


def steady_state_error(log, start_s: float | None = None) -> float:
    """|time mean of (v_body_xy - command_xy)| over t >= start_s (default: the second half), m/s.

    The mean over the window removes the gait's periodic oscillation and leaves the bias.
    """
    t = np.asarray(log.t, float)
    start_s = 0.5 * (t[0] + t[-1]) if start_s is None else start_s
    m = (t >= start_s) & _alive(log)
    if not m.any():
        return float("nan")
    e = np.asarray(log.base_lin_vel_body, float)[m, :2] - np.asarray(log.command, float)[m, :2]
    return float(np.linalg.norm(e.mean(axis=0)))


def roll_range(log, start_s: float = 0.0) -> float:
    """max - min of the trunk roll angle [rad] over t >= start_s (before a fall)."""
    t = np.asarray(log.t, float)
    m = (t >= start_s) & _alive(log)
    if not m.any():
        return float("nan")
    r = euler_zyx(np.asarray(log.base_quat, float)[m])[:, 0]
    return float(np.ptp(r))


def highest_speed(log, cfg: MetricConfig = DEFAULT, kind: str = "linear") -> float:
    """Highest smoothed speed the robot reached while tracking a (ramped) command [m/s or rad/s].

    The speed (along the command; yaw rate for ``kind='yaw'``) is averaged over speed_smooth_s;
    a tick counts if the robot has not fallen and the smoothed speed is within speed_tolerance
    of the command there (so a stumble's transient does not count). 0 if no tick counts.
    """
    v, c = _signal(log, kind)
    vs = moving_average(v, round(cfg.speed_smooth_s / control_dt(log)))
    s = np.sign(c)
    ok = _alive(log) & (np.abs(c) > 1e-6) & (np.abs(vs - c) <= cfg.speed_tolerance * np.abs(c))
    return float(np.max(s[ok] * vs[ok])) if ok.any() else 0.0


# ---------------------------------------------------------------------------- traversal
def distance_covered(log) -> float:
    """Planar distance of the trunk from its start at the end (or at the fall) [m]."""
    p = np.asarray(log.base_pos, float)[_alive(log)]
    return float(np.linalg.norm(p[-1, :2] - p[0, :2])) if len(p) else 0.0


def success(log, goal_x: float) -> bool:
    """Did the trunk reach world x >= goal_x without falling during the episode?"""
    if getattr(log, "fell", False):
        return False
    return bool(np.max(np.asarray(log.base_pos, float)[:, 0]) >= goal_x)


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % at z = 1.96).

    Ten course trials leave a wide interval (6 of 10: 31-83 %), so two rows of Table IV are told
    apart only where their intervals separate; Wilson's stays inside [0, 1] and is not empty at 0 or n.
    """
    if trials <= 0 or not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval needs 0 <= successes <= trials and trials > 0, got {successes}/{trials}")
    p, n = successes / trials, trials
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def summary(log, cfg: MetricConfig = DEFAULT, joint_range=None) -> dict[str, float]:
    """The scalar metrics of one episode in one dict (hazards, tracking, gait, traversal)."""
    h = hazard_counts(log, joint_range, cfg)
    return {
        "hazard_slip": h["slip"], "hazard_torque": h["torque"], "hazard_collision": h["collision"],
        "rise_time_s": rise_time(log, cfg), "steady_state_error": steady_state_error(log),
        "roll_range_rad": roll_range(log), "slip_per_stride_mm": slip_per_stride_mm(log, cfg),
        "step_length_m": step_length_per_stride(log, cfg), "distance_m": distance_covered(log),
        "fell": float(bool(getattr(log, "fell", False))),
    }
