"""Deployment configuration: one TOML/JSON file read at start-up, validated field by field.

Everything a user changes on the robot lives here: the scene and command (in simulation), the
rates, which follower, how contacts and friction reach it, sensor noise, and the whole-body
follower's overrides (``[follower_config]``, the fields of
:class:`wbcl_jax.follower.config.FollowerConfig` over the deployment stack: fixed friction, joint
ranges, soil preset, task stack / priorities, torque cap). Example (experiments/deploy/)::

    scene = "flat"
    duration = 5.0
    command = [0.3, 0.0, 0.0]
    follower = "wbc"
    contact_source = "fused"
    [follower_config]
    fixed_friction = 0.4
    soil = "dry_sand"
    stack = [["T1", "T2", "T3"], ["T4"], ["T5", "T6"], ["T7"]]
    [follower_config.joint_range]   # a joint name, or a joint type (HAA, HFE, KFE) for all six legs
    KFE = [0.3, 2.0]
    RF_KFE = [0.4, 1.8]             # a joint's own entry wins over its type's
    [noise]
    gyro = 0.01

An unknown key, a bad value, a negative friction or a joint range outside the mechanical range
raises ``ValueError`` naming the field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import tomllib
from typing import Any, Mapping

from wbcl_jax import robot as robot_lib
from wbcl_jax.deploy.sensors import SensorNoise
from wbcl_jax.follower.config import DEPLOYMENT_CONFIG, FollowerConfig
from wbcl_jax.follower.config import config_from_dict as _follower_from_dict

FOLLOWERS = ("wbc", "pd")
CONTACT_SOURCES = ("estimator", "pressure", "fused")


@dataclasses.dataclass(frozen=True)
class DeployConfig:
    scene: str = "flat"
    duration: float = 10.0  # s of simulated time
    command: tuple[float, float, float] = (0.5, 0.0, 0.0)  # vx [m/s], vy [m/s], yaw rate [rad/s]
    seed: int = 0  # sensor noise
    control_dt: float = 0.002  # follower tick [s] (500 Hz)
    policy_dt: float | None = None  # policy period [s]; None: the rate the policy was trained at (50 Hz)
    plant_dt: float = 0.001  # MuJoCo step of the plant [s]; see loop.py for why 1 ms
    plant_iterations: int | None = None  # plant constraint-solver iterations; None keeps the MJCF's
    plant_noslip_iterations: int | None = None  # plant's noslip iterations (no friction creep); None: the MJCF's 0
    plant_impratio: float | None = None  # plant's friction impedance ratio (less creep); None: the MJCF's 1
    follower: str = "wbc"  # 'wbc' (the paper's deployment stack) or 'pd' (the policy's training PD gains)
    follower_config: FollowerConfig = DEPLOYMENT_CONFIG
    # Stance for the follower: the estimator's contact probabilities, the foot pressure sensors, or
    # both fused (log-odds sum; see controllers.fuse_contacts).
    contact_source: str = "fused"
    pressure_threshold: float = 5.0  # N: foot pressure at which the pressure evidence is neutral
    pressure_scale: float = 2.0  # N: pressure change per unit of log-odds
    friction_range: tuple[float, float] = (0.1, 1.5)  # the friction estimate is clipped to this
    noise: SensorNoise = SensorNoise()
    realtime: bool = False
    fall_tilt_deg: float = 60.0
    stop_on_fall: bool = True
    # s of a joint PD stand before the controller takes over (loop.PlantOptions.stand_time): the
    # robot then starts standing on loaded feet, as after a real robot's stand-up routine; 0: it
    # starts at the env's spawn, feet 5 mm above the ground.
    stand_time: float = 0.0

    def __post_init__(self):
        _validate(self)

    def plant_options(self):
        from wbcl_jax.deploy.loop import PlantOptions

        return PlantOptions(plant_dt=self.plant_dt, iterations=self.plant_iterations,
                            noslip_iterations=self.plant_noslip_iterations, impratio=self.plant_impratio,
                            fall_tilt_deg=self.fall_tilt_deg, stop_on_fall=self.stop_on_fall,
                            stand_time=self.stand_time)


def _err(field, msg):
    raise ValueError(f"deploy config field {field!r}: {msg}")


def _pos(c, f):
    v = getattr(c, f)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        _err(f, f"must be a positive number, got {v!r}")


def _validate(c: DeployConfig):
    if c.scene not in robot_lib.SCENES and not (isinstance(c.scene, str) and c.scene.endswith(".xml")):
        _err("scene", f"unknown scene {c.scene!r}; known: {sorted(robot_lib.SCENES)} or a path to an .xml file")
    for f in ("duration", "control_dt", "plant_dt", "pressure_threshold", "pressure_scale"):
        _pos(c, f)
    if c.policy_dt is not None:
        _pos(c, "policy_dt")
        k = c.policy_dt / c.control_dt
        if abs(k - round(k)) > 1e-6 or round(k) < 1:
            _err("policy_dt", f"{c.policy_dt} must be a whole multiple of control_dt {c.control_dt}")
    k = c.control_dt / c.plant_dt
    if abs(k - round(k)) > 1e-6 or round(k) < 1:
        _err("plant_dt", f"{c.plant_dt} must divide control_dt {c.control_dt}")
    if len(c.command) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in c.command):
        _err("command", f"must be 3 finite numbers (vx, vy, yaw rate), got {c.command!r}")
    if not isinstance(c.seed, int) or isinstance(c.seed, bool):
        _err("seed", f"must be an integer, got {c.seed!r}")
    if (isinstance(c.stand_time, bool) or not isinstance(c.stand_time, (int, float))
            or not math.isfinite(c.stand_time) or c.stand_time < 0):
        _err("stand_time", f"must be a number of seconds >= 0, got {c.stand_time!r}")
    if c.plant_iterations is not None and (not isinstance(c.plant_iterations, int) or c.plant_iterations < 1):
        _err("plant_iterations", f"must be an integer >= 1, got {c.plant_iterations!r}")
    if c.plant_noslip_iterations is not None and (not isinstance(c.plant_noslip_iterations, int)
                                                  or isinstance(c.plant_noslip_iterations, bool)
                                                  or c.plant_noslip_iterations < 0):
        _err("plant_noslip_iterations", f"must be an integer >= 0, got {c.plant_noslip_iterations!r}")
    if c.plant_impratio is not None and (isinstance(c.plant_impratio, bool) or not isinstance(c.plant_impratio, (int, float))
                                         or not (math.isfinite(c.plant_impratio) and c.plant_impratio > 0)):
        _err("plant_impratio", f"must be a positive number, got {c.plant_impratio!r}")
    if c.follower not in FOLLOWERS:
        _err("follower", f"must be one of {FOLLOWERS}, got {c.follower!r}")
    if c.contact_source not in CONTACT_SOURCES:
        _err("contact_source", f"must be one of {CONTACT_SOURCES}, got {c.contact_source!r}")
    lo_hi = c.friction_range
    if (len(lo_hi) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in lo_hi)
            or not 0 <= lo_hi[0] <= lo_hi[1]):
        _err("friction_range", f"must be [lo, hi] with 0 <= lo <= hi, got {lo_hi!r}")
    if not isinstance(c.follower_config, FollowerConfig):
        _err("follower_config", f"must be a FollowerConfig, got {type(c.follower_config).__name__}")
    if abs(c.follower_config.control_dt - c.control_dt) > 1e-12:
        _err("follower_config.control_dt", f"{c.follower_config.control_dt} differs from control_dt {c.control_dt}: "
                                           "the follower runs at the deployment tick (set control_dt only)")
    if not 0 < c.fall_tilt_deg <= 180:
        _err("fall_tilt_deg", f"must be in (0, 180], got {c.fall_tilt_deg!r}")
    if not isinstance(c.noise, SensorNoise):
        _err("noise", f"must be a SensorNoise, got {type(c.noise).__name__}")


def expand_joint_range(ranges: Mapping[str, Any]) -> dict[str, Any]:
    """Joint-type keys (HAA, HFE, KFE) become the six joints of that type; a joint's own key wins."""
    if not isinstance(ranges, Mapping):
        _err("follower_config.joint_range", f"must be a table of joint -> [lo, hi], got {ranges!r}")
    out: dict[str, Any] = {}
    for kind in robot_lib.JOINT_KINDS:
        if kind in ranges:
            for leg in robot_lib.LEGS:
                out[f"{leg}_{kind}"] = ranges[kind]
    for k, v in ranges.items():
        if k in robot_lib.JOINT_KINDS:
            continue
        if k not in robot_lib.JOINT_NAMES:
            _err("follower_config.joint_range", f"unknown joint or joint type {k!r}; joints are "
                                                f"{robot_lib.JOINT_NAMES[:3]}..., types {robot_lib.JOINT_KINDS}")
        out[k] = v
    return out


