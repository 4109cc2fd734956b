"""Data parallelism (issue 8), CPU side: two host devices give the same update as one.

Runs in a subprocess with ``--xla_force_host_platform_device_count=2``. To keep the compile
cheap it trains on a stand-in env with the hexapod env's interface (observation dict, metrics,
info keys, set_curriculum) and trivial linear dynamics: what is under test is the sharded
training step (env split over the mesh, gradients and normaliser statistics averaged), not MJX.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent('''
    import dataclasses, tempfile
    import jax, jax.numpy as jnp, numpy as np
    from brax.envs.base import State
    from wbcl_jax.rl import checkpoint, config as config_lib
    from wbcl_jax.rl.train import Trainer
    from wbcl_jax.envs import HexapodEnv
    assert len(jax.devices()) == 2, jax.devices()

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        history_length: int = 4
        episode_length: int = 5

    class FakeEnv:
        cfg = Cfg()
        def _obs(self, x, hist, info):
            priv = jnp.concatenate([info["mu"][None], jnp.zeros(75)])
            est = jnp.concatenate([x[:3], (x[3:9] > 0).astype(jnp.float32), info["mu"][None]])
            return {"state": x, "history": hist, "privileged": priv, "estimator_target": est,
                    "critic": jnp.concatenate([x, priv, est])}
        def reset(self, rng):
            k1, k2, k3 = jax.random.split(rng, 3)
            x = jax.random.normal(k1, (64,)) * 0.1
            info = {"rng": k3, "step": jnp.zeros((), jnp.int32), "mu": jax.random.uniform(k2, ()),
                    "truncation": jnp.zeros(()), "cmd_progress": jnp.zeros(()), "penalty_scale": jnp.ones(())}
            hist = jnp.tile(x, (self.cfg.history_length + 1, 1))
            m = {"tracking_lin_vel": jnp.zeros(()), "hazard_slip": jnp.zeros(())}
            return State(x, self._obs(x, hist, info), jnp.zeros(()), jnp.zeros(()), m, info)
        def step(self, s, a):
            info = dict(s.info)
            rng, k = jax.random.split(info["rng"])
            x = 0.9 * s.pipeline_state + 0.1 * jnp.pad(a, (0, 46)) * info["mu"] + 0.01 * jax.random.normal(k, (64,))
            step = info["step"] + 1
            trunc = step >= self.cfg.episode_length
            reward = -jnp.mean(x ** 2) * info["penalty_scale"]
            x = jnp.where(trunc, jnp.zeros(64), x)
            step = jnp.where(trunc, 0, step)
            info.update(rng=rng, step=step, truncation=trunc.astype(jnp.float32))
            hist = jnp.concatenate([s.obs["history"][1:], x[None]])
            m = {"tracking_lin_vel": jnp.exp(-jnp.mean(x ** 2)), "hazard_slip": jnp.zeros(())}
            return State(x, self._obs(x, hist, info), reward, trunc.astype(jnp.float32), m, info)
        set_curriculum = staticmethod(HexapodEnv.set_curriculum)  # the real env's hook

    cfg = config_lib.from_dict({"num_envs": 8, "unroll_length": 4,
        "networks": {"policy_layers": [32, 32], "value_layers": [32, 32], "tcn_channels": 8},
        "ppo": {"num_epochs": 1, "num_minibatches": 1, "normalize_advantage": False, "entropy_cost": 0.0}})
    one, two = Trainer(cfg, env=FakeEnv(), devices=1), Trainer(cfg, env=FakeEnv(), devices=2)
    s1, s2 = one.init(), two.init()
    assert len(s2.env_state.pipeline_state.sharding.device_set) == 2
    for _ in range(2):
        s1, m1 = one.step(s1)
        s2, m2 = two.step(s2)
    def close(a, b, what):
        for (p, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree_util.tree_leaves(b)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=2e-6,
                                       err_msg=what + jax.tree_util.keystr(p))
    close(s1.params, s2.params, "params")
    close(s1.normalizer, s2.normalizer, "normalizer")
    close(s1.env_state.obs, s2.env_state.obs, "env obs")
    close(m1, m2, "metrics")
    # Checkpoints cross over: two devices -> one, one -> two.
    d = tempfile.mkdtemp()
    p2 = checkpoint.save(d + "/two", s2, 2)
    r1, _ = checkpoint.restore(p2, one.abstract_state())
    p1 = checkpoint.save(d + "/one", s1, 2)
    r2, _ = checkpoint.restore(p1, two.abstract_state())
    r2 = two.shard(r2)
    a, _ = one.step(r1)
    b, _ = two.step(r2)
    close(a.params, b.params, "after cross restore")
    print("PARALLEL_OK")
''')


def test_two_devices_match_one_device():
    # The session's XLA flags (conftest.py: LLVM -O0) plus two host devices.
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 0 and "PARALLEL_OK" in r.stdout, r.stdout[-3000:] + r.stderr[-6000:]
