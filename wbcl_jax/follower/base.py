"""The follower interface the environment calls (once per control tick, per env, under vmap)."""

from __future__ import annotations

from typing import Any, Protocol

import jax
from flax import struct
from mujoco import mjx


@struct.dataclass
class FollowerInput:
    """What the follower is told each control tick (one env; batched by vmap).

    target: (18,) joint position targets a_t [rad].
    kp, kd: (18,) gains. The PD follower reads them as torque gains [N m/rad, N m s/rad]; the
        whole-body follower as acceleration gains of qdd* = kp (a - q) - kd qd [1/s^2, 1/s].
        Randomised per episode and part of the privileged observation d_t.
    contact: (6,) foot contact state in [0, 1] (ground truth in training, the estimator's in deployment).
    friction: () friction coefficient mu the follower assumes (ground truth, estimate or a fixed override).
    """

    target: jax.Array
    kp: jax.Array
    kd: jax.Array
    contact: jax.Array
    friction: jax.Array


class Follower(Protocol):
    """``torques, state = follower(model, data, inp, state)``; pure, jit/vmap-able.

    ``state`` is the follower's own pytree carried in the env state (the WBC keeps its warm-start
    active sets there); ``init_state()`` gives the per-env initial value. ``solves_per_step``
    and ``substeps_per_solve`` say how the env interleaves follower calls with physics steps:
    their product is the number of physics steps per policy step.
    """

    name: str
    # Default gains; the env randomises around these and reports them in d_t.
    kp: Any
    kd: Any

    def init_state(self) -> Any: ...

    def __call__(self, model: mjx.Model, data: mjx.Data, inp: FollowerInput, state: Any
                 ) -> tuple[jax.Array, Any]: ...
