"""
Stress estimate against beam theory, mode-acceleration convergence, Hertz and the ISO fallback.

The beam: a clamped Euler-Bernoulli cantilever (cubic Hermite elements, consistent mass)
stands in for a tooth; a unit load at distance a from the root gives the root stress
6 F a / (b h^2). Its exact modes make a small ModalBasis whose load point moves up the beam
as the contact point moves along the path of contact.
"""

import math

from gear_twin.fe.basis import ModalBasis
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.model.stress import basis_tables, estimate, iso_tables, von_mises_field
from gear_twin.model.tooth_contact import rated_normal_force
import numpy as np
import pytest
import scipy.linalg

BEAM = {'length': 0.040, 'height': 0.004, 'width': 0.020, 'elements': 24}


def beam_modes(e=210e9, rho=7850.0, **kw):
    """Return (omega (n,), phi (n_dof, n), shape(a) -> (n,), root psi (n,), beam dict)."""
    p = dict(BEAM, **kw)
    n_el, length, h, b = p['elements'], p['length'], p['height'], p['width']
    le = length / n_el
    ei, ra = e * b * h ** 3 / 12.0, rho * b * h
    ke = ei / le ** 3 * np.array([[12, 6 * le, -12, 6 * le], [6 * le, 4 * le ** 2, -6 * le,
                                  2 * le ** 2], [-12, -6 * le, 12, -6 * le],
                                  [6 * le, 2 * le ** 2, -6 * le, 4 * le ** 2]])
    me = ra * le / 420.0 * np.array([[156, 22 * le, 54, -13 * le],
                                     [22 * le, 4 * le ** 2, 13 * le, -3 * le ** 2],
                                     [54, 13 * le, 156, -22 * le],
                                     [-13 * le, -3 * le ** 2, -22 * le, 4 * le ** 2]])
    nd = 2 * (n_el + 1)
    k, m = np.zeros((nd, nd)), np.zeros((nd, nd))
    for i in range(n_el):
        sl = slice(2 * i, 2 * i + 4)
        k[sl, sl] += ke
        m[sl, sl] += me
    w2, phi = scipy.linalg.eigh(k[2:, 2:], m[2:, 2:])
    phi = np.vstack([np.zeros((2, phi.shape[1])), phi])

    def shape(a):
        i = min(int(a / le), n_el - 1)
        xi = a / le - i
        n = np.array([1 - 3 * xi ** 2 + 2 * xi ** 3, le * (xi - 2 * xi ** 2 + xi ** 3),
                      3 * xi ** 2 - 2 * xi ** 3, le * (-xi ** 2 + xi ** 3)])
        return n @ phi[2 * i:2 * i + 4]

    kappa0 = 6.0 * phi[2] / le ** 2 - 2.0 * phi[3] / le      # curvature at the root
    psi = e * 0.5 * h * kappa0
    return np.sqrt(w2), phi, shape, psi, p


def beam_basis(gearset, n_keep=None, **kw):
    """Return a ModalBasis of two beam 'teeth' (pinion, wheel) and the load-position map."""
    geom = pair_geometry(gearset)
    omega, _, shape, psi, p = beam_modes(**kw)
    n = omega.size if n_keep is None else n_keep
    length = p['length']
    s_grid = np.linspace(0.0, geom.path_of_contact, 41)
    a_of = (lambda s: length * (0.3 + 0.7 * s / geom.path_of_contact),
            lambda s: length * (1.0 - 0.7 * s / geom.path_of_contact))
    part = np.zeros((2 * n, s_grid.size, 2))
    rsm = np.zeros((2 * n, 2))
    order = np.repeat(np.arange(n), 2)
    gear = np.tile([0, 1], n)
    for i, (mode, g) in enumerate(zip(order, gear)):
        part[i, :, g] = [shape(a_of[g](s))[mode] for s in s_grid]
        rsm[i, g] = psi[mode]
    unit = np.stack([6.0 * a_of[g](s_grid) / (p['width'] * p['height'] ** 2)
                     for g in range(2)], axis=1)
    phase = np.linspace(0.0, 1.0, 200, endpoint=False)
    share = np.where(geom.double_contact(phase)[:, None], 0.5, np.array([1.0, 0.0]))
    v = 5
    basis = ModalBasis(
        frequencies=np.repeat(omega[:n], 2) / (2.0 * math.pi),
        modal_damping=np.full(2 * n, 0.02), mode_gear=gear.astype(np.int8), s_grid=s_grid,
        participation=part, compliance=np.full((s_grid.size, 2), 1e-9),
        cross_compliance=np.zeros((s_grid.size, 2)), phase_grid=phase,
        mesh_stiffness=np.full(phase.size, 4e8), load_share=share, root_stress_unit=unit,
        root_point=np.zeros((2, 3)), root_direction=np.tile([1.0, 0.0, 0.0], (2, 1)),
        root_stress_modes=rsm, surface_vertices=np.random.default_rng(0).normal(size=(v, 3)),
        surface_triangles=np.array([[0, 1, 2], [2, 3, 4]], dtype=np.int32),
        surface_vertex_gear=np.array([0, 0, 0, 1, 1], dtype=np.int8),
        surface_mode_shapes=np.zeros((2 * n, v, 3), dtype=np.float32),
        surface_vm_unit=np.repeat(unit[:, :, None], v, axis=2).astype(np.float32),
        format_version=1, config_hash='beam', gearset_hash='beam', software='{}',
        mesh_stats='{}', design_load=rated_normal_force(gearset, geom))   # shares as given
    return basis, a_of, p


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


