"""
The ``window`` table of the twin's outputs: which quantities, which statistics, how computed.

One output window is ``m`` internal steps; for each quantity of :data:`QUANTITIES` the table holds
the value at the window's last step, its max, min and mean (:data:`STATS`). Shared by the node,
the offline replay and the tests' references. No ROS imports.
"""

import numba
import numpy as np

#: Rows of the ``window`` matrix: (name, unit).
QUANTITIES = (
    ('force_dynamic', 'N'), ('force_static', 'N'), ('dynamic_factor', '1'),
    ('root_stress_pinion', 'Pa'), ('root_stress_wheel', 'Pa'), ('contact_stress', 'Pa'),
    ('mesh_frequency', 'Hz'), ('deflection', 'm'), ('torque', 'N m'), ('speed', 'rad/s'),
    ('damage_pinion', '1'), ('damage_wheel', '1'),
    ('life_remaining_pinion', 's'), ('life_remaining_wheel', 's'))
#: Columns of the ``window`` matrix: value at the window's last grid step, max, min, mean.
STATS = ('instant', 'peak', 'min', 'mean')
#: Header elements before the matrix (``layout.data_offset`` of them).
HEADER = ('stamp_sec', 'stamp_nanosec', 'window_s', 'flags')
#: Bits of the ``flags`` header element. ``hole_interpolated``: the window's input was
#: interpolated across a hole (samples lost, detected from the stamps); ``settling``: the
#: start transient after a (re)start in equilibrium may still exceed the settling tolerance
#: (gear_twin.model.settling).
FLAGS = {'torque_stale': 1, 'speed_stale': 2, 'skipped_before': 4, 'low_load': 8,
         'contact_loss': 16, 'hole_interpolated': 32, 'settling': 64}
#: Remaining life above this (s, ~3e7 years) is published as this value (the core may say inf).
LIFE_CLAMP = 1e15
_SERIES = 10          # the first rows are per-sample series, the rest block scalars


def window_values(block, n_windows, life_clamp=LIFE_CLAMP):
    """
    Return (n_windows, len(QUANTITIES), len(STATS)) statistics of a TwinBlock of whole windows.

    The series rows give the last sample, max, min and mean of each window; block scalars
    (damage, remaining life, clamped to life_clamp) are repeated in every column and window.
    """
    series = [np.asarray(getattr(block, q), dtype=np.float64) for q, _ in QUANTITIES[:_SERIES]]
    n = series[0].size
    if n_windows < 1 or n % n_windows or any(a.shape != (n,) for a in series):
        raise ValueError(f'window_values: {n} samples per series (all 1-D, equal length) do not'
                         f' split into {n_windows} windows')
    out = np.empty((n_windows, len(QUANTITIES), len(STATS)))
    scalars = np.array([float(getattr(block, q)) for q, _ in QUANTITIES[_SERIES:]])
    _window_table(out, n // n_windows, np.stack(series[:8]), series[8], series[9], scalars,
                  float(life_clamp))
    return out


@numba.njit(cache=True)
def _stats_row(out, q, m, a):
    """Window statistics of one series (see _window_stats)."""
    for w in range(out.shape[0]):
        lo = w * m
        hi = a[lo]
        mn = a[lo]
        total = 0.0
        for k in range(lo, lo + m):
            x = a[k]
            if x > hi:
                hi = x
            if x < mn:
                mn = x
            total += x
        out[w, q, 0] = a[lo + m - 1]
        out[w, q, 1] = hi
        out[w, q, 2] = mn
        out[w, q, 3] = total / m


@numba.njit(cache=True, nogil=True)
def _window_table(out, m, series, torque, speed, scalars, life_clamp):
    """
    Fill out (W, len(QUANTITIES), len(STATS)) as window_values does, from raw rows.

    series (8, >= W m): the first eight QUANTITIES rows, NaN-guarded; torque, speed (>= W m);
    scalars (4,): damage and remaining life of pinion and wheel, clamped here to life_clamp
    (values > 0 only, like window_values). The compiled fast path of Twin.advance_windows.
    """
    for q in range(8):
        _stats_row(out, q, m, series[q])
    _stats_row(out, 8, m, torque)
    _stats_row(out, 9, m, speed)
    for i in range(4):
        v = scalars[i]
        if v > 0 and life_clamp < v:
            v = life_clamp
        for w in range(out.shape[0]):
            for s in range(out.shape[2]):
                out[w, _SERIES + i, s] = v
