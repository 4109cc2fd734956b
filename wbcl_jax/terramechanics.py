"""Foot-terrain interaction (paper eq. 2, after Ding et al., IJRR 32(13), 2013) and the T6 bounds.

Forces are those the terrain exerts on the foot. Normal = world z (flat-ground assumption; on
slopes and stairs the follower still uses world z: no terrain normal is estimated yet, and for
the scenes' slopes (< 20 deg) the error is absorbed by the inscribed pyramid's margin).

    F_N = pi R^2 (k_c / R + k_phi) delta^m + b_N delta_dot
    F_T = (pi R^2 a + mu F_N) s(xi) + b_T xi_dot,   s(xi) = (1 - e^{-1.43 xi/K}) / (1 + e^{-1.43 xi/K})
                                                          = tanh(0.715 xi / K)

The paper prints the damping term as ``b_T v xi_dot``; ``v`` is not defined there, we read it as
the slip rate's coefficient and use ``b_T xi_dot``. Only the static parts enter the QP (T6):

    F_xy,max = sqrt(2)/2 (pi R^2 a + mu F_z) s(xi_xy,max)          (per axis: inscribed pyramid)
    F_z,max  = (pi R k_c + pi R^2 k_phi) delta_max^m   (stance),   0 (swing)

which are linear in F, per stance foot (6 rows):

    +-F_x - c1 F_z <= c0,   +-F_y - c1 F_z <= c0,   -F_z <= 0,   F_z <= F_z,max
    c0 = sqrt(2)/2 pi R^2 a s(xi_max),  c1 = sqrt(2)/2 mu s(xi_max).

Rigid ground (``k_c = k_phi = inf``) has s = 1 (no slip is needed to mobilise friction) and a
structural F_z,max given directly.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

SQRT1_2 = math.sqrt(0.5)
G = 9.81


@dataclasses.dataclass(frozen=True)
class SoilParams:
    """Bekker-Wong style soil constants (SI). ``mu=None``: take the follower's friction input.

    k_c [N/m^(m+1)], k_phi [N/m^(m+2)], m [-], a: cohesion [Pa], mu = tan(phi) [-], K: shear
    deformation modulus [m], b_N [N s/m], b_T [N s/m], delta_max: allowed sinkage [m],
    fz_max: normal-force cap used when the soil is rigid [N]. ``source`` says where numbers are from.
    """

    name: str
    k_c: float
    k_phi: float
    m: float
    a: float
    mu: float | None
    K: float
    b_N: float = 0.0
    b_T: float = 0.0
    delta_max: float = 0.05
    rigid: bool = False
    fz_max: float | None = None
    source: str = ""

    def __post_init__(self):
        for f in ("k_c", "k_phi", "m", "a", "K", "b_N", "b_T", "delta_max"):
            if getattr(self, f) < 0:
                raise ValueError(f"SoilParams.{f} must be >= 0, got {getattr(self, f)}")
        if self.mu is not None and self.mu < 0:
            raise ValueError(f"SoilParams.mu must be >= 0, got {self.mu}")
        if self.rigid and self.fz_max is None:
            raise ValueError("SoilParams.fz_max is required for rigid ground")


def _deg(phi):
    return math.tan(math.radians(phi))


# Hard ground's normal cap: one leg's knee torque over its lever, 33.5 N m / 0.13 m ~ 258 N,
# rounded to 250 N (about 0.85 of the robot's weight on one foot).
SOILS: dict[str, SoilParams] = {
    "hard": SoilParams("hard", k_c=math.inf, k_phi=math.inf, m=1.0, a=0.0, mu=None, K=0.0,
                       rigid=True, fz_max=250.0,
                       source="rigid; mu from the friction input (0.6-0.8 typical, terrain.md)"),
    "dry_sand": SoilParams("dry_sand", k_c=0.99e3, k_phi=1528.43e3, m=1.1, a=1.04e3, mu=_deg(28.0),
                           K=0.015, delta_max=0.05,
                           source="Wong, Theory of Ground Vehicles, Table 2.3 (K: mid of 0.01-0.025)"),
    "clay": SoilParams("clay", k_c=13.19e3, k_phi=692.15e3, m=0.5, a=4.14e3, mu=_deg(13.0), K=0.006,
                       delta_max=0.05, source="Wong, Theory of Ground Vehicles"),
    "lunar_simulant": SoilParams("lunar_simulant", k_c=15.6e3, k_phi=2407.4e3, m=1.1, a=0.25e3,
                                 mu=_deg(31.9), K=0.010, delta_max=0.05,
                                 source="HIT-LSS1, Ding et al. 2015, Table I (as cited in terrain.md)"),
    "lete_sand": SoilParams("lete_sand", k_c=102e3, k_phi=5301e3, m=0.793, a=1.3e3, mu=_deg(31.1),
                            K=0.012, delta_max=0.05, source="Wong, Theory of Ground Vehicles"),
    # ASSUMED: no citable snow values were found (terrain.md). Soft, low cohesion, low friction,
    # large shear modulus (much slip before the shear stress is mobilised).
    "snow_assumed": SoilParams("snow_assumed", k_c=4.4e3, k_phi=196.7e3, m=1.6, a=1.0e3, mu=_deg(19.7),
                               K=0.04, delta_max=0.08, source="ASSUMED (no citable source found)"),
}


def get_soil(name: str) -> SoilParams:
    if name not in SOILS:
        raise ValueError(f"unknown soil preset {name!r}; known: {sorted(SOILS)}")
    return SOILS[name]


def shear_factor(xi, K):
    """s(xi) = (1 - e^{-1.43 xi/K}) / (1 + e^{-1.43 xi/K}) = tanh(0.715 xi/K); 1 for K = 0 (rigid)."""
    if isinstance(K, (int, float)) and K == 0:
        return jnp.ones_like(jnp.asarray(xi, dtype=float))
    return jnp.tanh(0.715 * jnp.asarray(xi) / K)


def normal_force(delta, delta_dot, soil: SoilParams, R: float):
    """Paper eq. 2, normal bearing force [N] for sinkage delta >= 0 [m]."""
    delta = jnp.maximum(jnp.asarray(delta), 0.0)
    return math.pi * R**2 * (soil.k_c / R + soil.k_phi) * delta**soil.m + soil.b_N * jnp.asarray(delta_dot)


def tangential_force(F_N, xi, xi_dot, soil: SoilParams, R: float, mu=None):
    """Paper eq. 2, tangential shear force [N] at slip xi [m] (signed: odd in xi)."""
    mu = soil.mu if mu is None else mu
    return (math.pi * R**2 * soil.a + mu * jnp.asarray(F_N)) * shear_factor(xi, soil.K) \
        + soil.b_T * jnp.asarray(xi_dot)


def fz_max(soil: SoilParams, R: float, delta_max: float | None = None) -> float:
    """F_z,max = (pi R k_c + pi R^2 k_phi) delta_max^m (soft), or the structural cap (rigid)."""
    if soil.rigid:
        return float(soil.fz_max)
    dm = soil.delta_max if delta_max is None else delta_max
    return float((math.pi * R * soil.k_c + math.pi * R**2 * soil.k_phi) * dm**soil.m)


@dataclasses.dataclass(frozen=True)
class ForceBoundCoeffs:
    """Per-foot T6 constants: |F_x|, |F_y| <= c0 + c1(mu) F_z, 0 <= F_z <= fz_max."""

    c0: float  # sqrt(2)/2 pi R^2 a s(xi_max)  [N]
    s: float  # s(xi_max); c1 = sqrt(2)/2 mu s
    fz_max: float  # [N]
    mu: float | None  # soil's own mu (None: use the friction input)


def bound_coeffs(soil: SoilParams, R: float, xi_max: float, delta_max: float | None = None,
                 fz_cap: float | None = None) -> ForceBoundCoeffs:
    s = 1.0 if soil.rigid else float(np.tanh(0.715 * xi_max / soil.K))
    fz = fz_max(soil, R, delta_max)
    if fz_cap is not None:
        fz = min(fz, fz_cap)
    return ForceBoundCoeffs(c0=SQRT1_2 * math.pi * R**2 * soil.a * s, s=s, fz_max=fz, mu=soil.mu)


def force_bound_rows(coeffs: ForceBoundCoeffs, mu, stance):
    """T6 rows for all feet: (S (nfeet*6, nfeet*3), f (nfeet*6,), mask (nfeet*6,)).

    ``mu``: () friction used where the soil has none of its own (or a fixed override, applied
    by the caller); ``stance``: (nfeet,) bool. Swing rows are masked: a swing foot's force is
    removed from the problem (zero by construction), not bounded.
    Row order per foot: +Fx, -Fx, +Fy, -Fy, -Fz, +Fz.
    """
    nf = stance.shape[0]
    c1 = SQRT1_2 * jnp.asarray(mu) * coeffs.s
    blk = jnp.stack([
        jnp.array([1.0, 0.0, 0.0]) - c1 * jnp.array([0.0, 0.0, 1.0]),
        jnp.array([-1.0, 0.0, 0.0]) - c1 * jnp.array([0.0, 0.0, 1.0]),
        jnp.array([0.0, 1.0, 0.0]) - c1 * jnp.array([0.0, 0.0, 1.0]),
        jnp.array([0.0, -1.0, 0.0]) - c1 * jnp.array([0.0, 0.0, 1.0]),
        jnp.array([0.0, 0.0, -1.0]),
        jnp.array([0.0, 0.0, 1.0]),
    ])
    S = jnp.kron(jnp.eye(nf), blk)
    f1 = jnp.array([coeffs.c0] * 4 + [0.0, coeffs.fz_max])
    f = jnp.tile(f1, nf)
    mask = jnp.repeat(jnp.asarray(stance, bool), 6)
    return S, f, mask