def test_beam_modal_static_stress_equals_beam_theory():
    omega, _, shape, psi, p = beam_modes()
    # Modal stress recovery with all modes: sum psi_i phi_i(a) / omega_i^2 = 6 a / (b h^2).
    for a in (0.3 * p['length'], 0.55 * p['length'], p['length']):
        static = np.sum(psi * shape(a) / omega ** 2)
        assert static == pytest.approx(6.0 * a / (p['width'] * p['height'] ** 2), rel=1e-8)
    # First frequency vs Euler-Bernoulli 1.8751^2 sqrt(EI / (rho A L^4)) / (2 pi).
    ei = 210e9 * p['width'] * p['height'] ** 3 / 12.0
    f1 = 1.87510407 ** 2 * math.sqrt(ei / (7850.0 * p['width'] * p['height'] * p['length'] ** 4))
    assert omega[0] == pytest.approx(f1, rel=1e-5)


def test_mode_acceleration_exact_for_slow_load_any_mode_count(gearset):
    basis, a_of, p = beam_basis(gearset)
    phase = 0.9                                  # single contact, pair 0 at s = 0.9 p_b
    geom = pair_geometry(gearset)
    s0 = 0.9 * geom.base_pitch
    t = np.linspace(0.0, 1e-3, 50)
    force = 1000.0 + 200.0 * t / t[-1]           # slow ramp: quasi-static modal response
    w = 2.0 * math.pi * basis.frequencies
    pmode = basis.mesh_participation(geom.contact_positions(np.array([phase])),
                                     np.array([[1.0, 0.0]]))[0]
    q = force[:, None] * pmode[None, :] / w ** 2
    exact = force * 6.0 * a_of[0](s0) / (p['width'] * p['height'] ** 2)
    for n in (1, 2, 4, 8):
        tb = basis_tables(gearset, basis, n_modes=2 * n)
        got = estimate(tb, np.full(t.size, phase), force, q[:, :2 * n]).root_pinion
        np.testing.assert_allclose(got, exact, rtol=1e-6)
        # Mode displacement alone (sum psi q) misses the truncated static part.
        md = q[:, :2 * n] @ basis.root_stress_modes[:2 * n, 0]
        if n <= 2:
            assert abs(md[-1] / exact[-1] - 1.0) > 0.02


