"""The robot as data: names, limits and default pose, read from the MJCF (one source of truth)."""

from __future__ import annotations

import dataclasses
import pathlib

import mujoco
import numpy as np

ROBOTS_DIR = pathlib.Path(__file__).resolve().parents[1] / "robots"
LEGS = ("RF", "RM", "RB", "LF", "LM", "LB")
JOINT_KINDS = ("HAA", "HFE", "KFE")
JOINT_NAMES = tuple(f"{leg}_{k}" for leg in LEGS for k in JOINT_KINDS)
# Joint PD gains of the PD follower (the E2E/RMA baseline's training default), the follower's torque
# hold and fallback, the MPC+WBC baseline's joint PD and the deploy plant's stand: one place.
JOINT_KP = 80.0  # N m/rad
JOINT_KD = 2.0  # N m s/rad
SCENES = {
    "flat": "scene_flat.xml",
    "low_friction": "scene_low_friction.xml",
    "slope": "scene_slope.xml",
    "stairs": "scene_stairs.xml",
    "rough": "scene_rough.xml",
    "terrain_grid": "scene_terrain_grid.xml",
}


class RobotModelError(ValueError):
    """The MJCF does not describe the robot this package expects."""


def scene_path(scene: str, robot: str = "elspider_air") -> pathlib.Path:
    if scene not in SCENES:
        p = pathlib.Path(scene)
        if p.suffix == ".xml" and p.exists():
            return p
        raise ValueError(f"unknown scene {scene!r}; known: {sorted(SCENES)} or a path to an .xml file")
    return ROBOTS_DIR / robot / SCENES[scene]


def load_model(scene: str = "flat") -> mujoco.MjModel:
    """The compiled scene; a ``terrain_grid`` heightfield declared without a file gets its heights here."""
    path = scene_path(scene)
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as e:  # mujoco raises ValueError with the parser's message
        raise RobotModelError(f"could not load MJCF {path}: {e}") from e
    fill_terrain_grid(model)
    return model


def fill_terrain_grid(model: mujoco.MjModel) -> None:
    """Writes wbcl_jax.terrain_grid's heights into an all-zero heightfield named ``terrain_grid``.

    The grid is generated rather than stored (22 MB at the stairs' 2 cm resolution; terrain_grid.py).
    A heightfield with data (from a file) is left as it is; a shape other than the generator's is an error.
    """
    h = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_HFIELD, "terrain_grid")
    if h < 0:
        return
    adr, nrow, ncol = int(model.hfield_adr[h]), int(model.hfield_nrow[h]), int(model.hfield_ncol[h])
    data = model.hfield_data[adr:adr + nrow * ncol]
    if np.any(data != 0):
        return
    from wbcl_jax.terrain_grid import training_grid

    z = training_grid()
    if z.shape != (nrow, ncol):
        raise RobotModelError(f"heightfield 'terrain_grid' is {nrow} x {ncol} samples; the generator "
                              f"(wbcl_jax.terrain_grid) makes {z.shape[0]} x {z.shape[1]}: rebuild the scene "
                              "(python robots/elspider_air/build.py)")
    zmax = float(model.hfield_size[h, 2])
    if abs(float(z.max()) - zmax) > 1e-5 * max(zmax, 1.0):
        raise RobotModelError(f"heightfield 'terrain_grid' declares a height of {zmax} m, the generator "
                              f"{float(z.max())} m: rebuild the scene (python robots/elspider_air/build.py)")
    model.hfield_data[adr:adr + nrow * ncol] = (z / zmax).ravel()  # MuJoCo's elevation = data * size[2]


def numeric(model: mujoco.MjModel, name: str) -> np.ndarray | None:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if i < 0:
        return None
    adr, n = model.numeric_adr[i], model.numeric_size[i]
    return np.array(model.numeric_data[adr:adr + n])


