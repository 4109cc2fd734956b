"""The paper's model-based baseline "WBC": convex MPC on the centroidal model + an HQP whole-body
controller tracking it, with a fixed tripod gait (docs/baselines.md).

    ctrl = MPCWBCController()                 # implements wbcl_jax.deploy.Controller
    ctrl.reset(sensors)
    tau = ctrl(sensors, np.array([0.3, 0.0, 0.0]))   # every follower tick (500 Hz)

Per tick: odometry from the sensors (IMU, encoders, foot pressure) onto the controller's own
MjData; dynamics terms from it (``dynamics.terms_mujoco``: never the plant's data); every
``mpc_every`` ticks, or when the scheduled stance set changes, one MPC solve (mpc.py); then one
HQP solve over x = [qdd, F, tau] with the follower's task builders:

    P0  T1 (eliminated in closed form), T2 kinematic limits, T3 torque limits
    P1  T5 stance feet do not accelerate, T6 foot-force bounds with the predefined friction
    P2  base acceleration (MPC feed-forward + PD on the reference) and swing-foot accelerations
    P3  contact forces = the MPC's forces
    (the solver's minimum-norm level fixes what is left)

Everything on the jnp side is float64 (``jax.enable_x64`` inside each call).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wbcl_jax import hqp
from wbcl_jax._compiled_cache import CompiledCache
from wbcl_jax import terramechanics as tm
from wbcl_jax.baselines import gait as G
from wbcl_jax.baselines import mpc as M
from wbcl_jax.baselines import odometry as O
from wbcl_jax.dynamics import DynamicsTerms, terms_mujoco
from wbcl_jax.follower import tasks as T
from wbcl_jax.follower.config import FollowerConfig, joint_limits, torque_limits, velocity_limits
from wbcl_jax.robot import JOINT_KD, JOINT_KP, load_model, robot_spec

GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class MPCWBCConfig:
    gait: G.GaitConfig = G.GaitConfig()
    mpc: M.MPCConfig = M.MPCConfig()
    odometry: O.OdometryConfig = O.OdometryConfig()
    # The follower's constraint settings used here: T2 (horizon, velocity limit, joint ranges) and
    # T3 (torque cap). T6 is hard ground with the predefined friction below (no estimator in this
    # baseline) and the MPC's normal-force cap; the follower's soil preset is not used.
    follower: FollowerConfig = FollowerConfig(control_dt=0.002)
    friction: float = 0.6  # predefined mu, used by the MPC's pyramid and by T6
    control_dt: float = 0.002  # s, the tick the deploy loop calls us at
    mpc_every: int = 10  # ticks between MPC solves (50 Hz)
    # ticks between whole-body solves (1: every tick, 500 Hz). In between, the last solve's
    # torques plus joint PD (joint_kp, joint_kd) along its predicted joint trajectory.
    wbc_every: int = 1
    joint_kp: float = JOINT_KP  # N m/rad
    joint_kd: float = JOINT_KD  # N m s/rad
    body_height: float = 0.18  # m, trunk-origin height target (default pose stands at 0.179)
    stand_speed: float = 0.02  # |command| below this (m/s, rad/s): stand on all six feet
    settle_time: float = 0.2  # s after reset on all six feet before the gait may start
    # Base PD on top of the MPC feed-forward [1/s^2, 1/s]: height, roll/pitch, velocity, yaw rate.
    kp_height: float = 100.0
    kd_height: float = 20.0
    kp_tilt: float = 100.0
    kd_tilt: float = 20.0
    kd_vel: float = 5.0
    kd_yaw: float = 5.0
    kp_swing: float = 900.0  # swing-foot PD [1/s^2]
    kd_swing: float = 60.0  # [1/s]
    early_touchdown: float = 0.7  # a swing foot sensing contact after this swing progress stands
    # Late touch-down: a foot whose scheduled stance begins without contact (the blind foothold
    # was above the ground, e.g. past a crest or down a step) is not a stance foot yet: it keeps
    # a swing task that lowers it from where it is at search_speed, at most search_depth, until
    # the foot senses contact. False: a scheduled stance foot is a stance foot (held by T5 even
    # in the air).
    late_touchdown: bool = True
    search_speed: float = 0.4  # m/s
    search_depth: float = 0.15  # m below the point where its stance began
    # ... and the gait waits for it: no foot lifts off while a foot of the landing tripod is still
    # searching (the double-support window is only 5 % of a cycle), for at most this long [s].
    max_wait: float = 0.1
    # s without contact after which a touched-down stance foot counts as lost and searches again
    # from where it is (a foot that slid off or was lifted carries nothing; 0: never)
    lost_contact: float = 0.02
    # s, time constant of the low-pass on the terrain plane's slope that the trunk's tilt and
    # height references follow (0: the raw plane of this tick's stance feet)
    terrain_tau: float = 0.3
    # Blind terrain model: a plane through the stance feet. Footholds land on it and the trunk
    # height is measured from it; the trunk also tilts along it by this fraction (0: level).
    follow_terrain: bool = True
    tilt_with_terrain: float = 0.7
    force_scale: float = 50.0  # N, the follower's scaling of F in the reduced problem
    # rad, T2 keeps each joint this far inside its range (the hazard counter fires within 0.01 rad)
    joint_margin: float = 0.02

    def validate(self) -> "MPCWBCConfig":
        self.gait.validate()
        if self.mpc.horizon * self.mpc.dt > self.gait.period + 1e-9:
            raise ValueError("MPC horizon longer than a gait cycle: one foothold per foot would not cover it")
        if self.mpc.horizon * self.mpc.dt > self.gait.min_period + 1e-9:
            raise ValueError("MPC horizon longer than the shortest gait cycle (gait.min_period)")
        if self.search_speed <= 0 or self.search_depth < 0:
            raise ValueError("search_speed must be > 0 and search_depth >= 0")
        for f in ("max_wait", "lost_contact", "terrain_tau", "joint_margin"):
            if not getattr(self, f) >= 0:
                raise ValueError(f"{f} must be >= 0, got {getattr(self, f)!r}")
        if self.mpc_every < 1 or self.wbc_every < 1:
            raise ValueError("mpc_every and wbc_every must be >= 1")
        if self.mpc_every % self.wbc_every:
            raise ValueError("mpc_every must be a multiple of wbc_every (the MPC runs on WBC ticks)")
        return self


class TickOut(NamedTuple):
    tau: jax.Array  # (18,)
    x: jax.Array  # (60,) [qdd, F, tau]
    stance: jax.Array  # (6,) bool, the stance the WBC used
    f_ref: jax.Array  # (18,) the MPC forces it tracked
    status: jax.Array  # () HQP status
    iterations: jax.Array  # (L + 1,) active-set iterations per level and of the minimum-norm level
    warm: hqp.HQPWarmStart
    p_swing: jax.Array  # (6, 3) swing-foot reference positions (world; meaningful for swing feet)
    a_swing: jax.Array  # (6, 3) commanded swing-foot accelerations (feed-forward + PD)
    a_base: jax.Array  # (6,) commanded base acceleration (MuJoCo coordinates)


def _x64():
    return jax.enable_x64(True)


def srb_params(model, spec) -> tuple[float, np.ndarray, np.ndarray]:
    """Total mass, whole-body inertia about the CoM (trunk frame) and the CoM in the trunk frame,
    at the default pose."""
    d = mujoco.MjData(model)
    d.qpos[:3] = 0.0
    d.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    d.qpos[spec.qpos_adr] = spec.default_pose
    mujoco.mj_kinematics(model, d)
    mujoco.mj_comPos(model, d)
    com = d.subtree_com[spec.trunk_body_id].copy()
    inertia = np.zeros((3, 3))
    for b in range(1, model.nbody):
        R = d.ximat[b].reshape(3, 3)
        r = d.xipos[b] - com
        m = model.body_mass[b]
        inertia += R @ np.diag(model.body_inertia[b]) @ R.T + m * (r @ r * np.eye(3) - np.outer(r, r))
    return float(model.body_mass[1:].sum()), inertia, com


def limits_for(cfg: MPCWBCConfig, spec) -> T.Limits:
    # the follower's period is the whole-body solve's (T2's one-period velocity bound and horizon)
    fc = dataclasses.replace(cfg.follower, fixed_friction=cfg.friction,
                             control_dt=cfg.control_dt * cfg.wbc_every).validate(spec)
    rng = joint_limits(fc, spec) + np.array([cfg.joint_margin, -cfg.joint_margin])
    coeffs = tm.bound_coeffs(tm.get_soil("hard"), spec.foot_radius, fc.slip_max, fz_cap=cfg.mpc.fz_max)
    return T.Limits(q_min=rng[:, 0], q_max=rng[:, 1], qd_max=velocity_limits(fc, spec), tau_max=torque_limits(fc, spec),
                    horizon=fc.horizon, control_dt=fc.control_dt, use_velocity_limit=fc.use_velocity_limit,
                    force=coeffs)


# --- pure pieces (jitted once per config) -----------------------------------------------------

def footholds(cfg: MPCWBCConfig, nominal_xy, t_gait, k, base_pos, yaw, vel, cmd, feet, stance):
    """Raibert footholds, each lowered or raised onto the plane through the stance feet."""
    t_td = k * G.next_touchdown(cfg.gait, t_gait)  # real seconds
    fh = G.raibert_footholds(cfg.gait, base_pos[:2], yaw, vel, cmd, t_td, nominal_xy, k=k)
    z = G.on_plane(_terrain(cfg, feet, stance, 0.0)[0], fh[:, :2])
    return fh.at[:, 2].set(z)


def without_searching(cfg: MPCWBCConfig, stance, t_gait, k, searching):
    """The MPC's horizon stance (N, 6) with each searching foot (6,) out of stance until its next
    scheduled lift-off: it carries nothing in the plan until it has touched down (then the
    controller replans)."""
    tau = jnp.arange(cfg.mpc.horizon) * cfg.mpc.dt
    before_lift = tau[:, None] < k * G.next_liftoff(cfg.gait, t_gait)[None, :] - 1e-9
    return stance & ~(searching[None, :] & before_lift)


def mpc_step(cfg: MPCWBCConfig, srb: M.SRBParams, com_offset, nominal_xy, terms: DynamicsTerms, base_pos,
             t_gait, k, walking, cmd, touched=None, slope=None) -> M.MPCResult:
    """One MPC solve from the estimated state (trunk origin ``base_pos``, the rest from the terms).
    ``touched`` (6,) bool: each foot has been down since its last lift-off (None: all); a foot in
    its scheduled stance that has not carries nothing until its next lift-off in the plan (the
    controller replans when it touches down)."""
    R = terms.base_rot
    rpy = M.rpy_from_rot(R)
    omega_w = R @ terms.qvel[3:6]
    com = base_pos + R @ com_offset
    v_com = terms.qvel[:3] + jnp.cross(omega_w, R @ com_offset)
    x0 = jnp.concatenate([rpy, com, omega_w, v_com, jnp.array([GRAVITY], R.dtype)])
    sched = G.stance(cfg.gait, t_gait, walking)
    down = sched if touched is None else sched & touched
    fh = footholds(cfg, nominal_xy, t_gait, k, base_pos, rpy[2], terms.qvel[:3], cmd, terms.foot_pos, down)
    stance, feet = M.horizon_feet(cfg.gait, cfg.mpc, t_gait, walking, terms.foot_pos, fh, k)
    if touched is not None:
        stance = without_searching(cfg, stance, t_gait, k, sched & ~touched)
    plane, tilt = _terrain(cfg, terms.foot_pos, down, rpy[2], slope)
    z_des = cfg.body_height + (R @ com_offset)[2]
    return M.solve_mpc(cfg.mpc, srb, x0, cmd, z_des, feet, stance, plane, tilt)


def _terrain(cfg: MPCWBCConfig, feet, stance, yaw, slope=None):
    """Ground plane through the stance feet and the trunk tilt along it (level when off).
    ``slope`` (2,): the plane's (dz/dx, dz/dy) given (the controller's low-passed estimate), the
    plane then passes through the stance feet's centroid; None: the least-squares plane."""
    if slope is None:
        plane = G.ground_plane(feet, stance)
    else:
        w = jnp.asarray(stance, feet.dtype)
        c = (feet * w[:, None]).sum(0) / jnp.maximum(w.sum(), 1.0)
        plane = jnp.stack([c[2] - slope[0] * c[0] - slope[1] * c[1], slope[0], slope[1]])
    if not cfg.follow_terrain:
        plane = plane.at[1:].set(0.0)
    tilt = G.plane_tilt(plane, yaw) * cfg.tilt_with_terrain
    return plane, tilt


