"""The TCN's matmul causal convolution is the same function as flax's dilated causal nn.Conv."""

import flax.linen as nn
import jax
import numpy as np
import pytest

from wbcl_jax.rl.networks import TCN, CausalConv


@pytest.mark.parametrize("dilation", [1, 2, 4])
def test_causal_conv_equals_flax_conv(dilation):
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 5, 17, 8))
    ref = nn.Conv(6, (3,), kernel_dilation=(dilation,), padding=[(2 * dilation, 0)])
    p = ref.init(jax.random.PRNGKey(1), x)
    ours = CausalConv(6, 3, dilation).apply({"params": dict(p["params"])}, x)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(ref.apply(p, x)), atol=1e-5)


def test_tcn_sees_the_whole_window():
    t = 17
    x = jax.random.normal(jax.random.PRNGKey(0), (2, t, 8))
    net = TCN(out=4)
    p = net.init(jax.random.PRNGKey(1), x)
    y = net.apply(p, x)
    assert y.shape == (2, 4)
    # the dilations' receptive field covers the window: the oldest step changes the output
    y_old = net.apply(p, x.at[:, 0].add(1.0))
    assert float(np.abs(np.asarray(y_old - y)).max()) > 1e-6
