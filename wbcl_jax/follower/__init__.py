"""(B) Followers: turn the policy's joint targets into joint torques.

``PDFollower`` is the classical unconstrained baseline; ``WholeBodyFollower`` (wbc.py) solves
the paper's hierarchical QP. Both implement :class:`Follower`.
"""

from wbcl_jax.follower.base import Follower, FollowerInput
from wbcl_jax.follower.pd import PDFollower
from wbcl_jax.follower.config import (DEPLOYMENT_CONFIG, DEPLOYMENT_STACK, TRAINING_CONFIG, TRAINING_STACK,
                                      FollowerConfig, load_config)
from wbcl_jax.follower.wbc import WBCInfo, WBCState, WholeBodyFollower

__all__ = ["Follower", "FollowerInput", "PDFollower", "WholeBodyFollower", "WBCState", "WBCInfo",
           "FollowerConfig", "TRAINING_CONFIG", "DEPLOYMENT_CONFIG", "TRAINING_STACK", "DEPLOYMENT_STACK",
           "load_config"]
