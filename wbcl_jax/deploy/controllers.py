"""Controllers for the deployment loop: the trained policy with a follower, and a stand-still baseline.

:class:`PolicyController` is the paper's deployment architecture on the robot's own sensors:

* every ``policy_dt`` (50 Hz, the training rate): o_t = [imu quat, gyro, command, q - q0, qd, last
  action] exactly as ``HexapodEnv._obs_state`` builds it, pushed onto the k+1 history (tiled from
  the first observation, as the env's reset does); the student path (sigma + pi_b + pi_e, no
  privileged input) gives the action and e_hat = [body velocity, 6 contact probabilities, mu];
  the joint targets a = q0 + action_scale * clip(action, -10, 10) are held until the next policy tick;
* every follower tick (``control_dt``, 500 Hz):
  - ``wbc``: the deployment stack (T1-T7, ``DEPLOYMENT_CONFIG`` + overrides; T4's kp, kd those the
    policy was trained with if it was trained under the WBC) solved on dynamics terms
    from the controller's own MuJoCo model of the robot (no terrain, contacts off), whose state is
    built from sensor values only: base orientation from the IMU, joints from the encoders, base
    angular velocity from the gyro, base linear velocity from e_hat (rotated to the world), base
    position a constant (the terms do not depend on it). Stance from ``contact_source``; friction
    the estimate clipped to ``friction_range`` unless the config fixes it (or the soil has its own);
  - ``pd``: tau = kp (a - q) - kd qd with the PD follower's training gains (follower/pd.py, 80 / 2),
    clipped to the torque limit; targets are clipped to the configured joint ranges (the only way a
    PD can honour a reduced range of motion).

Contact fusion (``contact_source="fused"``): the estimator's probability p (50 Hz) and the foot
pressure F (every tick) are combined as independent evidence, log-odds summed:
``logit(p_fused) = logit(p) + (F - pressure_threshold) / pressure_scale``. A loaded foot (50 N at
rest) is stance whatever the estimator says; an unloaded one needs a confident estimator. The
paper's follower reads the estimator alone (``"estimator"``); ``"pressure"`` uses the sensor alone.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
import weakref
from typing import Any

import mujoco
import numpy as np

from wbcl_jax import dynamics
from wbcl_jax._compiled_cache import CompiledCache
from wbcl_jax import robot as robot_lib
from wbcl_jax.deploy.config import CONTACT_SOURCES, DeployConfig, follower_config_from_dict, read_file
from wbcl_jax.deploy.interface import Sensors
from wbcl_jax.follower.config import DEPLOYMENT_CONFIG, FollowerConfig, joint_limits, torque_limits
from wbcl_jax.follower.pd import PDFollower

ACTION_CLIP = 10.0  # the env clips actions to +-10 before use (HexapodEnv.step)


# ---------------------------------------------------------------------------------- policy sources
class CheckpointPolicy:
    """A :class:`wbcl_jax.rl.policy.Policy` behind the same ``act`` interface as an ExportedPolicy."""

    def __init__(self, policy):
        self.policy = policy
        env_cfg = policy.cfg.env_config()
        self.history_length = policy.history_length
        self.action_scale = float(env_cfg.action_scale)
        self.policy_dt = float(env_cfg.ctrl_dt)
        self.method = policy.cfg.networks.method
        self.trained_follower = policy.cfg.follower
        self.trained_gains = trained_gains(policy.cfg.follower, policy.cfg.wbc)
        self._fn = policy.student_fn()

    def act(self, state, history):
        action, aux = self._fn({"state": np.asarray(state, np.float32), "history": np.asarray(history, np.float32)})
        return np.asarray(action), np.asarray(aux["e_hat_vector"])


@dataclasses.dataclass(frozen=True)
class ConstantPolicy:
    """No network: action 0 (the default pose) and a fixed estimate. For bring-up and benchmarks:
    the follower stands the robot with everything else of the loop unchanged."""

    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    contact: float = 1.0  # the estimator's contact probability for every foot
    friction: float = 0.8
    history_length: int = 32
    action_scale: float = 0.5
    policy_dt: float = 0.02
    method: str = "none"
    trained_follower: str = "none"
    trained_gains: tuple[float, float] | None = None

    def act(self, state, history):
        e = np.concatenate([self.velocity, np.full(6, self.contact), [self.friction]])
        return np.zeros(18), e


def trained_gains(follower: str, wbc: dict | None) -> tuple[float, float] | None:
    """T4's (kp, kd) of the training follower, if the policy was trained under the WBC, else None.
    The policy learned its targets for these gains, so the deployment stack tracks with them too."""
    if follower != "wbc":
        return None
    from wbcl_jax.follower.config import config_from_dict

    fc = config_from_dict({k: v for k, v in (wbc or {}).items() if k in ("kp", "kd")})
    return float(fc.kp), float(fc.kd)


_RUNNERS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def policy_source(policy):
    """A Policy, an ExportedPolicy, a checkpoint directory or an export file -> an ``act`` object."""
    from wbcl_jax.deploy.export import ExportedPolicy
    from wbcl_jax.rl.policy import Policy

    if isinstance(policy, (ExportedPolicy, CheckpointPolicy, ConstantPolicy)):
        return policy
    if isinstance(policy, Policy):
        if policy not in _RUNNERS:  # one jitted student per Policy object: controllers share the compile
            _RUNNERS[policy] = CheckpointPolicy(policy)
        return _RUNNERS[policy]
    if isinstance(policy, (str, pathlib.Path)):
        p = pathlib.Path(policy)
        if p.is_file():
            return ExportedPolicy.load(p)
        return CheckpointPolicy(Policy.from_checkpoint(p))
    raise TypeError(f"policy: expected a Policy, an ExportedPolicy, a checkpoint dir or an export file, "
                    f"got {type(policy)}")


# ---------------------------------------------------------------------------------- followers
# The packed follower tick: every per-tick input of ``solve_terms`` in one float32 vector (the
# dynamics terms, then the follower inputs), in this order and these shapes.
_PACK_FIELDS = (("M", (24, 24)), ("h", (24,)), ("J", (18, 24)), ("Jdqd", (18,)), ("foot_pos", (6, 3)),
                ("q", (18,)), ("qd", (18,)), ("qvel", (24,)), ("base_rot", (3, 3)),
                ("target", (18,)), ("kp", (18,)), ("kd", (18,)), ("contact", (6,)), ("friction", ()))


def _pack_layout(fields):
    """name -> (slice into the packed vector, shape), and the vector's size."""
    slices, o = {}, 0
    for k, shape in fields:
        n = int(np.prod(shape, dtype=int))
        slices[k] = (slice(o, o + n), shape)
        o += n
    return slices, o


