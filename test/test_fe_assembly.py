"""FE assembly: mass and stiffness of tet4/tet10 against invariants and scikit-fem."""

import time

from gear_twin.fe import assembly, eigen
import numpy as np
import pytest

STEEL = assembly.Elasticity(210e9, 0.3, 7850.0)


def _rigid_modes(nodes):
    """Six rigid-body displacement fields (3 n, 6): three translations, three rotations."""
    x, y, z = nodes.T
    r = np.zeros((3 * len(nodes), 6))
    r[0::3, 0] = r[1::3, 1] = r[2::3, 2] = 1.0
    r[1::3, 3], r[2::3, 3] = -z, y
    r[0::3, 4], r[2::3, 4] = z, -x
    r[0::3, 5], r[1::3, 5] = -y, x
    return r


def annulus(r_in, r_out, thickness, nr, nt, nz, order=2):
    """Return a structured annulus mesh with exact curved tet10 edges (seam merged)."""
    pnodes, tets = assembly.structured_box((r_out - r_in, 2 * np.pi, thickness), (nr, nt, nz),
                                           origin=(r_in, 0.0, 0.0))

    def to_xyz(p):
        return np.column_stack([p[:, 0] * np.cos(p[:, 1]), p[:, 0] * np.sin(p[:, 1]), p[:, 2]])

    if order == 2:
        nodes, elements = assembly.tet4_to_tet10(pnodes, tets, mapping=to_xyz)
    else:
        nodes, elements = to_xyz(pnodes), tets
    key = np.round(nodes / (1e-9 * r_out)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return nodes[first], inv.ravel()[elements]


@pytest.mark.parametrize('order', [1, 2])
def test_total_mass_is_rho_volume(order):
    nodes, tets = assembly.structured_box((0.1, 0.02, 0.03), (6, 2, 3))
    if order == 2:
        nodes, tets = assembly.tet4_to_tet10(nodes, tets)
    m = assembly.mass_matrix(nodes, tets, STEEL)
    volume = 0.1 * 0.02 * 0.03
    # Each of the three components carries the full mass: sum(M) = 3 rho V.
    np.testing.assert_allclose(m.sum() / 3.0, STEEL.density * volume, rtol=1e-12)
    # Rigid translation: u^T M u = rho V for a unit translation in x.
    r = _rigid_modes(nodes)[:, 0]
    np.testing.assert_allclose(r @ (m @ r), STEEL.density * volume, rtol=1e-12)


def test_curved_tet10_mass_of_annulus():
    nodes, tets = annulus(0.05, 0.1, 0.01, 3, 24, 1)
    m = assembly.mass_matrix(nodes, tets, STEEL)
    exact = STEEL.density * np.pi * (0.1 ** 2 - 0.05 ** 2) * 0.01
    # Quadratic edges on a 15 degree sector chord: volume error O(h^4), well below 1e-4.
    np.testing.assert_allclose(m.sum() / 3.0, exact, rtol=1e-4)
    # The same mesh with straight edges (tet4 corners) misses the chord segments: ~0.3 %.
    corner_only = assembly.element_volumes(nodes, tets[:, :4]).sum()
    assert abs(corner_only / (exact / STEEL.density) - 1.0) > 1e-3


@pytest.mark.parametrize('order', [1, 2])
def test_stiffness_symmetric_with_rigid_null_space(order):
    nodes, tets = assembly.structured_box((0.1, 0.02, 0.03), (5, 2, 3))
    if order == 2:
        nodes, tets = assembly.tet4_to_tet10(nodes, tets)
    k = assembly.stiffness_matrix(nodes, tets, STEEL)
    scale = abs(k).max()
    assert abs(k - k.T).max() <= 1e-13 * scale
    assert np.abs(k @ _rigid_modes(nodes)).max() <= 1e-11 * scale
    # A homogeneous strain u = G x gives the strain energy V eps : C : eps exactly.
    g = np.array([[1e-3, 2e-4, 0.0], [0.0, -3e-4, 5e-4], [1e-4, 0.0, 2e-4]])
    u = (nodes @ g.T).ravel()
    eps = 0.5 * (g + g.T)
    lam, mu = STEEL.lame
    energy = 0.1 * 0.02 * 0.03 * (lam * np.trace(eps) ** 2 + 2 * mu * np.sum(eps * eps))
    np.testing.assert_allclose(u @ (k @ u), energy, rtol=1e-11)


def test_six_rigid_body_modes_free_free():
    nodes, tets = assembly.tet4_to_tet10(*assembly.structured_box((0.1, 0.02, 0.03), (8, 2, 3)))
    k = assembly.stiffness_matrix(nodes, tets, STEEL)
    m = assembly.mass_matrix(nodes, tets, STEEL)
    # A negative shift keeps K - sigma M positive definite for the free body.
    res = eigen.modes(k, m, 10, solver='pardiso', shift=-(2 * np.pi * 100.0) ** 2)
    f = res.frequencies_hz
    assert np.all(f[:6] < 1e-4 * f[6]), f
    assert f[6] > 1000.0
    assert res.residual_mass < 1e-10


def _skfem_matrices(nodes, tets, order):
    """K and M of the same mesh with scikit-fem (reference implementation)."""
    from skfem import Basis, BilinearForm, ElementTetP1, ElementTetP2, ElementVector, MeshTet
    from skfem.helpers import dot
    from skfem.models.elasticity import linear_elasticity
    mesh = MeshTet(nodes[:, :].T.copy(), tets[:, :4].T.copy())
    elem = ElementVector(ElementTetP2() if order == 2 else ElementTetP1())
    basis = Basis(mesh, elem, intorder=4)
    lam, mu = STEEL.lame

    @BilinearForm
    def mass(u, v, w):
        return STEEL.density * dot(u, v)

    k = linear_elasticity(lam, mu).assemble(basis)
    m = mass.assemble(basis)
    return k, m, basis


@pytest.mark.parametrize('order', [1, 2])
def test_matches_scikit_fem(order):
    p4, t4 = assembly.structured_box((0.12, 0.02, 0.03), (12, 3, 4))
    if order == 2:
        nodes, tets = assembly.tet4_to_tet10(p4, t4)
    else:
        nodes, tets = p4, t4
    t0 = time.perf_counter()
    k = assembly.stiffness_matrix(nodes, tets, STEEL)
    m = assembly.mass_matrix(nodes, tets, STEEL)
    t_own = time.perf_counter() - t0
    t0 = time.perf_counter()
    ks, ms, basis = _skfem_matrices(p4, t4, order)
    t_skfem = time.perf_counter() - t0
    print(f'\nassembly tet{4 if order == 1 else 10}, {len(tets)} elements:'
          f' gear_twin {t_own * 1e3:.1f} ms, scikit-fem {t_skfem * 1e3:.1f} ms')

    # Compare quadratic forms of a smooth field sampled at each code's own dof locations
    # (scikit-fem numbers dofs differently): u = (sin x, x y, cos z).
    def field(x):
        return np.column_stack([np.sin(20 * x[:, 0]), 30 * x[:, 0] * x[:, 1],
                                np.cos(25 * x[:, 2]) * x[:, 0]])

    u = field(nodes).ravel()
    us = _skfem_interpolate(basis, field)
    np.testing.assert_allclose(u @ (k @ u), us @ (ks @ us), rtol=1e-10)
    np.testing.assert_allclose(u @ (m @ u), us @ (ms @ us), rtol=1e-10)
    # And the spectra agree (free-free, first elastic modes).
    shift = -(2 * np.pi * 100.0) ** 2
    f_own = eigen.modes(k, m, 10, shift=shift).frequencies_hz[6:]
    f_sk = eigen.modes(ks, ms, 10, shift=shift, solver='scipy').frequencies_hz[6:]
    np.testing.assert_allclose(f_own, f_sk, rtol=1e-9)


def _skfem_interpolate(basis, field):
    """Nodal interpolant of field at scikit-fem's Lagrange dof locations."""
    comp = np.zeros(basis.N, dtype=int)
    for arr in (basis.nodal_dofs, basis.edge_dofs):
        for c in range(3):
            comp[arr[c::3].ravel()] = c
    return field(basis.doflocs.T)[np.arange(basis.N), comp]