def follower_config_from_dict(d: Mapping[str, Any], control_dt: float = 0.002, spec=None,
                              base: FollowerConfig = DEPLOYMENT_CONFIG) -> FollowerConfig:
    """FollowerConfig overrides over the deployment stack (joint types expanded), validated against ``spec``."""
    if not isinstance(d, Mapping):
        _err("follower_config", f"must be a table, got {d!r}")
    d = dict(d)
    if "control_dt" in d:
        _err("follower_config.control_dt", "set the top-level control_dt instead (the follower runs at the tick rate)")
    if "joint_range" in d:
        d["joint_range"] = expand_joint_range(d["joint_range"])
    base = dataclasses.replace(base, control_dt=control_dt)
    try:
        return _follower_from_dict(d, base, spec)
    except ValueError as e:
        raise ValueError(f"deploy config [follower_config]: {e}") from e


_TUPLES = ("command", "friction_range")


def config_from_dict(d: Mapping[str, Any], base: DeployConfig = DeployConfig(), spec=None) -> DeployConfig:
    """A DeployConfig from a mapping of overrides (e.g. a parsed TOML/JSON file)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"deploy config: top level must be a table/object, got {type(d).__name__}")
    fields = {f.name for f in dataclasses.fields(DeployConfig)}
    kw: dict[str, Any] = {}
    for k, v in d.items():
        if k not in fields:
            _err(k, f"unknown key; known: {sorted(fields)}")
        if k in _TUPLES:
            if not isinstance(v, (list, tuple)):
                _err(k, f"must be a list, got {v!r}")
            v = tuple(float(x) if isinstance(x, int) and not isinstance(x, bool) else x for x in v)
        elif k == "noise":
            if not isinstance(v, Mapping):
                _err("noise", f"must be a table of standard deviations, got {v!r}")
            known = {f.name for f in dataclasses.fields(SensorNoise)}
            for nk in v:
                if nk not in known:
                    _err(f"noise.{nk}", f"unknown key; known: {sorted(known)}")
            v = SensorNoise(**{nk: float(x) if isinstance(x, int) and not isinstance(x, bool) else x
                               for nk, x in v.items()})
        elif k == "follower_config":
            continue  # below, once control_dt is known
        elif k in ("duration", "control_dt", "policy_dt", "plant_dt", "pressure_threshold", "pressure_scale",
                   "fall_tilt_deg", "stand_time") and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        kw[k] = v
    control_dt = kw.get("control_dt", base.control_dt)
    if spec is None:
        spec = robot_lib.robot_spec(robot_lib.load_model("flat"))  # the robot's mechanical ranges
    if "follower_config" in d:
        kw["follower_config"] = follower_config_from_dict(d["follower_config"], control_dt, spec)
    elif abs(base.follower_config.control_dt - control_dt) > 1e-12:
        kw["follower_config"] = dataclasses.replace(base.follower_config, control_dt=control_dt)
    return dataclasses.replace(base, **kw)


def read_file(path) -> dict:
    p = pathlib.Path(path)
    if not p.is_file():
        raise ValueError(f"deploy config {p}: no such file")
    try:
        if p.suffix == ".json":
            d = json.loads(p.read_text())
        elif p.suffix == ".toml":
            d = tomllib.loads(p.read_text())
        else:
            raise ValueError(f"deploy config {p}: use a .toml or .json file")
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"deploy config {p}: cannot parse ({e})") from e
    if not isinstance(d, dict):
        raise ValueError(f"deploy config {p}: top level must be a table/object")
    return d


def load_deploy_config(path, base: DeployConfig = DeployConfig(), spec=None) -> DeployConfig:
    """Reads and validates a deployment config file (.toml or .json)."""
    p = pathlib.Path(path)
    try:
        return config_from_dict(read_file(p), base, spec)
    except ValueError as e:
        msg = str(e)
        raise ValueError(msg if msg.startswith(f"deploy config {p}") else f"{p}: {msg}") from e


def to_dict(c: DeployConfig) -> dict:
    """JSON-friendly view (for logs and exports)."""
    return json.loads(json.dumps(dataclasses.asdict(c), default=str))


__all__ = ["DeployConfig", "load_deploy_config", "config_from_dict", "follower_config_from_dict",
           "expand_joint_range", "to_dict", "FOLLOWERS", "CONTACT_SOURCES"]
