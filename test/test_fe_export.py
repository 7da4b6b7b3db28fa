"""Exports (.inp, NASTRAN, .msh) read back exactly, and CalculiX runs the .inp."""

import math
import shutil

from gear_twin.fe import export
from gear_twin.fe.mesh import mesh_box, mesh_single_gear
from gear_twin.model.params import Gear, GearSet, Material
import numpy as np
import pytest

MAT = Material()


@pytest.fixture(scope='module')
def box10():
    return mesh_box(0.1, 0.01, 0.01, 0.0025, order=2)


@pytest.fixture(scope='module')
def gear4():
    gs = GearSet(pinion=Gear(teeth=19, module=0.002, face_width=0.012, bore_radius=0.005),
                 wheel=Gear(teeth=31, module=0.002, face_width=0.012, bore_radius=0.008))
    return mesh_single_gear(gs, 'pinion', 'coarse', order=1, n_contact=3)


def test_inp_round_trip(tmp_path, box10, gear4):
    for m, etype in ((box10, 'C3D10'), (gear4, 'C3D4')):
        path = export.write_inp(m, tmp_path / f'{etype}.inp', MAT, n_modes=7)
        back = export.read_inp(path)
        assert back['etype'] == etype
        # 20-character fields for CalculiX: exact or 14 significant digits
        np.testing.assert_allclose(back['nodes'], m.nodes, rtol=1e-13, atol=1e-300)
        np.testing.assert_array_equal(back['elements'], m.elements)  # node order undone
        assert back['frequency_modes'] == 7
        fixed = export.boundary_sets(m)
        assert [b[0] for b in back['boundary']] == fixed
        assert all(b[1:] == (1, 3) for b in back['boundary'])
        for name in fixed:
            np.testing.assert_array_equal(back['node_sets'][name], m.node_sets[name])
    assert 'pinion_contact001' in back['node_sets']
    np.testing.assert_array_equal(back['elsets']['pinion'], np.arange(gear4.n_elements))
    text = (tmp_path / 'C3D4.inp').read_text()
    assert '*FREQUENCY\n7\n' in text and '*ELASTIC\n210000000000.0, 0.3\n' in text


def test_c3d10_order_is_abaqus(box10, tmp_path):
    """Abaqus C3D10: nodes 5-10 on edges 1-2, 2-3, 3-1, 1-4, 2-4, 3-4."""
    back = export.write_inp(box10, tmp_path / 'b.inp', MAT)
    rows = [ln for ln in back.read_text().splitlines() if ln.count(',') == 10]
    e = np.array([[int(v) for v in ln.split(',')[1:]] for ln in rows[:50]]) - 1
    x = box10.nodes[e]
    for j, (a, b) in enumerate(((0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3))):
        np.testing.assert_allclose(x[:, 4 + j], 0.5 * (x[:, a] + x[:, b]), atol=1e-12)


def test_nastran_fields(tmp_path, box10, gear4):
    for m in (box10, gear4):
        path = export.write_nastran(m, tmp_path / 'm.bdf', MAT, n_modes=12)
        lines = path.read_text().splitlines()
        assert lines[0] == 'SOL 103' and 'CEND' in lines and lines[-1] == 'ENDDATA'
        bulk = lines[lines.index('BEGIN BULK') + 1:-1]
        for ln in bulk:
            assert len(ln) <= 80
            if ln.startswith(('GRID*', '*')):
                assert (len(ln) - 8) % 16 == 0, ln       # large field: 8 + 16 k
            else:
                assert (len(ln) - 8) % 8 == 0, ln        # small field: 8 + 8 k
        back = export.read_nastran(path)
        assert back['cards']['GRID*'] == m.n_nodes
        assert back['cards']['CTETRA'] == m.n_elements
        assert back['cards']['EIGRL'] == 1 and back['n_modes'] == 12
        np.testing.assert_allclose(back['nodes'], m.nodes, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(back['elements'], m.elements)
        fixed = np.unique(np.concatenate([m.node_sets[n] for n in export.boundary_sets(m)]))
        np.testing.assert_array_equal(back['spc'], fixed)
        assert back['e'] == MAT.youngs_modulus and back['nu'] == MAT.poisson_ratio
        assert back['rho'] == MAT.density
        tet = [ln for ln in bulk if ln.startswith('CTETRA')][0]
        assert len(tet) == 8 + 8 * (8 if m.order == 2 else 6)   # EID PID G1..G6 | G1..G4


def test_nastran_real_format():
    assert export.nastran_real(210e9) == '2.1+11'
    assert export.nastran_real(0.3) == '.3'
    assert export.nastran_real(7850.0) == '7850.'
    assert export.nastran_real(-1.5e-7) == '-1.5-7'
    rng = np.random.default_rng(1)
    for v in np.concatenate([rng.normal(size=50) * 10.0 ** rng.integers(-9, 12, 50), [0.0]]):
        for width, rtol in ((8, 5e-3), (16, 1e-9)):   # worst case '-1.23-10'
            f = export.nastran_real(v, width)
            assert len(f) <= width and '.' in f
            assert export._nastran_to_float(f) == pytest.approx(v, rel=rtol, abs=1e-300)


def test_msh_round_trip(tmp_path, box10, gear4):
    for m in (box10, gear4):
        path = export.write_msh(m, tmp_path / 'm.msh')
        back = export.read_msh(path)
        np.testing.assert_allclose(back['nodes'], m.nodes, rtol=1e-15, atol=1e-17)
        np.testing.assert_array_equal(back['elements'], m.elements)
        for name in export.boundary_sets(m):
            dim, nodes = back['groups'][name]
            assert dim == 2
            np.testing.assert_array_equal(nodes, m.node_sets[name])
    assert back['groups']['pinion'][0] == 3


@pytest.mark.skipif(shutil.which('ccx') is None, reason='CalculiX (ccx) not installed')
def test_calculix_runs_the_inp(tmp_path, box10, gear4):
    # cantilever 100 x 10 x 10 mm: Euler-Bernoulli f1 = (1.8751^2 / 2 pi) sqrt(EI / (rho A L^4));
    # shear (Timoshenko, L/h = 10) lowers it by ~1 %, the tet10 mesh raises it slightly
    f, seconds, _ = export.run_calculix(box10, MAT, n_modes=4, workdir=tmp_path / 'box',
                                        threads=1)
    e, rho, h, length = MAT.youngs_modulus, MAT.density, 0.01, 0.1
    f_eb = 1.875104 ** 2 / (2 * math.pi) * math.sqrt(e * h ** 4 / 12 / (rho * h * h * length ** 4))
    assert f[0] == pytest.approx(f_eb, rel=0.02)
    assert f[1] == pytest.approx(f[0], rel=5e-3)            # square section: two equal modes
    # the exported gear runs too: fixed at the bore, no rigid-body modes, ascending
    fg, _, inp = export.run_calculix(gear4, MAT, n_modes=6, workdir=tmp_path / 'gear',
                                     threads=1)
    assert fg.shape == (6,) and np.all(np.diff(fg) >= 0) and fg[0] > 1000.0
    assert inp.suffix == '.inp'