_PACK_SLICES, PACK_SIZE = _pack_layout(_PACK_FIELDS)  # PACK_SIZE 1198
N_INFO = 4  # after the 18 torques: mu, status, iterations, fallback (as float32; exact small integers)
_TERM_NAMES = tuple(k for k, _ in _PACK_FIELDS[:9])


def pack_inputs(terms, target, kp, kd, contact, friction, out: np.ndarray | None = None) -> np.ndarray:
    """The packed tick's input vector (float32, ``PACK_SIZE``), written into ``out`` if given."""
    if out is None:
        out = np.empty(PACK_SIZE, np.float32)
    vals = {k: getattr(terms, k) for k in _TERM_NAMES}
    vals.update(target=target, kp=kp, kd=kd, contact=contact, friction=friction)
    for k, (sl, _) in _PACK_SLICES.items():
        out[sl] = np.ravel(vals[k])  # float64 -> float32 on assignment: the same rounding as np.asarray(x, float32)
    return out


def decode_output(out) -> tuple[np.ndarray, dict]:
    """The packed tick's output vector as ``(tau (18,) float64, info)``."""
    out = np.asarray(out)
    info = {"mu": float(out[18]), "status": int(out[19]), "iterations": int(out[20]),
            "fallback": bool(out[21])}
    return out[:18].astype(np.float64), info


