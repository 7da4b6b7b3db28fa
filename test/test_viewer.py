"""
Rerun recordings written by gear_twin.viz.logger, read back with rerun's own RrdReader.

The inputs are small synthetic blocks and a synthetic modal basis with the contract's fields:
two cyclically symmetric rings (one per gear) whose vertices map onto each other under a
rotation by one tooth pitch, and von Mises unit fields linear in s, so the expected colours
follow in closed form (linear interpolation is exact) without the viewer's KD-tree.
"""

from collections import defaultdict
import json
import math
import socket
import time
from types import SimpleNamespace

from gear_twin.model.geometry import pair_geometry
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.viz.blueprint import mode_entity
from gear_twin.viz.logger import RerunLogger
from gear_twin.viz.rrd import grpc_url
from gear_twin.viz.series import BLOCK_SERIES, SERIES, SERIES_BY_ENTITY
from gear_twin.viz.surfaces import colormap
import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from scipy.optimize import brentq

RATE = 50e3
PER_TOOTH = (4, 2)   # ring vertices per tooth pitch (pinion, wheel)
#: Display unit (the last parenthesis of a series name) -> factor from SI, written out here.
UNIT_SCALE = {'N m': 1.0, 'rpm': 30.0 / math.pi, 'Hz': 1.0, 'kN': 1e-3, '-': 1.0, 'µm': 1e6,
              'MPa': 1e-6, 'h': 1.0 / 3600.0, '1, 0 open, -1': 1.0}


def unit_of(name):
    """Return the unit in the last parenthesis of a series or view name."""
    return name[name.rindex('(') + 1:name.rindex(')')]


def shown(series, si):
    """Display values of SI values, from the unit in the series name (log10 when named so)."""
    value = np.asarray(si, np.float64) * UNIT_SCALE[unit_of(series.name)]
    return np.log10(value) if series.name.startswith('log10') else value


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


def read_recording(path):
    """Return {entity: {'static': {component: [rows]}, 'temporal': [(times, {comp: col})]}}."""
    out = defaultdict(lambda: {'static': {}, 'temporal': []})
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        entity = chunk.entity_path.lstrip('/')
        names = [n for n in batch.schema.names if 'RowId' not in n]
        if chunk.is_static:
            for n in names:
                out[entity]['static'][n] = batch.column(n).to_pylist()
        else:
            times = {n: batch.column(n) for n in chunk.timeline_names}
            comps = {n: batch.column(n) for n in names if n not in times}
            out[entity]['temporal'].append((times, comps))
    return out


def scalar_series(rec, entity, timeline='stamp'):
    """Concatenate a scalar entity's (stamp s, value) over chunks, sorted by stamp."""
    t, v = [], []
    for times, comps in rec[entity]['temporal']:
        t.append(times[timeline].cast('int64').to_numpy() * 1e-9)
        v.append(comps['Scalars:scalars'].flatten().to_numpy())
    t, v = np.concatenate(t), np.concatenate(v)
    order = np.argsort(t, kind='stable')
    return t[order], v[order]


def ring(radius, n, width, centre_x):
    """Vertices (2n, 3) and triangles of a closed cylindrical band (a gear's outer surface)."""
    angle = np.arange(n) * 2.0 * math.pi / n
    v = np.concatenate([np.stack([centre_x + radius * np.cos(angle), radius * np.sin(angle),
                                  np.full(n, z)], axis=1) for z in (-0.5 * width, 0.5 * width)])
    i = np.arange(n)
    j = (i + 1) % n
    tri = np.concatenate([np.stack([i, j, n + i], 1), np.stack([j, n + j, n + i], 1)])
    return v, tri


def synthetic_basis(gearset, n_modes=3, n_s=9):
    """Build a ModalBasis-like namespace with the contract's array names and shapes."""
    g = pair_geometry(gearset)
    parts = []
    for k, (gear, z) in enumerate(((g.pinion, g.pinion.teeth), (g.wheel, g.wheel.teeth))):
        v, tri = ring(gear.tip_radius, z * PER_TOOTH[k], 0.02, k * g.centre_distance)
        parts.append((v, tri))
    vertices = np.concatenate([parts[0][0], parts[1][0]])
    triangles = np.concatenate([parts[0][1], parts[1][1] + len(parts[0][0])]).astype(np.int32)
    owner = np.r_[np.zeros(len(parts[0][0])), np.ones(len(parts[1][0]))].astype(np.int8)
    s_grid = np.linspace(0.0, g.path_of_contact, n_s)
    rng = np.random.default_rng(7)
    a = rng.uniform(1e4, 1e5, (2, len(vertices)))
    b = rng.uniform(0.0, 4e6, (2, len(vertices)))
    vm = (a[None] + b[None] * s_grid[:, None, None]).astype(np.float32)
    vm[:, 0, owner == 1] = 0.0
    vm[:, 1, owner == 0] = 0.0
    shapes = rng.normal(size=(n_modes, len(vertices), 3)).astype(np.float32)
    return SimpleNamespace(
        frequencies=np.array([1631.48, 1650.80, 1755.15])[:n_modes], modal_damping=np.full(
            n_modes, 0.02), mode_gear=np.array([0, 1, 0], np.int8)[:n_modes], s_grid=s_grid,
        surface_vertices=vertices, surface_triangles=triangles, surface_vertex_gear=owner,
        surface_mode_shapes=shapes, surface_vm_unit=vm, config_hash='synthetic'), (a, b)


def synthetic_block(gearset, t0, n, seed=0):
    """Build a TwinBlock-like namespace on the internal grid, force ripple at f_mesh."""
    g = pair_geometry(gearset)
    rng = np.random.default_rng(seed)
    t = t0 + (np.arange(n) + 1) / RATE
    speed = gearset.rating.speed
    f_mesh = g.pinion.teeth * speed / (2.0 * math.pi)
    f_s = gearset.rating.torque / g.pinion.base_radius
    ripple = 1.0 + 0.2 * np.sin(2.0 * math.pi * f_mesh * t) + 0.01 * rng.normal(size=n)
    return SimpleNamespace(
        t=t, torque=np.full(n, gearset.rating.torque), speed=np.full(n, speed),
        mesh_phase=np.mod(f_mesh * t, 1.0), mesh_frequency=np.full(n, f_mesh),
        force_dynamic=f_s * ripple, force_static=np.full(n, f_s), dynamic_factor=ripple,
        deflection=ripple * 1e-5, contact=np.ones(n, np.int8),
        root_stress_pinion=2e8 * ripple, root_stress_wheel=1.9e8 * ripple,
        contact_stress=9e8 * np.sqrt(ripple), damage_pinion=1e-9 * (t0 + 1),
        damage_wheel=2e-9 * (t0 + 1), life_remaining_pinion=1e9, life_remaining_wheel=math.inf,
        warnings=('mesh harmonic 3 near mode 1 (1631 Hz)',))


