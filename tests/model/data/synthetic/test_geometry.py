"""The scene's layers: curved surfaces keep the closed-form inverse of the warp into the right view."""

from __future__ import annotations

import numpy as np

from model.data.synthetic import SyntheticConfig


def test_curved_layers_invert_the_warp_exactly() -> None:
    from model.data.synthetic.geometry import Everywhere, Layer, curve

    cfg = SyntheticConfig(height=64, width=128, max_disparity=64, curved_prob=1.0)
    tex = np.zeros((64, 200, 3), np.float32)
    plane = Layer(Everywhere(), a=20.0, b=0.05, c=0.1, texture=tex, textured=True)
    bent = [curve(np.random.default_rng(i), plane, 100.0, 32.0, 100.0, cfg, 200) for i in range(20)]
    curved = [layer for layer in bent if layer.curved]
    assert len(curved) >= 15  # proposals are only rarely rejected for this plane
    ys, xs = np.mgrid[0:64, 0:200].astype(np.float64)
    for layer in curved:
        d = layer.disparity(xs, ys)
        assert d.min() >= cfg.min_disparity and d.max() < cfg.max_disparity
        assert np.abs(layer.slope_x(xs, ys)).max() < 0.45
        # x_r = x - d(x, y) maps back to x through the closed-form inverse
        back, ok = layer.left_x(xs - d, ys)
        assert ok.all()
        np.testing.assert_allclose(back, xs, atol=1e-9)
    # the surfaces really bend: the second difference along x is 2e, not 0
    assert max(abs(layer.e) for layer in curved) > 1e-4