def wbc_levels(cfg: MPCWBCConfig, lim: T.Limits, srb: M.SRBParams, com_offset, nominal_xy, terms: DynamicsTerms,
               base_pos, t_gait, k, walking, contact, lift_pos, plan_forces, plan_age, cmd, touched, search_ref,
               slope=None):
    """The HQP levels (reduced onto u = [qdd_j, F / force_scale]), the reduction, stance and MPC forces.
    ``touched`` (6,) bool: down since the last lift-off; ``search_ref`` (6, 4): for a foot in its
    scheduled stance that has not touched down, its lowering reference [p (3), vz]."""
    dt = terms.M.dtype
    gc = cfg.gait
    sched = G.stance(gc, t_gait, walking)
    s_sw = G.swing_progress(gc, t_gait)
    down = sched & touched
    stance = down | (contact & (s_sw > cfg.early_touchdown))
    search = sched & ~stance  # late touch-down: still lowering onto the ground
    R = terms.base_rot
    rpy = M.rpy_from_rot(R)
    omega_b = terms.qvel[3:6]
    omega_w = R @ omega_b
    v = terms.qvel[:3]
    # MPC forces of the current plan step (the plan is plan_age real seconds old)
    step = jnp.clip(jnp.floor(plan_age / cfg.mpc.dt + 1e-9).astype(jnp.int32), 0, cfg.mpc.horizon - 1)
    F = plan_forces[step] * stance[:, None]  # (6, 3)
    com = base_pos + R @ com_offset
    # feed-forward of the plan's forces through the single rigid body
    a_ff = F.sum(0) / srb.mass - jnp.array([0.0, 0.0, GRAVITY], dt)
    Rz = G.yaw_rot(rpy[2]).astype(dt)
    Iw = Rz @ srb.inertia @ Rz.T
    tq = jnp.cross(terms.foot_pos - com, F).sum(0)
    alpha_ff = jnp.linalg.solve(Iw, tq)
    # PD on the reference (height, roll/pitch, commanded velocity and yaw rate)
    v_cmd = Rz[:, :2] @ cmd[:2]
    plane, tilt = _terrain(cfg, terms.foot_pos, down, rpy[2], slope)
    h_ref = cfg.body_height + G.on_plane(plane, base_pos[:2])
    a_lin = a_ff + jnp.array([cfg.kd_vel * (v_cmd[0] - v[0]), cfg.kd_vel * (v_cmd[1] - v[1]),
                              cfg.kp_height * (h_ref - base_pos[2]) - cfg.kd_height * v[2]], dt)
    alpha_w = alpha_ff + jnp.array([cfg.kp_tilt * (tilt[0] - rpy[0]) - cfg.kd_tilt * omega_w[0],
                                    cfg.kp_tilt * (tilt[1] - rpy[1]) - cfg.kd_tilt * omega_w[1],
                                    cfg.kd_yaw * (cmd[2] - omega_w[2])], dt)
    a_base = jnp.concatenate([a_lin, R.T @ alpha_w])
    # swing feet: trajectory from the lift-off point to the Raibert foothold
    fh = footholds(cfg, nominal_xy, t_gait, k, base_pos, rpy[2], v, cmd, terms.foot_pos, down)
    side = jnp.sign(nominal_xy[:, 1])  # +1 left legs, -1 right legs (trunk frame)
    lateral = jnp.einsum("ij,fj->fi", Rz, jnp.stack([jnp.zeros(6, dt), side * gc.swing_out, jnp.zeros(6, dt)], -1))
    p_ref, v_ref, a_ref = G.swing_trajectory(lift_pos, fh, s_sw, k * gc.swing_time, gc.step_height, lateral)
    sr = search[:, None]
    p_ref = jnp.where(sr, search_ref[:, :3], p_ref)
    v_ref = jnp.where(sr, jnp.zeros((6, 3), dt).at[:, 2].set(search_ref[:, 3]), v_ref)
    a_ref = jnp.where(sr, 0.0, a_ref)
    v_foot = (terms.J @ terms.qvel).reshape(6, 3)
    a_sw = a_ref + cfg.kp_swing * (p_ref - terms.foot_pos) + cfg.kd_swing * (v_ref - v_foot)
    # tasks in x = [qdd, F, tau], then reduced onto u = [qdd_j, F / force_scale]
    t2 = T.t2_kinematic_limits(terms, lim)
    t3 = T.t3_torque_limits(terms, lim)
    t5 = T.t5_contact_motion(terms, stance)
    t6 = T.t6_force_bounds(terms, lim, stance, jnp.asarray(cfg.friction, dt))
    nx = T.NX
    base = hqp.equality_task(jnp.zeros((6, nx), dt).at[:, :6].set(jnp.eye(6, dtype=dt)), a_base)
    sw = hqp.equality_task(jnp.zeros((18, nx), dt).at[:, T.QDD].set(terms.J), a_sw.reshape(-1) - terms.Jdqd,
                           jnp.repeat(~stance, 3))
    frc = hqp.equality_task(jnp.zeros((18, nx), dt).at[:, T.FRC].set(jnp.eye(18, dtype=dt)), F.reshape(-1),
                            jnp.repeat(stance, 3))
    red = T.eliminate_dynamics(terms, stance, cfg.force_scale)
    levels = [T.merge([t2, t3]), T.merge([t5, t6]), T.merge([base, sw]), frc]
    levels = [T.reduce_task(t, red) for t in levels]
    refs = {"p_swing": p_ref, "a_swing": a_sw, "a_base": a_base}
    return levels, red, stance, F, refs