def test_series_round_trip(tmp_path, gearset):
    path = tmp_path / 'twin.rrd'
    blocks = [synthetic_block(gearset, 0.0, 5000, 1), synthetic_block(gearset, 0.1, 5000, 2)]
    with RerunLogger(path=path, gearset=gearset) as logger:
        for block in blocks:
            logger.log_block(block)
    assert logger.samples == 10000 and logger.error is None
    rec = read_recording(path)
    t_in = np.concatenate([b.t for b in blocks])
    for series in SERIES:
        t, v = scalar_series(rec, series.entity)
        expect = np.concatenate([np.asarray(getattr(b, series.field), float) for b in blocks])
        np.testing.assert_allclose(v, shown(series, expect), rtol=1e-15, atol=0.0,
                                   err_msg=series.entity)
        np.testing.assert_allclose(t, t_in, rtol=0.0, atol=1e-9)   # ns timeline
        style = rec[series.entity]['static']
        assert style['SeriesLines:names'] == [[series.name]]
        # Extremes kept when zoomed out: the MinMax aggregation, not the viewer's average.
        assert style['SeriesLines:aggregation_policy'] == [[
            rr.components.AggregationPolicy.MinMax.value]], series.entity
    units = {unit_of(s.name) for s in SERIES + BLOCK_SERIES}
    assert {'kN', 'MPa', 'µm', 'rpm'} <= units and not {'N', 'Pa', 'm', 'rad/s'} & units
    t, damage = scalar_series(rec, 'series/damage/pinion')
    np.testing.assert_allclose(t, [0.1, 0.2], atol=1e-9)
    np.testing.assert_allclose(damage, np.log10([1e-9, 1.1e-9]), rtol=1e-15)
    t, life = scalar_series(rec, 'series/life/pinion')
    np.testing.assert_allclose(life, [np.log10(1e9 / 3600.0)] * 2, rtol=1e-15)
    t, life = scalar_series(rec, 'series/life/wheel')      # inf: the topic's cap, 1e15 s
    np.testing.assert_allclose(life, [np.log10(1e15 / 3600.0)] * 2, rtol=1e-15)
    texts = [c['TextLog:text'].to_pylist() for _, c in rec['warnings']['temporal']]
    assert texts == [[['mesh harmonic 3 near mode 1 (1631 Hz)']]]   # repeat < 1 s suppressed
    from gear_twin.model.params import config_hash
    assert rec['__properties/gear_twin']['static']['config_hash'] == [[config_hash(gearset)]]
    views = blueprint_views(path)
    for series in SERIES:                                 # every series has a plot
        assert any(series.entity.startswith(origin + '/') or series.entity == origin
                   for origin in views.values()), series.entity
    assert views['Mesh force (kN)'] == 'series/force'
    assert views['Warnings'] == 'warnings'
    assert [o for n, o in views.items() if n.startswith('Gears: peak von Mises')] == ['world']
    assert views['log10 life (h)'] == 'series/life'           # remaining life has a view


def blueprint_views(path):
    """Return {view name: origin entity} of the recording's (last) blueprint."""
    reader = RrdReader(path)
    stores = reader.blueprints()
    assert stores, 'no blueprint in the recording'
    views = {}
    for chunk in reader.stream(store=stores[-1]):
        batch = chunk.to_record_batch()
        if 'ViewBlueprint:space_origin' in batch.schema.names:
            for name, origin in zip(batch.column('ViewBlueprint:display_name').to_pylist(),
                                    batch.column('ViewBlueprint:space_origin').to_pylist()):
                views[name[0]] = origin[0]
    return views


def _rotation(q):
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def world_points(rec, entity, points, stamp_ns):
    """
    World positions of points given in entity's frame, at stamp_ns, as rerun 0.41 draws them.

    Each ancestor's transform is its latest Transform3D row: a row holding only a rotation
    has no translation (rerun then draws the body at its parent's origin). An entity with
    both static and temporal transform rows is an error: the static row would hide the other.
    """
    p = np.asarray(points, np.float64)
    parts = entity.split('/')
    for depth in range(len(parts), 0, -1):
        path = '/'.join(parts[:depth])
        if path not in rec:
            continue
        static = {k: v for k, v in rec[path]['static'].items() if k.startswith('Transform3D:')}
        rows = []
        for times, comps in rec[path]['temporal']:
            keys = [k for k in comps if k.startswith('Transform3D:')]
            if not keys:
                continue
            t = times['stamp'].cast('int64').to_numpy()
            for r in np.flatnonzero(t <= stamp_ns):
                rows.append((t[r], {k: comps[k][r].as_py() for k in keys}))
        assert not (static and rows), f'{path}: static and temporal transforms on one entity'
        if rows:
            row = max(rows, key=lambda item: item[0])[1]
        elif static:
            row = {k: v[0] for k, v in static.items()}
        else:
            continue
        q = (row.get('Transform3D:quaternion') or [[0.0, 0.0, 0.0, 1.0]])[0]
        shift = (row.get('Transform3D:translation') or [[0.0, 0.0, 0.0]])[0]
        p = p @ _rotation(q).T + np.asarray(shift, np.float64)
    return p


def blueprint_hidden(path):
    """Return the entities switched off (EntityBehavior visible = False) in the blueprint."""
    reader = RrdReader(path)
    hidden = set()
    for chunk in reader.stream(store=reader.blueprints()[-1]):
        batch = chunk.to_record_batch()
        if 'EntityBehavior:visible' in batch.schema.names and \
                batch.column('EntityBehavior:visible').to_pylist() == [[False]]:
            path = chunk.entity_path
            hidden.add(path[path.index('/overrides/') + 11:path.rindex('/visualizers')])
    return hidden


