"""
A static PNG summary of a twin run, for people without a rerun viewer.

`summary_png(path, blocks_or_arrays, basis=None, rating=None)` draws the dynamic and static mesh
force, the dynamic factor K (with the ISO 6336-1 K_v of the rating), the root and contact stresses
(with the ISO working and permissible values), the inputs, a mode table of the basis and the
ISO rating table. Long runs are drawn from a min/max envelope per pixel column, so a million
samples plot as fast as a thousand and no peak is lost. Uses matplotlib's Agg canvas directly
(no pyplot state, no display needed). Stresses are shown in MPa; everything else in SI.
"""

from collections.abc import Mapping
import math
from pathlib import Path

import numpy as np

FIELDS = ('t', 'torque', 'speed', 'mesh_frequency', 'force_dynamic', 'force_static',
          'dynamic_factor', 'root_stress_pinion', 'root_stress_wheel', 'contact_stress')
BLOCK_FIELDS = ('damage_pinion', 'damage_wheel')
MPA = 1e-6


def collect(blocks_or_arrays):
    """
    Return the run as a dict of 1-D arrays (`FIELDS` that are present) plus block scalars.

    Accepts one TwinBlock, a sequence of them (concatenated in order) or a mapping of field
    name to array with `t` (s) or `stamp_ns` (int ns; plotted as seconds since the first stamp).
    Block scalars become arrays `<name>` with stamps `<name>_t`.
    """
    if isinstance(blocks_or_arrays, Mapping):
        data = {k: np.asarray(v, dtype=np.float64).ravel() for k, v in blocks_or_arrays.items()
                if k in FIELDS or k in BLOCK_FIELDS or k.endswith('_t')}
        if 't' not in data and 'stamp_ns' in blocks_or_arrays:
            stamp = np.asarray(blocks_or_arrays['stamp_ns'], dtype=np.int64).ravel()
            data['t'] = (stamp - stamp[0]) * 1e-9 if stamp.size else stamp.astype(float)
        if 't' not in data:
            raise ValueError('summary_png: the arrays need a time axis "t" (s) or "stamp_ns"')
        n = data['t'].size
        bad = [k for k in FIELDS if k in data and data[k].size != n]
        if bad:
            raise ValueError(f'summary_png: {", ".join(bad)} not the length of t ({n})')
        return data
    blocks = [blocks_or_arrays] if hasattr(blocks_or_arrays, 't') else list(blocks_or_arrays)
    if not blocks:
        raise ValueError('summary_png: no blocks to plot')
    data = {}
    for name in FIELDS:
        parts = [getattr(b, name, None) for b in blocks]
        if all(p is not None for p in parts):
            data[name] = np.concatenate([np.asarray(p, dtype=np.float64).ravel() for p in parts])
    for name in BLOCK_FIELDS:
        values = [getattr(b, name, None) for b in blocks]
        if all(v is not None for v in values):
            data[name] = np.array([float(v) for v in values])
            data[name + '_t'] = np.array([float(np.asarray(b.t)[-1]) for b in blocks])
    if 't' not in data:
        raise ValueError('summary_png: the blocks have no time axis "t"')
    n = data['t'].size
    for name in FIELDS:
        if name in data and data[name].size != n:
            raise ValueError(f'summary_png: {name} has {data[name].size} samples, t has {n}')
    return data


def envelope(t, y, bins=2000):
    """
    Reduce (t, y) to at most 2 * bins points: each bin's minimum and maximum in time order.

    A line through these points covers exactly the pixels the full series would (for bins >=
    the plot's width in pixels); non-finite samples are dropped.
    """
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    keep = np.isfinite(t) & np.isfinite(y)
    t, y = t[keep], y[keep]
    if t.size <= 2 * bins:
        return t, y
    m = t.size // bins
    n = bins * m
    rows = y[:n].reshape(bins, m)
    pick = np.sort(np.stack([np.argmin(rows, 1), np.argmax(rows, 1)], 1), 1)
    index = (np.arange(bins)[:, None] * m + pick).ravel()
    if n < t.size:
        tail = np.arange(n, t.size)
        index = np.concatenate([index, tail[[np.argmin(y[n:]), np.argmax(y[n:])]]])
    return t[index], y[index]


