"""The rerun blueprint of a twin recording: views, data ranges, mode entities, colour bar."""

from gear_twin.viz.series import GEAR_NAMES, MODE_TIMELINE, PLOTS, TIMELINE
from gear_twin.viz.surfaces import _get
import numpy as np
import rerun.blueprint as rrb


def mode_table_markdown(basis):
    """Return a markdown table of the basis's modes (number, frequency, gear, damping)."""
    freq = np.asarray(_get(basis, 'frequencies'), dtype=np.float64)
    gear = _get(basis, 'mode_gear')
    damping = _get(basis, 'modal_damping')
    lines = ['# Modal basis', '',
             f'config_hash: `{_get(basis, "config_hash", "?")}`', '',
             '| mode | frequency (Hz) | gear | damping ratio |', '|---:|---:|:---|---:|']
    for i, f in enumerate(freq):
        name = GEAR_NAMES[int(gear[i])] if gear is not None else '?'
        zeta = f'{float(damping[i]):.4f}' if damping is not None else '?'
        lines.append(f'| {i + 1} | {f:.2f} | {name} | {zeta} |')
    stats = _get(basis, 'mesh_stats')
    if stats is not None:
        lines += ['', f'mesh: `{str(np.asarray(stats))}`']
    lines += ['', f'Modes animate over the `{MODE_TIMELINE}` timeline (select it in the time '
              'panel); amplitude exaggerated, colour = displacement magnitude.']
    return '\n'.join(lines)


def mode_label(basis, i):
    """Return the view name of mode i: number, frequency and gear."""
    freq = float(np.asarray(_get(basis, 'frequencies'))[i])
    gear = _get(basis, 'mode_gear')
    name = f' {GEAR_NAMES[int(gear[i])]}' if gear is not None else ''
    return f'mode {i + 1}: {freq:.1f} Hz{name}'


def mode_entity(basis, i):
    """Return the entity path of mode i: number, frequency and gear, readable in the tree."""
    freq = float(np.asarray(_get(basis, 'frequencies'))[i])
    gear = _get(basis, 'mode_gear')
    name = f'_{GEAR_NAMES[int(gear[i])]}' if gear is not None else ''
    return f'modes/mode_{i + 1:02d}_{freq:.0f}Hz{name}'


def mode_entities(basis, max_modes=None):
    """Return the entity paths of the basis's modes (all, or the first max_modes)."""
    if basis is None or _get(basis, 'frequencies') is None:
        return []
    n = len(np.asarray(_get(basis, 'frequencies')))
    return [mode_entity(basis, i) for i in range(n if max_modes is None else min(n, max_modes))]


def data_range(low, high, headroom=0.0):
    """
    Return a y-range (lo, hi) that contains [low, high] with 5 % margins and head room on top.

    A flat series (low == high) gets +-5 % of its value (or +-1 when it is 0).
    """
    low, high = float(low), float(high)
    span = high - low
    if not span > 0.0:
        span = 0.1 * abs(high) if high != 0.0 else 2.0
        low, high = low - 0.5 * span, high + 0.5 * span
    return (low - 0.05 * span, high + (0.05 + headroom) * span)


def _time_series_view(view, ranges):
    """Return the TimeSeriesView of a PlotView; y-range from ranges {origin: (lo, hi)}."""
    kw = {}
    if view.origin in ranges:
        kw['axis_y'] = rrb.ScalarAxis(range=ranges[view.origin], zoom_lock=False)
    legend = (rrb.PlotLegend(corner=getattr(rrb.Corner2D, view.corner), visible=True)
              if view.legend else rrb.PlotLegend(visible=False))   # one series: the title
    return rrb.TimeSeriesView(origin=view.origin, name=view.name, plot_legend=legend, **kw)


def gears_view_name(vm_max=None, mesh_hz=None):
    """Return the 3D view's title: what the colours are and their scale."""
    what = 'peak von Mises'
    if mesh_hz:
        what += f' per {1e3 / mesh_hz:.0f} ms'
    if vm_max:
        what += f' 0–{vm_max / 1e6:.0f} MPa'
    return f'Gears: {what}'


