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


def _share_above(cfg: SyntheticConfig, threshold: float, scenes: int = 12) -> float:
    from model.data.synthetic import generate_scene

    above = total = 0
    for i in range(scenes):
        d = generate_scene(cfg, np.random.default_rng([11, i])).disparity
        above += int((d > threshold).sum())
        total += d.size
    return above / total


def test_the_fill_layout_spreads_disparities_over_the_range() -> None:
    """Rounds one to three put ~85 % of the pixels below half the range (a far background, objects
    of any size at any depth); "fill" (a ground plane to the near end, near objects big) puts more
    than a third above it, and fill_prob mixes the two."""
    base = dict(height=64, width=128, max_disparity=64, min_objects=2, max_objects=6)
    default = _share_above(SyntheticConfig(**base), 32.0)
    fill = _share_above(SyntheticConfig(**base, fill_prob=1.0), 32.0)
    half = _share_above(SyntheticConfig(**base, fill_prob=0.5), 32.0)
    assert default < 0.25 and fill > 0.35 and default < half < fill, (default, half, fill)


def test_foliage_is_thin_and_fragmented_in_front_of_the_background() -> None:
    from scipy import ndimage

    from model.data.synthetic import generate_scene
    from model.data.synthetic.geometry import Foliage, foliage

    plant = foliage(np.random.default_rng(2), 60.0, 40.0, 30.0, 80, 160)
    assert isinstance(plant, Foliage) and plant.mask.shape == (640, 1280)
    ys, xs = np.mgrid[0:80, 0:160].astype(np.float64)
    inside = plant.contains(xs, ys)
    # leaves on branches: a fraction of the plant's extent, the background showing through in many holes
    rows, cols = np.nonzero(inside)
    box = inside[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
    assert 0.002 < inside.mean() < 0.2 and box.mean() < 0.6 and ndimage.label(~box)[1] >= 5
    # sub-pixel queries read the 1/8-px raster; outside the canvas is never inside
    assert not plant.contains(np.array([-5.0, 500.0]), np.array([10.0, 10.0])).any()

    def edges_per_object_pixel(cfg: SyntheticConfig) -> float:
        ratios = []
        for i in range(4):
            layers = generate_scene(cfg, np.random.default_rng(i)).layers
            edges = (layers[:, 1:] != layers[:, :-1]).sum() + (layers[1:] != layers[:-1]).sum()
            ratios.append(edges / max(int((layers > 0).sum()), 1))
        return float(np.median(ratios))

    kw = dict(height=128, width=256, max_disparity=64, min_objects=4, max_objects=6)
    plants, solid = (
        edges_per_object_pixel(SyntheticConfig(**kw, foliage_prob=1.0)),
        edges_per_object_pixel(SyntheticConfig(**kw)),
    )
    assert plants > 2 * solid, (plants, solid)  # depth edges everywhere: the occlusions of foliage