def _pair(value):
    """Return (pinion, wheel) floats of a scalar or 2-sequence, or None."""
    if value is None:
        return None
    arr = np.atleast_1d(np.asarray(value, dtype=np.float64))
    return (float(arr[0]), float(arr[-1]))


def _mode_rows(basis, limit=16):
    freq = np.asarray(getattr(basis, 'frequencies', []), dtype=np.float64)
    gear = getattr(basis, 'mode_gear', None)
    damping = getattr(basis, 'modal_damping', None)
    rows = []
    for i, f in enumerate(freq[:limit]):
        rows.append([str(i + 1), f'{f:.1f}',
                     ('pinion', 'wheel')[int(gear[i])] if gear is not None else '?',
                     f'{float(damping[i]):.3f}' if damping is not None else '?'])
    if freq.size > limit:
        rows.append(['...', f'{freq[-1]:.1f}', f'{freq.size} modes', ''])
    return rows


def _rating_rows(rating):
    rows = []
    for name, pinion, wheel, unit in rating.rows():
        fmt = (lambda v: '' if v is None else f'{v:.4g}')
        rows.append([name, fmt(pinion), fmt(wheel), unit])
    return rows


def _table(ax, rows, columns, title, widths):
    ax.axis('off')
    ax.set_title(title, fontsize=10, loc='left')
    if not rows:
        ax.text(0.0, 0.5, '(none)', fontsize=9)
        return
    height = min(1.0, 0.075 * (len(rows) + 1) / ax.get_position().height)
    table = ax.table(cellText=rows, colLabels=columns, cellLoc='right', colWidths=widths,
                     bbox=(0.0, 1.0 - height, 1.0, height))
    table.auto_set_font_size(False)
    table.set_fontsize(7.5)


def _line(ax, data, name, scale=1.0, **style):
    if name in data:
        t, y = envelope(data['t'], data[name])
        ax.plot(t, y * scale, linewidth=0.7, **style)


