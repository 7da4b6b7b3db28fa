"""Semi-analytic eigenvalue sensitivities on a morphed mesh against finite differences."""

from gear_twin.fe import sensitivity as sens
from gear_twin.fe.mesh import mesh_single_gear
from gear_twin.model.params import Gear, GearSet, Web
import numpy as np
import pytest

WEB = Web(hub_radius=0.008, rim_radius=0.013, thickness=0.006, offset=0.002, hub_width=0.02)
GS = GearSet(pinion=Gear(teeth=19, module=0.002, face_width=0.016, bore_radius=0.005, web=WEB),
             wheel=Gear(teeth=31, module=0.002, face_width=0.016, bore_radius=0.01))
NAMES = ('face_width', 'bore_radius', 'web_thickness', 'web_offset', 'hub_radius', 'rim_radius',
         'hub_width')


@pytest.fixture(scope='module')
def mesh():
    return mesh_single_gear(GS, 'pinion', 'coarse', order=1)


def test_morph_keeps_the_faces_on_the_new_geometry(mesh):
    new = sens.with_values(GS, [sens.Parameter('pinion', n) for n in NAMES],
                           [0.018, 0.0055, 0.005, 0.001, 0.009, 0.0125, 0.024])
    x = sens.morph(mesh, GS, new)
    g = new.pinion
    bore = x[mesh.node_sets['pinion_bore']]
    np.testing.assert_allclose(np.hypot(bore[:, 0], bore[:, 1]), g.bore_radius, rtol=1e-12)
    np.testing.assert_allclose([x[:, 2].min(), x[:, 2].max()],
                               [-0.5 * g.hub_width, 0.5 * g.hub_width], atol=1e-12)
    r = np.hypot(x[:, 0], x[:, 1])
    ring = (r > g.web.hub_radius * (1 + 1e-9)) & (r < g.web.rim_radius * (1 - 1e-9))
    lo, hi = g.web.offset - 0.5 * g.web.thickness, g.web.offset + 0.5 * g.web.thickness
    assert x[ring, 2].min() >= lo - 1e-12 and x[ring, 2].max() <= hi + 1e-12
    teeth = r >= g.root_radius * (1 - 1e-12)     # nothing above the root circle moves radially
    np.testing.assert_allclose(r[teeth], np.hypot(*mesh.nodes[teeth, :2].T), rtol=1e-12)
    z0 = mesh.nodes[teeth, 2]
    face = np.abs(np.abs(z0) - 0.5 * GS.pinion.face_width) < 1e-12
    np.testing.assert_allclose(np.abs(x[teeth, 2][face]), 0.5 * g.face_width, rtol=1e-12)
    assert np.all(np.abs(x[teeth, 2]) <= 0.5 * g.face_width * (1 + 1e-12))
    # identity at the base geometry
    np.testing.assert_allclose(sens.morph(mesh, GS, GS), mesh.nodes, rtol=0, atol=1e-15)


def test_sensitivities_match_finite_differences(mesh):
    """d(omega^2)/dp = phi^T (dK - omega^2 dM) phi against re-solved eigenvalues, 1e-3."""
    params = [sens.Parameter('pinion', n) for n in NAMES]
    n = 5
    base = sens.solve_morphed(mesh, GS, GS, params, n, gears=('pinion',), solver='scipy')
    assert base.residual_equation < 1e-8
    for j, p in enumerate(params):
        v = sens.gear_value(GS.pinion, p.name)
        h = 1e-4 * v
        up = sens.solve_morphed(mesh, GS, sens.with_values(GS, [p], [v + h]), [], n,
                                gears=('pinion',), derivatives=False, solver='scipy').omega2
        dn = sens.solve_morphed(mesh, GS, sens.with_values(GS, [p], [v - h]), [], n,
                                gears=('pinion',), derivatives=False, solver='scipy').omega2
        fd = (up - dn) / (2.0 * h)
        an = base.d_omega2[:, j]
        # relative to the derivative itself, with a floor of 1e-6 of omega^2 / p
        scale = np.maximum(np.abs(an), 1e-6 * base.omega2 / v)
        assert np.max(np.abs(fd - an) / scale) < 1e-3, (p.label, fd, an)
    # df/dp is the chain rule of d(omega^2)/dp
    np.testing.assert_allclose(base.d_frequency, base.d_omega2 / (
        8 * np.pi ** 2 * base.frequencies[:, None]), rtol=1e-12)


def test_degenerate_pair_uses_the_projected_derivative():
    """A repeated eigenvalue: the 2x2 projected derivative's eigenvalues are the FD slopes."""
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    lam = np.array([1.0, 2.0, 2.0, 3.0, 4.5, 6.0])
    k = q @ np.diag(lam) @ q.T
    m = np.eye(6)
    a = rng.standard_normal((6, 6))
    dk = a + a.T
    dm = 0.1 * np.diag(rng.uniform(0.5, 1.5, 6))
    w, phi = np.linalg.eigh(k)
    # any orthonormal basis of the pair's subspace: mix the two
    c, s = np.cos(0.7), np.sin(0.7)
    phi[:, 1:3] = phi[:, 1:3] @ np.array([[c, -s], [s, c]])
    assert [len(g) for g in sens.clusters(w)] == [1, 2, 1, 1, 1]
    an = sens.eigen_derivatives(phi, w, dk, dm)
    h = 1e-6
    import scipy.linalg as sla
    fd = (sla.eigh(k + h * dk, m + h * dm, eigvals_only=True)
          - sla.eigh(k - h * dk, m - h * dm, eigvals_only=True)) / (2 * h)
    # one-sided slopes of a split pair: +h and -h swap the branches; compare the branches
    up = (sla.eigh(k + h * dk, m + h * dm, eigvals_only=True) - lam) / h
    np.testing.assert_allclose(up, an, rtol=1e-4, atol=1e-5)
    # the naive diagonal terms are wrong for the pair (the basis is arbitrary)
    naive = np.einsum('ij,ij->j', phi, (dk - w * dm) @ phi)
    assert np.abs(naive[1:3] - an[1:3]).max() > 1e-2
    np.testing.assert_allclose(fd[[0, 3, 4, 5]], an[[0, 3, 4, 5]], rtol=1e-6)


def test_a_parameter_at_a_face_junction_is_refused(mesh):
    """hub_width = face width: growing the hub would add faces the mesh does not have."""
    gs = sens.with_values(GS, [sens.Parameter('pinion', 'hub_width')], [GS.pinion.face_width])
    with pytest.raises(ValueError, match='pinion.hub_width = 0.016 m sits where two faces'):
        sens.node_velocity(mesh, gs, gs, sens.Parameter('pinion', 'hub_width'))
