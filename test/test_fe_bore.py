"""
The bore of every gear is the fixed boundary: its node set must be exactly the bore surface.

For each mesh preset and several gear sets (small bores of a few modules included), every node
of ``<gear>_bore`` (the 10-node elements' mid-edge nodes too) lies on the bore cylinder to
rounding, every node on that cylinder is in the set, the bore circle has enough corners, and no
curved element is inverted. The reference is the geometry itself (radius, face width).
"""

import dataclasses
import math

from gear_twin.fe.mesh import BORE_SEGMENTS, mesh_gear_pair, min_jacobian_ratio
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
import numpy as np
import pytest


def _gearset(module=None, bore=None):
    g = load_gearset(default_gearset_path())
    if module is not None:
        scale = module / g.pinion.module
        g = dataclasses.replace(
            g, pinion=dataclasses.replace(g.pinion, module=module,
                                          bore_radius=g.pinion.bore_radius * scale),
            wheel=dataclasses.replace(g.wheel, module=module,
                                      bore_radius=g.wheel.bore_radius * scale))
    if bore is not None:
        g = dataclasses.replace(g, pinion=dataclasses.replace(g.pinion, bore_radius=bore))
    return g


CASES = [
    ('coarse', {}),                                  # the paper set, 15 mm bore (5 modules)
    ('coarse', {'bore': 0.006}),                     # 2 modules: the coarse elements span it
    ('coarse', {'module': 0.002, 'bore': 0.005}),    # another module, 2.5 modules bore
    ('medium', {'bore': 0.006}),
    ('paper', {'bore': 0.006}),
]


@pytest.mark.slow
@pytest.mark.parametrize('preset, change', CASES,
                         ids=[f'{p}-' + ('-'.join(f'{k}{v:g}' for k, v in c.items()) or 'paper')
                              for p, c in CASES])
def test_bore_set_is_exactly_the_bore_surface(preset, change):
    g = _gearset(**change)
    mesh = mesh_gear_pair(g, preset=preset, order=2, gears=('pinion',), n_contact=3)
    rb, b = g.pinion.bore_radius, g.pinion.face_width
    idx = mesh.node_sets['pinion_bore']
    x = mesh.nodes
    r = np.hypot(x[:, 0], x[:, 1])
    # every node of the set on the cylinder, mid-edge nodes included
    assert np.max(np.abs(r[idx] - rb)) <= 1e-12 + 1e-9 * rb, np.max(np.abs(r[idx] - rb))
    assert np.all(np.abs(x[idx, 2]) <= 0.5 * b * (1 + 1e-12))
    # every node on the cylinder is in the set (nothing else lies on the bore)
    on = np.flatnonzero(np.abs(r - rb) <= 1e-9 * rb)
    assert np.array_equal(np.sort(on), np.sort(idx))
    # mid-edge nodes of the bore faces are on the arc, not on the chord
    faces = mesh.surface_faces
    bore_faces = faces[np.all(np.isin(faces, idx), axis=1)]
    assert len(bore_faces) > 0
    mids = np.unique(bore_faces[:, 3:])
    assert np.max(np.abs(r[mids] - rb)) <= 1e-9 * rb
    # the circle is resolved: the corner nodes at one end face
    corners = np.unique(bore_faces[:, :3])
    end = corners[np.abs(x[corners, 2] + 0.5 * b) < 1e-9 * b]
    n_corners = np.unique(np.round(np.arctan2(x[end, 1], x[end, 0]), 9)).size
    size = mesh.metadata['bore_size']['pinion']
    if size is not None:     # re-meshed with that size at the bore: 2 pi r / size corners
        assert size <= 2.0 * math.pi * rb / BORE_SEGMENTS
        assert n_corners >= 0.9 * 2.0 * math.pi * rb / size
    assert n_corners >= 6
    # Between the nodes, each quadratic edge deviates from the cylinder only by the quadratic
    # interpolation error of its arc (mid-node on the geometry): closed form at t = 1/4, for
    # an arc of angle 2 phi, r |1 - sqrt((cos(phi) / 4 + 3 / 4)^2 + sin(phi)^2 / 4)|; a
    # mid-node pulled onto the chord would exceed it by about the sagitta r (1 - cos phi).
    worst, n_edges = 0.0, 0
    for a, c, mid in ((0, 1, 3), (1, 2, 4), (2, 0, 5)):
        pa, pc, pm = x[bore_faces[:, a]], x[bore_faces[:, c]], x[bore_faces[:, mid]]
        turn = np.arctan2(pc[:, 1], pc[:, 0]) - np.arctan2(pa[:, 1], pa[:, 0])
        phi = 0.5 * np.abs(np.angle(np.exp(1j * turn)))
        bound = rb * np.abs(1.0 - np.sqrt((0.25 * np.cos(phi) + 0.75) ** 2
                                          + 0.25 * np.sin(phi) ** 2))
        for t in (0.25, 0.75):
            p = (1 - t) * (1 - 2 * t) * pa + t * (2 * t - 1) * pc + 4 * t * (1 - t) * pm
            dev = np.abs(np.hypot(p[:, 0], p[:, 1]) - rb)
            assert np.all(dev <= bound * (1 + 1e-6) + 1e-12 * rb), np.max(dev - bound)
            worst = max(worst, float(dev.max()))
        n_edges += len(phi)
    print(f'{preset} {change}: {n_corners} corners, {n_edges} bore edges, quadratic edges '
          f'within {worst / rb:.2e} r of the cylinder')
    assert min_jacobian_ratio(x, mesh.elements).min() > 0.0
