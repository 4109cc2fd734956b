"""The deployment loop: a controller against MuJoCo's C engine as the plant.

One follower tick (``control_dt``, 2 ms = 500 Hz):
  1. ``mj_forward`` so sensors, contacts and kinematics describe the current state (after
     ``mj_step`` they still describe the state before the last integration);
  2. read :class:`Sensors` (optionally noisy) and the command; record the ground truth;
  3. ``tau = controller(sensors, command)`` (timed: this is the controller's wall time);
  4. hold tau for ``control_dt / plant_dt`` plant steps (a zero-order hold, like a motor driver).

Plant step: 1 ms by default (the MJCF's 5 ms is the training step). Reason: the follower runs at
2 ms, so the plant must step at least that finely; at 1 ms each held torque spans two contact
solves, which keeps foot contact smooth with the MJCF's single solver iteration (tested: a PD stand
holds the trunk height within a few mm with no bounce), and a C-engine step costs ~20 us, nothing
next to the follower. ``plant_dt=0.002`` is allowed too.

Falls: the episode ends (``stop_on_fall``) when any corner of the trunk's collision box is below
the terrain under it plus ``fall_clearance`` (the env's trunk-contact termination), or when the
trunk's z axis tilts more than ``fall_tilt_deg`` (60 deg) from the world's.

Real time (``realtime=True``): each tick is paced to ``control_dt`` of wall time. A tick that
overruns its deadline is counted (``EpisodeLog.overruns``) and the schedule restarts from now,
so a slow controller runs slower than real time instead of bursting to catch up.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import sys
import time
from typing import Any, Callable

import mujoco
import numpy as np

from wbcl_jax import robot as robot_lib
from wbcl_jax.deploy import sensors as sensors_lib
from wbcl_jax.deploy.interface import Controller, EpisodeLog

SPAWN_HEIGHT = 0.19  # m above the terrain: EnvConfig.spawn_height, before the clearance below
STAND_KP, STAND_KD = robot_lib.JOINT_KP, robot_lib.JOINT_KD  # PlantOptions.stand_time's PD: the PD follower's gains
SPAWN_CLEARANCE = 0.005  # m, EnvConfig.spawn_clearance: the trunk is then moved so the lowest foot is this high
CONTACT_DISTANCE = 0.005  # m, the env's ground-truth contact rule (SafetyConfig.contact_distance)
_FOOTPRINT = np.stack(np.meshgrid(np.linspace(-0.45, 0.45, 5), np.linspace(-0.45, 0.45, 5)), -1).reshape(-1, 2)
_INIT_KEYS = ("qpos", "qvel", "xy", "yaw", "joint_pos")


@dataclasses.dataclass(frozen=True)
class PlantOptions:
    plant_dt: float = 0.001  # s, MuJoCo step of the plant
    iterations: int | None = None  # constraint-solver iterations; None keeps the MJCF's
    # MuJoCo's noslip post-solve iterations; None keeps the MJCF's (0). The soft friction of MuJoCo's
    # default solver lets a loaded foot creep inside its friction cone (7 cm in 4 s standing on the
    # 20 deg ramp), which the slip hazard counts; noslip removes the creep, though both walking
    # controllers fared worse on such a plant (docs/deploy.md).
    noslip_iterations: int | None = None
    # MuJoCo's frictional-to-normal impedance ratio; None keeps the MJCF's (1). 100 (Menagerie's
    # quadrupeds' value) stiffens friction: the ramp creep falls from 7 cm to under 6 mm (docs/deploy.md).
    impratio: float | None = None
    fall_tilt_deg: float = 60.0
    fall_clearance: float = 0.0  # m of trunk-box clearance above the terrain below which it fell
    stop_on_fall: bool = True
    # Seconds the plant holds the spawn pose with a joint PD (STAND_KP / STAND_KD, the PD follower's
    # gains) before the controller takes over, as a robot's stand-up routine does; the episode (its
    # clock, log and the controller's reset) starts at the hand-over. 0: the controller gets the
    # robot at the spawn, feet 5 mm above the ground, as the env's episodes start.
    stand_time: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.plant_dt) and self.plant_dt > 0):
            raise ValueError(f"plant_dt: must be positive, got {self.plant_dt!r}")
        if self.iterations is not None and self.iterations < 1:
            raise ValueError(f"iterations: must be >= 1, got {self.iterations!r}")
        if self.noslip_iterations is not None and self.noslip_iterations < 0:
            raise ValueError(f"noslip_iterations: must be >= 0, got {self.noslip_iterations!r}")
        if self.impratio is not None and not (math.isfinite(self.impratio) and self.impratio > 0):
            raise ValueError(f"impratio: must be positive, got {self.impratio!r}")
        if not (math.isfinite(self.stand_time) and self.stand_time >= 0):
            raise ValueError(f"stand_time: must be >= 0 seconds, got {self.stand_time!r}")
        if not 0 < self.fall_tilt_deg <= 180:
            raise ValueError(f"fall_tilt_deg: must be in (0, 180], got {self.fall_tilt_deg!r}")


@dataclasses.dataclass(frozen=True)
class Truth:
    """The plant's ground truth at one tick (for logging and the safety monitor, never a controller)."""

    t: float
    base_pos: np.ndarray
    base_quat: np.ndarray
    base_rot: np.ndarray
    v_world: np.ndarray
    v_body: np.ndarray
    w_body: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    foot_pos: np.ndarray  # (6, 3) foot site (sphere centre), world
    foot_contact: np.ndarray  # (6,) bool: lowest foot point within CONTACT_DISTANCE of the terrain
    foot_force: np.ndarray  # (6, 3) world force of the terrain on each foot
    trunk_clearance: float  # m, lowest trunk-box corner above the terrain under it


