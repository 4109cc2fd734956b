"""The Elspider-Air MJX environment (Brax ``Env`` API).

One env is written for one robot; ``brax.envs.wrappers.training.VmapWrapper`` (or ``jax.vmap``)
batches it. Each policy step: the follower turns the policy's joint targets into torques,
physics advances ``ctrl_dt / sim_dt`` substeps, then rewards, hazards and terminations are
computed. Episodes end on trunk contact, excessive tilt, non-finite state or the time limit,
and the env resets itself in place (``auto_reset``), resampling the domain randomisation, the
command and, on the terrain grid, the curriculum tile: Brax's AutoResetWrapper would replay the
first state and so keep one randomisation per env slot for the whole run.

Observations (a dict):
  state             o_t = [quat (w,x,y,z), gyro, command, q - q0, qd, last action]   (64,)
  history           the last k+1 observations, oldest first, o_t last                 (k+1, 64)
  privileged        d_t = [mass, CoM offset, mu, kp (18), kd (18), 35 heights]        (76,)
  estimator_target  e_t = [base velocity in the base frame, 6 contacts, mu]           (10,)
  critic            [o_t, d_t, e_t], what the value function sees                     (150,)
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from wbcl_jax import robot as robot_lib
from wbcl_jax.envs import rewards as rewards_lib
from wbcl_jax.envs import safety, terrain
from wbcl_jax.envs.config import PENALTY_TERMS, EnvConfig
from wbcl_jax.follower import FollowerInput, PDFollower


def mjx_model(mj_model: mujoco.MjModel) -> mjx.Model:
    """The MJX model the env steps: ``mj_model`` with sensors disabled (``mjDSBL_SENSOR``). The env
    reads the state, never ``sensordata``, and the IMU's accelerometer alone costs MJX an extra
    RNE pass every physics step (bare mjx.step, 2-core CPU: 15 % fewer HLO ops; 256 envs 30.9-33.4k
    against 29.0-29.4k steps/s, 128 envs within noise; the dynamics are unchanged). The flag is set
    on the MJX model's options, so ``mj_model`` is not touched."""
    mx = mjx.put_model(mj_model)
    return mx.replace(opt=mx.opt.replace(disableflags=mx.opt.disableflags | mujoco.mjtDisableBit.mjDSBL_SENSOR))


OBS_SIZE = 64
OBS_COMMAND = slice(7, 10)  # the command's columns in o_t
PRIV_SIZE = 76
EST_SIZE = 10
METRIC_KEYS = (
    "tracking_lin_vel", "tracking_ang_vel", "joint_motion", "energy", "lin_vel_z", "action_rate",
    "action_jerk", "feet_air_time", "feet_clearance", "hazard_slip", "hazard_torque", "hazard_collision", "max_slip", "max_torque",
    "terminated", "nonfinite", "terrain_level", "lin_vel_error", "follower_fallback", "follower_iterations",
)


FOOTPRINT = np.stack(np.meshgrid(np.linspace(-0.45, 0.45, 5), np.linspace(-0.45, 0.45, 5)), -1).reshape(-1, 2)


def _quat_to_mat(q):
    w, x, y, z = q
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _yaw_quat(yaw):
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