def wbc_tick(cfg: MPCWBCConfig, lim: T.Limits, srb: M.SRBParams, com_offset, nominal_xy, q_hold,
             terms: DynamicsTerms, base_pos, t_gait, k, walking, contact, lift_pos, plan_forces, plan_age, cmd,
             touched, search_ref, slope, warm) -> TickOut:
    """One whole-body control step (pure): task references from the gait and the plan, HQP, torques."""
    dt = terms.M.dtype
    levels, red, stance, F, refs = wbc_levels(cfg, lim, srb, com_offset, nominal_xy, terms, base_pos, t_gait, k,
                                              walking, contact, lift_pos, plan_forces, plan_age, cmd, touched,
                                              search_ref, slope)
    res = hqp.solve(levels, warm_start=warm)
    x = red.x0 + red.N @ res.x
    ok = (res.status != hqp.STATUS_NUMERICAL) & jnp.all(jnp.isfinite(x))
    tmax = jnp.asarray(lim.tau_max, dt)
    # numerical failure: the follower's PD fallback law towards the standing pose
    pd = cfg.follower.fallback_kp * (q_hold - terms.q) - cfg.follower.fallback_kd * terms.qd
    tau = jnp.clip(jnp.where(ok, jnp.nan_to_num(x[T.TAU]), pd), -tmax, tmax)
    new_warm = jax.tree_util.tree_map(lambda a: a & ok, res.warm)
    its = jnp.concatenate([res.iterations, res.final_iterations[None]]).astype(jnp.int32)
    return TickOut(tau=tau, x=x, stance=stance, f_ref=F.reshape(-1), status=res.status, iterations=its, warm=new_warm,
                   p_swing=refs["p_swing"], a_swing=refs["a_swing"], a_base=refs["a_base"])


