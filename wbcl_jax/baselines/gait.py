"""Fixed tripod gait of the model-based baseline: schedule, swing trajectories, footholds.

Legs are ordered RF, RM, RB, LF, LM, LB (robot.LEGS). The two tripods {RF, RB, LM} and
{LF, LB, RM} swing in turn, half a cycle apart. A leg's local phase phi in [0, 1) starts at its
lift-off: it swings for phi < 1 - duty and stands for the rest. With duty > 0.5 both tripods
are down for a short double-support window between swings, so at least three feet (one whole
tripod) always carry the robot.

Every function is pure jnp (jit-able) and takes the gait time: seconds of the *nominal* cycle
(``period``). The cycle speeds up with the commanded speed (``period_at``): the controller advances
the gait time by dt * period / period_at(speed), and every duration in real seconds is the
nominal one times the time scale k = period_at(speed) / period (argument ``k`` below).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

TRIPOD_A = (0, 2, 4)  # RF, RB, LM
TRIPOD_B = (1, 3, 5)  # RM, LF, LB
# Phase offset of each leg (cycles): tripod A lifts off at 0, tripod B half a cycle later.
LEG_OFFSET = np.array([0.0, 0.5, 0.0, 0.5, 0.0, 0.5])


@dataclasses.dataclass(frozen=True)
class GaitConfig:
    period: float = 0.6  # s, one full cycle (each tripod swings once) when walking slowly
    min_period: float = 0.4  # s, the shortest cycle (fast walking)
    period_per_speed: float = 0.2  # s of cycle removed per m/s of commanded speed
    duty: float = 0.55  # stance fraction of a leg's cycle; > 0.5 gives a double-support window
    step_height: float = 0.04  # m, apex of the swing foot above the straight lift-off/touch-down line
    # m, the swing foot also bulges outward (away from the trunk) by this much at mid-swing: a
    # straight lift at the nominal stance width passes close to the straight-knee singularity
    # (smallest singular value of the leg Jacobian 0.014 m/rad, against 0.064 standing), where
    # modest foot accelerations needed the full motor torque.
    swing_out: float = 0.03
    raibert_gain: float = 0.03  # s, foothold feedback on the velocity error, p += k (v - v_cmd)
    max_step: float = 0.12  # m, the foothold stays within this distance of the nominal foot position

    @property
    def swing_time(self) -> float:
        return (1.0 - self.duty) * self.period

    @property
    def stance_time(self) -> float:
        return self.duty * self.period

    def period_at(self, speed):
        """Cycle duration [s] at a commanded speed (|v| + yaw rate x 0.3 m, m/s)."""
        return np.clip(self.period - self.period_per_speed * speed, self.min_period, self.period)

    def validate(self) -> "GaitConfig":
        if not 0 < self.min_period <= self.period:
            raise ValueError(f"GaitConfig needs 0 < min_period <= period, got {self.min_period}, {self.period}")
        if self.period_per_speed < 0:
            raise ValueError("GaitConfig.period_per_speed must be >= 0")
        if not 0.5 <= self.duty < 1.0:
            raise ValueError(f"GaitConfig.duty must be in [0.5, 1) (a tripod always down), got {self.duty}")
        if self.step_height < 0 or self.max_step <= 0:
            raise ValueError("GaitConfig.step_height must be >= 0 and max_step > 0")
        return self


def start_time(cfg: GaitConfig) -> float:
    """Gait time of the first double-support window (tripod A just down, B about to lift):
    a gait started here begins with every foot on the ground."""
    return (1.0 - cfg.duty) * cfg.period


def leg_phase(cfg: GaitConfig, t):
    """(..., 6) local phase in [0, 1) of each leg at gait time t (any shape)."""
    t = jnp.asarray(t)[..., None]
    return jnp.mod(t / cfg.period - jnp.asarray(LEG_OFFSET), 1.0)


def stance(cfg: GaitConfig, t, walking=True):
    """(..., 6) bool, scheduled stance; every foot is down while not walking."""
    st = leg_phase(cfg, t) >= 1.0 - cfg.duty
    return st | ~jnp.asarray(walking)[..., None]


def swing_progress(cfg: GaitConfig, t):
    """(..., 6) progress s in [0, 1] through the current swing (1 while in stance)."""
    phi = leg_phase(cfg, t)
    sw = 1.0 - cfg.duty
    return jnp.where(phi < sw, phi / sw, 1.0)


def next_touchdown(cfg: GaitConfig, t):
    """(..., 6) time from t to the end of the leg's current or next swing [s] (> 0)."""
    phi = leg_phase(cfg, t)
    sw = 1.0 - cfg.duty
    cycles = jnp.where(phi < sw, sw - phi, 1.0 - phi + sw)
    return cycles * cfg.period


def next_liftoff(cfg: GaitConfig, t):
    """(..., 6) time from t to the leg's next lift-off [s] (0 at the lift-off instant)."""
    phi = leg_phase(cfg, t)
    return jnp.mod(1.0 - phi, 1.0) * cfg.period