class Plant:
    """The scene's model (own copy, plant step applied), its data and ground-truth queries."""

    def __init__(self, scene, options: PlantOptions = PlantOptions()):
        if isinstance(scene, mujoco.MjModel):
            model = copy.deepcopy(scene)  # the caller's model is not modified
        elif isinstance(scene, str):
            model = robot_lib.load_model(scene)
        else:
            raise TypeError(f"scene: expected a scene name {sorted(robot_lib.SCENES)} or an MjModel, got {type(scene)}")
        model.opt.timestep = options.plant_dt
        if options.iterations is not None:
            model.opt.iterations = options.iterations
        if options.noslip_iterations is not None:
            model.opt.noslip_iterations = options.noslip_iterations
        if options.impratio is not None:
            model.opt.impratio = options.impratio
        self.model = model
        self.options = options
        self.spec = robot_lib.robot_spec(model)
        self.data = mujoco.MjData(model)
        self.layout = sensors_lib.SensorLayout.of(model, self.spec)
        self._height = _terrain_height_fn(model, self.spec.terrain_geom_id)
        g = self.spec.trunk_collision_geom_id
        sx, sy, sz = model.geom_size[g]
        corners = np.array([[a * sx, b * sy, c * sz] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)])
        self._corners = corners + model.geom_pos[g]
        self._foot_geoms = np.asarray(self.spec.foot_geom_ids)
        self._act = np.asarray(self.spec.actuator_ids)
        self._ctrl_lo = model.actuator_ctrlrange[self._act, 0].copy()
        self._ctrl_hi = model.actuator_ctrlrange[self._act, 1].copy()

    def terrain_height(self, xy: np.ndarray) -> np.ndarray:
        return self._height(np.asarray(xy, np.float64))

    # -------------------------------------------------------------- state
    def reset(self, init=None, rng: np.random.Generator | None = None):
        m, d, spec = self.model, self.data, self.spec
        mujoco.mj_resetData(m, d)
        qpos, qvel = default_qpos(self, 0.0, np.zeros(2)), np.zeros(m.nv)
        if init is not None:
            if isinstance(init, dict):
                unknown = set(init) - set(_INIT_KEYS)
                if unknown:
                    raise ValueError(f"init: unknown keys {sorted(unknown)}; known {list(_INIT_KEYS)}")
                if "qpos" in init:
                    qpos = _vec(init["qpos"], m.nq, "init['qpos']")
                else:
                    xy = _vec(init.get("xy", (0.0, 0.0)), 2, "init['xy']")
                    qpos = default_qpos(self, float(init.get("yaw", 0.0)), xy)
                    if "joint_pos" in init:
                        qpos[spec.qpos_adr] = _vec(init["joint_pos"], 18, "init['joint_pos']")
                if "qvel" in init:
                    qvel = _vec(init["qvel"], m.nv, "init['qvel']")
            else:
                qpos = _vec(init, m.nq, "init (qpos)")
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        mujoco.mj_forward(m, d)

    def forward(self):
        mujoco.mj_forward(self.model, self.data)

    def stand(self, seconds: float):
        """Holds the current joint positions with a PD for ``seconds``, then restarts the clock at 0
        (``ctrl`` keeps the last PD torque until the controller's first one replaces it)."""
        m, d, spec = self.model, self.data, self.spec
        q_ref = d.qpos[spec.qpos_adr].copy()
        for _ in range(int(round(seconds / m.opt.timestep))):
            tau = STAND_KP * (q_ref - d.qpos[spec.qpos_adr]) - STAND_KD * d.qvel[spec.dof_adr]
            d.ctrl[self._act] = np.clip(tau, self._ctrl_lo, self._ctrl_hi)
            mujoco.mj_step(m, d)
        d.time = 0.0
        mujoco.mj_forward(m, d)  # ctrl keeps the stand's last torque: the sensors see the robot held

    def apply(self, tau: np.ndarray, n_steps: int) -> np.ndarray:
        """Holds ``tau`` for ``n_steps`` plant steps; returns the torque the motors applied (clipped)."""
        tau = np.clip(tau, self._ctrl_lo, self._ctrl_hi)
        self.data.ctrl[self._act] = tau
        for _ in range(n_steps):
            mujoco.mj_step(self.model, self.data)
        return tau

    def truth(self) -> Truth:
        m, d, spec = self.model, self.data, self.spec
        rot = d.xmat[spec.trunk_body_id].reshape(3, 3).copy()
        pos = d.qpos[0:3].copy()
        v_world = d.qvel[0:3].copy()
        feet = d.site_xpos[spec.foot_site_ids].copy()
        ground = self.terrain_height(feet[:, :2])
        contact = feet[:, 2] - spec.foot_radius - ground < CONTACT_DISTANCE
        corners = pos + self._corners @ rot.T
        clearance = float(np.min(corners[:, 2] - self.terrain_height(corners[:, :2])))
        return Truth(t=float(d.time), base_pos=pos, base_quat=d.qpos[3:7].copy(), base_rot=rot, v_world=v_world,
                     v_body=rot.T @ v_world, w_body=d.qvel[3:6].copy(), q=d.qpos[spec.qpos_adr].copy(),
                     qd=d.qvel[spec.dof_adr].copy(), foot_pos=feet, foot_contact=contact,
                     foot_force=foot_forces_world(m, d, self._foot_geoms), trunk_clearance=clearance)

    def fallen(self, tr: Truth) -> bool:
        tilt_cos = tr.base_rot[2, 2]
        return bool(tr.trunk_clearance < self.options.fall_clearance
                    or tilt_cos < math.cos(math.radians(self.options.fall_tilt_deg))
                    or not np.all(np.isfinite(self.data.qpos)))