def test_mode_acceleration_converges_with_modes_under_dynamic_load(gearset):
    basis, a_of, p = beam_basis(gearset)
    geom = pair_geometry(gearset)
    phase = 0.85
    w = 2.0 * math.pi * basis.frequencies
    big_omega = 0.5 * (w[0] + w[2])               # between the first and second beam modes
    t = np.linspace(0.0, 4.0 * math.pi / big_omega, 200)
    f0, f1 = 1000.0, 300.0
    force = f0 + f1 * np.sin(big_omega * t)
    pmode = basis.mesh_participation(geom.contact_positions(np.array([phase])),
                                     np.array([[1.0, 0.0]]))[0]
    z = basis.modal_damping
    h = 1.0 / (w ** 2 - big_omega ** 2 + 2j * z * w * big_omega)
    q = pmode * f0 / w ** 2 + np.imag(np.exp(1j * big_omega * t)[:, None] * (pmode * f1 * h))
    reference = q @ basis.root_stress_modes[:, 0]           # all modes: the converged answer
    err_ma, err_md = [], []
    for n in (1, 2, 3, 5, 8):
        tb = basis_tables(gearset, basis, n_modes=2 * n)
        got = estimate(tb, np.full(t.size, phase), force, q[:, :2 * n]).root_pinion
        err_ma.append(np.max(np.abs(got - reference)) / np.max(np.abs(reference)))
        md = q[:, :2 * n] @ basis.root_stress_modes[:2 * n, 0]
        err_md.append(np.max(np.abs(md - reference)) / np.max(np.abs(reference)))
    assert all(b < a for a, b in zip(err_ma, err_ma[1:]))      # monotone
    assert err_ma[-1] < 1e-3
    assert err_ma[1] < 0.2 * err_md[1]                          # MA beats MD at equal n
    diffs = np.abs(np.diff(err_ma))
    assert all(b < a for a, b in zip(diffs, diffs[1:]))        # changes shrink


def test_hertz_at_contact_point_closed_form(gearset):
    geom = pair_geometry(gearset)
    tb = iso_tables(gearset)
    phase = np.linspace(geom.contact_ratio - 1.0 + 1e-3, 0.999, 37)   # single contact
    force = np.full(phase.size, 1671.4)
    got = estimate(tb, phase, force).contact
    s = phase * geom.base_pitch
    r1, r2 = geom.roll_distance_pinion(s), geom.roll_distance_wheel(s)
    e_star = 210e9 / (2.0 * (1.0 - 0.3 ** 2))
    b = 0.020
    # Johnson: a = sqrt(4 F' R / (pi E*)), p0 = 2 F' / (pi a).
    red = r1 * r2 / (r1 + r2)
    a = np.sqrt(4.0 * force / b * red / (math.pi * e_star))
    np.testing.assert_allclose(got, 2.0 * force / b / (math.pi * a), rtol=2e-5)


def test_iso_fallback_load_sharing_and_nominal_stress(gearset):
    from gear_twin.model.iso6336 import rate_gearset, root_stress_per_newton
    geom = pair_geometry(gearset)
    tb = iso_tables(gearset)
    rating = rate_gearset(gearset)
    f = rating.normal_force
    # Outer point of single contact of the pinion (phase -> 1) = ISO sigma_F0.
    out = estimate(tb, np.array([1.0 - 1e-9]), np.array([f]))
    assert out.root_pinion[0] == pytest.approx(rating.sigma_f0[0], rel=1e-4)
    # Wheel: its outer point of single contact is phi_c from the single-contact side.
    out = estimate(tb, np.array([geom.contact_ratio - 1.0 + 1e-9]), np.array([f]))
    assert out.root_wheel[0] == pytest.approx(rating.sigma_f0[1], rel=1e-4)
    # Double contact: each pair carries half the force at its own position.
    ph = np.array([0.3])
    out = estimate(tb, ph, np.array([f]))
    s = np.array([0.3, 1.3]) * geom.base_pitch
    per_n = root_stress_per_newton(gearset, s, geom)
    np.testing.assert_allclose(out.pairs[0, :, 0], 0.5 * f * per_n[:, 0], rtol=1e-4)
    np.testing.assert_allclose(out.pairs[0, :, 1], 0.5 * f * per_n[:, 1], rtol=1e-4)


def test_non_finite_input_gives_zero_not_nan(gearset):
    tb = iso_tables(gearset)
    out = estimate(tb, np.array([0.2, np.nan, 0.5]), np.array([1000.0, 1000.0, np.inf]))
    assert np.all(np.isfinite(out.root_pinion)) and np.all(np.isfinite(out.contact))
    assert out.root_pinion[1] == 0.0 and out.contact[2] == 0.0
    assert out.root_pinion[0] > 0.0


def test_von_mises_field_scales_with_load(gearset):
    basis, a_of, p = beam_basis(gearset, n_keep=2)
    geom = pair_geometry(gearset)
    vm = von_mises_field(gearset, basis, 0.9, 1000.0, gear=0)
    s0 = 0.9 * geom.base_pitch
    expect = 1000.0 * 6.0 * a_of[0](s0) / (p['width'] * p['height'] ** 2)
    np.testing.assert_allclose(vm, expect, rtol=1e-4)
    assert vm.dtype == np.float32
