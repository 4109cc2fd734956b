"""Baseline RMA (paper Sec. V-B, after Kumar et al. 2021): teacher-student, unconstrained.

The teacher's encoder phi turns the privileged d_t into a latent z; the student's TCN sigma
estimates it from the history; pi_b acts on (o_t, z) (``networks.method = "rma"``: no e_hat
input). Trained with the PD follower on the terrain curriculum (``experiments/rma.json``) and
deployed with the student (no privileged information) through the PD follower, no constraints.
"""

from __future__ import annotations

METHOD = "rma"
CONFIG = "experiments/rma.json"
FOLLOWER = "pd"


def make_controller(checkpoint_dir, **overrides):
    """A PolicyController of the RMA checkpoint (student path) with the PD follower."""
    from wbcl_jax.baselines import load_policy, policy_controller

    return policy_controller(load_policy(checkpoint_dir, METHOD), FOLLOWER, METHOD, **overrides)
