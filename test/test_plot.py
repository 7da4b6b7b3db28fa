"""PNG run summary (gear_twin.viz.plot): image size, content, envelope decimation."""

import math
from types import SimpleNamespace

from gear_twin.model.iso6336 import rate_gearset
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.viz.plot import collect, envelope, summary_png
from matplotlib.image import imread
import numpy as np
import pytest


def run_blocks(n_blocks=3, n=20000, rate=50e3):
    """TwinBlock-like blocks: force ripple at 506.7 Hz on the paper's static force."""
    blocks = []
    for k in range(n_blocks):
        t = (k * n + np.arange(n) + 1) / rate
        ripple = 1.0 + 0.15 * np.sin(2.0 * math.pi * 506.7 * t)
        blocks.append(SimpleNamespace(
            t=t, torque=np.full(n, 89.52), speed=np.full(n, 83.78),
            mesh_frequency=np.full(n, 506.7), force_dynamic=1671.4 * ripple,
            force_static=np.full(n, 1671.4), dynamic_factor=ripple,
            root_stress_pinion=2.1e8 * ripple, root_stress_wheel=2.0e8 * ripple,
            contact_stress=9.0e8 * np.sqrt(ripple), damage_pinion=1e-9 * (k + 1),
            damage_wheel=5e-10 * (k + 1)))
    return blocks


def test_summary_png(tmp_path):
    gearset = load_gearset(default_gearset_path())
    rating = rate_gearset(gearset)
    basis = SimpleNamespace(frequencies=np.array([1631.5, 1650.8, 1755.2, 1849.8]),
                            mode_gear=np.array([0, 0, 1, 1]), modal_damping=np.full(4, 0.02))
    path = summary_png(tmp_path / 'out' / 'summary.png', run_blocks(), basis=basis,
                       rating=rating, size=(14.0, 10.0), dpi=100)
    image = imread(path)
    assert image.shape[:2] == (1000, 1400)
    rgb = image[..., :3]
    assert float(np.var(rgb)) > 0.01                      # not blank
    assert 0.02 < float(np.mean(np.any(rgb < 0.9, axis=-1))) < 0.6   # ink, but not a fill
    red = np.all(np.abs(rgb - np.array([214, 39, 40]) / 255.0) < 0.08, axis=-1)
    assert red.sum() > 500                                # the dynamic-force/K lines are drawn


def test_summary_from_arrays(tmp_path):
    t = np.linspace(0.0, 1.0, 5001)
    arrays = {'t': t, 'force_dynamic': 1000.0 + 100.0 * np.sin(40 * t),
              'force_static': np.full_like(t, 1000.0)}
    image = imread(summary_png(tmp_path / 'a.png', arrays, size=(8.0, 6.0), dpi=50))
    assert image.shape[:2] == (300, 400)
    assert float(np.var(image[..., :3])) > 0.005
    with pytest.raises(ValueError, match='time axis'):
        summary_png(tmp_path / 'b.png', {'force_dynamic': t})
    with pytest.raises(ValueError, match='not the length of t'):
        summary_png(tmp_path / 'c.png', {'t': t, 'force_dynamic': t[:-1]})
    stamped = collect({'stamp_ns': 1_765_000_000_000_000_000 + np.arange(3) * 20_000,
                       'force_dynamic': np.ones(3)})
    np.testing.assert_allclose(stamped['t'], [0.0, 2e-5, 4e-5], rtol=0, atol=1e-15)


def test_envelope_keeps_every_extreme():
    rng = np.random.default_rng(1)
    t = np.arange(1_000_003) / 50e3
    y = np.sin(2 * math.pi * 506.7 * t) + 0.1 * rng.normal(size=t.size)
    te, ye = envelope(t, y, bins=500)
    assert te.size == 2 * 500 + 2
    assert np.all(np.diff(te) > 0.0)                       # time order kept
    m = t.size // 500
    for b in (0, 123, 499):                                # brute force on sample bins
        seg = y[b * m:(b + 1) * m]
        np.testing.assert_allclose(sorted(ye[2 * b:2 * b + 2]), [seg.min(), seg.max()],
                                   rtol=0, atol=0)
    np.testing.assert_allclose([ye.max(), ye.min()], [y.max(), y.min()], rtol=0, atol=0)


def test_collect_concatenates_blocks():
    blocks = run_blocks(2, 100)
    data = collect(blocks)
    np.testing.assert_allclose(data['t'], np.concatenate([b.t for b in blocks]), rtol=1e-15)
    np.testing.assert_allclose(data['damage_pinion'], [1e-9, 2e-9], rtol=1e-15)
    np.testing.assert_allclose(data['damage_pinion_t'], [100 / 50e3, 200 / 50e3], rtol=1e-12)
