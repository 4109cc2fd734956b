"""The checkpoints shipped under checkpoints/ load on a CPU and do what checkpoints/README.md says.

These are the trained weights a fresh clone evaluates with, so a change to the env, the
networks or the deployment loop that breaks them must fail here.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
FLAT_PD = REPO / "checkpoints" / "flat_pd"
FLAT_WBC_FT = REPO / "checkpoints" / "flat_wbc_ft"


@pytest.mark.parametrize("path", [FLAT_PD, FLAT_WBC_FT], ids=lambda p: p.name)
def test_shipped_checkpoint_records_its_origin(path):
    meta = json.loads((path / "meta.json").read_text())
    assert meta["kind"] == "learner" and meta["config"]["name"] in ("flat", "flat_pd")
    assert meta["env_steps"] > 50_000_000 and meta["git_revision"]
    from wbcl_jax.rl.policy import Policy

    pol = Policy.from_checkpoint(path)
    assert pol.cfg.networks.method == "wbcl" and pol.history_length == 32


@pytest.mark.slow
def test_flat_pd_policy_walks_at_half_a_metre_per_second():
    """The PD-trained flat policy, student + estimator (no privileged input), PD follower, C engine:
    a 0.5 m/s command is tracked within 0.1 m/s (the issue's criterion) without a fall."""
    from wbcl_jax.baselines import policy_controller
    from wbcl_jax.deploy.interface import run_episode
    from wbcl_jax.eval import metrics
    from wbcl_jax.rl.policy import Policy

    ctrl = policy_controller(Policy.from_checkpoint(FLAT_PD), "pd", "flat_pd")
    log = run_episode(ctrl, "flat", (0.5, 0.0, 0.0), 4.0, seed=0)
    assert not log.fell
    err = metrics.steady_state_error(log, start_s=2.0)
    assert err < 0.1, err
    assert np.linalg.norm(log.base_pos[-1, :2] - log.base_pos[0, :2]) > 1.0  # it really went somewhere