def text(model: mujoco.MjModel, name: str) -> str | None:
    """A custom text element's data (e.g. the terrain grid's type names), None if absent."""
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXT, name)
    if i < 0:
        return None
    adr, n = model.text_adr[i], model.text_size[i]
    return bytes(model.text_data[adr:adr + n]).split(b"\0", 1)[0].decode()


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """Indices and limits of the hexapod in a compiled model. Arrays are numpy (static)."""

    joint_names: tuple[str, ...]
    qpos_adr: np.ndarray  # (18,) index into qpos of each joint
    dof_adr: np.ndarray  # (18,) index into qvel of each joint
    actuator_ids: np.ndarray  # (18,) actuator of each joint, in joint order
    joint_range: np.ndarray  # (18, 2) mechanical limits [rad]
    torque_limit: np.ndarray  # (18,) [N m]
    velocity_limit: np.ndarray  # (18,) [rad/s]
    default_pose: np.ndarray  # (18,)
    foot_site_ids: np.ndarray  # (6,)
    foot_geom_ids: np.ndarray  # (6,)
    foot_body_ids: np.ndarray  # (6,)
    foot_radius: float
    trunk_body_id: int
    trunk_collision_geom_id: int
    imu_site_id: int
    terrain_geom_id: int
    total_mass: float

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_feet(self) -> int:
        return len(self.foot_site_ids)

    def key(self) -> tuple:
        """A hashable value equal for specs with equal fields (the arrays by dtype, shape and
        bytes): the key under which compiled programs built from this spec are cached."""
        def frozen(v):
            if isinstance(v, np.ndarray):
                return (v.dtype.str, v.shape, v.tobytes())
            return v
        return tuple(frozen(getattr(self, f.name)) for f in dataclasses.fields(self))


def robot_spec(model: mujoco.MjModel) -> RobotSpec:
    """Validates ``model`` and returns its spec; raises RobotModelError naming what is missing."""

    def need(obj, name):
        i = mujoco.mj_name2id(model, obj, name)
        if i < 0:
            raise RobotModelError(f"MJCF has no {obj.name[6:].lower()} named {name!r}")
        return i

    jids = np.array([need(mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES])
    for n, j in zip(JOINT_NAMES, jids):
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise RobotModelError(f"joint {n!r} must be a hinge (revolute) joint")
        if not model.jnt_limited[j]:
            raise RobotModelError(f"joint {n!r} must have a range (mechanical limits)")
    if model.nq != 7 + 18 or model.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE:
        raise RobotModelError(f"expected a free joint first and 18 hinges (nq=25), got nq={model.nq}")
    act = np.full(18, -1)
    for a in range(model.nu):
        if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
            idx = np.nonzero(jids == model.actuator_trnid[a, 0])[0]
            if idx.size:
                act[idx[0]] = a
    if (act < 0).any():
        raise RobotModelError(f"joints without a motor: {[JOINT_NAMES[i] for i in np.nonzero(act < 0)[0]]}")
    vel = numeric(model, "joint_velocity_limit")
    pose = numeric(model, "default_joint_pose")
    radius = numeric(model, "foot_radius")
    torque = np.abs(model.actuator_ctrlrange[act]).min(axis=1)
    return RobotSpec(
        joint_names=JOINT_NAMES,
        qpos_adr=model.jnt_qposadr[jids].copy(),
        dof_adr=model.jnt_dofadr[jids].copy(),
        actuator_ids=act,
        joint_range=model.jnt_range[jids].copy(),
        torque_limit=torque,
        velocity_limit=np.full(18, float(vel[0]) if vel is not None else 21.0),
        default_pose=pose if pose is not None and pose.size == 18 else np.zeros(18),
        foot_site_ids=np.array([need(mujoco.mjtObj.mjOBJ_SITE, f"{leg}_foot") for leg in LEGS]),
        foot_geom_ids=np.array([need(mujoco.mjtObj.mjOBJ_GEOM, f"{leg}_foot") for leg in LEGS]),
        foot_body_ids=np.array([need(mujoco.mjtObj.mjOBJ_BODY, f"{leg}_FOOT") for leg in LEGS]),
        foot_radius=float(radius[0]) if radius is not None else 0.02,
        trunk_body_id=need(mujoco.mjtObj.mjOBJ_BODY, "trunk"),
        trunk_collision_geom_id=need(mujoco.mjtObj.mjOBJ_GEOM, "trunk_collision"),
        imu_site_id=need(mujoco.mjtObj.mjOBJ_SITE, "imu"),
        terrain_geom_id=need(mujoco.mjtObj.mjOBJ_GEOM, "terrain"),
        total_mass=float(model.body_mass.sum()),
    )
