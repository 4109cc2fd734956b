"""(B) Followers: turn the policy's joint targets into joint torques.

``PDFollower`` is the classical unconstrained baseline; ``WholeBodyFollower`` (wbc.py) solves
the paper's hierarchical QP. Both implement :class:`Follower`.
"""

from wbcl_jax.follower.base import Follower, FollowerInput
from wbcl_jax.follower.pd import PDFollower

__all__ = ["Follower", "FollowerInput", "PDFollower"]