def default_qpos(plant: Plant, yaw: float, xy: np.ndarray) -> np.ndarray:
    """The env's spawn: default pose, trunk SPAWN_HEIGHT above the highest terrain under the footprint,
    then moved vertically so the lowest foot is SPAWN_CLEARANCE above the terrain."""
    c, s = math.cos(yaw), math.sin(yaw)
    ground = float(np.max(plant.terrain_height(xy + _FOOTPRINT @ np.array([[c, s], [-s, c]]))))
    qpos = np.zeros(plant.model.nq)
    qpos[0:2] = xy
    qpos[2] = ground + SPAWN_HEIGHT
    qpos[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    qpos[plant.spec.qpos_adr] = plant.spec.default_pose
    # As the env does (HexapodEnv._clear_feet), so a policy starts from the state it was trained on
    # (before: the lowest foot 1.5 cm up, the pose having no joint noise).
    d = mujoco.MjData(plant.model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(plant.model, d)
    feet = d.site_xpos[np.asarray(plant.spec.foot_site_ids)]
    gap = feet[:, 2] - plant.spec.foot_radius - plant.terrain_height(feet[:, :2])
    qpos[2] += SPAWN_CLEARANCE - float(np.min(gap))
    return qpos


def _vec(x, n, field):
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{field}: expected {n} finite numbers, got shape {np.shape(x)}")
    return a


def foot_forces_world(model, data, foot_geoms) -> np.ndarray:
    """(6, 3) world-frame force of the terrain on each foot, from the C engine's contacts."""
    out = np.zeros((len(foot_geoms), 3))
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        if c.efc_address < 0:
            continue
        for g, sign in ((c.geom1, -1.0), (c.geom2, 1.0)):
            hit = np.nonzero(foot_geoms == g)[0]
            if hit.size:
                mujoco.mj_contactForce(model, data, i, f6)
                # f6 is in the contact frame (rows of c.frame), acting on geom2 from geom1.
                out[hit[0]] += sign * (c.frame.reshape(3, 3).T @ f6[:3])
    return out


def _terrain_height_fn(model, geom_id) -> Callable[[np.ndarray], np.ndarray]:
    if model.geom_type[geom_id] == mujoco.mjtGeom.mjGEOM_PLANE:
        z0 = float(model.geom_pos[geom_id, 2])
        return lambda xy: np.full(np.shape(xy)[:-1], z0)
    import jax
    import jax.numpy as jnp

    from wbcl_jax.envs import terrain

    info = terrain.terrain_info(model, geom_id)
    hdata = jnp.asarray(model.hfield_data, jnp.float32)
    z0 = float(model.geom_pos[geom_id, 2])
    f = jax.jit(lambda xy: terrain.height(info, hdata, xy))  # the env's own bilinear lookup
    return lambda xy: np.asarray(f(jnp.asarray(xy, jnp.float32)), np.float64) + z0


def _command_fn(command) -> Callable[[float], np.ndarray]:
    if callable(command):
        def fn(t):
            return _vec(command(t), 3, f"command({t:.3f})")
        return fn
    c = _vec(command, 3, "command")
    return lambda t: c


def run_episode(controller: Controller, scene, command, duration: float, *, seed: int = 0,
                control_dt: float = 0.002, init=None, realtime: bool = False, monitor=None,
                progress: bool = False, plant: PlantOptions = PlantOptions(),
                noise: sensors_lib.SensorNoise | None = None,
                stop_when: Callable[[Truth], bool] | None = None,
                steer: Callable[[Truth, np.ndarray], np.ndarray] | None = None) -> EpisodeLog:
    """Runs ``controller`` for ``duration`` s of simulated time; returns the ground-truth log.

    ``scene``: a name in ``wbcl_jax.robot.SCENES`` or an MjModel (copied). ``command``: (3,)
    (vx, vy, yaw rate) or a callable t -> (3,). ``init``: None (the env's spawn), a qpos (25,), or
    a dict with ``qpos``/``qvel`` or ``xy``/``yaw``/``joint_pos``. ``seed`` drives the sensor noise.
    ``monitor``: an object with ``reset(truth)``, ``update(truth, tau)`` and ``summary()``
    (e.g. :class:`wbcl_jax.deploy.monitor.SafetyMonitor`); its summary lands in ``log.hazards``.
    ``stop_when``: a predicate on the tick's ground truth; the episode ends after the first tick where
    it holds (that tick is logged), e.g. a course's goal reached. ``steer``: an operator in the loop,
    (truth, command) -> the command the controller gets this tick (e.g. holding a heading); the
    controller itself still sees only its sensors.
    """
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration: must be positive, got {duration!r}")
    if not (math.isfinite(control_dt) and control_dt > 0):
        raise ValueError(f"control_dt: must be positive, got {control_dt!r}")
    n_sub = int(round(control_dt / plant.plant_dt))
    if n_sub < 1 or abs(n_sub * plant.plant_dt - control_dt) > 1e-9:
        raise ValueError(f"control_dt {control_dt} must be a whole multiple of plant_dt {plant.plant_dt}")
    want = getattr(controller, "control_dt", None)
    if want is not None and abs(float(want) - control_dt) > 1e-9:
        raise ValueError(f"control_dt {control_dt} does not match the controller's {want} (its follower's rate)")
    rng = np.random.default_rng(seed)
    cmd_fn = _command_fn(command)
    P = Plant(scene, plant)
    P.reset(init, rng)
    if plant.stand_time > 0:
        P.stand(plant.stand_time)
    n = int(round(duration / control_dt))
    logs: dict[str, list] = {k: [] for k in ("t", "base_pos", "base_quat", "base_lin_vel_world", "base_lin_vel_body",
                                             "base_ang_vel_body", "q", "qd", "tau", "foot_pos", "foot_contact",
                                             "foot_force", "command", "tick_time")}
    s0 = sensors_lib.read_sensors(P.model, P.data, P.layout, noise, rng)
    controller.reset(s0)
    tr = P.truth()
    if monitor is not None:
        monitor.reset(tr)
    fell, fall_time, overruns = False, None, 0
    wall0 = time.perf_counter()
    deadline = wall0
    next_report = 1.0
    for i in range(n):
        if i:
            P.forward()
            tr = P.truth()
        s = s0 if i == 0 else sensors_lib.read_sensors(P.model, P.data, P.layout, noise, rng)
        cmd = cmd_fn(tr.t)
        if steer is not None:
            cmd = _vec(steer(tr, cmd.copy()), 3, f"steer at t={tr.t:.3f}")
        t0 = time.perf_counter()
        tau = controller(s, cmd.copy())
        dt_ctrl = time.perf_counter() - t0
        tau = np.asarray(tau, np.float64).reshape(-1)
        if tau.shape != (18,) or not np.all(np.isfinite(tau)):
            raise ValueError(f"controller {getattr(controller, 'name', controller)!r} returned torques of shape "
                             f"{tau.shape} (finite: {bool(np.all(np.isfinite(tau)))}); expected 18 finite values")
        tau = P.apply(tau, n_sub)
        for k, v in (("t", tr.t), ("base_pos", tr.base_pos), ("base_quat", tr.base_quat),
                     ("base_lin_vel_world", tr.v_world), ("base_lin_vel_body", tr.v_body),
                     ("base_ang_vel_body", tr.w_body), ("q", tr.q), ("qd", tr.qd), ("tau", tau),
                     ("foot_pos", tr.foot_pos), ("foot_contact", tr.foot_contact), ("foot_force", tr.foot_force),
                     ("command", cmd), ("tick_time", dt_ctrl)):
            logs[k].append(v)
        if monitor is not None:
            monitor.update(tr, tau)
        if P.fallen(tr):
            fell, fall_time = True, tr.t
            if plant.stop_on_fall:
                break
        if stop_when is not None and stop_when(tr):
            break
        if realtime:
            deadline += control_dt
            now = time.perf_counter()
            if now > deadline:
                overruns += 1
                deadline = now  # no catch-up burst: the schedule restarts from here
            else:
                time.sleep(deadline - now)
        if progress and tr.t + 1e-9 >= next_report:
            print(f"  t={tr.t:6.2f}s  x={tr.base_pos[0]:+.2f} m  vx={tr.v_body[0]:+.2f} m/s  "
                  f"wall={time.perf_counter() - wall0:.1f}s", file=sys.stderr, flush=True)
            next_report += 1.0
    info: dict[str, Any] = {}
    get_info = getattr(controller, "episode_info", None)
    if callable(get_info):
        info = dict(get_info())
    log = EpisodeLog(**{k: np.asarray(v) for k, v in logs.items()}, fell=fell, fall_time=fall_time,
                     info=info, overruns=overruns)
    log.foot_contact = log.foot_contact.astype(bool)
    if monitor is not None:
        log.hazards = dict(monitor.summary())
    return log


__all__ = ["run_episode", "Plant", "PlantOptions", "Truth", "SPAWN_HEIGHT", "SPAWN_CLEARANCE", "STAND_KP", "STAND_KD", "CONTACT_DISTANCE", "default_qpos"]
