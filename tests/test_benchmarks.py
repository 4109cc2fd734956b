"""The benchmark scripts' own helpers (benchmarks/ is not a package: put it on sys.path)."""
import json
import pathlib
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import common  # noqa: E402


def test_write_json_is_atomic(tmp_path):
    p = tmp_path / "r.json"
    common.write_json(str(p), {"rows": [1, 2]})
    assert json.loads(p.read_text()) == {"rows": [1, 2]}
    # a payload that fails half-way through serialising leaves the previous file whole
    with pytest.raises(TypeError):
        common.write_json(str(p), {"rows": [3], "bad": object()})
    assert json.loads(p.read_text()) == {"rows": [1, 2]} and not (tmp_path / "r.json.tmp").exists()
    common.write_json(None, {"ignored": True})  # no path: nothing written


def test_bench_follower_uses_the_experiments_follower():
    import bench_follower

    from wbcl_jax.follower.config import TRAINING_CONFIG

    c = bench_follower.base_config("training", str(REPO / "experiments" / "rough_air_stairs_high.json"))
    assert (c.kp, c.kd, c.torque_cap, c.max_iter, c.batch_stop) == (1000.0, 60.0, 20.0, 5, 0.05)
    assert bench_follower.base_config("training") == TRAINING_CONFIG
    d = bench_follower.base_config("deployment")
    assert d.control_dt == 0.02 and d.stack != TRAINING_CONFIG.stack


def test_trace_summary_reads_a_profiler_trace(tmp_path):
    import jax
    import jax.numpy as jnp
    import trace_summary

    f = jax.jit(lambda x: jnp.linalg.cholesky(x @ jnp.swapaxes(x, -1, -2) + jnp.eye(8)))
    x = jnp.ones((4, 8, 8))
    jax.block_until_ready(f(x))
    with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
        for _ in range(2):
            jax.block_until_ready(f(x))
    s = trace_summary.summarise(str(tmp_path), top=5, device_filter="no-such-process")
    assert s["device_events"] > 0 and 0 < len(s["top_ops"]) <= 5
    assert all(r["busy_ms"] <= r["span_ms"] + 1e-9 for r in s["threads"])
    with pytest.raises(FileNotFoundError):
        trace_summary.summarise(str(tmp_path / "empty"))


def test_busy_time_counts_overlaps_once():
    import trace_summary

    assert trace_summary.busy_us([(0, 10), (2, 3), (8, 4), (20, 1)]) == 13.0


def test_pallas_lanes_prototypes_match_jax():
    """The batch-in-lanes kernels whose GPU timings docs/benchmarks.md cites compute what jax's own do
    (Pallas' interpreter on the CPU; a batch that is not a multiple of the lane count checks the padding)."""
    sys.path.insert(0, str(REPO / "benchmarks" / "wip"))
    import pallas_lanes

    err = pallas_lanes.check(B=33, n=5, m=2)
    assert set(err) == {"cholesky", "trsm", "trsm_t", "cho_solve_vec", "cho_solve_vec_rows"}
    assert max(err.values()) < 1e-5, err


def test_torque_chatter_counts_back_and_forth_jumps():
    import numpy as np
    import torque_chatter

    n = 40
    t = np.arange(n) * 0.002
    policy = np.arange(n) % 10 == 0
    tau = np.zeros((n, 18))
    tau[:, 1] = np.linspace(0, 1, n)                  # smooth: no jumps
    tau[n // 2:, 0] = np.where(np.arange(n - n // 2) % 2, 10.0, -10.0)   # +-10 N m every tick, second half
    log = dict(t=t, tau=tau, info_policy_tick=policy, info_contact_used=np.ones((n, 6)))
    r = torque_chatter.chatter(log, jump=5.0, cap=20.0)
    b = r["between_policy_ticks"]
    assert b["n"] == int((~policy[1:] & (t[1:] >= t[-1] / 2)).sum())
    assert b["max"] == 20.0 and b["jump_share"] == 1.0 and b["jumps_at_cap"] == 0.0
    assert r["reversing"] == 1.0 and r["jump_pairs"] > 0
    smooth = dict(log, tau=np.tile(tau[:, 1:2], (1, 18)))
    s = torque_chatter.chatter(smooth, jump=5.0, cap=20.0)
    assert s["between_policy_ticks"]["jump_share"] == 0.0 and s["jump_pairs"] == 0