def summary_png(path, blocks_or_arrays, basis=None, rating=None, title=None, size=(14.0, 10.0),
                dpi=100, detail=None):
    """
    Write the PNG summary of a run to path and return the path.

    blocks_or_arrays: TwinBlock(s) or a mapping of arrays (see `collect`); basis: a ModalBasis
    for the mode table; rating: an iso6336.IsoRating (K_v, sigma_F, sigma_FP, sigma_H, sigma_HP
    reference lines and the rating table). The image is size (in) x dpi pixels. detail: optional
    full-rate arrays (same forms as blocks_or_arrays) for the zoom on the last mesh periods, when
    the main series are decimated (e.g. read back from window messages).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    data = collect(blocks_or_arrays)
    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(4, 2, width_ratios=(1.6, 1.0), hspace=0.45, wspace=0.18,
                            left=0.06, right=0.95, top=0.91, bottom=0.06)
    fig.suptitle(title or 'gear_twin run summary', fontsize=13, y=0.99)

    ax_force = fig.add_subplot(grid[0, 0])
    _line(ax_force, data, 'force_dynamic', color='tab:red', label='dynamic F_d')
    _line(ax_force, data, 'force_static', color='0.2', label='static F_s', linestyle='--')
    ax_force.set_ylabel('mesh force (N)')

    ax_k = fig.add_subplot(grid[1, 0], sharex=ax_force)
    _line(ax_k, data, 'dynamic_factor', color='tab:orange', label='K = F_d / F_s (twin)')
    dynamic = getattr(rating, 'dynamic', None)
    if dynamic is not None:
        ax_k.axhline(dynamic.k_v, color='tab:blue', linestyle='--',
                     label=f'ISO 6336-1 K_v = {dynamic.k_v:.3f} ({dynamic.region})')
    ax_k.set_ylabel('dynamic factor (-)')

    ax_root = fig.add_subplot(grid[2, 0], sharex=ax_force)
    _line(ax_root, data, 'root_stress_pinion', MPA, color='tab:blue', label='root pinion')
    _line(ax_root, data, 'root_stress_wheel', MPA, color='tab:green', label='root wheel',
          alpha=0.6)
    ax_contact = fig.add_subplot(grid[3, 0], sharex=ax_force)
    _line(ax_contact, data, 'contact_stress', MPA, color='tab:red', label='contact (Hertz)')
    if rating is not None:
        for ax, key, colours in ((ax_root, 'sigma_f', ('tab:blue', 'tab:green')),
                                 (ax_contact, 'sigma_h', ('tab:red', 'tab:purple'))):
            working = _pair(getattr(rating, key, None))
            limit = _pair(getattr(rating, key + 'p', None))
            sym = 'F' if key == 'sigma_f' else 'H'
            if working is not None:
                for value, colour, gear in zip(working, colours, ('pinion', 'wheel')):
                    ax.axhline(value * MPA, color=colour, linestyle='--', linewidth=0.8,
                               label=f'ISO sigma_{sym} {gear} {value * MPA:.0f} MPa')
            if limit is not None:
                ax.axhline(min(limit) * MPA, color='k', linestyle=':', linewidth=0.8,
                           label=f'permissible sigma_{sym}P {min(limit) * MPA:.0f} MPa')
    ax_root.set_ylabel('root stress (MPa)')
    ax_contact.set_ylabel('contact stress (MPa)')
    ax_contact.set_xlabel('time (s)')

    right = grid[:, 1].subgridspec(4, 1, height_ratios=(1.0, 1.0, 1.1, 2.4), hspace=0.55)
    _zoom(fig.add_subplot(right[0]), collect(detail) if detail is not None else data)
    ax_in = fig.add_subplot(right[1])
    _line(ax_in, data, 'torque', color='tab:blue', label='torque (N m)')
    ax_in.set_ylabel('torque (N m)', color='tab:blue')
    if 'speed' in data:
        ax_speed = ax_in.twinx()
        t, y = envelope(data['t'], data['speed'] * 30.0 / math.pi)
        ax_speed.plot(t, y, color='tab:green', linewidth=0.7, linestyle='--')
        ax_speed.set_ylabel('speed (rpm)', color='tab:green')
    ax_in.set_xlabel('time (s)')
    ax_in.grid(True, linewidth=0.3)

    _table(fig.add_subplot(right[2]), _mode_rows(basis, limit=6) if basis is not None else [],
           ['mode', 'f (Hz)', 'gear', 'zeta'], 'Modal basis (FE body modes)', (0.2, 0.3, 0.3, 0.2))
    _table(fig.add_subplot(right[3]), _rating_rows(rating) if rating is not None else [],
           ['ISO 6336', 'pinion', 'wheel', 'unit'], 'ISO 6336 rating' + (
               f' at {rating.torque:.1f} N m, {rating.speed * 30.0 / math.pi:.0f} rpm'
               if rating is not None else ''), (0.52, 0.18, 0.18, 0.12))

    for ax in (ax_force, ax_k, ax_root, ax_contact):
        ax.grid(True, linewidth=0.3)
        if ax.get_lines():
            ax.legend(loc='upper right', fontsize=7, ncol=2)
    fig.text(0.5, 0.955, _peaks_text(data), ha='center', va='top', fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def _zoom(ax, data, periods=5):
    """Plot the last few mesh periods of the dynamic force at full resolution."""
    ax.set_title('last mesh periods (full rate)', fontsize=9, loc='left')
    if 'force_dynamic' not in data or data['t'].size < 2:
        return
    t = data['t']
    span = 0.01 * (t[-1] - t[0])
    if 'mesh_frequency' in data and data['mesh_frequency'][-1] > 0.0:
        span = periods / data['mesh_frequency'][-1]
    keep = t >= t[-1] - span
    ax.plot(t[keep], data['force_dynamic'][keep], color='tab:red', linewidth=0.9)
    if 'force_static' in data:
        ax.plot(t[keep], data['force_static'][keep], color='0.2', linewidth=0.8,
                linestyle='--')
    ax.set_ylabel('F (N)')
    ax.grid(True, linewidth=0.3)


def _peaks_text(data):
    """Return one line with the run's peak values and final damage."""
    parts = []
    if 'force_dynamic' in data:
        parts.append(f'max F_d {np.nanmax(data["force_dynamic"]):.0f} N')
    if 'dynamic_factor' in data:
        parts.append(f'max K {np.nanmax(data["dynamic_factor"]):.3f}')
    for name, label in (('root_stress_pinion', 'sigma_F1'), ('root_stress_wheel', 'sigma_F2'),
                        ('contact_stress', 'sigma_H')):
        if name in data:
            parts.append(f'max {label} {np.nanmax(data[name]) * MPA:.0f} MPa')
    for name, label in (('damage_pinion', 'D1'), ('damage_wheel', 'D2')):
        if name in data and data[name].size:
            parts.append(f'{label} {data[name][-1]:.3g}')
    return ', '.join(parts)


