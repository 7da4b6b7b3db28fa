"""FE modal analysis against analytical and published plate/beam frequencies."""

from gear_twin.fe import assembly, eigen
import numpy as np
import pytest

STEEL = assembly.Elasticity(210e9, 0.3, 7850.0)


def _cantilever(length, side, div, order):
    """Square cantilever along x, clamped at x = 0: reduced K, M."""
    nodes, tets = assembly.structured_box((length, side, side), div)
    if order == 2:
        nodes, tets = assembly.tet4_to_tet10(nodes, tets)
    k = assembly.stiffness_matrix(nodes, tets, STEEL)
    m = assembly.mass_matrix(nodes, tets, STEEL)
    free = assembly.free_dofs(len(nodes), np.nonzero(nodes[:, 0] < 1e-12 * length)[0])
    return assembly.reduce_matrix(k, free), assembly.reduce_matrix(m, free)


def euler_bernoulli_cantilever(length, side, mode=1):
    """First bending frequency (Hz) of a square cantilever, Euler-Bernoulli theory."""
    beta = {1: 1.8751040687, 2: 4.6940911330}[mode]
    inertia = side ** 4 / 12.0
    area = side ** 2
    return beta ** 2 / (2 * np.pi * length ** 2) * np.sqrt(
        STEEL.youngs_modulus * inertia / (STEEL.density * area))


def test_cantilever_vs_euler_bernoulli():
    length, side = 0.2, 0.01                  # L / h = 20: shear + rotary inertia ~ 0.3 %
    k, m = _cantilever(length, side, (20, 2, 2), order=2)
    res = eigen.modes(k, m, 6)
    f = res.frequencies_hz
    f_eb = euler_bernoulli_cantilever(length, side)
    # The two lowest modes are the bending pair (square section: equal frequencies).
    np.testing.assert_allclose(f[:2], f_eb, rtol=0.015)
    np.testing.assert_allclose(f[0], f[1], rtol=1e-3)
    # Second bending pair: EB f2 / f1 = (4.694 / 1.875)^2 = 6.27; Timoshenko lowers f2 by
    # a few per cent at L / h = 20 (higher modes feel shear more).
    f2 = [x for x in f if 4.0 * f_eb < x < 8.0 * f_eb]
    assert len(f2) == 2
    ratio = f2[0] / euler_bernoulli_cantilever(length, side, mode=2)
    assert 0.95 < ratio < 1.005, ratio


def test_frequency_convergence_order_tet4():
    length, side = 0.2, 0.02
    k, m = _cantilever(length, side, (24, 3, 3), order=2)
    f_ref = eigen.modes(k, m, 1).frequencies_hz[0]     # tet10: error ~1e-4, far below tet4
    hs, errs = [], []
    for n in (1, 2, 3, 4):
        k, m = _cantilever(length, side, (8 * n, n, n), order=1)
        f = eigen.modes(k, m, 1).frequencies_hz[0]
        hs.append(side / n)
        errs.append(f - f_ref)
    errs = np.array(errs)
    assert np.all(errs > 0.0)                          # tet4 is too stiff: upper bounds
    assert np.all(np.diff(errs) < 0.0)                 # monotone convergence
    order = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    # Linear elements: frequency error O(h^2).
    assert 1.6 < order < 2.6, order


def test_rayleigh_quotient_and_orthogonality():
    k, m = _cantilever(0.1, 0.01, (10, 2, 2), order=2)
    res = eigen.modes(k, m, 8, solver='pardiso')
    phi = res.shapes
    rq = np.einsum('ij,ij->j', phi, k @ phi) / np.einsum('ij,ij->j', phi, m @ phi)
    np.testing.assert_allclose(rq, res.omega2, rtol=1e-9)
    assert res.residual_mass < 1e-10           # max |Phi^T M Phi - I| (eq. 12)
    assert res.residual_stiffness < 1e-8       # max |Phi^T K Phi - diag(w^2)| / w^2
    assert res.residual_equation < 1e-7
    ref = eigen.modes(k, m, 8, solver='scipy')
    np.testing.assert_allclose(res.frequencies_hz, ref.frequencies_hz, rtol=1e-9)


def _annulus(r_in, r_out, thickness, nr, nt, nz):
    """Structured annulus with exact curved tet10 edges; seam nodes merged."""
    pnodes, tets = assembly.structured_box((r_out - r_in, 2 * np.pi, thickness), (nr, nt, nz),
                                           origin=(r_in, 0.0, 0.0))

    def to_xyz(p):
        return np.column_stack([p[:, 0] * np.cos(p[:, 1]), p[:, 0] * np.sin(p[:, 1]), p[:, 2]])

    nodes, elements = assembly.tet4_to_tet10(pnodes, tets, mapping=to_xyz)
    key = np.round(nodes / (1e-9 * r_out)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return nodes[first], inv.ravel()[elements]


# Leissa, "Vibration of Plates", NASA SP-160 (1969), annular plate clamped at the inner edge,
# free at the outer edge, nu = 0.3, b/a = 0.5: lambda^2 = omega a^2 sqrt(rho h / D) for
# n = 0, 1, 2, 3 nodal diameters (no nodal circle) = 13.0, 13.3, 14.7, 18.5 (as reproduced
# in Blevins, "Formulas for Natural Frequency and Mode Shape", 1979, table 11-?; three
# significant figures, so +-0.4 %).
LEISSA_CF_05 = (13.0, 13.3, 13.3, 14.7, 14.7, 18.5, 18.5)


def test_annular_plate_vs_leissa():
    a, b, h = 0.1, 0.05, 0.002
    nodes, tets = _annulus(b, a, h, 10, 80, 1)
    k = assembly.stiffness_matrix(nodes, tets, STEEL)
    m = assembly.mass_matrix(nodes, tets, STEEL)
    inner = np.nonzero(np.hypot(nodes[:, 0], nodes[:, 1]) < b * (1 + 1e-9))[0]
    free = assembly.free_dofs(len(nodes), inner)
    res = eigen.modes(assembly.reduce_matrix(k, free), assembly.reduce_matrix(m, free), 7)
    d = STEEL.youngs_modulus * h ** 3 / (12 * (1 - STEEL.poisson_ratio ** 2))
    lam2 = 2 * np.pi * res.frequencies_hz * a ** 2 * np.sqrt(STEEL.density * h / d)
    np.testing.assert_allclose(lam2, LEISSA_CF_05, rtol=0.02)


@pytest.mark.parametrize('solver', ['pardiso', 'scipy'])
def test_bad_requests_raise(solver):
    k, m = _cantilever(0.1, 0.01, (2, 1, 1), order=1)
    with pytest.raises(ValueError):
        eigen.modes(k, m, 0, solver=solver)
    with pytest.raises(ValueError):
        eigen.modes(k, m, k.shape[0], solver=solver)
    with pytest.raises(ValueError):
        eigen.factorise(k, solver='umfpack')


def test_block_lanczos_matches_arpack():
    k, m = _cantilever(0.1, 0.01, (10, 2, 2), order=2)
    ref = eigen.modes(k, m, 12, method='arpack')
    res = eigen.modes(k, m, 12, method='block')
    np.testing.assert_allclose(res.frequencies_hz, ref.frequencies_hz, rtol=1e-9)
    assert res.residual_mass < 1e-9 and res.residual_stiffness < 1e-8
    with pytest.raises(ValueError):
        eigen.modes(k, m, 4, method='lobpcg')