def test_minmax_decimation_keeps_peaks(tmp_path, gearset):
    path = tmp_path / 'decimated.rrd'
    blocks = [synthetic_block(gearset, 0.0, 7003, 3), synthetic_block(gearset, 7003 / RATE,
                                                                      4998, 4)]
    with RerunLogger(path=path, max_series_hz=1000.0, max_mesh_hz=0) as logger:
        for block in blocks:
            logger.log_block(block)
    t_in = np.concatenate([b.t for b in blocks])
    f_in = np.concatenate([b.force_dynamic for b in blocks])
    t, v = scalar_series(read_recording(path), 'series/force/dynamic')
    window = 100   # 2 * 50 kHz / 1 kHz
    n = t_in.size // window
    expect_t, expect_v = [], []
    for w in range(n + 1):                               # plain loop as the reference
        seg = slice(w * window, min((w + 1) * window, t_in.size))
        lo, hi = sorted((int(np.argmin(f_in[seg])), int(np.argmax(f_in[seg]))))
        expect_t += [t_in[seg][lo], t_in[seg][hi]]
        expect_v += [f_in[seg][lo], f_in[seg][hi]]
    v = v * 1e3                                          # the recording shows kN
    np.testing.assert_allclose(v, expect_v, rtol=1e-15)
    np.testing.assert_allclose(t, expect_t, atol=1e-9)
    assert v.size == 2 * n + 2   # full windows + the final partial window flushed by close()
    np.testing.assert_allclose([v.max(), v.min()], [f_in.max(), f_in.min()], rtol=1e-15)
    np.testing.assert_allclose(t[np.argmax(v)], t_in[np.argmax(f_in)], atol=1e-9)


def decode_levels(packed, lut):
    """Map packed RGBA uint32 colours back to their index in the colour table."""
    lut_packed = (lut[:, 0].astype(np.uint64) << 24 | lut[:, 1].astype(np.uint64) << 16
                  | lut[:, 2].astype(np.uint64) << 8 | lut[:, 3].astype(np.uint64))
    diff = np.abs(np.asarray(packed, np.int64)[:, None] - lut_packed[None, :].astype(np.int64))
    return np.argmin(diff, axis=1)