class StatePacking:
    """The follower state (a pytree of bool, int32 and float32 arrays) as two flat arrays, int32
    and float32, fixed by a template state. A jitted call pays per argument and per output
    (on the 2-core dev CPU ~0.6 us per argument and ~1.8 us per output, docs/deploy.md); the WBC state has 15 leaves, so the tick
    carries it packed. ``pack``/``unpack`` are jnp functions, used inside the jitted tick."""

    def __init__(self, template):
        import jax

        leaves, self.treedef = jax.tree_util.tree_flatten(template)
        self.specs = []
        for leaf in leaves:
            dt = np.dtype(leaf.dtype)
            if dt not in (np.dtype(bool), np.dtype(np.int32), np.dtype(np.float32)):
                raise TypeError(f"StatePacking: leaf of dtype {dt} (expected bool, int32 or float32)")
            self.specs.append((tuple(np.shape(leaf)), dt))

    def pack(self, state):
        import jax
        import jax.numpy as jnp

        leaves = jax.tree_util.tree_leaves(state)
        ints = [jnp.ravel(a).astype(jnp.int32) for a, (_, dt) in zip(leaves, self.specs) if dt != np.float32]
        flts = [jnp.ravel(a).astype(jnp.float32) for a, (_, dt) in zip(leaves, self.specs) if dt == np.float32]
        cat = lambda xs, d: jnp.concatenate(xs) if xs else jnp.zeros(0, d)  # noqa: E731
        return cat(ints, jnp.int32), cat(flts, jnp.float32)

    def unpack(self, si, sf):
        import jax

        leaves, oi, of = [], 0, 0
        for shape, dt in self.specs:
            n = int(np.prod(shape, dtype=int))
            if dt == np.float32:
                leaves.append(sf[of:of + n].reshape(shape))
                of += n
            else:
                leaves.append(si[oi:oi + n].reshape(shape).astype(dt))
                oi += n
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


def packed_tick(wbc, packing: StatePacking | None = None):
    """``(buf (PACK_SIZE,) float32, si int32, sf float32) -> (out (18 + N_INFO,) float32, si, sf)``:
    one follower tick of ``wbc.solve_terms`` on a packed input, with only what the controller reads
    as output (torques, friction used, status, iterations, fallback) and the follower state packed
    (``StatePacking``, from ``wbc.init_state()`` unless given); jit it once. Same computation as
    ``solve_terms`` on the unpacked arrays (tests/test_deploy.py compares the two)."""
    import jax.numpy as jnp

    from wbcl_jax.dynamics import DynamicsTerms
    from wbcl_jax.follower.base import FollowerInput

    packing = packing if packing is not None else StatePacking(wbc.init_state())

    def tick(buf, si, sf):
        v = {k: buf[sl].reshape(shape) for k, (sl, shape) in _PACK_SLICES.items()}
        terms = DynamicsTerms(**{k: v[k] for k in _TERM_NAMES})
        inp = FollowerInput(target=v["target"], kp=v["kp"], kd=v["kd"], contact=v["contact"], friction=v["friction"])
        tau, state, sol = wbc.solve_terms(terms, inp, packing.unpack(si, sf))
        i = state.info
        info = jnp.stack([jnp.asarray(a).astype(jnp.float32) for a in (sol.mu, i.status, i.iterations, i.fallback)])
        return (jnp.concatenate([tau.astype(jnp.float32), info]),) + packing.pack(state)

    return tick


class _LiveWBC:
    """``WholeBodyFollower.solve_terms`` jitted once per robot spec and config (shared by all
    controllers; the spec's limits are constants of the compiled tick), called
    as one packed tick: the inputs packed into one float32 buffer, the follower state packed into
    two flat arrays kept as the jitted call's own outputs, one small output vector pulled back (see
    ``packed_tick``). Three arguments and three outputs instead of 1 + 15 and 1 + 15."""

    _cache = CompiledCache(maxsize=8)

    def __init__(self, spec, config: FollowerConfig):
        import jax

        from wbcl_jax.follower.wbc import WholeBodyFollower

        def make():
            wbc = WholeBodyFollower(spec, config)
            packing = StatePacking(wbc.init_state())
            return wbc, packing, jax.jit(wbc.solve_terms), jax.jit(packed_tick(wbc, packing))

        self.wbc, self.packing, self._solve, self._tick = self._cache.get((spec.key(), config), make)
        self.config = config
        self.control_dt = config.control_dt
        self.kp, self.kd = config.kp, config.kd
        self._buf = np.empty(PACK_SIZE, np.float32)

    def init_state(self):
        import jax

        # On the device once: the ticks then pass back the arrays the jitted call returned.
        return jax.device_put(self.packing.pack(self.wbc.init_state()))

    def unpack_state(self, state):
        """The packed state as the follower's own pytree (``WBCState``)."""
        return self.packing.unpack(*state)

    def step(self, terms, target, kp, kd, contact, friction, state):
        out, si, sf = self._tick(pack_inputs(terms, target, kp, kd, contact, friction, self._buf), *state)
        return (*decode_output(out), (si, sf))

    def step_unpacked(self, terms, target, kp, kd, contact, friction, state):
        """The same tick through ``jax.jit(solve_terms)`` on separate arrays and the unpacked state
        (the reference the packed tick is tested against); takes and returns the packed state."""
        import jax

        from wbcl_jax.follower.base import FollowerInput

        t32 = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), terms)
        inp = FollowerInput(target=np.asarray(target, np.float32), kp=np.asarray(kp, np.float32),
                            kd=np.asarray(kd, np.float32), contact=np.asarray(contact, np.float32),
                            friction=np.asarray(friction, np.float32))
        tau, st, sol = self._solve(t32, inp, self.unpack_state(state))
        i = st.info
        info = {"mu": float(sol.mu), "status": int(i.status), "iterations": int(i.iterations),
                "fallback": bool(i.fallback)}
        return np.asarray(tau, np.float64), info, self.packing.pack(st)