def _plane_slope(feet: np.ndarray, stance: np.ndarray, reg: float = 1e-3) -> np.ndarray:
    """numpy twin of ``gait.ground_plane``'s (dz/dx, dz/dy)."""
    w = stance.astype(float)
    X = np.stack([np.ones(6), feet[:, 0], feet[:, 1]], -1)
    A = (X * w[:, None]).T @ X + np.diag([1e-9, reg, reg])
    return np.linalg.solve(A, (X * w[:, None]).T @ feet[:, 2])[1:]


# numpy twins of gait.leg_phase / stance (while walking) / swing_progress for the controller's
# per-tick bookkeeping (no jnp dispatch on the 500 Hz path)
def _leg_phase_np(gc: G.GaitConfig, t_gait) -> np.ndarray:
    return np.mod(t_gait / gc.period - G.LEG_OFFSET, 1.0)


def _stance_np(gc: G.GaitConfig, t_gait) -> np.ndarray:
    return _leg_phase_np(gc, t_gait) >= 1.0 - gc.duty


def _swing_progress(gc: G.GaitConfig, t_gait) -> np.ndarray:
    phi, sw = _leg_phase_np(gc, t_gait), 1.0 - gc.duty
    return np.where(phi < sw, phi / sw, 1.0)


_CACHE = CompiledCache(maxsize=4)