def test_surfaces_coloured_by_von_mises(tmp_path, gearset):
    g = pair_geometry(gearset)
    basis, (a, b) = synthetic_basis(gearset)
    block = synthetic_block(gearset, 0.0, 10000)        # 0.2 s
    vm_max = 5e8
    path = tmp_path / 'mesh.rrd'
    with RerunLogger(basis=basis, path=path, gearset=gearset, max_mesh_hz=25.0,
                     vm_max=vm_max) as logger:
        logger.log_block(block)
    assert logger.mesh_updates == 5                     # t = 0.00002, 0.04, ..., 0.16 s
    rec = read_recording(path)
    owner = basis.surface_vertex_gear
    lut = colormap('turbo')
    for gear, name in enumerate(('pinion', 'wheel')):
        static = rec[f'world/{name}/rotor/surface']['static']
        nv = int(np.sum(owner == gear))
        assert len(static['Mesh3D:vertex_positions'][0]) == nv
        assert len(static['Mesh3D:triangle_indices'][0]) == nv   # band: n quads, 2n verts
        (times, comps), = rec[f'world/{name}/rotor/surface']['temporal']
        stamps = times['stamp'].cast('int64').to_numpy() * 1e-9
        np.testing.assert_allclose(np.diff(stamps), 0.04, atol=1.0 / RATE)
        colours = comps['Mesh3D:vertex_colors'].to_pylist()
        assert [len(c) for c in colours] == [nv] * 5
        index = np.searchsorted(block.t, stamps - 1e-12)
        z = (g.pinion.teeth, g.wheel.teeth)[gear]
        per = PER_TOOTH[gear]
        ring_n = z * per
        idx = np.arange(nv)
        shift = -per if gear == 0 else per
        back = (idx % ring_n + shift) % ring_n + (idx // ring_n) * ring_n

        def field_at(i):
            """Closed-form field (nv,) at sample i: pair 0 on tooth 0, pair 1 ahead."""
            s = (block.mesh_phase[i] + np.arange(2)) * g.base_pitch
            double = s[1] <= g.path_of_contact
            share = (0.5, 0.5) if double else (1.0, 0.0)
            ref = [block.force_dynamic[i] * share[j] * (a[gear, owner == gear]
                                                        + b[gear, owner == gear] * s[j])
                   for j in range(2)]
            # Tooth ahead: vertex v takes the reference field at v rotated back one pitch.
            # The pinion turns +z (ring index - per), the wheel -z (ring index + per).
            return ref[0] + (ref[1][back] if double else 0.0)

        for k, i in enumerate(index):
            # The colour is the per-vertex peak over the update's interval (every sample since
            # the previous update), by brute force over all its samples here.
            first = 0 if k == 0 else index[k - 1] + 1
            peak = np.max([field_at(j) for j in range(first, i + 1)], axis=0)
            expect = np.clip(peak * 255.0 / vm_max, 0, 255)
            got = decode_levels(colours[k], lut)
            # 32 phase bins: within a bin the field varies by < 1 % of its top here.
            assert np.all(got <= expect + 1) and np.all(got >= expect - 3), (name, k)
            instant = np.clip(field_at(i) * 255.0 / vm_max, 0, 255)
            assert np.all(got >= instant - 1)
            if k:
                assert np.max(got - instant) > 5             # the peak, not the last sample
        assert np.ptp(decode_levels(colours[0], lut)) > 5      # a field, not one colour


def test_contact_lines_on_the_path_of_contact(tmp_path, gearset):
    g = pair_geometry(gearset)
    block = synthetic_block(gearset, 0.0, 10000)
    path = tmp_path / 'contact.rrd'
    with RerunLogger(path=path, gearset=gearset, max_mesh_hz=50.0) as logger:
        logger.log_block(block)
    rec = read_recording(path)
    (times, comps), = rec['world/contact_lines']['temporal']
    stamps = times['stamp'].cast('int64').to_numpy() * 1e-9
    strips = comps['LineStrips3D:strips'].to_pylist()
    assert len(strips) == 10
    for stamp, lines in zip(stamps, strips):
        phase = block.mesh_phase[np.searchsorted(block.t, stamp - 1e-12)]
        s = (phase + np.arange(2)) * g.base_pitch
        s = s[s <= g.path_of_contact]
        assert len(lines) == len(s)
        for line, s_j in zip(lines, s):
            p = np.mean(np.asarray(line), axis=0)
            # Independent reference: radii of the contact point from geometry.PairGeometry.
            np.testing.assert_allclose(np.hypot(p[0], p[1]), g.contact_radius_pinion(s_j),
                                       rtol=1e-6)
            np.testing.assert_allclose(np.hypot(p[0] - g.centre_distance, p[1]),
                                       g.contact_radius_wheel(s_j), rtol=1e-6)
            np.testing.assert_allclose(np.ptp(np.asarray(line)[:, 2]), 0.020, rtol=1e-6)
    # The pinion turns from the meshed FE position (tooth 0 centred on +x) so that the
    # reference pair touches at s_0 = phase p_b. Reference: where the involute drive flank of
    # tooth 0 crosses the line of action, found by root finding on the flank polar equation.
    alpha_w = g.working_pressure_angle
    n = np.array([math.sin(alpha_w), math.cos(alpha_w)])
    t1 = g.pinion.base_radius * np.array([math.cos(alpha_w), -math.sin(alpha_w)])
    psi_b = g.pinion.pitch_thickness / (2 * g.pinion.pitch_radius) + (
        math.tan(gearset.pinion.pressure_angle) - gearset.pinion.pressure_angle)

    def off_line(r):
        a_r = math.acos(g.pinion.base_radius / r)
        theta = psi_b - (math.tan(a_r) - a_r)
        p = r * np.array([math.cos(theta), math.sin(theta)]) - t1
        return p[0] * n[1] - p[1] * n[0]

    r_c = brentq(off_line, g.pinion.base_radius * (1 + 1e-9), g.pinion.tip_radius)
    s_ref = math.sqrt(r_c ** 2 - g.pinion.base_radius ** 2) - g.approach_start
    quat = rec['world/pinion/rotor']['temporal'][0][1]['Transform3D:quaternion'].to_pylist()
    for k in (0, 3, 7):
        phase = block.mesh_phase[np.searchsorted(block.t, stamps[k] - 1e-12)]
        np.testing.assert_allclose(2.0 * math.atan2(quat[k][0][2], quat[k][0][3]),
                                   (phase * g.base_pitch - s_ref) / g.pinion.base_radius,
                                   rtol=1e-6, atol=1e-9)


def test_modes_animated(tmp_path, gearset):
    basis, _ = synthetic_basis(gearset)
    path = tmp_path / 'modes.rrd'
    frames, amplitude = 8, 0.05
    with RerunLogger(basis=basis, path=path, gearset=gearset, mode_frames=frames,
                     mode_amplitude=amplitude):
        pass
    rec = read_recording(path)
    g = pair_geometry(gearset)
    for i, gear in enumerate(basis.mode_gear):
        entity = mode_entity(basis, i)
        (times, comps), = rec[entity]['temporal']
        np.testing.assert_array_equal(times['mode_phase'].to_numpy(), np.arange(frames))
        pos = np.array(comps['Mesh3D:vertex_positions'].to_pylist()[frames // 4])   # sin = 1
        rest = np.array(comps['Mesh3D:vertex_positions'].to_pylist()[0])
        tip = (g.pinion.tip_radius, g.wheel.tip_radius)[gear]
        np.testing.assert_allclose(np.max(np.linalg.norm(pos - rest, axis=1)),
                                   amplitude * tip, rtol=1e-5)
        label = rec[f'{entity}/label']['static']['Points3D:labels'][0][0]
        assert f'{basis.frequencies[i]:.1f} Hz' in label
        assert len(rec[entity]['static']['Mesh3D:vertex_colors'][0]) == rest.shape[0]
    table = rec['modes/table']['static']['TextDocument:text'][0][0]
    assert '| 3 | 1755.15 | pinion | 0.0200 |' in table
    # With twin data the recording opens on `stamp`: each mode is there too, at its peak.
    path2 = tmp_path / 'modes_and_block.rrd'
    with RerunLogger(basis=basis, path=path2, gearset=gearset, mode_amplitude=amplitude,
                     max_mesh_hz=0) as logger:
        logger.log_block(synthetic_block(gearset, 2.0, 100))
    chunks = read_recording(path2)['modes/mode_02_1651Hz_wheel']['temporal']
    (times, comps), = [c for c in chunks if 'stamp' in c[0]]
    np.testing.assert_allclose(times['stamp'].cast('int64').to_numpy() * 1e-9, 2.0 + 1 / RATE)
    peak = np.array(comps['Mesh3D:vertex_positions'].to_pylist()[0])
    rest_wheel = basis.surface_vertices[basis.surface_vertex_gear == 1] - [g.centre_distance, 0, 0]
    np.testing.assert_allclose(np.max(np.linalg.norm(peak - rest_wheel, axis=1)),
                               amplitude * g.wheel.tip_radius, rtol=1e-5)
    # One mode view (a picker: the first mode visible, the others off in the blueprint tree),
    # not a tab per mode.
    views = blueprint_views(path)
    assert [o for n, o in views.items() if n.startswith('Mode shapes')] == ['modes']
    assert len([o for o in views.values() if o.startswith('modes')]) == 2   # + mode table
    hidden = blueprint_hidden(path)
    assert hidden == {mode_entity(basis, i) for i in (1, 2)} | {
        mode_entity(basis, i) + '/label' for i in (1, 2)}


def test_unreachable_viewer_does_not_block(tmp_path):
    sock = socket.socket()
    sock.bind(('127.0.0.1', 0))
    port = sock.getsockname()[1]
    sock.close()                                        # nothing listens on this port now
    start = time.perf_counter()
    logger = RerunLogger(path=tmp_path / 'file.rrd', address=f'127.0.0.1:{port}')
    logger.log_block(SimpleNamespace(t=np.arange(1.0, 11.0), force_dynamic=np.arange(10.0)))
    logger.close()
    assert time.perf_counter() - start < 5.0
    assert not logger.live and 'no rerun viewer' in logger.error
    t, v = scalar_series(read_recording(tmp_path / 'file.rrd'), 'series/force/dynamic')
    np.testing.assert_allclose(v, np.arange(10.0) * 1e-3, rtol=1e-15, atol=0.0)   # kN
    alone = RerunLogger(address=f'127.0.0.1:{port}')      # no sink at all: disabled, no crash
    alone.log_block(SimpleNamespace(t=np.arange(3.0), force_dynamic=np.ones(3)))
    alone.close()
    assert not alone.enabled and alone.samples == 3


def test_live_viewer_connection(tmp_path):
    sock = socket.socket()
    sock.bind(('127.0.0.1', 0))
    port = sock.getsockname()[1]
    sock.close()
    server = rr.RecordingStream('viewer_stand_in')       # a gRPC proxy, as `rerun --serve`
    server.serve_grpc(grpc_port=port)
    try:
        logger = RerunLogger(address=grpc_url(port), path=tmp_path / 'both.rrd')
        logger.log_block(SimpleNamespace(t=np.arange(5.0), force_dynamic=np.ones(5)))
        start = time.perf_counter()
        logger.close()
        assert time.perf_counter() - start < 5.0
        assert logger.live and logger.error is None
    finally:
        server.disconnect()


def test_bad_input_is_rejected(tmp_path):
    with pytest.raises(ValueError, match='file path and/or a viewer address'):
        RerunLogger()
    logger = RerunLogger(path=tmp_path / 'bad.rrd')
    with pytest.raises(ValueError, match='force_dynamic'):
        logger.log_block(SimpleNamespace(t=np.arange(4.0), force_dynamic=np.ones(3)))
    logger.close()
    with pytest.raises(RuntimeError, match='after close'):
        logger.log_block(SimpleNamespace(t=np.arange(4.0)))
    assert grpc_url('10.0.0.2') == 'rerun+http://10.0.0.2:9876/proxy'
    blocked = tmp_path / 'file'
    blocked.write_text('')                                # a file where a directory should be
    with pytest.raises(OSError):
        RerunLogger(path=blocked / 'x.rrd')
    nested = RerunLogger(path=tmp_path / 'new' / 'dir' / 'x.rrd')   # parents are created
    nested.close()
    assert (tmp_path / 'new' / 'dir' / 'x.rrd').is_file()


def test_message_stamps_timeline(tmp_path, gearset):
    path = tmp_path / 'stamps.rrd'
    block = synthetic_block(gearset, 3.0, 1000)
    end = 1_765_000_000_123_456_789                      # a ROS wall-clock stamp (ns)
    with RerunLogger(path=path, max_mesh_hz=0) as logger:
        logger.log_block(block, stamp_end_ns=end)
        logger.log_warning((end + 5_000_000) * 1e-9, 'speed sensor stale')
    rec = read_recording(path)
    (times, _), = rec['series/force/static']['temporal']
    assert str(times['stamp'].type) == 'timestamp[ns]'
    got = times['stamp'].cast('int64').to_numpy()
    expect = end - np.round((block.t[-1] - block.t) * 1e9).astype(np.int64)
    assert np.max(np.abs(got - expect)) == 0
    assert np.all(np.diff(got) == 20_000)                # 50 kHz grid, exactly
    stamps = [times['stamp'].cast('int64').to_numpy()[0] for times, _ in
              rec['warnings']['temporal']]
    assert abs(sorted(stamps)[-1] - (end + 5_000_000)) < 1_000   # float s -> ns at 1.7e9 s


@pytest.fixture(scope='module')
def fe_basis(tmp_path_factory):
    """
    Build a real coarse full-ring FE basis with gear_twin_precompute (4-node tets, 4 modes, ~3 s).

    A smaller pair than the paper's (19/33 teeth, b = 10 mm, same module and material) keeps the
    mesh small; what is tested is the frame shared by the FE mesh and the viewer.
    """
    from gear_twin.cli.precompute import main as precompute
    tmp = tmp_path_factory.mktemp('fe')
    text = default_gearset_path().read_text()
    for old, new in (('n_modes: 20', 'n_modes: 4'), ('  teeth: 38', '  teeth: 19'),
                     ('  teeth: 65', '  teeth: 33'), ('face_width: 0.020 ', 'face_width: 0.010 ')):
        assert text.count(old) >= 1, old
        text = text.replace(old, new)
    config = tmp / 'gearset.yaml'
    config.write_text(text)
    out = tmp / 'basis.npz'
    assert precompute(['--config', str(config), '--out', str(out), '--preset', 'coarse',
                       '--order', '1', '--quiet', '--solution', 'full']) == 0
    return config, out


def test_view_cli_on_a_real_basis(tmp_path, fe_basis, capsys):
    from gear_twin.fe.basis import load_basis
    from gear_twin.cli.view import main
    config, npz = fe_basis
    out = tmp_path / 'modes.rrd'
    assert main([str(npz), '--out', str(out), '--config', str(config), '--frames', '6']) == 0
    assert 'wrote' in capsys.readouterr().out
    basis = load_basis(npz)
    rec = read_recording(out)
    for i, f in enumerate(basis.frequencies):
        entity = mode_entity(basis, i)
        (times, comps), = rec[entity]['temporal']
        assert times['mode_phase'].to_pylist() == list(range(6))
        nv = int(np.sum(basis.surface_vertex_gear == basis.mode_gear[i]))
        assert len(comps['Mesh3D:vertex_positions'][0]) == nv
        assert f'{f:.1f} Hz' in rec[f'{entity}/label']['static']['Points3D:labels'][0][0]
    assert f'| 1 | {basis.frequencies[0]:.2f} |' in rec['modes/table']['static'][
        'TextDocument:text'][0][0]
    assert not any(e.startswith('series/') for e in rec)        # basis layout: no series
    bare = tmp_path / 'bare.rrd'                                  # no --config: frame of the file
    assert main([str(npz), '--out', str(bare)]) == 0
    wheel = read_recording(bare)['world/wheel']['static']['Transform3D:translation'][0][0]
    a = pair_geometry(load_gearset(config)).centre_distance
    np.testing.assert_allclose(wheel, [a, 0.0, 0.0], rtol=1e-7, atol=1e-12)   # float32
    assert main([str(tmp_path / 'missing.npz')]) == 2             # clear error, no traceback
    assert 'gear_twin_precompute' in capsys.readouterr().err


def test_real_basis_hot_spot_lands_on_the_contact_point(tmp_path, fe_basis):
    """At phase 0 the reference pinion tooth is loaded at A: its hottest vertex must be there."""
    _hot_spot_on_the_contact_point(tmp_path, *fe_basis)


def test_cyclic_basis_hot_spot_lands_on_the_contact_point(tmp_path, fe_basis):
    """
    The same frame check with a cyclic-symmetry basis (10-node tetrahedra).

    With 4-node tetrahedra the wheel's hottest vertex of the cyclic basis is its coast fillet
    (compressive root, 66.8 kPa per N against 63.9 at the contact line of the sector's own
    mesh, 8 mm from A): the coarse linear tetrahedra of a different mesh than the pair mesh's
    tooth 0 (55.5 kPa there), not the expansion. The cyclic field equals the full ring of the
    same sectors node for node (test_fe_cyclic), and 10-node or finer 4-node meshes put the
    peak on A in both models; the contact peak itself is then the test of the frame.
    """
    from gear_twin.cli.precompute import main as precompute
    config, _ = fe_basis
    npz = tmp_path / 'cyclic.npz'
    assert precompute(['--config', str(config), '--out', str(npz), '--preset', 'coarse',
                       '--order', '2', '--quiet', '--solution', 'cyclic']) == 0
    _hot_spot_on_the_contact_point(tmp_path, config, npz)


def _hot_spot_on_the_contact_point(tmp_path, config, npz):
    from gear_twin.fe.basis import load_basis
    gearset = load_gearset(config)
    basis = load_basis(npz, gearset)
    g = pair_geometry(gearset)
    n = 2000
    block = synthetic_block(gearset, 0.0, n)
    block.mesh_phase = np.zeros(n)                            # pair 0 at s = 0, pair 1 at p_b
    path = tmp_path / 'fe.rrd'
    with RerunLogger(basis=basis, path=path, gearset=gearset) as logger:
        logger.log_block(block)
    rec = read_recording(path)
    a = g.pinion.base_radius * np.array([math.cos(g.working_pressure_angle),
                                         -math.sin(g.working_pressure_angle)])
    a += g.approach_start * np.array([math.sin(g.working_pressure_angle),
                                      math.cos(g.working_pressure_angle)])
    # Within half the finest FE element size; a wrong frame, tooth or reference offset misses
    # A by a tooth pitch (9.4 mm) or a roll of reference_contact_s (~10 mm), a lost axis
    # translation of the wheel by the centre distance.
    size = json.loads(basis.mesh_stats)['mesh_metadata']['size_fine']
    stamp = rec['world/pinion/rotor']['temporal'][0][0]['stamp'].cast('int64').to_numpy()[0]
    for gear, name in enumerate(('pinion', 'wheel')):
        own = basis.surface_vertex_gear == gear
        hot = int(np.argmax(np.where(own, basis.surface_vm_unit[0, gear], -1.0)))
        local = int(np.sum(own[:hot]))                          # index within the gear
        entity = f'world/{name}/rotor/surface'
        rest = np.array(rec[entity]['static']['Mesh3D:vertex_positions'][0])
        assert rest.shape[0] == int(own.sum())
        x = world_points(rec, entity, rest[local:local + 1], stamp)[0]
        assert np.linalg.norm(x[:2] - a) < 0.5 * size, name
    colours = rec['world/pinion/rotor/surface']['temporal'][0][1][
        'Mesh3D:vertex_colors'].to_pylist()
    own = basis.surface_vertex_gear == 0
    hot = int(np.argmax(np.where(own, basis.surface_vm_unit[0, 0], -1.0)))
    local = int(np.sum(own[:hot]))
    level = decode_levels(colours[0], colormap('turbo'))
    # Pair 0's part alone (pair 1 can only add): F w_0(0) vm(s=0) on the default colour
    # scale, 0 .. 2 x (rated static force) x (largest FE root stress per newton).
    share0 = np.interp(0.0, basis.phase_grid, basis.load_share[:, 0], period=1.0)
    vm_max = 2.0 * gearset.rating.torque / g.pinion.base_radius * np.abs(
        basis.root_stress_unit).max()
    alone = 255.0 * block.force_dynamic[0] * share0 * basis.surface_vm_unit[0, 0, hot] / vm_max
    assert alone > 10.0 and level[local] >= int(alone) - 1
    assert np.ptp(level) > 20


def test_real_twin_blocks(tmp_path, gearset):
    """The real TwinBlock class: every field the viewer logs exists and reads back unchanged."""
    from dataclasses import fields
    from gear_twin.twin.twin import TwinBlock
    names = {f.name for f in fields(TwinBlock)}
    assert {s.field for s in SERIES + BLOCK_SERIES} <= names
    blocks = []
    for k in range(2):                 # built directly: Twin.advance may JIT-compile for 20 s
        fake = synthetic_block(gearset, 0.08 * k, 4000, k)
        blocks.append(TwinBlock(**{n: getattr(fake, n) for n in names if hasattr(fake, n)}))
    path = tmp_path / 'twin.rrd'
    with RerunLogger(path=path, gearset=gearset) as logger:
        for block in blocks:
            logger.log_block(block)
    rec = read_recording(path)
    for series in SERIES:
        _, v = scalar_series(rec, series.entity)
        expect = np.concatenate([np.asarray(getattr(b, series.field), float) for b in blocks])
        np.testing.assert_allclose(v, shown(series, expect), rtol=1e-15, atol=0.0,
                                   err_msg=series.entity)
    _, damage = scalar_series(rec, 'series/damage/wheel')
    np.testing.assert_allclose(damage, np.log10([b.damage_wheel for b in blocks]), rtol=1e-15)
    assert logger.mesh_updates == 4 and logger.error is None     # 0.16 s at 25 Hz


def test_small_blocks_are_batched(tmp_path, gearset):
    """A live node's small windows: queued and sent as few chunks, values unchanged."""
    whole = synthetic_block(gearset, 0.0, 10000)
    path = tmp_path / 'small.rrd'
    with RerunLogger(path=path, max_mesh_hz=0, batch_samples=4000, max_latency=1e9) as logger:
        for k in range(50):
            part = slice(200 * k, 200 * (k + 1))
            logger.log_block(SimpleNamespace(t=whole.t[part], force_dynamic=whole.force_dynamic[
                part], damage_pinion=float(k)))
    rec = read_recording(path)
    t, v = scalar_series(rec, 'series/force/dynamic')
    np.testing.assert_allclose(v, whole.force_dynamic * 1e-3, rtol=1e-15, atol=0.0)
    np.testing.assert_allclose(t, whole.t, atol=1e-9)
    assert len(rec['series/force/dynamic']['temporal']) == 3     # 4000 + 4000 + 2000 at close
    _, damage = scalar_series(rec, 'series/damage/pinion')
    np.testing.assert_allclose(damage, np.log10(np.arange(1.0, 50.0)), rtol=1e-15)   # 0: none


def test_bodies_in_place_at_every_update(tmp_path, gearset):
    """
    Composed as rerun draws them, both gears sit on their axes and turn in mesh.

    Reference: the gear-set geometry (axes at 0 and a on x; tip radii) and the kinematics of a
    pair in mesh, wheel angle increment = -(z1 / z2) x pinion angle increment.
    """
    g = pair_geometry(gearset)
    basis, _ = synthetic_basis(gearset)
    block = synthetic_block(gearset, 0.0, 10000)
    path = tmp_path / 'place.rrd'
    with RerunLogger(basis=basis, path=path, gearset=gearset, max_mesh_hz=50.0) as logger:
        logger.log_block(block)
    rec = read_recording(path)
    stamps = rec['world/wheel/rotor']['temporal'][0][0]['stamp'].cast('int64').to_numpy()
    assert stamps.size == 10
    axes = ([0.0, 0.0, 0.0], [g.centre_distance, 0.0, 0.0])
    tips = (g.pinion.tip_radius, g.wheel.tip_radius)
    angle = {}
    for gear, name in enumerate(('pinion', 'wheel')):
        entity = f'world/{name}/rotor/surface'
        rest = np.array(rec[entity]['static']['Mesh3D:vertex_positions'][0], np.float64)
        for stamp in stamps:
            world = world_points(rec, entity, rest, stamp)
            # The ring is symmetric: its centroid is the axis, whatever the rotation.
            np.testing.assert_allclose(world.mean(axis=0), axes[gear], atol=1e-6)
            np.testing.assert_allclose(np.hypot(*(world - axes[gear])[:, :2].T), tips[gear],
                                       rtol=1e-6)
            v = world[0] - axes[gear]
            angle.setdefault(name, []).append(math.atan2(v[1], v[0]))
    dp = np.diff(np.unwrap(angle['pinion']))
    dw = np.diff(np.unwrap(angle['wheel']))
    assert np.all(np.abs(dp) > 1e-3)                       # the pinion turns
    np.testing.assert_allclose(dw, -g.pinion.teeth / g.wheel.teeth * dp, rtol=0.0,
                               atol=1e-6)            # float32 vertex positions
    # The axis frames are static, the rotations temporal, each on its own entity.
    for name in ('pinion', 'wheel'):
        assert 'Transform3D:translation' in rec[f'world/{name}']['static']
        assert not rec[f'world/{name}']['temporal']


def blueprint_axes(path):
    """Return {view name: (y-range or None, legend visible)} of the recording's TimeSeriesViews."""
    reader = RrdReader(path)
    names, ranges, legends = {}, {}, {}
    for chunk in reader.stream(store=reader.blueprints()[-1]):
        batch = chunk.to_record_batch()
        entity = chunk.entity_path
        if 'ViewBlueprint:class_identifier' in batch.schema.names and \
                batch.column('ViewBlueprint:class_identifier').to_pylist() == [['TimeSeries']]:
            names[entity] = batch.column('ViewBlueprint:display_name').to_pylist()[0][0]
        if entity.endswith('/ScalarAxis'):
            ranges[entity[:-len('/ScalarAxis')]] = batch.column('ScalarAxis:range').to_pylist()[
                0][0]
        if entity.endswith('/PlotLegend'):
            legends[entity[:-len('/PlotLegend')]] = batch.column(
                'PlotLegend:visible').to_pylist()[0][0]
    return {name: (ranges.get(view), legends.get(view)) for view, name in names.items()}


def test_y_ranges_contain_the_data_and_legends_sit_above_it(tmp_path, gearset):
    path = tmp_path / 'ranges.rrd'
    blocks = [synthetic_block(gearset, 0.0, 5000, 1), synthetic_block(gearset, 0.1, 5000, 2)]
    blocks[1].force_dynamic[1234] = 9.9e3                  # one spike: must be in range
    with RerunLogger(path=path, gearset=gearset, max_mesh_hz=0) as logger:
        for block in blocks:
            logger.log_block(block)
    rec = read_recording(path)
    axes = blueprint_axes(path)
    views = blueprint_views(path)
    checked = 0
    for name, (y_range, legend) in axes.items():
        origin = views[name]
        values = np.concatenate([scalar_series(rec, e)[1] for e in rec
                                 if (e == origin or e.startswith(origin + '/'))
                                 and rec[e]['temporal']])
        lo, hi = values.min(), values.max()
        span = max(hi - lo, 1e-12)
        assert y_range is not None, name
        assert y_range[0] <= lo and y_range[1] >= hi, (name, y_range, lo, hi)
        n_series = len([e for e in SERIES_BY_ENTITY if e.startswith(origin + '/')])
        if n_series > 1:
            assert legend is True, name
            # Head room above the data for the legend: a third of the span per entry.
            assert y_range[1] >= hi + 0.3 * n_series * span, name
        else:
            assert legend is False, name                    # one series: named in the title
        unit = unit_of(name)
        assert all(unit_of(SERIES_BY_ENTITY[e].name) == unit for e in rec
                   if e in SERIES_BY_ENTITY and (e == origin or e.startswith(origin + '/'))), name
        checked += 1
    assert checked >= 10
    assert axes['Mesh force (kN)'][0][1] >= 9.9             # the spike, in kN


def test_colour_scale_is_a_view_beside_the_gears(tmp_path, gearset):
    basis, _ = synthetic_basis(gearset)
    path = tmp_path / 'scale.rrd'
    vm_max = 3.0e8
    with RerunLogger(basis=basis, path=path, gearset=gearset, vm_max=vm_max) as logger:
        logger.log_block(synthetic_block(gearset, 0.0, 2000))
    rec = read_recording(path)
    views = blueprint_views(path)
    assert views['MPa'] == 'legend/von_mises'             # its scale; the title says von Mises
    gears = [n for n, o in views.items() if o == 'world']
    assert gears == ['Gears: peak von Mises per 40 ms 0–300 MPa']
    image = rec['legend/von_mises']['static']
    buffer = np.frombuffer(bytes(image['Image:buffer'][0][0]), np.uint8)
    fmt = image['Image:format'][0][0]
    rgb = buffer.reshape(fmt['height'], fmt['width'], 3)
    lut = colormap('turbo')
    np.testing.assert_array_equal(rgb[0, 0], lut[255, :3])     # top: the top of the scale
    np.testing.assert_array_equal(rgb[-1, 0], lut[0, :3])
    labels = rec['legend/von_mises/ticks']['static']['Points2D:labels'][0]
    assert labels == ['0 MPa', '75 MPa', '150 MPa', '225 MPa', '300 MPa']
    rows = np.array(rec['legend/von_mises/ticks']['static']['Points2D:positions'][0])[:, 1]
    np.testing.assert_allclose(rows, 255.0 * (1.0 - np.array([0, 75, 150, 225, 300]) / 300.0))


def sweep_block(gearset, t0, n, rate, omega, factor):
    """Return a TwinBlock-like sweep: speed omega(t) rad/s and dynamic factor factor(t)."""
    t = t0 + (np.arange(n) + 1) / rate
    f_s = gearset.rating.torque / pair_geometry(gearset).pinion.base_radius
    k = factor(t)
    return SimpleNamespace(t=t, speed=omega(t), dynamic_factor=k, force_dynamic=f_s * k,
                           force_static=np.full(n, f_s), contact=np.ones(n, np.int8),
                           warnings=())


def test_warnings_at_their_time_and_at_each_crossing_peak(tmp_path, gearset):
    from gear_twin.model.resonance import Mode, ResonanceChecker
    z1 = gearset.pinion.teeth
    rate = 10e3
    f_a, f_b = 1000.0, 1600.0                                # two modes the sweep crosses
    modes = (Mode('mode A', f_a), Mode('mode B', f_b))
    checker = ResonanceChecker(modes, z1, harmonics=1, band=0.10)
    w_a, w_b = (2.0 * math.pi * f / z1 for f in (f_a, f_b))   # crossing speeds, h = 1

    def omega(t):                                            # linear sweep over 0..4 s
        return 0.8 * w_a + (1.2 * w_b - 0.8 * w_a) * t / 4.0

    t_a = 4.0 * (w_a - 0.8 * w_a) / (1.2 * w_b - 0.8 * w_a)
    t_pk = t_a + 0.013                                       # the peak lags the crossing

    def factor(t):        # a resonance bump at A; a slow rise only through B's band
        return 1.0 + 3.0 * np.exp(-((t - t_pk) / 0.02) ** 2) + 0.01 * t

    path = tmp_path / 'warn.rrd'
    blocks = [sweep_block(gearset, 0.5 * k, 5000, rate, omega, factor) for k in range(8)]
    blocks[1].warnings = ('resonance: a text made at the block mean speed',)
    blocks[2].contact[1717:1800] = 0
    blocks[2].warnings = ('contact loss: teeth off the drive flank',)
    with RerunLogger(path=path, gearset=gearset, max_mesh_hz=0, resonance=checker) as logger:
        for block in blocks:
            logger.log_block(block)
    rec = read_recording(path)
    got = []
    for times, comps in rec['warnings']['temporal']:
        got += zip(times['stamp'].cast('int64').to_numpy(),
                   [x[0] for x in comps['TextLog:text'].to_pylist()])
    got = {text: ns for ns, text in got}
    # Reference by brute force: A's band holds the samples with |z1 w / (2 pi f_a) - 1| <= 0.1;
    # its peak is the largest K among them.
    t = np.concatenate([b.t for b in blocks])
    k = np.concatenate([b.dynamic_factor for b in blocks])
    w = np.concatenate([b.speed for b in blocks])
    band = np.abs(z1 * w / (2.0 * math.pi * f_a) - 1.0) <= 0.10
    i = np.flatnonzero(band)[np.argmax(k[band])]
    peaks = {text: ns for text, ns in got.items() if text.startswith('resonance peak')}
    assert len(peaks) == 1, peaks                            # none at B: K only rises there
    (text, ns), = peaks.items()
    assert abs(ns * 1e-9 - t[i]) < 0.5 / rate
    assert abs(t[i] - t_pk) < 1.0 / rate
    assert f'K = {k[i]:.2f}' in text and 'mode A (1000.0 Hz' in text
    assert f'at {w[i] * 30.0 / math.pi:.0f} rpm' in text
    # The twin's texts: resonance at the sample nearest the block's mean speed (its middle in
    # a linear sweep), contact loss at its first sample off the flank.
    b = blocks[1]
    mid = b.t[np.argmin(np.abs(b.speed - b.speed.mean()))]
    assert abs(got['resonance: a text made at the block mean speed'] * 1e-9 - mid) < 0.5 / rate
    assert abs(mid - 0.5 * (b.t[0] + b.t[-1])) < 1.0 / rate
    assert abs(got['contact loss: teeth off the drive flank'] * 1e-9
               - blocks[2].t[1717]) < 0.5 / rate
    # Resonance texts never read "-0.0 %" (a speed just below the crossing).
    text, = checker.check(w_a * (1.0 - 2e-4))
    assert '+0.0 %' in text and '-0.0' not in text


def count_chunks(path):
    """Return the number of data chunks of the recording (not its blueprint)."""
    return sum(1 for _ in RrdReader(path).stream())


def test_recording_is_compacted(tmp_path, gearset):
    basis, _ = synthetic_basis(gearset)
    paths = {}
    for compact in (False, True):
        paths[compact] = tmp_path / f'compact_{compact}.rrd'
        with RerunLogger(basis=basis, path=paths[compact], gearset=gearset, compact=compact,
                         recording_id='same') as logger:
            for k in range(12):
                logger.log_block(synthetic_block(gearset, 0.04 * k, 2000, k))
        assert logger.error is None
    loose, tight = (count_chunks(paths[c]) for c in (False, True))
    rec_loose, rec_tight = read_recording(paths[False]), read_recording(paths[True])
    # Lower bound: one chunk per entity and kind (static / temporal) plus a few for the
    # entities that carry both; compacted, the file is within a few chunks of it.
    kinds = sum(bool(r['static']) + bool(r['temporal']) for r in rec_tight.values())
    assert tight <= kinds + 5 and loose > 2 * tight, (loose, tight, kinds)
    for series in SERIES:
        np.testing.assert_array_equal(scalar_series(rec_tight, series.entity)[1],
                                      scalar_series(rec_loose, series.entity)[1])
    assert blueprint_views(paths[True]).keys() == blueprint_views(paths[False]).keys()
    from gear_twin.viz.rrd import compact_rrd
    bad = tmp_path / 'not_a_recording.rrd'
    bad.write_bytes(b'not an rrd file')
    reason = compact_rrd(bad)
    assert 'left uncompacted' in reason and bad.read_bytes() == b'not an rrd file'
    assert not (tmp_path / 'not_a_recording.rrd.optimize.rrd').exists()