def swing_trajectory(p0, pf, s, swing_time, height, lateral=None):
    """World-frame swing-foot reference at progress s: (pos, vel, acc), each (..., 3).

    Horizontal: quintic smoothstep from lift-off p0 to foothold pf (zero velocity and
    acceleration at both ends, so the foot lands without horizontal speed). Vertical: the
    same blend of the end heights plus a raised cosine bump of ``height``, h (1 - cos 2 pi s) / 2.
    ``lateral`` (..., 3), optional: a horizontal offset added with the same bump (outward bulge).
    ``s`` (...,), ``p0``/``pf`` (..., 3); derivatives are with respect to time (ds/dt = 1/T_sw).
    """
    s = jnp.clip(jnp.asarray(s), 0.0, 1.0)[..., None]
    b = s**3 * (10.0 - 15.0 * s + 6.0 * s**2)
    db = 30.0 * s**2 * (1.0 - s) ** 2
    ddb = 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s)
    w = 2.0 * jnp.pi
    bump = 0.5 * (1.0 - jnp.cos(w * s))  # 0 at both ends, 1 at mid-swing
    dbump = 0.5 * w * jnp.sin(w * s)
    ddbump = 0.5 * w**2 * jnp.cos(w * s)
    offset = height * jnp.array([0.0, 0.0, 1.0])
    if lateral is not None:
        offset = offset + lateral
    d = pf - p0
    pos = p0 + b * d + bump * offset
    vel = (db * d + dbump * offset) / swing_time
    acc = (ddb * d + ddbump * offset) / swing_time**2
    return pos, vel, acc


def yaw_rot(yaw):
    """(..., 3, 3) rotation about world z."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2)


def raibert_footholds(cfg: GaitConfig, base_xy, yaw, v_world, cmd, t_td, nominal_xy, ground_z=0.0, k=1.0):
    """(6, 3) world footholds for touch-downs t_td (6,) seconds from now (Raibert heuristic).
    ``k``: the cycle's time scale (the stance lasts k stance_time).

    The hip-fixed nominal point (``nominal_xy`` (6, 2), trunk frame) is carried to where the trunk
    will be at touch-down under the command (vx, vy in the yaw frame, yaw rate), then moved by
    half a stance of the commanded velocity of that point (so the stance is centred on it) and by
    the feedback k (v - v_cmd). The step is clipped to ``max_step`` around the carried point.
    """
    vx, vy, wz = cmd[0], cmd[1], cmd[2]
    yaw_td = yaw + wz * t_td  # (6,)
    # Trunk displacement under the command, integrated exactly for a constant yaw rate.
    v_cmd_w = yaw_rot(yaw)[:2, :2] @ jnp.array([vx, vy])
    small = jnp.abs(wz) < 1e-6
    wz_safe = jnp.where(small, 1.0, wz)
    # integral of R(yaw + wz t) v dt = [R(yaw + wz T) - R(yaw)] J^-1 v / wz,  J = [[0, -1], [1, 0]]
    def disp(T):
        Rt = yaw_rot(yaw + wz_safe * T)[:2, :2]
        R0 = yaw_rot(yaw)[:2, :2]
        Jinv = jnp.array([[0.0, 1.0], [-1.0, 0.0]])
        return jnp.where(small, v_cmd_w * T, (Rt - R0) @ Jinv @ jnp.array([vx, vy]) / wz_safe)
    d_xy = jax.vmap(disp)(t_td)  # (6, 2)
    R_td = yaw_rot(yaw_td)[:, :2, :2]  # (6, 2, 2)
    hip = base_xy + d_xy + jnp.einsum("fij,fj->fi", R_td, nominal_xy)
    # Commanded world velocity of each nominal point at touch-down: trunk velocity + wz x r.
    r_w = jnp.einsum("fij,fj->fi", R_td, nominal_xy)
    v_pt = jnp.einsum("fij,j->fi", R_td, jnp.array([vx, vy])) + wz * jnp.stack([-r_w[:, 1], r_w[:, 0]], -1)
    v_err = v_world[:2] - v_cmd_w
    step = 0.5 * k * cfg.stance_time * v_pt + cfg.raibert_gain * v_err
    n = jnp.linalg.norm(step, axis=-1, keepdims=True)
    step = step * jnp.minimum(1.0, cfg.max_step / jnp.maximum(n, 1e-9))
    xy = hip + step
    return jnp.concatenate([xy, jnp.full((6, 1), ground_z, xy.dtype)], axis=-1)


def ground_plane(foot_pos, stance, reg: float = 1e-3):
    """Plane z = a + b x + c y through the stance feet (least squares, slopes weakly pulled to 0 so
    that collinear or too few feet give a level plane). Returns (a, b, c). A blind controller's only
    terrain model: footholds land on it (slopes), the swing apex is measured from it."""
    w = jnp.asarray(stance, foot_pos.dtype)
    X = jnp.stack([jnp.ones_like(foot_pos[:, 0]), foot_pos[:, 0], foot_pos[:, 1]], -1)
    A = (X * w[:, None]).T @ X + jnp.diag(jnp.array([1e-9, reg, reg], foot_pos.dtype))
    return jnp.linalg.solve(A, (X * w[:, None]).T @ foot_pos[:, 2])


def on_plane(coef, xy):
    """Heights (...,) of the plane ``coef`` = (a, b, c) at points xy (..., 2)."""
    return coef[0] + coef[1] * xy[..., 0] + coef[2] * xy[..., 1]


def plane_tilt(coef, yaw):
    """(roll, pitch) of a trunk lying along the plane at heading ``yaw`` (ZYX angles: nose up on a
    rising slope is a negative pitch, left side up a positive roll)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    fwd = coef[1] * c + coef[2] * s  # dz/dx along the heading
    lat = -coef[1] * s + coef[2] * c  # dz/dy to the left
    return jnp.stack([jnp.arctan(lat), -jnp.arctan(fwd)])
