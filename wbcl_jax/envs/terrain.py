"""Terrain queries in JAX: height under a point, the 35-point height scan, curriculum tiles.

The terrain is the geom named ``terrain``: a plane (height 0) or a heightfield. Heights are read
from the model's own heightfield data by bilinear interpolation, so they match what MJX collides
with up to the heightfield's triangulation.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# 35 scan points (7 along x by 5 along y) in the yaw-aligned base frame, as in legged_gym-style scans.
SCAN_X = np.linspace(-0.45, 0.45, 7)
SCAN_Y = np.linspace(-0.30, 0.30, 5)
SCAN_POINTS = np.stack(np.meshgrid(SCAN_X, SCAN_Y, indexing="ij"), -1).reshape(-1, 2)  # (35, 2)


@dataclasses.dataclass(frozen=True)
class TerrainInfo:
    """Static description of the terrain geom (numpy; shapes fixed at trace time)."""

    is_hfield: bool
    center: np.ndarray  # (2,) geom position
    half: np.ndarray  # (2,) half extents x, y
    z_scale: float
    nrow: int
    ncol: int
    adr: int
    # Curriculum grid (scene terrain_grid only): levels along y (rows), types along x (columns).
    grid_levels: int = 0
    grid_types: int = 0
    tile: float = 0.0


def terrain_info(model: mujoco.MjModel, geom_id: int, grid: tuple[int, int, float] | None = None) -> TerrainInfo:
    if model.geom_type[geom_id] == mujoco.mjtGeom.mjGEOM_HFIELD:
        h = model.geom_dataid[geom_id]
        levels, types, tile = grid if grid else (0, 0, 0.0)
        return TerrainInfo(True, model.geom_pos[geom_id, :2].copy(), model.hfield_size[h, :2].copy(),
                           float(model.hfield_size[h, 2]), int(model.hfield_nrow[h]), int(model.hfield_ncol[h]),
                           int(model.hfield_adr[h]), levels, types, tile)
    if model.geom_type[geom_id] != mujoco.mjtGeom.mjGEOM_PLANE:
        raise ValueError("the terrain geom must be a plane or a heightfield")
    return TerrainInfo(False, np.zeros(2), np.zeros(2), 0.0, 0, 0, 0)


def height(t: TerrainInfo, hfield_data: jax.Array, xy: jax.Array) -> jax.Array:
    """Terrain height at world points ``xy`` (..., 2); outside the heightfield it is clamped to the edge."""
    if not t.is_hfield:
        return jnp.zeros(xy.shape[:-1], xy.dtype)
    data = hfield_data[t.adr:t.adr + t.nrow * t.ncol].reshape(t.nrow, t.ncol)
    local = xy - jnp.asarray(t.center, xy.dtype)
    u = (local[..., 0] + t.half[0]) / (2 * t.half[0]) * (t.ncol - 1)  # column (x)
    v = (local[..., 1] + t.half[1]) / (2 * t.half[1]) * (t.nrow - 1)  # row (y)
    u = jnp.clip(u, 0.0, t.ncol - 1.000001)
    v = jnp.clip(v, 0.0, t.nrow - 1.000001)
    j0, i0 = jnp.floor(u).astype(jnp.int32), jnp.floor(v).astype(jnp.int32)
    fu, fv = u - j0, v - i0
    z00, z01 = data[i0, j0], data[i0, j0 + 1]
    z10, z11 = data[i0 + 1, j0], data[i0 + 1, j0 + 1]
    z = (1 - fv) * ((1 - fu) * z00 + fu * z01) + fv * ((1 - fu) * z10 + fu * z11)
    return z * t.z_scale


def scan(t: TerrainInfo, hfield_data: jax.Array, base_pos: jax.Array, yaw: jax.Array) -> jax.Array:
    """Heights of the 35 scan points relative to the base, (35,), clipped to [-1, 1] m."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    p = jnp.asarray(SCAN_POINTS, base_pos.dtype)
    xy = base_pos[:2] + jnp.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], -1)
    return jnp.clip(base_pos[2] - height(t, hfield_data, xy), -1.0, 1.0)


def tile_center(t: TerrainInfo, level: jax.Array, ttype: jax.Array) -> jax.Array:
    """World xy of the centre of curriculum tile (level, type)."""
    x = t.center[0] - t.half[0] + (ttype + 0.5) * t.tile
    y = t.center[1] - t.half[1] + (level + 0.5) * t.tile
    return jnp.stack([x, y]).astype(jnp.float32)
