"""The training terrain grid's heights: rows are difficulty levels, columns terrain types.

Generated in memory when a scene declares it (``robot.load_model`` fills the scene's
``terrain_grid`` heightfield), not stored: at the stairs' resolution the grid is 5.4M samples (22 MB),
more than the repository and the device copy should carry. Pure numpy and seeded, so every load of the
scene gives the same terrain.

Resolution (docs/design.md, "Sharp risers"): a MuJoCo heightfield is a triangulated surface, so a riser
between two samples is a ramp one sample wide. At the old uniform 0.05 m a 12 cm riser was a 67 deg ramp
that a foot slides up; the Table IV stairs course (0.02 m) has 80 deg risers, and a policy that climbed
the training stairs fell at the course's first riser. The stairs tiles are therefore generated at
``GRID_RES`` (0.02 m, the course's), and the other tiles keep their 0.05 m relief, resampled bilinearly
onto the finer grid (their random bumps would otherwise become 2 cm spikes).
"""

from __future__ import annotations

import functools

import numpy as np

GRID_LEVELS = 10
GRID_TYPES = ("smooth_slope", "rough_slope", "stairs_up", "stairs_down", "rough_flat", "flat")
GRID_TILE = 6.0  # m
GRID_RES = 0.02  # m, the heightfield's sample spacing (= the stairs course's)
RELIEF_RES = 0.05  # m, the spacing at which slopes and random relief are drawn
STAIRS_TREAD = 0.30  # m
# Half-width of the flat square at a stairs tile's centre, where its robots spawn: the first riser is this
# far ahead, as on the Table IV course (start at x = 0, first riser at 1 m). Without it the front feet spawned
# at the first riser and no policy learned to meet a riser from a flat approach (docs/design.md, "Stairs landing").
STAIRS_LANDING = 1.0  # m


def _samples(res: float, tile: float) -> np.ndarray:
    n = int(round(tile / res))
    return np.arange(n) * res - tile / 2 + res / 2  # cell centres, symmetric about the tile centre


def _tile_at(ttype: str, level: int, res: float, tile: float, seed: int) -> np.ndarray:
    u = _samples(res, tile)
    X, Y = np.meshgrid(u, u)
    d = level / (GRID_LEVELS - 1)
    rng = np.random.default_rng(seed + 97 * level + 13 * GRID_TYPES.index(ttype))
    if ttype in ("smooth_slope", "rough_slope"):
        # a pyramid: the robot climbs out of the centre in any direction
        z = np.maximum(np.abs(X), np.abs(Y)) * np.tan(np.radians(20.0 * d))
        if ttype == "rough_slope":
            z = z + rng.uniform(0, 0.02 + 0.04 * d, z.shape)
    elif ttype in ("stairs_up", "stairs_down"):
        riser = 0.02 + 0.12 * d
        r = np.maximum(np.abs(X), np.abs(Y))
        k = np.where(r < STAIRS_LANDING, 0.0, np.floor((r - STAIRS_LANDING) / STAIRS_TREAD) + 1)
        z = k * riser if ttype == "stairs_up" else (k.max() - k) * riser
    elif ttype == "rough_flat":
        z = rng.uniform(0, 0.01 + 0.06 * d, X.shape)
    elif ttype == "flat":
        z = np.zeros_like(X)
    else:
        raise ValueError(f"unknown terrain type {ttype!r}; known: {GRID_TYPES}")
    return z - z.min()


def _resample(z: np.ndarray, src: float, dst: float, tile: float) -> np.ndarray:
    """Bilinear resampling of a tile sampled at cell centres of spacing src onto spacing dst."""
    us, ud = _samples(src, tile), _samples(dst, tile)
    rows = np.stack([np.interp(ud, us, r) for r in z])  # along x (columns)
    return np.stack([np.interp(ud, us, c) for c in rows.T]).T  # then along y (rows)


def grid_tile(ttype: str, level: int, res: float = GRID_RES, tile: float = GRID_TILE, seed: int = 0) -> np.ndarray:
    """One tile's heights [m], shape (tile / res, tile / res), lowest point 0."""
    if ttype in ("stairs_up", "stairs_down") or res >= RELIEF_RES:
        return _tile_at(ttype, level, res, tile, seed)
    return _resample(_tile_at(ttype, level, RELIEF_RES, tile, seed), RELIEF_RES, res, tile)


def training_grid(res: float = GRID_RES, tile: float = GRID_TILE) -> np.ndarray:
    """The whole grid [m]: level rows along y (level 0 first), the GRID_TYPES columns along x (a fresh copy)."""
    return _training_grid(res, tile).copy()


@functools.lru_cache(maxsize=1)  # ~0.5 s a build, and a training process loads the scene several times
def _training_grid(res: float, tile: float) -> np.ndarray:
    rows = [np.concatenate([grid_tile(t, lvl, res, tile) for t in GRID_TYPES], axis=1) for lvl in range(GRID_LEVELS)]
    return np.concatenate(rows, axis=0)