class HexapodEnv(Env):
    """Elspider-Air on a scene, with a follower between the policy and the motors."""

    def __init__(self, config: EnvConfig = EnvConfig(), follower: Any = None,
                 solves_per_step: int | None = None, auto_reset: bool = True):
        self.cfg = config
        self.mj_model: mujoco.MjModel = robot_lib.load_model(config.scene)
        self.spec = robot_lib.robot_spec(self.mj_model)
        self.sim_dt = float(self.mj_model.opt.timestep)
        n_sub = int(round(config.ctrl_dt / self.sim_dt))
        if abs(n_sub * self.sim_dt - config.ctrl_dt) > 1e-9:
            raise ValueError(f"ctrl_dt {config.ctrl_dt} is not a multiple of the physics step {self.sim_dt}")
        self.follower = follower if follower is not None else PDFollower(self.spec)
        # PD runs every physics substep (legged_gym style); the whole-body follower once per policy
        # step in training (the paper's 50 Hz). Their product is the substep count.
        if solves_per_step is None:
            solves_per_step = n_sub if isinstance(self.follower, PDFollower) else 1
        if n_sub % solves_per_step:
            raise ValueError(f"solves_per_step={solves_per_step} must divide the {n_sub} substeps")
        self.solves_per_step = solves_per_step
        self.substeps_per_solve = n_sub // solves_per_step
        self.auto_reset = auto_reset
        self.mx = mjx_model(self.mj_model)
        layout = robot_lib.numeric(self.mj_model, "terrain_grid")  # curriculum grid scenes declare it
        grid = (int(layout[0]), int(layout[1]), float(layout[2])) if layout is not None else None
        self.terrain = terrain.terrain_info(self.mj_model, self.spec.terrain_geom_id, grid)
        self.use_curriculum = config.terrain_curriculum and grid is not None
        names = (robot_lib.text(self.mj_model, "terrain_grid_types") or "").split()
        # Column names for the logs (terrain/level_<name>); t<i> where the MJCF names none.
        self.grid_type_names = tuple(names) if len(names) == self.terrain.grid_types else tuple(
            f"t{i}" for i in range(self.terrain.grid_types))
        # Grid columns whose tiles stay flat at every level: the command curriculum's full ranges
        # apply there at any level (EnvConfig.rough_command_level).
        self._flat_types = tuple(i for i, n in enumerate(self.grid_type_names) if n == "flat")
        self.terrain_type_probs = self._type_probs(config.terrain_type_weights) if self.use_curriculum else None
        self.terrain_min_levels = self._min_levels(config.terrain_min_level) if self.use_curriculum else None
        self._default_pose = jnp.asarray(self.spec.default_pose, jnp.float32)
        self._kp0 = jnp.broadcast_to(jnp.asarray(self.follower.kp, jnp.float32), (18,))
        self._kd0 = jnp.broadcast_to(jnp.asarray(self.follower.kd, jnp.float32), (18,))
        self._trunk_mass0 = float(self.mj_model.body_mass[self.spec.trunk_body_id])
        self._trunk_ipos0 = np.array(self.mj_model.body_ipos[self.spec.trunk_body_id])
        g = self.spec.trunk_collision_geom_id
        sx, sy, sz = self.mj_model.geom_size[g]
        corners = np.array([[a * sx, b * sy, c * sz] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)])
        self._trunk_corners = corners + self.mj_model.geom_pos[g]  # in the trunk frame
        foot_geoms = np.asarray(self.spec.foot_geom_ids)
        self._foot_geoms = foot_geoms

    def _per_column(self, field: str, by_name: dict, default: float) -> np.ndarray:
        """A config dict keyed by grid type names as one value per grid column (``default`` where unnamed)."""
        unknown = sorted(set(by_name) - set(self.grid_type_names))
        if unknown:
            raise ValueError(f"{field}: unknown terrain types {unknown}; this grid has {list(self.grid_type_names)}")
        return np.array([by_name.get(n, default) for n in self.grid_type_names], np.float64)

    def _type_probs(self, weights: dict | None) -> np.ndarray | None:
        """EnvConfig.terrain_type_weights as one probability per grid column (None: uniform)."""
        if weights is None:
            return None
        w = self._per_column("terrain_type_weights", weights, 1.0)
        if not w.sum() > 0:
            raise ValueError(f"terrain_type_weights: every type weighs 0 ({weights})")
        return w / w.sum()

    def _min_levels(self, floors: dict | None) -> np.ndarray | None:
        """EnvConfig.terrain_min_level as one lowest level per grid column (None: 0 everywhere)."""
        if floors is None:
            return None
        top = self.terrain.grid_levels - 1
        high = {k: v for k, v in floors.items() if v > top}
        if high:
            raise ValueError(f"terrain_min_level: {high} above this grid's top level {top}")
        return self._per_column("terrain_min_level", floors, 0).astype(np.int32)

    def level_floor(self, ttype: jax.Array) -> jax.Array:
        """The lowest curriculum level of grid column ``ttype`` (EnvConfig.terrain_min_level)."""
        if self.terrain_min_levels is None:
            return jnp.zeros_like(ttype)
        return jnp.asarray(self.terrain_min_levels)[ttype]

    def sample_tile(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        """A fresh episode's curriculum tile: a level up to max_init_level (at least the column's
        terrain_min_level), a type by the type weights."""
        k_level, k_type, _ = jax.random.split(rng, 3)  # reset's own split: its draws stay as before
        level = jax.random.randint(k_level, (), 0, self.cfg.max_init_level + 1)
        T = max(self.terrain.grid_types, 1)
        if self.terrain_type_probs is None:
            ttype = jax.random.randint(k_type, (), 0, T)
        else:
            ttype = jax.random.choice(k_type, T, p=jnp.asarray(self.terrain_type_probs, jnp.float32))
        return jnp.maximum(level, self.level_floor(ttype)), ttype

    # ------------------------------------------------------------------ Brax Env API
    @property
    def observation_size(self):
        k = self.cfg.history_length + 1
        return {"state": (OBS_SIZE,), "history": (k, OBS_SIZE), "privileged": (PRIV_SIZE,),
                "estimator_target": (EST_SIZE,), "critic": (OBS_SIZE + PRIV_SIZE + EST_SIZE,)}

    @property
    def action_size(self) -> int:
        return 18

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.cfg.ctrl_dt

    # ------------------------------------------------------------------ model per episode
    def _model(self, info) -> mjx.Model:
        """The model with this episode's randomised friction, trunk mass and CoM."""
        sid = self.spec.trunk_body_id
        mu = info["friction"]
        pf = self.mx.pair_friction
        pf = pf.at[:, 0].set(mu).at[:, 1].set(mu)
        body_mass = self.mx.body_mass.at[sid].set(self._trunk_mass0 + info["added_mass"])
        body_ipos = self.mx.body_ipos.at[sid].set(jnp.asarray(self._trunk_ipos0) + info["com_offset"])
        return self.mx.replace(pair_friction=pf, body_mass=body_mass, body_ipos=body_ipos)

    def _sample_episode(self, rng, level, ttype):
        r = self.cfg.randomization
        ks = jax.random.split(rng, 6)
        if r.enabled:
            friction = jax.random.uniform(ks[0], (), minval=r.friction[0], maxval=r.friction[1])
            added = jax.random.uniform(ks[1], (), minval=r.added_mass[0], maxval=r.added_mass[1])
            com = jax.random.uniform(ks[2], (3,), minval=-r.com_offset, maxval=r.com_offset)
            gk = jax.random.uniform(ks[3], (18,), minval=r.gain_scale[0], maxval=r.gain_scale[1])
            gd = jax.random.uniform(ks[4], (18,), minval=r.gain_scale[0], maxval=r.gain_scale[1])
        else:
            friction = jnp.asarray(float(self.mj_model.pair_friction[0, 0]))
            added, com, gk, gd = jnp.zeros(()), jnp.zeros(3), jnp.ones(18), jnp.ones(18)
        return {"friction": friction, "added_mass": added, "com_offset": com,
                "kp": self._kp0 * gk, "kd": self._kd0 * gd,
                "terrain_level": level.astype(jnp.int32), "terrain_type": ttype.astype(jnp.int32)}

    def _command_progress(self, progress, level, ttype):
        """The command curriculum's progress on this tile: its start ranges (0) off the flat tiles
        from ``rough_command_level`` up (legged_gym keeps rough-terrain commands to +-1 m/s)."""
        lvl0 = self.cfg.rough_command_level
        if not self.use_curriculum or lvl0 is None:
            return progress
        flat = jnp.isin(jnp.asarray(ttype), jnp.asarray(self._flat_types or (-1,), jnp.int32))
        return jnp.where((jnp.asarray(level) >= lvl0) & ~flat, 0.0, progress)

    def _sample_command(self, rng, progress, level=0, ttype=0):
        c = self.cfg.commands
        if c.fixed is not None:
            return jnp.asarray(c.fixed, jnp.float32)
        progress = self._command_progress(progress, level, ttype)
        hi = jnp.array([c.lin_x_start, c.lin_y_start, c.yaw_start]) + progress * jnp.array(
            [c.lin_x_max - c.lin_x_start, c.lin_y_max - c.lin_y_start, c.yaw_max - c.yaw_start])
        k1, k2 = jax.random.split(rng)
        cmd = jax.random.uniform(k1, (3,), minval=-hi, maxval=hi)
        return jnp.where(jax.random.uniform(k2) < c.still_fraction, jnp.zeros(3), cmd)

    # ------------------------------------------------------------------ reset
    def reset(self, rng: jax.Array) -> State:
        level, ttype = self.sample_tile(rng)
        return self.reset_on_tile(rng, level, ttype)

    def reset_on_tile(self, rng: jax.Array, level: jax.Array, ttype: jax.Array) -> State:
        """``reset`` on a given curriculum tile (level, type): how a run moved between machines
        keeps its terrain curriculum (``Trainer.from_learner``). Off the terrain grid, tile (0, 0)."""
        _, _, k_ep = jax.random.split(rng, 3)
        if self.use_curriculum:
            level, ttype = jnp.asarray(level, jnp.int32), jnp.asarray(ttype, jnp.int32)
        else:
            level = ttype = jnp.zeros((), jnp.int32)
        return self._reset(k_ep, level, ttype, jnp.zeros(()), jnp.ones(()))

    def _reset(self, rng, level, ttype, cmd_progress, penalty_scale, data: mjx.Data | None = None) -> State:
        """A new episode. With ``data`` (the auto-reset path) its arrays are reused and only the state
        variables are overwritten: every derived quantity is recomputed by the next ``mjx.step``, and the
        follower refreshes what it reads, so the per-step reset costs no ``mjx.forward``."""
        k_ep, k_cmd, k_yaw, k_q, k_next = jax.random.split(rng, 5)
        info = self._sample_episode(k_ep, level, ttype)
        mx = self._model(info)
        if self.use_curriculum:
            spawn_xy = terrain.tile_center(self.terrain, level, ttype)
            yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
        else:
            spawn_xy, yaw = jnp.zeros(2), jnp.zeros(())
        # Highest terrain under the robot's footprint, so no foot starts inside a slope or a step.
        ground = jnp.max(terrain.height(self.terrain, mx.hfield_data, spawn_xy + jnp.asarray(FOOTPRINT, jnp.float32)))
        noise = self.cfg.randomization.init_joint_noise if self.cfg.randomization.enabled else 0.0
        qj = self._default_pose + jax.random.uniform(k_q, (18,), minval=-noise, maxval=noise)
        lo, hi = self.spec.joint_range[:, 0], self.spec.joint_range[:, 1]
        qj = jnp.clip(qj, lo, hi)
        qpos = jnp.concatenate([spawn_xy, (ground + self.cfg.spawn_height)[None], _yaw_quat(yaw), qj])
        if self.cfg.spawn_clearance is not None:
            qpos = self._clear_feet(mx, qpos)
        zeros_v = jnp.zeros(self.mx.nv)
        if data is None:
            data = mjx.forward(mx, mjx.make_data(mx).replace(qpos=qpos, qvel=zeros_v))
        else:
            data = data.replace(qpos=qpos, qvel=zeros_v, qacc=zeros_v, qacc_warmstart=zeros_v,
                                ctrl=jnp.zeros_like(data.ctrl), time=jnp.zeros_like(data.time))
        cmd = self._sample_command(k_cmd, cmd_progress, level, ttype)
        # The robot spawns with every foot above the terrain: none touches it yet.
        contact = jnp.zeros(6, bool)
        info.update({
            "rng": k_next,
            "step": jnp.zeros((), jnp.int32),
            "command": cmd,
            "cmd_progress": cmd_progress,
            "penalty_scale": penalty_scale,
            "last_actions": jnp.zeros((3, 18)),  # a_{t-1}, a_{t-2}, a_{t-3}
            "last_qvel": jnp.zeros(self.mx.nv),
            "last_tau": jnp.zeros(18),
            "spawn_xy": spawn_xy,
            "cmd_travel": jnp.zeros(2),  # world-frame displacement the commands asked for (curriculum)
            "follower_state": self.follower.init_state(),
            "hazards": safety.init_hazards(jnp.zeros((6, 2)), contact),
            "contact": contact,
            "feet_air_time": jnp.zeros(6),
            "foot_xy": data.site_xpos[self.spec.foot_site_ids, :2],  # feet_clearance's foot speed
            "truncation": jnp.zeros(()),
            "episode_done": jnp.zeros(()),
        })
        obs0 = self._obs_state(data, cmd, jnp.zeros(18))
        info["history"] = jnp.tile(obs0, (self.cfg.history_length + 1, 1))
        obs = self._observations(data, info, contact, info["history"])
        metrics = {k: jnp.zeros(()) for k in METRIC_KEYS}
        metrics["terrain_level"] = level.astype(jnp.float32)
        return State(data, obs, jnp.zeros(()), jnp.zeros(()), metrics, info)

    # ------------------------------------------------------------------ observations
    def _clear_feet(self, mx, qpos):
        """``qpos`` with the trunk moved vertically so the lowest foot is spawn_clearance above the terrain."""
        feet = mjx.kinematics(mx, mjx.make_data(mx).replace(qpos=qpos)).site_xpos[self.spec.foot_site_ids]
        gap = feet[:, 2] - self.spec.foot_radius - terrain.height(self.terrain, mx.hfield_data, feet[:, :2])
        return qpos.at[2].add(self.cfg.spawn_clearance - jnp.min(gap))

    def _contacts(self, data: mjx.Data) -> jax.Array:
        """Ground-truth foot contact (6,) bool, from MJX's contact distances."""
        con = data._impl.contact
        is_foot = (con.geom[:, :1] == self._foot_geoms[None]) | (con.geom[:, 1:2] == self._foot_geoms[None])
        dist = jnp.min(jnp.where(is_foot, con.dist[:, None], jnp.inf), axis=0)
        return dist < self.cfg.safety.contact_distance

    def _base(self, data):
        quat = data.qpos[3:7]
        rot = _quat_to_mat(quat)
        v_body = rot.T @ data.qvel[0:3]  # MuJoCo: free-joint linear velocity is in the world frame
        w_body = data.qvel[3:6]  # ... and angular velocity in the body frame
        return quat, rot, v_body, w_body

    def _obs_state(self, data, cmd, last_action):
        quat, _, _, w_body = self._base(data)
        q = data.qpos[self.spec.qpos_adr] - self._default_pose
        qd = data.qvel[self.spec.dof_adr]
        return jnp.concatenate([quat, w_body, cmd, q, qd, last_action])

    def _observations(self, data, info, contact, history):
        quat, rot, v_body, _ = self._base(data)
        yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
        heights = terrain.scan(self.terrain, self.mx.hfield_data, data.qpos[:3], yaw)
        priv = jnp.concatenate([
            (self._trunk_mass0 + info["added_mass"])[None] - self._trunk_mass0,
            info["com_offset"], info["friction"][None], info["kp"] / self._kp0, info["kd"] / self._kd0, heights])
        est = jnp.concatenate([v_body, contact.astype(jnp.float32), info["friction"][None]])
        state = history[-1]
        return {"state": state, "history": history, "privileged": priv, "estimator_target": est,
                "critic": jnp.concatenate([state, priv, est])}

    # ------------------------------------------------------------------ step
    def step(self, state: State, action: jax.Array) -> State:
        info = dict(state.info)
        data0: mjx.Data = state.pipeline_state
        mx = self._model(info)
        rng, k_push, k_cmd, k_reset = jax.random.split(info["rng"], 4)
        action = jnp.clip(action, -10.0, 10.0)  # keeps targets finite whatever the policy emits

        # Pushes: a velocity kick on the base every push interval.
        r = self.cfg.randomization
        push_every = max(int(round(r.push_interval_s / self.cfg.ctrl_dt)), 1)
        if r.enabled and r.push_velocity > 0:
            kick = jax.random.uniform(k_push, (2,), minval=-r.push_velocity, maxval=r.push_velocity)
            do_push = (info["step"] > 0) & (info["step"] % push_every == 0)
            qvel = data0.qvel.at[:2].add(jnp.where(do_push, kick, 0.0))
            data0 = data0.replace(qvel=qvel)

        target = self._default_pose + self.cfg.action_scale * action
        contact0 = info["contact"]  # from the last substep's collision pass (5 ms old)
        inp = FollowerInput(target=target, kp=info["kp"], kd=info["kd"], contact=contact0.astype(jnp.float32),
                            friction=info["friction"])

        hold = getattr(self.follower, "hold_torque", None)
        qa, da, sim_dt = self.spec.qpos_adr, self.spec.dof_adr, self.sim_dt

        def solve(carry, _):
            data, fstate = carry
            tau, fstate = self.follower(mx, data, inp, fstate)
            if hold is None or self.substeps_per_solve == 1:
                data = data.replace(ctrl=tau)
                data = jax.lax.fori_loop(0, self.substeps_per_solve, lambda _, d: mjx.step(mx, d), data)
                return (data, fstate), jnp.abs(tau)

            # The follower's own feedback while its torque is held (WholeBodyFollower.hold_torque).
            def sub(k, c):
                d, peak = c
                u = hold(tau, fstate, d.qpos[qa], d.qvel[da], k * sim_dt)
                return mjx.step(mx, d.replace(ctrl=u)), jnp.maximum(peak, jnp.abs(u))

            data, peak = jax.lax.fori_loop(0, self.substeps_per_solve, sub, (data, jnp.zeros_like(tau)))
            return (data, fstate), peak

        (data, fstate), taus = jax.lax.scan(solve, (data0, info["follower_state"]), None,
                                            length=self.solves_per_step)
        tau = data.ctrl  # the last torque applied (the reward's energy term)
        tau_abs_max = jnp.max(taus, axis=0)
        # The whole-body follower reports PD fallbacks (solver failure, non-finite x) in its state.
        finfo = getattr(fstate, "info", None)
        fallback = jnp.asarray(getattr(finfo, "fallback", 0.0), jnp.float32)
        solver_iters = jnp.asarray(getattr(finfo, "iterations", 0), jnp.float32)

        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        data = jax.tree_util.tree_map(lambda x: jnp.where(finite, x, jnp.zeros_like(x)) if
                                      jnp.issubdtype(x.dtype, jnp.floating) else x, data)

        quat, rot, v_body, w_body = self._base(data)
        qd = data.qvel[self.spec.dof_adr]
        dqd = qd - info["last_qvel"][self.spec.dof_adr]  # qdd x dt, see rewards.reward_terms
        last = info["last_actions"]
        terms = rewards_lib.reward_terms(cmd=info["command"], v_body=v_body, w_body=w_body, dqd=dqd, qd=qd,
                                         tau=tau, actions=(action, last[0], last[1], last[2]),
                                         sigma=self.cfg.tracking_sigma)
        contact = self._contacts(data)
        air_time, terms["feet_air_time"] = rewards_lib.feet_air_time(
            info["feet_air_time"], info["contact"], contact, cmd=info["command"], dt=self.cfg.ctrl_dt,
            target=self.cfg.air_time_target)
        feet = data.site_xpos[self.spec.foot_site_ids]
        foot_xy = feet[:, :2]
        sole_height = feet[:, 2] - self.spec.foot_radius - terrain.height(self.terrain, self.mx.hfield_data, foot_xy)
        terms["feet_clearance"] = rewards_lib.feet_clearance(sole_height, foot_xy, info["foot_xy"],
                                                             dt=self.cfg.ctrl_dt, target=self.cfg.clearance_target)
        reward = rewards_lib.total_reward(terms, self.cfg.reward_weights, self.cfg.ctrl_dt,
                                          info["penalty_scale"], PENALTY_TERMS)

        q = data.qpos[self.spec.qpos_adr]
        hazards, counts, slip = safety.update_hazards(
            info["hazards"], foot_xy=foot_xy, contact=contact, tau_abs_max=tau_abs_max, q=q,
            joint_range=jnp.asarray(self.spec.joint_range), cfg=self.cfg.safety)

        # Terminations: trunk touching the terrain, tilt, non-finite state.
        corners = data.qpos[:3] + jnp.asarray(self._trunk_corners, jnp.float32) @ rot.T
        trunk_contact = jnp.any(corners[:, 2] < terrain.height(self.terrain, self.mx.hfield_data, corners[:, :2]))
        tilted = rot[2, 2] < jnp.cos(self.cfg.max_tilt)
        terminated = trunk_contact | tilted | ~finite
        step_i = info["step"] + 1
        truncated = ((step_i >= self.cfg.episode_length) | self._left_tile(info, data)) & ~terminated
        done = terminated | truncated
        reward = jnp.where(finite, reward, 0.0)

        # The displacement this step's command asks for, along the robot's own heading (curriculum).
        heading = jnp.arctan2(rot[1, 0], rot[0, 0])
        c, s_ = jnp.cos(heading), jnp.sin(heading)
        cx, cy = info["command"][0], info["command"][1]
        cmd_travel = info["cmd_travel"] + self.cfg.ctrl_dt * jnp.stack([c * cx - s_ * cy, s_ * cx + c * cy])

        # Command resampling within an episode.
        resample_every = max(int(round(self.cfg.commands.resample_s / self.cfg.ctrl_dt)), 1)
        fresh_cmd = self._sample_command(k_cmd, info["cmd_progress"], info["terrain_level"], info["terrain_type"])
        cmd = jnp.where(step_i % resample_every == 0, fresh_cmd, info["command"])

        obs_t = self._obs_state(data, cmd, action)
        obs_t = jnp.where(finite, obs_t, 0.0)
        history = jnp.concatenate([info["history"][1:], obs_t[None]], axis=0)
        info.update({
            "rng": rng, "step": step_i, "command": cmd,
            "last_actions": jnp.stack([action, last[0], last[1]]),
            "last_qvel": data.qvel, "last_tau": tau, "follower_state": fstate, "hazards": hazards,
            "truncation": truncated.astype(jnp.float32), "history": history, "contact": contact,
            "feet_air_time": air_time, "foot_xy": foot_xy, "cmd_travel": cmd_travel,
            "episode_done": done.astype(jnp.float32),
        })
        obs = self._observations(data, info, contact, history)
        metrics = dict(terms)
        metrics.update(counts)
        metrics.update({
            "max_slip": jnp.max(slip), "max_torque": jnp.max(tau_abs_max),
            "terminated": terminated.astype(jnp.float32), "nonfinite": (~finite).astype(jnp.float32),
            "terrain_level": info["terrain_level"].astype(jnp.float32),
            "lin_vel_error": jnp.linalg.norm(cmd[:2] - v_body[:2]),
            "follower_fallback": fallback, "follower_iterations": solver_iters,
        })
        metrics = {k: jnp.where(finite, v, 0.0) for k, v in metrics.items()}
        metrics["nonfinite"] = (~finite).astype(jnp.float32)
        new = State(data, obs, reward, done.astype(jnp.float32), metrics, info)
        if not self.auto_reset:
            return new
        return self._auto_reset(new, k_reset, terminated)

    def _left_tile(self, info, data):
        """True where ``EnvConfig.tile_exit_ends_episode`` ends the episode: the robot is over half a tile
        from its spawn (the distance that promotes it), on the curriculum's grid."""
        if not (self.use_curriculum and self.cfg.tile_exit_ends_episode):
            return jnp.zeros((), bool)
        return jnp.linalg.norm(data.qpos[:2] - info["spawn_xy"]) > self.terrain.tile / 2

    def _next_level(self, info, data, fell):
        """Promotion per ``EnvConfig.terrain_promotion``; demotion per ``EnvConfig.terrain_demotion``."""
        if not self.use_curriculum:
            return info["terrain_level"]
        walked = jnp.linalg.norm(data.qpos[:2] - info["spawn_xy"])
        promote = walked > self.terrain.tile / 2
        if self.cfg.terrain_promotion == "tracked":
            asked = jnp.linalg.norm(info["cmd_travel"])
            promote = promote | (~fell & (asked >= self.cfg.promotion_min_travel)
                                 & (walked >= self.cfg.promotion_tracked * asked))
        if self.cfg.terrain_demotion == "legged_gym":
            t_ep = info["step"] * self.cfg.ctrl_dt
            demote = walked < 0.5 * jnp.linalg.norm(info["command"][:2]) * t_ep
        else:
            demote = fell | (walked < 0.5 * jnp.linalg.norm(info["cmd_travel"]))
        lvl = info["terrain_level"] + promote.astype(jnp.int32) - (demote & ~promote).astype(jnp.int32)
        top = self.terrain.grid_levels - 1
        lo = self.level_floor(info["terrain_type"])  # EnvConfig.terrain_min_level (0 without)
        k = jax.random.fold_in(info["rng"], 7)
        lvl = jnp.where(lvl > top, jax.random.randint(k, (), lo, top + 1), lvl)
        return jnp.clip(lvl, lo, top)

    def _auto_reset(self, state: State, rng, terminated) -> State:
        info = state.info
        level = self._next_level(info, state.pipeline_state, terminated)
        fresh = self._reset(rng, level, info["terrain_type"], info["cmd_progress"], info["penalty_scale"],
                            data=state.pipeline_state)
        done = state.done > 0

        def pick(a, b):
            return jnp.where(done, a, b)

        data = jax.tree_util.tree_map(pick, fresh.pipeline_state, state.pipeline_state)
        obs = jax.tree_util.tree_map(pick, fresh.obs, state.obs)
        keep = ("truncation", "episode_done")
        new_info = {k: (v if k in keep else jax.tree_util.tree_map(pick, fresh.info[k], v))
                    for k, v in info.items()}
        return state.replace(pipeline_state=data, obs=obs, info=new_info)

    # ------------------------------------------------------------------ curriculum hooks
    @staticmethod
    def set_curriculum(state: State, *, cmd_progress=None, penalty_scale=None) -> State:
        """Sets the command-range and penalty-weight curricula (scalars in [0, 1]) in a (batched) state."""
        info = dict(state.info)
        if cmd_progress is not None:
            info["cmd_progress"] = jnp.full_like(info["cmd_progress"], cmd_progress)
        if penalty_scale is not None:
            info["penalty_scale"] = jnp.full_like(info["penalty_scale"], penalty_scale)
        return state.replace(info=info)


def make_env(config: EnvConfig | None = None, follower: Any = None, **kw) -> HexapodEnv:
    return HexapodEnv(config or EnvConfig(), follower=follower, **kw)


__all__ = ["HexapodEnv", "make_env", "EnvConfig", "OBS_SIZE", "OBS_COMMAND", "PRIV_SIZE", "EST_SIZE"]
