"""Writes the Elspider-Air MJCF and its scenes from this file's tables.

The numbers (frames, axes, ranges, masses, inertias) are those of the public Elspider-Air
description (MIT, see docs/design.md); the geometry is ours and made of primitives, since the
description's meshes are not public. Run ``python robots/elspider_air/build.py`` after editing.
Outputs: elspider_air.xml (robot), scene_*.xml, and the heightfield .bin files they use.
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))  # the repository, for wbcl_jax
from wbcl_jax.terrain_grid import GRID_LEVELS, GRID_RES, GRID_TILE, GRID_TYPES, training_grid  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent

LEGS = ("RF", "RM", "RB", "LF", "LM", "LB")
PI = 3.1416  # the description writes pi this way; kept so the frames are the same

# Joint frames: (xyz in parent, rpy in parent, URDF fixed-axis convention).
HAA_POS = {
    "RF": (0.3, -0.08, 0.011), "RM": (0.0, -0.14, 0.011), "RB": (-0.3, -0.08, 0.011),
    "LF": (0.3, 0.08, 0.011), "LM": (0.0, 0.14, 0.011), "LB": (-0.3, 0.08, 0.011),
}
HAA_RPY = {leg: ((0.0, 0.0, 0.0) if leg[0] == "R" else (-PI, 0.0, 0.0)) for leg in LEGS}
HFE_POS = {
    "RF": (0.0355, -0.14999, -0.045056), "RM": (0.0355, -0.14999, -0.045056),
    "RB": (-0.0355, -0.14999, -0.045056), "LF": (0.0355, -0.14999, 0.045056),
    "LM": (0.0355, -0.14999, 0.045056), "LB": (-0.0355, -0.14999, 0.045056),
}
HFE_RPY = {leg: ((PI, -1.5708, 0.0) if leg[0] == "R" else (PI, 1.5708, 0.0)) for leg in LEGS}
KFE_POS = {leg: (0.13, 0.0, 0.0) for leg in LEGS}
KFE_RPY = {
    "RF": (PI, 0.0, 1.5708), "RM": (PI, 0.0, 1.5708), "RB": (PI, 0.0, 1.5708),
    "LF": (-PI, 0.0, 1.5708), "LM": (-PI, 0.0, 1.5708), "LB": (PI, 0.0, 1.5708),
}
FOOT_POS = {
    "RF": (0.0, -0.232, -0.018), "RM": (0.0, -0.232, -0.018), "RB": (0.0, -0.232, 0.018),
    "LF": (0.0, -0.232, 0.018), "LM": (0.0, -0.232, 0.018), "LB": (0.0, -0.232, -0.018),
}
RANGES = {"HAA": (-0.785, 0.785), "HFE": (-0.5233, 3.14), "KFE": (-0.6978, 3.925)}
TORQUE_LIMIT = 33.5  # N m, the description's effort limit
VELOCITY_LIMIT = 21.0  # rad/s
FOOT_RADIUS = 0.02
DEFAULT_POSE = {"HAA": 0.0, "HFE": 0.6, "KFE": 0.6}  # published training default
# Reflected rotor inertia of a 9.1:1 A1-type drive (~1.1e-4 kg m^2 * 9.1^2); the description has none.
ARMATURE = 0.01

# Inertials: (com xyz, mass, (ixx, iyy, izz, ixy, ixz, iyz)) in the link frame.
TRUNK = ((0.00000732, 0.0, 0.02428745), 15.8991,
         (0.0926086, 0.47054913, 0.53896766, -1.892e-05, 1.58e-06, 0.0))
HIP_M, THIGH_M, SHANK_M, FOOT_M = 1.20924153, 0.92523512, 0.28148664, 0.01901289
HIP_DIAG, THIGH_DIAG, SHANK_DIAG = (0.00506259, 0.00134204, 0.00448477), (0.0006569, 0.00209449, 0.00237655), (0.00256638, 9.216e-05, 0.00258818)
# Per-leg sign patterns of (com x, com z) and of the off-diagonal terms (ixy, ixz, iyz).
HIP_SIGNS = {"RF": (-1, -1, (-1, -1, -1)), "RM": (-1, -1, (-1, -1, -1)), "RB": (1, -1, (1, 1, -1)),
             "LF": (-1, 1, (-1, 1, 1)), "LM": (-1, 1, (-1, 1, 1)), "LB": (1, 1, (1, -1, 1))}
THIGH_ZS = {"RF": 1, "RM": 1, "RB": -1, "LF": -1, "LM": -1, "LB": 1}  # sign of -com z, ixz, iyz flip
SHANK_ZS = {"RF": -1, "RM": -1, "RB": 1, "LF": 1, "LM": 1, "LB": -1}
FOOT_INERTIA = (3.96e-06, 5.73e-06, 3.96e-06, 0.0, 0.0, 0.0)


def rpy_to_quat(rpy) -> np.ndarray:
    """URDF rpy (fixed axes X, Y, Z) as a MuJoCo quaternion (w, x, y, z)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r / 2), np.sin(r / 2), np.cos(p / 2), np.sin(p / 2), np.cos(y / 2), np.sin(y / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def _v(x) -> str:
    return " ".join(f"{float(a):.9g}" for a in x)


def _inertial(pos, mass, full) -> str:
    return f'<inertial pos="{_v(pos)}" mass="{mass:.9g}" fullinertia="{_v(full)}"/>'


def leg_inertials(leg):
    hx, hz, (sxy, sxz, syz) = HIP_SIGNS[leg]
    hip = ((hx * 0.01146909, -0.12306389, hz * 0.03643601), HIP_M,
           (*HIP_DIAG, sxy * 0.00037922, sxz * 0.00012353, syz * 0.00101741))
    t = THIGH_ZS[leg]
    thigh = ((0.11424797, -0.00005753, -t * 0.01976803), THIGH_M, (*THIGH_DIAG, 1.48e-06, t * 0.0001226, t * 1.58e-06))
    s = SHANK_ZS[leg]
    shank = ((0.0, -0.07024046, s * 0.00923673), SHANK_M, (*SHANK_DIAG, 0.0, 0.0, s * 0.00017328))
    foot = ((0.0, -0.0070918, 0.0), FOOT_M, FOOT_INERTIA)
    return hip, thigh, shank, foot


def robot_xml() -> str:
    legs = []
    for leg in LEGS:
        hip, thigh, shank, foot = leg_inertials(leg)
        q = lambda rpy: _v(rpy_to_quat(rpy))  # noqa: E731
        legs.append(f"""
      <body name="{leg}_HIP" pos="{_v(HAA_POS[leg])}" quat="{q(HAA_RPY[leg])}">
        {_inertial(*hip)}
        <joint name="{leg}_HAA" class="haa"/>
        <geom class="link" type="capsule" size="0.03" fromto="0 0 0 {_v(HFE_POS[leg])}"/>
        <body name="{leg}_THIGH" pos="{_v(HFE_POS[leg])}" quat="{q(HFE_RPY[leg])}">
          {_inertial(*thigh)}
          <joint name="{leg}_HFE" class="hfe"/>
          <geom class="link" type="capsule" size="0.025" fromto="0 0 0 0.13 0 0"/>
          <body name="{leg}_SHANK" pos="{_v(KFE_POS[leg])}" quat="{q(KFE_RPY[leg])}">
            {_inertial(*shank)}
            <joint name="{leg}_KFE" class="kfe"/>
            <geom class="link" type="capsule" size="0.015" fromto="0 0 0 {_v(FOOT_POS[leg])}"/>
            <body name="{leg}_FOOT" pos="{_v(FOOT_POS[leg])}">
              {_inertial(*foot)}
              <geom name="{leg}_foot" class="foot"/>
              <site name="{leg}_foot" size="0.005"/>
            </body>
          </body>
        </body>
      </body>""")
    motors = "\n".join(
        f'    <motor name="{leg}_{j}" joint="{leg}_{j}" ctrlrange="-{TORQUE_LIMIT} {TORQUE_LIMIT}"/>'
        for leg in LEGS for j in ("HAA", "HFE", "KFE"))
    default_pose = " ".join(str(DEFAULT_POSE[j]) for _ in LEGS for j in ("HAA", "HFE", "KFE"))
    return f"""<!-- Elspider-Air hexapod, generated by build.py: edit that file, not this one. -->
<mujoco model="elspider_air">
  <compiler angle="radian" autolimits="true"/>
  <custom>
    <numeric name="joint_velocity_limit" data="{VELOCITY_LIMIT}"/>
    <numeric name="default_joint_pose" data="{default_pose}"/>
    <numeric name="foot_radius" data="{FOOT_RADIUS}"/>
  </custom>
  <default>
    <default class="elspider">
      <joint type="hinge" axis="0 0 1" armature="{ARMATURE}" damping="0"/>
      <geom contype="0" conaffinity="0" group="1" rgba="0.35 0.37 0.4 1"/>
      <default class="haa"><joint range="{_v(RANGES['HAA'])}"/></default>
      <default class="hfe"><joint range="{_v(RANGES['HFE'])}"/></default>
      <default class="kfe"><joint range="{_v(RANGES['KFE'])}"/></default>
      <default class="link"><geom group="1"/></default>
      <!-- Feet collide only through explicit <pair>s declared by each scene. -->
      <default class="foot"><geom type="sphere" size="{FOOT_RADIUS}" group="2" rgba="0.1 0.1 0.1 1"/></default>
      <!-- Group 3: trunk collision volume, checked against the terrain for termination. -->
      <default class="trunk_collision"><geom type="box" group="3" rgba="0.8 0.2 0.2 0.2"/></default>
    </default>
  </default>
  <worldbody>
    <body name="trunk" pos="0 0 0.25" childclass="elspider">
      <freejoint name="root"/>
      {_inertial(*TRUNK)}
      <geom name="trunk_visual" type="box" size="0.33 0.11 0.045" pos="0 0 0.02"/>
      <geom name="trunk_collision" class="trunk_collision" size="0.34 0.12 0.05" pos="0 0 0.02"/>
      <site name="imu" size="0.01"/>{''.join(legs)}
    </body>
  </worldbody>
  <actuator>
{motors}
  </actuator>
  <sensor>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
  </sensor>
</mujoco>
"""


# ---------------------------------------------------------------- scenes
def _save_hfield(name: str, z: np.ndarray) -> str:
    """MuJoCo's binary heightfield: int32 nrow, int32 ncol, float32 data (row-major, y rows)."""
    path = HERE / f"{name}.bin"
    with open(path, "wb") as fh:
        np.array(z.shape, dtype=np.int32).tofile(fh)
        zn = z / max(float(z.max()), 1e-9)
        zn.astype(np.float32).tofile(fh)
    return path.name


def _scene(name: str, floor: str, assets: str = "", friction: float = 1.0, custom: str = "") -> str:
    pairs = "\n".join(
        f'    <pair geom1="{leg}_foot" geom2="terrain" condim="3" friction="{friction} {friction} 0.005 0.0001 0.0001"/>'
        for leg in LEGS)
    return f"""<!-- Scene '{name}' for Elspider-Air, generated by build.py. -->
<mujoco model="elspider_air_{name}">
  <include file="elspider_air.xml"/>{custom}
  <option timestep="0.005" iterations="1" ls_iterations="5" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <visual><headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/><global offwidth="640" offheight="480"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.35 0.4 0.45" width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.05"/>{assets}
  </asset>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    {floor}
  </worldbody>
  <contact>
{pairs}
  </contact>
</mujoco>
"""


def _hfield_scene(name: str, z: np.ndarray, half_x: float, half_y: float, center=(0.0, 0.0), friction=1.0,
                  custom: str = "") -> str:
    zmax = max(float(z.max()), 1e-3)
    fname = _save_hfield(f"hfield_{name}", z if z.max() > 0 else z + 1e-3)
    asset = f'\n    <hfield name="{name}" file="{fname}" size="{half_x} {half_y} {zmax:.6g} 0.1"/>'
    floor = (f'<geom name="terrain" type="hfield" hfield="{name}" pos="{center[0]} {center[1]} 0" '
             f'material="grid" friction="{friction}"/>')
    return _scene(name, floor, asset, friction, custom)


def grid_xy(half_x, half_y, res):
    nx, ny = int(round(2 * half_x / res)) + 1, int(round(2 * half_y / res)) + 1
    x = np.linspace(-half_x, half_x, nx)
    y = np.linspace(-half_y, half_y, ny)
    return np.meshgrid(x, y)  # rows index y, as MuJoCo's heightfield does


# Slope and stairs scenes: the heightfield spans world x in [-3, 9] (geom at x = +3), the robot
# starts at the origin and the ramp or the first step begins at world x = START.
COURSE_CENTER_X, START = 3.0, 1.0


def slope_heights(half_x=6.0, half_y=2.0, res=0.05, angle_deg=20.0, top=2.0):
    """Flat start, a ramp of angle_deg from world x = START, then a plateau of height ``top``."""
    X, _ = grid_xy(half_x, half_y, res)
    xr = X + COURSE_CENTER_X - START
    length = top / np.tan(np.radians(angle_deg)) if top else 0.0
    return np.clip(xr, 0.0, length) * np.tan(np.radians(angle_deg))


def stairs_heights(half_x=6.0, half_y=2.0, res=0.02, riser=0.12, tread=0.30, n=8):
    """Flat start, then n steps of ``riser`` height and ``tread`` depth from world x = START."""
    X, _ = grid_xy(half_x, half_y, res)
    xr = X + COURSE_CENTER_X - START
    steps = np.clip(np.floor(xr / tread) + 1, 0, n)
    return np.where(xr >= 0, steps, 0) * riser


def rough_heights(half=5.0, res=0.05, amp=0.05, seed=0):
    X, Y = grid_xy(half, half, res)
    rng = np.random.default_rng(seed)
    z = rng.uniform(0, amp, X.shape)
    k = np.ones(5) / 5  # smooth so that cells are walkable, relief stays ~amp
    z = np.apply_along_axis(lambda r: np.convolve(r, k, mode="same"), 0, z)
    z = np.apply_along_axis(lambda r: np.convolve(r, k, mode="same"), 1, z)
    z = z - z.min()
    return z * (amp / max(z.max(), 1e-9))


# Training terrain grid: generated in memory by wbcl_jax.terrain_grid when the scene is loaded
# (robot.load_model), so the XML declares the heightfield's shape and extent only.
def grid_scene() -> str:
    z = training_grid()
    hx, hy = z.shape[1] * GRID_RES / 2, z.shape[0] * GRID_RES / 2
    asset = (f'\n    <hfield name="terrain_grid" nrow="{z.shape[0]}" ncol="{z.shape[1]}" '
             f'size="{hx:.6g} {hy:.6g} {float(z.max()):.6g} 0.1"/>')
    floor = '<geom name="terrain" type="hfield" hfield="terrain_grid" pos="0.0 0.0 0" material="grid" friction="1.0"/>'
    # The env reads the grid layout from here: levels (rows along y), types (columns along x), tile size.
    layout = (f'\n  <custom><numeric name="terrain_grid" data="{GRID_LEVELS} {len(GRID_TYPES)} {GRID_TILE}"/>'
              f'<text name="terrain_grid_types" data="{" ".join(GRID_TYPES)}"/></custom>')
    return _scene("terrain_grid", floor, asset, 1.0, layout)


def main() -> None:
    (HERE / "elspider_air.xml").write_text(robot_xml())
    plane = '<geom name="terrain" type="plane" size="0 0 0.05" material="grid" friction="{mu}"/>'
    (HERE / "scene_flat.xml").write_text(_scene("flat", plane.format(mu=1.0)))
    (HERE / "scene_low_friction.xml").write_text(_scene("low_friction", plane.format(mu=0.1), friction=0.1))
    (HERE / "scene_slope.xml").write_text(_hfield_scene("slope", slope_heights(), 6.0, 2.0, (COURSE_CENTER_X, 0.0)))
    (HERE / "scene_stairs.xml").write_text(_hfield_scene("stairs", stairs_heights(), 6.0, 2.0, (COURSE_CENTER_X, 0.0)))
    (HERE / "scene_rough.xml").write_text(_hfield_scene("rough", rough_heights(), 5.0, 5.0))
    (HERE / "scene_terrain_grid.xml").write_text(grid_scene())


if __name__ == "__main__":
    main()
