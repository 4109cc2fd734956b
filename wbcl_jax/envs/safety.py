"""Per-step safety signals of the paper: stance-foot slip, torque over a threshold, joint at a limit.

Each hazard is counted on its rising edge (a foot that slips 4 cm counts once for that stance
phase; a joint that stays at its limit counts once until it leaves), so several per trial are possible.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class HazardState:
    stance_xy: jax.Array  # (6, 2) foot xy at touch-down
    in_stance: jax.Array  # (6,) bool
    slip_flagged: jax.Array  # (6,) bool, this stance phase already counted
    torque_over: jax.Array  # (18,) bool, last step over the torque threshold
    at_limit: jax.Array  # (18,) bool


def contact_rules(band, foot_force, loaded_force: float) -> np.ndarray:
    """The two contact rules the evaluation and the deploy monitor count slips under, stacked on a new
    leading axis: the band rule (``band``, the training one) and the band rule with a loaded foot (contact
    force norm over ``loaded_force``). ``band`` (..., 6), ``foot_force`` (..., 6, 3) -> (2, ..., 6)."""
    band = np.asarray(band, bool)
    force = np.linalg.norm(np.asarray(foot_force, float), axis=-1)
    return np.stack([band, band & (force > loaded_force)])


def init_hazards(foot_xy: jax.Array, contact: jax.Array) -> HazardState:
    return HazardState(foot_xy, contact, jnp.zeros(6, bool), jnp.zeros(18, bool), jnp.zeros(18, bool))


def update_hazards(h: HazardState, *, foot_xy, contact, tau_abs_max, q, joint_range, cfg):
    """Returns the new state and this step's counts {slip, torque, collision} and the slip distances."""
    touchdown = contact & ~h.in_stance
    stance_xy = jnp.where(touchdown[:, None], foot_xy, h.stance_xy)
    slip = jnp.where(contact, jnp.linalg.norm(foot_xy - stance_xy, axis=-1), 0.0)
    slipping = contact & (slip > cfg.slip_distance)
    new_slip = slipping & ~(h.slip_flagged & ~touchdown)
    slip_flagged = jnp.where(contact, (h.slip_flagged & ~touchdown) | slipping, False)
    over = tau_abs_max > cfg.torque
    at_limit = (q <= joint_range[:, 0] + cfg.limit_margin) | (q >= joint_range[:, 1] - cfg.limit_margin)
    counts = {
        "hazard_slip": jnp.sum(new_slip).astype(jnp.float32),
        "hazard_torque": jnp.sum(over & ~h.torque_over).astype(jnp.float32),
        "hazard_collision": jnp.sum(at_limit & ~h.at_limit).astype(jnp.float32),
    }
    return HazardState(stance_xy, contact, slip_flagged, over, at_limit), counts, slip
