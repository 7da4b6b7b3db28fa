"""
Shared by the window-pipeline tests: a reference twin and a fast twin, stepped side by side.

The reference is window_values(Twin.advance(...)); the fast path is Twin.advance_windows. Both
must leave the same window table, flags, warnings and twin state, bit for bit.
"""

import importlib.util
from pathlib import Path

from gear_twin.twin.twin import Twin, WindowResult
from gear_twin.twin.windows import QUANTITIES, STATS, window_values
import numpy as np

BENCH_NODE = Path(__file__).resolve().parents[1] / 'bench' / 'node.py'
STATE = ('time', 'mesh_phase', 'deflection', 'deflection_rate', 'contact', 'last_torque',
         'last_speed', 'mesh_cycle')


def synthetic_basis(gearset, n_modes=20):
    """Return the synthetic basis of bench/node.py (timing shapes, magnitudes) for a gear set."""
    spec = importlib.util.spec_from_file_location('gear_twin_bench_node', BENCH_NODE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.synthetic_basis(gearset, n_modes)


def twin_pair(gs, basis=None, torque=None):
    """Return a reference twin and a fast twin in the same state."""
    twins = (Twin(gs, basis), Twin(gs, basis))
    for t in twins:
        t.reset(torque=gs.rating.torque if torque is None else torque)
    return twins


def snapshot(twin):
    """Return everything advance_windows must leave as advance does (copies)."""
    s = twin.state
    pairs = getattr(s, 'pair_states', None)
    return ({k: getattr(s, k) for k in STATE if hasattr(s, k)}, s.modal_eta.copy(),
            None if pairs is None else np.array(pairs, copy=True),
            [f.damage_per_tooth().copy() for f in twin.fatigue],
            [(f.damage, f.rate, f.life_remaining(), f.cycles.copy()) for f in twin.fatigue],
            twin._cycle, twin._last, twin.active_warnings, twin.resonance.active)


def assert_same_state(a, b):
    """Assert two twins hold the same state (NaN-aware, bit for bit)."""
    assert_same_snapshot(snapshot(a), snapshot(b))


def assert_same_snapshot(sa, sb):
    """Assert two snapshots are equal (NaN-aware, bit for bit)."""
    np.testing.assert_equal(sa[0], sb[0])
    np.testing.assert_array_equal(sa[1], sb[1])
    np.testing.assert_array_equal(sa[2], sb[2])
    for x, y in zip(sa[3], sb[3]):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(sa[4], sb[4]):
        assert x[:3] == y[:3]
        np.testing.assert_array_equal(x[3], y[3])
    np.testing.assert_equal(sa[5:7], sb[5:7])
    assert sa[7:] == sb[7:]


def step(ref, fast, torque, speed, window):
    """Advance both ways; assert the window table, flags, warnings and state are equal."""
    torque = np.asarray(torque, dtype=float)
    speed = np.asarray(speed, dtype=float)
    k = torque.size // window
    block = ref.advance(torque, speed)
    expect = window_values(block, k)
    got = fast.advance_windows(torque, speed, window)
    assert isinstance(got, WindowResult) and len(got) == k
    assert got.values.shape == (k, len(QUANTITIES), len(STATS))
    np.testing.assert_array_equal(got.values, expect)
    np.testing.assert_array_equal(got.low_load, block.low_load.reshape(k, window).any(axis=1))
    np.testing.assert_array_equal(got.contact_loss,
                                  (block.contact != 1).reshape(k, window).any(axis=1))
    assert got.warnings == block.warnings
    assert_same_state(ref, fast)
    return block, got
