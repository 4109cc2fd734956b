"""Checkpoints under a relative run directory (what `make train` passes) save and restore."""

import jax.numpy as jnp
import numpy as np

from wbcl_jax.rl import checkpoint


def test_relative_directory_round_trip(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    state = {"w": jnp.arange(6.0).reshape(2, 3), "step": jnp.array(3)}
    path = checkpoint.save("runs/rel/checkpoints", state, 3)
    assert path.is_absolute() and path.exists()
    assert checkpoint.latest("runs/rel/checkpoints").resolve() == path
    restored, _ = checkpoint.restore("runs/rel/checkpoints/" + path.name, state)
    np.testing.assert_array_equal(np.asarray(restored["w"]), np.asarray(state["w"]))