def ltca_png(path, analysis, title=None, size=(13.0, 9.0), dpi=100):
    """
    Draw a loaded-tooth-contact analysis (``ltca_tool.analyse`` dict) into a PNG; return path.

    Panels: LSTE over one mesh cycle at each load; load sharing of the slots at the rated load;
    the tip-relief chart (LSTE p-p vs C_a at several loads); peak dynamic factor vs speed with
    and without relief when the analysis has it, else the mesh stiffness vs load.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    a = analysis
    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    axs = fig.subplots(2, 2)
    fig.suptitle(title or f'Loaded tooth contact: {a["gearset"]} ({a["source"]} compliance,'
                 f' C_a {a["tip_relief"][0] * 1e6:.1f} / {a["tip_relief"][1] * 1e6:.1f} um)',
                 fontsize=12)
    phase = np.asarray(a['phase'])
    ax = axs[0, 0]
    for w, lste in zip(a['loads'], a['lste']):
        ax.plot(phase, np.asarray(lste) * 1e6, label=f'{w / a["rated_force"]:.2f} x rated')
    ax.set_xlabel('mesh phase (-)')
    ax.set_ylabel('LSTE along the line of action (um)')
    ax.set_title('loaded static transmission error', fontsize=10, loc='left')
    ax = axs[0, 1]
    share = np.asarray(a['load_share_rated'])
    for j, name in enumerate(('approach', 'path', 'path / recess', 'far recess')):
        if np.any(share[:, j] > 0.0):
            ax.plot(phase, share[:, j], label=f'slot {j} ({name})')
    ax.set_xlabel('mesh phase (-)')
    ax.set_ylabel('load share (-)')
    ax.set_title('load sharing at the rated load', fontsize=10, loc='left')
    ax = axs[1, 0]
    ca = np.asarray(a['relief_amounts']) * 1e6
    for key, pp in a['relief_chart'].items():
        ax.plot(ca, np.asarray(pp) * 1e6, marker='o', markersize=3, label=f'{key} x rated')
    ax.axvline(a['tip_relief'][0] * 1e6, color='k', linestyle=':', linewidth=0.8,
               label='configured C_a')
    ax.set_xlabel('tip relief C_a, both gears (um)')
    ax.set_ylabel('LSTE peak-to-peak (um)')
    ax.set_title('tip-relief chart', fontsize=10, loc='left')
    ax = axs[1, 1]
    if 'speeds' in a:
        rpm = np.asarray(a['speeds']) * 30.0 / math.pi
        ax.plot(rpm, a['k_with_relief'], marker='o', label='with relief')
        ax.plot(rpm, a['k_without_relief'], marker='s', label='without relief')
        ax.set_xlabel('pinion speed (rpm)')
        ax.set_ylabel('peak dynamic factor K (-)')
        ax.set_title('dynamic factor vs speed (pair model)', fontsize=10, loc='left')
    else:
        w = np.asarray(a['loads'])
        ax.plot(w, a['stiffness_mean'], marker='o', label='mean')
        ax.fill_between(w, a['stiffness_min'], a['stiffness_max'], alpha=0.2,
                        label='min .. max over the cycle')
        ax.set_xlabel('normal load (N)')
        ax.set_ylabel('mesh stiffness W / (LSTE - NLTE) (N/m)')
        ax.set_title('mesh stiffness vs load', fontsize=10, loc='left')
    for ax in axs.ravel():
        ax.grid(True, linewidth=0.3)
        if ax.get_lines():
            ax.legend(fontsize=7)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