def _compiled(cfg: MPCWBCConfig, lim: T.Limits, key):
    """jit-compiled (mpc, tick) for a config; shared by controllers of the same config and model."""
    return _CACHE.get(key, lambda: (jax.jit(functools.partial(mpc_step, cfg)),
                                    jax.jit(functools.partial(wbc_tick, cfg, lim))))


class MPCWBCController:
    """The WBC baseline as a deploy ``Controller`` (wbcl_jax.deploy.interface)."""

    name = "mpc_wbc"

    def __init__(self, model: mujoco.MjModel | None = None, config: MPCWBCConfig = MPCWBCConfig(), *,
                 name: str | None = None, **overrides):
        """``model``: the controller's own robot model (default: the flat scene's; only the robot's
        bodies matter). ``overrides``: MPCWBCConfig fields replacing those of ``config``
        (e.g. ``friction=0.4``, ``wbc_every=5``)."""
        if overrides:
            config = dataclasses.replace(config, **overrides)
        if name is not None:
            self.name = name
        self.config = config = config.validate()
        self.model = load_model("flat") if model is None else model
        self.spec = robot_spec(self.model)
        self.data = mujoco.MjData(self.model)
        self.limits = limits_for(config, self.spec)
        mass, inertia, com = srb_params(self.model, self.spec)
        self.mass = mass
        d = mujoco.MjData(self.model)
        d.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
        d.qpos[self.spec.qpos_adr] = self.spec.default_pose
        mujoco.mj_kinematics(self.model, d)
        with _x64():
            self.srb = M.SRBParams(jnp.asarray(mass, jnp.float64), jnp.asarray(inertia, jnp.float64))
            self.com_offset = jnp.asarray(com, jnp.float64)
            self.nominal_xy = jnp.asarray(d.site_xpos[self.spec.foot_site_ids][:, :2], jnp.float64)
            self.q_hold = jnp.asarray(self.spec.default_pose, jnp.float64)
        key = (config, None) if model is None else (config, id(self))
        self._mpc, self._tick = _compiled(self.config, self.limits, key)
        self._warm0 = None
        self.info: dict = {}

    def _tick_args(self, tj, base_pos, t, contact, cmd_j, warm):
        return (self.srb, self.com_offset, self.nominal_xy, self.q_hold, tj, base_pos, self.t_gait, self.k,
                self.walking, jnp.asarray(contact), jnp.asarray(self.lift_pos), self.plan.forces,
                t - self.plan_t, cmd_j, jnp.asarray(self.touched), jnp.asarray(self._search_ref(t)),
                jnp.asarray(self.slope), warm)

    def _must_wait(self, t_next) -> bool:
        """True when moving the gait clock to t_next would lift a foot off while a foot in its
        scheduled stance has not touched down yet."""
        gc = self.config.gait
        now, nxt = _stance_np(gc, self.t_gait), _stance_np(gc, t_next)
        searching = now & ~(self.touched | np.asarray(self.odo.contact, bool))
        return bool((now & ~nxt).any() and searching.any())

    def _search_ref(self, t) -> np.ndarray:
        """(6, 4) [p, vz] lowering references: from where each foot's stance began, down at
        search_speed to search_depth (used only for feet still searching)."""
        c = self.config
        depth = np.minimum(c.search_speed * np.maximum(t - self.stance_t0, 0.0), c.search_depth)
        p = self.stance_p0.copy()
        p[:, 2] -= depth
        vz = np.where(depth < c.search_depth, -c.search_speed, 0.0)
        return np.concatenate([p, vz[:, None]], 1)

    @property
    def control_dt(self) -> float:
        return self.config.control_dt

    def episode_info(self) -> dict:
        """Per-episode solver statistics (``run_episode`` copies them into ``EpisodeLog.info``)."""
        i = self.info
        return {"mpc_solves": np.asarray(i.get("mpc_solves", 0)), "wbc_solves": np.asarray(i.get("wbc_solves", 0)),
                "mpc_iterations": np.asarray(i.get("mpc_iterations", []), int),
                "mpc_converged": np.asarray(i.get("mpc_converged", []), bool),
                "hqp_status": np.asarray(i.get("hqp_status", []), int),
                "hqp_iterations": np.asarray(i.get("hqp_iterations", []), int),
                "tau_qp_max": np.asarray(i.get("tau_qp_max", []), float)}

    # -- Controller protocol ------------------------------------------------------------------
    def reset(self, sensors) -> None:
        c = self.config
        self.odo = O.init(self.model, self.data, self.spec, c.odometry, sensors)
        self.walking = False
        self.t_reset = self.t_last = float(sensors.t)
        self.t_gait, self.k = 0.0, 1.0  # nominal gait clock and the cycle's time scale
        self.ticks = 0
        self.plan = None
        self.plan_stance = None
        self.warm = self._warm0
        self.prev_sched = np.ones(6, bool)
        self.lift_pos = None
        self.touched = np.ones(6, bool)  # down since the last lift-off (late touch-down)
        self.waited = 0.0  # s the gait clock has been held for a searching foot
        self.slope = None  # low-passed (dz/dx, dz/dy) of the plane through the stance feet
        self.t_slope = self.t_reset
        self.stance_t0 = np.zeros(6)  # when each foot's scheduled stance began, and where
        self.stance_p0 = np.zeros((6, 3))
        self.t_contact = np.full(6, float(sensors.t))  # last tick each foot sensed contact
        self.hold = None  # (tau, q, qd, qdd, t) of the last WBC solve, for the ticks in between
        self.info = {"mpc_solves": 0, "mpc_iterations": [], "mpc_converged": [], "hqp_status": [],
                     "hqp_iterations": [], "tau_qp_max": [],
                     "wbc_solves": 0}

    def __call__(self, sensors, command) -> np.ndarray:
        c = self.config
        cmd = np.asarray(command, float).reshape(3)
        if self.ticks > 0:
            self.odo = O.update(self.model, self.data, self.spec, c.odometry, self.odo, sensors)
        t = float(sensors.t)
        solve_now = self.hold is None or self.ticks % c.wbc_every == 0
        if not solve_now:
            self.ticks += 1
            return self._between(sensors, t)
        terms = terms_mujoco(self.model, self.data, self.spec, refresh=False)
        moving = np.abs(cmd).max() > c.stand_speed and t - self.t_reset >= c.settle_time
        if self.walking:  # advance the nominal gait clock at the cycle's current rate
            t_next = self.t_gait + (t - self.t_last) / self.k
            if c.late_touchdown and self.waited < c.max_wait and self._must_wait(t_next):
                self.waited += t - self.t_last  # a landing foot still searches: hold the clock
            else:
                self.t_gait, self.waited = t_next, 0.0
        if moving and not self.walking:
            # start the cycle at the double-support window before tripod B lifts off
            self.walking, self.t_gait = True, G.start_time(c.gait)
            self.prev_sched = np.ones(6, bool)
            self.plan = None  # replan on the new schedule
        self.t_last = t
        speed = float(np.hypot(cmd[0], cmd[1]) + 0.3 * abs(cmd[2]))  # 0.3 m: a foot's lever about the trunk
        self.k = float(c.gait.period_at(speed)) / c.gait.period
        t_gait = self.t_gait
        with _x64():
            sched = np.asarray(G.stance(c.gait, t_gait, self.walking))
            if self.walking and not moving and sched.all():
                self.walking = False  # stop in a double-support window
                self.plan = None
                sched = np.ones(6, bool)
            if self.lift_pos is None:
                self.lift_pos = terms.foot_pos.copy()
            lifted = self.prev_sched & ~sched
            self.lift_pos[lifted] = terms.foot_pos[lifted]
            landing = ~self.prev_sched & sched
            self.stance_t0[landing] = t
            self.stance_p0[landing] = terms.foot_pos[landing]
            if c.late_touchdown:  # else every scheduled stance foot counts as down (touched stays True)
                self.touched[lifted] = False
                contact = np.asarray(self.odo.contact, bool)
                self.t_contact[contact] = t
                if c.lost_contact > 0 and self.walking:
                    lost = sched & self.touched & ~landing & (t - self.t_contact > c.lost_contact)
                    self.touched[lost] = False
                    self.stance_t0[lost] = t
                    self.stance_p0[lost] = terms.foot_pos[lost]
                self.touched |= contact & (sched | (_swing_progress(c.gait, t_gait) > c.early_touchdown))
            self.prev_sched = sched
            tj = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), terms)
            base_pos = jnp.asarray(self.odo.pos, jnp.float64)
            cmd_j = jnp.asarray(cmd if self.walking else np.zeros(3), jnp.float64)
            down = sched & self.touched
            raw = _plane_slope(terms.foot_pos, down)
            if self.slope is None or c.terrain_tau <= 0:
                self.slope = raw
            else:
                self.slope = self.slope + (raw - self.slope) * min(1.0, (t - self.t_slope) / c.terrain_tau)
            self.t_slope = t
            replan = (self.plan is None or self.ticks % c.mpc_every == 0
                      or not np.array_equal(down, self.plan_stance))
            if replan:
                res = self._mpc(self.srb, self.com_offset, self.nominal_xy, tj, base_pos, t_gait, self.k,
                                self.walking, cmd_j, jnp.asarray(self.touched), jnp.asarray(self.slope))
                self.plan = res
                self.plan_t = t
                self.plan_stance = down
                self.info["mpc_solves"] += 1
                self.info["mpc_iterations"].append(int(res.qp.iterations))
                self.info["mpc_converged"].append(bool(res.qp.converged))
            if self.warm is None:  # an all-false warm start of the solver's own structure
                shape = jax.eval_shape(self._tick, *self._tick_args(tj, base_pos, t, self.odo.contact, cmd_j, None))
                self._warm0 = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shape.warm)
                self.warm = self._warm0
            out = self._tick(*self._tick_args(tj, base_pos, t, self.odo.contact, cmd_j, self.warm))
            self.warm = out.warm
            tau = np.asarray(out.tau)
            qdd = np.asarray(out.x[6:T.NV])
        self.hold = (tau, np.asarray(sensors.q, float), np.asarray(sensors.qd, float), qdd, t)
        self.last = out
        self.ticks += 1
        self.info["wbc_solves"] += 1
        self.info["hqp_status"].append(int(out.status))
        self.info["hqp_iterations"].append(np.asarray(out.iterations))
        self.info["tau_qp_max"].append(float(np.abs(np.asarray(out.x[T.TAU])).max()))
        return tau

    def _between(self, sensors, t):
        """Ticks between WBC solves: the solve's torques plus joint PD along its own prediction
        (q + qd s + qdd s^2 / 2): the classical feed-forward + joint-impedance split."""
        c = self.config
        tau, q0, qd0, qdd, t0 = self.hold
        s = t - t0
        q_des = q0 + qd0 * s + 0.5 * qdd * s * s
        qd_des = qd0 + qdd * s
        out = tau + c.joint_kp * (q_des - np.asarray(sensors.q)) + c.joint_kd * (qd_des - np.asarray(sensors.qd))
        lim = self.limits.tau_max
        return np.clip(out, -lim, lim)