def fuse_contacts(p_est, pressure, source: str, threshold: float, scale: float) -> np.ndarray:
    """(6,) stance probabilities for the follower; see the module doc."""
    if source == "estimator":
        return np.asarray(p_est, np.float64)
    lp = (np.asarray(pressure, np.float64) - threshold) / scale
    if source == "pressure":
        return 1.0 / (1.0 + np.exp(-lp))
    if source != "fused":
        raise ValueError(f"contact_source: must be one of {CONTACT_SOURCES}, got {source!r}")
    # minimum/maximum, not np.clip: this runs every 500 Hz tick, and np.clip costs several us more.
    p = np.minimum(np.maximum(np.asarray(p_est, np.float64), 1e-4), 1 - 1e-4)
    return 1.0 / (1.0 + np.exp(-(np.log(p / (1 - p)) + lp)))


def _quat_to_mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, np.float64))
    return m.reshape(3, 3)


# ---------------------------------------------------------------------------------- controllers
class PolicyController:
    """The trained policy (50 Hz) with the whole-body or PD follower (every tick); see the module doc.

    ``policy``: a Policy, an ExportedPolicy, a checkpoint directory or a policy export file.
    ``follower``: ``"wbc"``, ``"pd"``, or a follower export file / ExportedFollower (its config is
    frozen, so ``follower_config``/``overrides`` must then be left out).
    ``follower_config``: the base FollowerConfig (default ``DEPLOYMENT_CONFIG``); ``overrides``: a
    mapping or a .toml/.json file of FollowerConfig fields over it (joint types allowed in
    ``joint_range``), validated against the robot's mechanical ranges.
    """

    def __init__(self, policy, follower: Any = "wbc", follower_config: FollowerConfig | None = None,
                 overrides=None, *, contact_source: str = "fused", pressure_threshold: float = 5.0,
                 pressure_scale: float = 2.0, friction_range=(0.1, 1.5), policy_dt: float | None = None,
                 name: str | None = None):
        from wbcl_jax.deploy.export import ExportedFollower

        self.model = robot_lib.load_model("flat")  # the robot's own model; terrain plays no part
        # The follower's terms need only the smooth dynamics: contacts and constraints off saves time.
        self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(
            mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        self.data = mujoco.MjData(self.model)
        self.spec = robot_lib.robot_spec(self.model)
        self.source = policy_source(policy)
        if contact_source not in CONTACT_SOURCES:
            raise ValueError(f"contact_source: must be one of {CONTACT_SOURCES}, got {contact_source!r}")
        lo, hi = friction_range
        if not 0 <= lo <= hi:
            raise ValueError(f"friction_range: must satisfy 0 <= lo <= hi, got {friction_range!r}")
        self.contact_source, self.friction_range = contact_source, (float(lo), float(hi))
        self.pressure_threshold, self.pressure_scale = float(pressure_threshold), float(pressure_scale)

        if isinstance(follower, (str, pathlib.Path)) and str(follower) not in ("wbc", "pd"):
            p = pathlib.Path(follower)
            if not p.is_file():
                raise ValueError(f"follower: expected 'wbc', 'pd' or a follower export file, got {follower!r}")
            follower = ExportedFollower.load(p)
        if isinstance(follower, ExportedFollower):
            if follower_config is not None or overrides is not None:
                raise ValueError("follower: an exported follower has its config frozen in; "
                                 "do not pass follower_config or overrides")
            self.kind = "wbc"
            self.follower = follower
            self.config = None
        else:
            cfg = follower_config if follower_config is not None else DEPLOYMENT_CONFIG
            gains = getattr(self.source, "trained_gains", None)
            if follower_config is None and gains is not None:  # T4 as in training (see trained_gains)
                cfg = dataclasses.replace(cfg, kp=gains[0], kd=gains[1])
            cfg = cfg.validate(self.spec)
            if overrides is not None:
                d = read_file(overrides) if isinstance(overrides, (str, pathlib.Path)) else overrides
                cfg = follower_config_from_dict(d, cfg.control_dt, self.spec, base=cfg)
            self.config = cfg
            self.kind = follower
            if follower == "wbc":
                self.follower = _LiveWBC(self.spec, cfg)
            elif follower == "pd":
                pd = PDFollower(self.spec)  # the training follower's gains (make_follower('pd'))
                self.follower = None
                self.pd_kp, self.pd_kd = float(pd.kp), float(pd.kd)
                rng = joint_limits(cfg, self.spec)
                self._target_lo, self._target_hi = rng[:, 0], rng[:, 1]
                self._tau_max = torque_limits(cfg, self.spec)
            else:
                raise ValueError(f"follower: expected 'wbc', 'pd' or a follower export file, got {follower!r}")
        self.control_dt = float(self.follower.control_dt if self.kind == "wbc" and self.config is None
                                else self.config.control_dt)
        self.policy_dt = float(policy_dt if policy_dt is not None else self.source.policy_dt)
        ratio = self.policy_dt / self.control_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"policy_dt {self.policy_dt} must be a whole multiple of the follower's "
                             f"control_dt {self.control_dt}")
        self.decimation = int(round(ratio))
        self.name = name or f"policy+{self.kind}"
        self.q0 = np.asarray(self.spec.default_pose, np.float64)
        self._warm = False
        self._reset_state()

    @classmethod
    def from_config(cls, policy, cfg: DeployConfig, follower=None) -> "PolicyController":
        """A controller set up as the deployment config says (``follower`` may name an export file)."""
        f = follower if follower is not None else cfg.follower
        exported = not (isinstance(f, str) and f in ("wbc", "pd"))
        return cls(policy, f, None if exported else cfg.follower_config, contact_source=cfg.contact_source,
                   pressure_threshold=cfg.pressure_threshold, pressure_scale=cfg.pressure_scale,
                   friction_range=cfg.friction_range, policy_dt=cfg.policy_dt)

    # ------------------------------------------------------------------ state
    def _reset_state(self):
        self._history = None
        self._last_action = np.zeros(18)
        self._target = self.q0.copy()
        self._e_hat = np.zeros(10)
        self._ticks = 0
        self._fstate = self.follower.init_state() if self.kind == "wbc" else None
        self._log: dict[str, list] = {k: [] for k in (
            "policy_tick", "policy_time", "follower_time", "tick_cpu_time", "target", "e_hat", "contact_used",
            "friction_used", "follower_status", "follower_iterations", "follower_fallback")}

    def reset(self, sensors: Sensors) -> None:
        if not self._warm:  # compile now, not inside the first timed tick
            self._warmup(sensors)
            self._warm = True
        self._reset_state()

    def _warmup(self, sensors: Sensors):
        k1 = self.source.history_length + 1
        o = np.zeros(64, np.float32)
        self.source.act(o, np.zeros((k1, 64), np.float32))
        if self.kind == "wbc":
            self._e_hat = np.zeros(10)
            self._follow(sensors, self.q0, np.ones(6), 1.0)

    # ------------------------------------------------------------------ observation (HexapodEnv._obs_state)
    def observation(self, s: Sensors, command) -> np.ndarray:
        return np.concatenate([s.imu_quat, s.imu_gyro, np.asarray(command, np.float64), s.q - self.q0, s.qd,
                               self._last_action]).astype(np.float32)

    def _policy_tick(self, s: Sensors, command):
        o = self.observation(s, command)
        if self._history is None:  # the env's reset: the first observation repeated k+1 times
            self._history = np.tile(o, (self.source.history_length + 1, 1))
        else:
            self._history = np.concatenate([self._history[1:], o[None]], axis=0)
        action, e_hat = self.source.act(o, self._history)
        action = np.clip(np.asarray(action, np.float64), -ACTION_CLIP, ACTION_CLIP)
        self._last_action = action
        self._target = self.q0 + self.source.action_scale * action
        self._e_hat = np.asarray(e_hat, np.float64)

    # ------------------------------------------------------------------ follower tick
    def _follow(self, s: Sensors, target, contact, friction):
        m, d, spec = self.model, self.data, self.spec
        quat = np.asarray(s.imu_quat, np.float64)
        rot = _quat_to_mat(quat)
        d.qpos[0:3] = (0.0, 0.0, 0.5)  # the terms do not depend on where the robot is
        d.qpos[3:7] = quat
        d.qpos[spec.qpos_adr] = s.q
        d.qvel[0:3] = rot @ self._e_hat[0:3]  # estimated body-frame velocity -> MuJoCo's world-frame qvel
        d.qvel[3:6] = s.imu_gyro
        d.qvel[spec.dof_adr] = s.qd
        terms = dynamics.terms_mujoco(m, d, spec)
        n = 18
        tau, info, self._fstate = self.follower.step(terms, target, np.full(n, self.follower.kp),
                                                     np.full(n, self.follower.kd), contact, friction, self._fstate)
        return tau, info

    def __call__(self, sensors: Sensors, command) -> np.ndarray:
        t0 = time.perf_counter()
        c0 = time.process_time()  # CPU time too: on a shared machine wall time mostly measures the others
        policy_tick = self._ticks % self.decimation == 0
        if policy_tick:
            self._policy_tick(sensors, command)
        t1 = time.perf_counter()
        contact = fuse_contacts(self._e_hat[3:9], sensors.foot_pressure, self.contact_source,
                                self.pressure_threshold, self.pressure_scale)
        lo, hi = self.friction_range
        friction = min(max(float(self._e_hat[9]), lo), hi)
        if self.kind == "wbc":
            tau, info = self._follow(sensors, self._target, contact, friction)
        else:
            target = np.clip(self._target, self._target_lo, self._target_hi)
            tau = pd_torques(self.pd_kp, self.pd_kd, target, sensors, self._tau_max)
            info = {"mu": friction, "status": 0, "iterations": 0, "fallback": False}
        t2 = time.perf_counter()
        c2 = time.process_time()
        self._ticks += 1
        L = self._log
        L["policy_tick"].append(policy_tick)
        L["policy_time"].append(t1 - t0 if policy_tick else 0.0)
        L["follower_time"].append(t2 - t1)
        L["tick_cpu_time"].append(c2 - c0)
        L["target"].append(self._target.copy())
        L["e_hat"].append(self._e_hat.copy())
        L["contact_used"].append(contact)
        L["friction_used"].append(info["mu"])
        L["follower_status"].append(info["status"])
        L["follower_iterations"].append(info["iterations"])
        L["follower_fallback"].append(info["fallback"])
        return tau

    def episode_info(self) -> dict[str, np.ndarray]:
        out = {k: np.asarray(v) for k, v in self._log.items()}
        out["policy_tick"] = out["policy_tick"].astype(bool)
        out["follower_fallback"] = out["follower_fallback"].astype(bool)
        return out


def pd_torques(kp, kd, target, sensors: Sensors, tau_max) -> np.ndarray:
    """The PD follower's law (follower/pd.py) in numpy: a jitted call per 2 ms tick would cost more
    than the arithmetic."""
    return np.clip(kp * (target - sensors.q) - kd * sensors.qd, -tau_max, tau_max)


@dataclasses.dataclass
class StandController:
    """Holds the default pose with the PD follower's law and gains (no policy): a plant/loop baseline."""

    kp: float = robot_lib.JOINT_KP
    kd: float = robot_lib.JOINT_KD
    name: str = "stand_pd"
    control_dt: float | None = None

    def __post_init__(self):
        spec = robot_lib.robot_spec(robot_lib.load_model("flat"))
        self.q0 = np.asarray(spec.default_pose, np.float64)
        self.tau_max = np.asarray(spec.torque_limit, np.float64)

    def reset(self, sensors: Sensors) -> None:
        pass

    def __call__(self, sensors: Sensors, command) -> np.ndarray:
        return pd_torques(self.kp, self.kd, self.q0, sensors, self.tau_max)


__all__ = ["PolicyController", "StandController", "CheckpointPolicy", "ConstantPolicy", "policy_source",
           "fuse_contacts"]