MODES_VIEW = 'Mode shapes (pick one in the blueprint tree)'
MODE_COLOURS = 'colour |u| / max |u|: blue 0 → red 1'


def blueprint(basis=None, series=True, ranges=None, vm_max=None, mesh_hz=None):
    """
    Return the layout: time series on the left; gears, colour scale, modes, warnings right.

    ranges: {plot origin: (lo, hi)} y-ranges (display units) of the plots; vm_max (Pa) and
    mesh_hz name the colour scale in the 3D view's title. One mode view: every mode is an
    entity under `modes`, the first visible, the others switched on in the blueprint tree.
    series=False gives the layout of a basis-only recording (modes first, playing over
    `mode_phase`).
    """
    ranges = ranges or {}
    modes = mode_entities(basis)
    mode_view = None
    if modes:
        hidden = {}
        for entity in modes[1:]:
            hidden[entity] = rrb.EntityBehavior(visible=False)
            hidden[f'{entity}/label'] = rrb.EntityBehavior(visible=False)
        mode_view = rrb.Spatial3DView(origin='modes', name=f'{MODES_VIEW}; {MODE_COLOURS}',
                                      contents=['+ modes/**', '- modes/table'],
                                      overrides=hidden)
    table = rrb.TextDocumentView(origin='modes/table', name='Mode table')
    if not series:
        tabs = [v for v in (mode_view,) if v is not None]
        tabs.append(rrb.Spatial3DView(origin='world', name='Gear surfaces'))
        return rrb.Blueprint(
            rrb.Horizontal(rrb.Tabs(*tabs, name='Modal basis'), table, column_shares=[3, 1]),
            rrb.TimePanel(timeline=MODE_TIMELINE, play_state='playing', loop_mode='all'),
            collapse_panels=False)
    rows = []
    for row in PLOTS:
        views = [_time_series_view(v, ranges) for v in row]
        rows.append(views[0] if len(views) == 1 else rrb.Horizontal(*views))
    left = rrb.Vertical(*rows, name='Time series')
    gears = rrb.Horizontal(
        rrb.Spatial3DView(origin='world', name=gears_view_name(vm_max, mesh_hz)),
        rrb.Spatial2DView(origin='legend/von_mises', name='MPa'),
        column_shares=[4, 1])
    right = [gears]
    if mode_view is not None:
        right.append(rrb.Tabs(mode_view, table, name='Modes'))
    right.append(rrb.TextLogView(origin='warnings', name='Warnings', columns=rrb.TextLogColumns(
        timeline_columns=[rrb.encodings.TimelineColumn(TIMELINE)],
        text_log_columns=[rrb.encodings.TextLogColumn('EntityPath', visible=False),
                          rrb.encodings.TextLogColumn('LogLevel'),
                          rrb.encodings.TextLogColumn('Body')])))
    right = rrb.Vertical(*right, row_shares=[4, 3, 2] if len(right) == 3 else [3, 1])
    # The selection panel starts collapsed (room for the views), the blueprint tree stays: it
    # is the mode picker.
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[1, 1]),
                         rrb.TimePanel(timeline=TIMELINE, state='collapsed'),
                         rrb.SelectionPanel(state='collapsed'), collapse_panels=False)


def colour_bar(lut, top, ticks=5, width=24):
    """
    Return the colour scale as an image (256, width, 3) (top row = top) and its tick labels.

    Ticks: positions (ticks, 2) in image pixels right of the bar (rerun centres a label on its
    point) and labels in MPa of top (Pa).
    """
    image = np.repeat(lut[::-1, None, :3], width, axis=1)
    value = np.linspace(0.0, top, ticks)
    rows = 255.0 * (1.0 - value / top)
    positions = np.stack([np.full(ticks, width + 36.0), rows], axis=1)
    labels = [f'{v / 1e6:.0f} MPa' for v in value]
    return image, positions, labels
