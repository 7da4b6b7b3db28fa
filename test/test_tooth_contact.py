"""Loaded tooth contact: corner gap, relief, ISO 1328, contact solve, LTCA vs FE, PairTable."""

from dataclasses import replace
import itertools
import math
from pathlib import Path

from gear_twin.fe.static import hertz_compliance, mesh_stiffness_curve
from gear_twin.model import profile as prof
from gear_twin.model import tooth_contact as tc
from gear_twin.model.geometry import pair_geometry
from gear_twin.model.iso6336 import iso1328_deviations
from gear_twin.model.params import ConfigError, gearset_from_dict, gearset_to_dict, load_gearset
import numpy as np
import pytest

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'paper_gearset.yaml'


def _modified(gs, **pm):
    """Both gears with the given profile_modification fields."""
    out = {}
    for name in ('pinion', 'wheel'):
        g = getattr(gs, name)
        out[name] = replace(g, profile_modification=replace(g.profile_modification, **pm))
    return replace(gs, **out)


@pytest.fixture(scope='module')
def paper():
    return load_gearset(CONFIG)


@pytest.fixture(scope='module')
def plain(paper):
    """Return the paper pair without relief (unmodified teeth)."""
    return _modified(paper, tip_relief=0.0)


@pytest.fixture(scope='module')
def basis(paper):
    from gear_twin.fe.precompute import build_basis
    b, _ = build_basis(paper, 'coarse', 2, n_modes=2, config_path=str(CONFIG))
    return b


# -- geometry ---------------------------------------------------------------------------------

def _corner_gap_from_profiles(gs, geom, s):
    """
    Return the tip-corner gap by a second route, rigid rotation of the generated flanks.

    The rack-generated flanks of fe.profile placed by rigid rotation (no involute-function
    algebra): rotate both teeth back from the pose where
    the corner touches at A (s < 0) or E (s > g_alpha), then find the extra rotation of the
    loaded gear that brings its flank onto the corner.
    """
    aw = geom.working_pressure_angle
    t1 = geom.pinion.base_radius * np.array([math.cos(aw), -math.sin(aw)])
    o2 = np.array([geom.centre_distance, 0.0])
    t2 = o2 + geom.wheel.base_radius * np.array([-math.cos(aw), math.sin(aw)])
    u = (t2 - t1) / np.linalg.norm(t2 - t1)
    p, w = gs.pinion, gs.wheel
    rb1, rb2 = geom.pinion.base_radius, geom.wheel.base_radius

    def flank_angle(gear, radius):
        q = prof.involute_flank(gear, np.array([radius]))[0]
        return math.atan2(q[1], q[0])

    def ang(v):
        return math.atan2(v[1], v[0])

    if s < 0:
        a = t1 + geom.approach_start * u                          # point A
        th_p = ang(a) - flank_angle(p, np.linalg.norm(a))          # pinion tooth frame angle
        th_w = ang(a - o2) - flank_angle(w, geom.wheel.tip_radius)
        d = -s
        th_p -= d / rb1                                            # both back by d along the LoA
        th_w += d / rb2                                            # (the wheel turns clockwise)
        q = o2 + geom.wheel.tip_radius * np.array(
            [math.cos(th_w + flank_angle(w, geom.wheel.tip_radius)),
             math.sin(th_w + flank_angle(w, geom.wheel.tip_radius))])
        rq = np.linalg.norm(q)
        extra = ang(q) - (th_p + flank_angle(p, rq))
        return rb1 * (math.remainder(extra, 2 * math.pi))
    e = t1 + (geom.approach_start + geom.path_of_contact) * u     # point E
    th_p = ang(e) - flank_angle(p, geom.pinion.tip_radius)
    th_w = ang(e - o2) - flank_angle(w, np.linalg.norm(e - o2))
    d = s - geom.path_of_contact
    th_p += d / rb1
    th_w -= d / rb2
    q = geom.pinion.tip_radius * np.array(
        [math.cos(th_p + flank_angle(p, geom.pinion.tip_radius)),
         math.sin(th_p + flank_angle(p, geom.pinion.tip_radius))])
    rq = np.linalg.norm(q - o2)
    extra = (th_w + flank_angle(w, rq)) - ang(q - o2)   # the wheel must turn back (ccw)
    return rb2 * -math.remainder(extra, 2 * math.pi)


def test_corner_gap_zero_on_path_and_equal_to_rigid_profile_kinematics(paper):
    geom = pair_geometry(paper)
    g_a = geom.path_of_contact
    s_in = np.linspace(0.0, g_a, 7)
    assert np.all(tc.corner_gap(geom, s_in) == 0.0)
    s_out = np.array([-1.5e-3, -0.8e-3, -0.2e-3, g_a + 0.2e-3, g_a + 0.8e-3, g_a + 1.5e-3])
    gap = tc.corner_gap(geom, s_out)
    ref = np.array([_corner_gap_from_profiles(paper, geom, s) for s in s_out])
    assert np.all(gap > 0.0)
    # Two routes (involute parameter algebra vs rack-generated flanks and rotations): 1 nm.
    np.testing.assert_allclose(gap, ref, rtol=1e-6, atol=1e-9)
    # Grows about quadratically away from A and E (corner rolling off the mating flank).
    small = tc.corner_gap(geom, np.array([-1e-4, -2e-4]))
    assert 3.5 < small[1] / small[0] < 4.5


# -- micro-geometry ---------------------------------------------------------------------------

def test_relief_shapes_and_start_by_diameter_or_length(paper):
    geom = pair_geometry(paper)
    sap, tip = tc._gear_roll_limits(geom, 0)
    length = 2.0e-3
    start = tip - length
    d_start = 2.0 * math.hypot(geom.pinion.base_radius, start)
    for shape, mid in (('linear', 0.5), ('parabolic', 0.25)):
        by_len = replace(paper.pinion, profile_modification=replace(
            paper.pinion.profile_modification, tip_relief=10e-6, tip_relief_length=length,
            shape=shape))
        by_dia = replace(paper.pinion, profile_modification=replace(
            paper.pinion.profile_modification, tip_relief=10e-6, tip_relief_diameter=d_start,
            shape=shape))
        rolls = np.array([sap, start - 1e-4, start, start + 0.5 * length, tip, tip + 1e-3])
        a = tc.relief(by_len, geom, 0, rolls)
        b = tc.relief(by_dia, geom, 0, rolls)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
        np.testing.assert_allclose(a, [0, 0, 0, mid * 10e-6, 10e-6, 10e-6], rtol=1e-9,
                                   atol=1e-15)
    root = replace(paper.wheel, profile_modification=replace(
        paper.wheel.profile_modification, tip_relief=0.0, root_relief=4e-6,
        root_relief_length=1e-3))
    sap2, _ = tc._gear_roll_limits(geom, 1)
    np.testing.assert_allclose(tc.relief(root, geom, 1, [sap2, sap2 + 0.5e-3, sap2 + 2e-3]),
                               [4e-6, 2e-6, 0.0], atol=1e-15)


def test_iso1328_tolerances_and_deviation_patterns(paper):
    f_pt, f_ha, f_fa = tc.iso1328_tolerances(paper.pinion, 6)
    assert (f_pt, f_fa) == pytest.approx(iso1328_deviations(paper.pinion, 6), rel=1e-12)
    # f_Halpha by hand: (2 sqrt 3 + 0.14 sqrt 114 + 0.5) sqrt 2 um.
    assert f_ha == pytest.approx((2 * 3 ** 0.5 + 0.14 * 114 ** 0.5 + 0.5) * 2 ** 0.5 * 1e-6)
    assert tc.tooth_deviations(paper.pinion) is None
    worst = tc.tooth_deviations(replace(paper.pinion, quality=replace(
        paper.pinion.quality, pattern='worst')))
    assert np.max(np.abs(np.diff(worst.pitch))) == pytest.approx(f_pt)
    assert np.all(worst.slope == -f_ha)
    q = replace(paper.wheel.quality, pattern='random', seed=7, grade=8)
    d1 = tc.tooth_deviations(replace(paper.wheel, quality=q))
    d2 = tc.tooth_deviations(replace(paper.wheel, quality=q))
    f_pt8, f_ha8, f_fa8 = tc.iso1328_tolerances(paper.wheel, 8)
    np.testing.assert_array_equal(d1.pitch, d2.pitch)          # seeded: reproducible
    assert np.max(np.abs(np.diff(d1.pitch))) <= f_pt8          # every pitch within f_pt
    assert np.max(np.abs(d1.slope)) <= f_ha8 and np.max(np.abs(d1.form)) <= 0.5 * f_fa8
    assert np.std(d1.pitch) > 0.1 * f_pt8                      # and not all zero


def test_deviations_follow_the_teeth_through_the_pattern_cycles(paper):
    gs = replace(paper, pinion=replace(paper.pinion, quality=replace(
        paper.pinion.quality, pattern='random', seed=3)))
    geom = pair_geometry(gs)
    assert tc.n_pattern_cycles(gs) == 38 * 65
    ph = np.array([0.1, 0.4])
    r = tc.separations(gs, geom, ph, cycles=[0, 1, 38])
    base = tc.separations(paper, geom, ph, cycles=[0])[0]
    dev = tc.tooth_deviations(gs.pinion)
    l1, _ = tc.roll_lengths(geom, tc.slot_positions(geom, ph))
    sap, tip = tc._gear_roll_limits(geom, 0)
    for n, c in ((0, 0), (1, 1), (38, 2)):
        teeth = np.mod(n + np.asarray(tc.SLOT_OFFSETS), 38)
        want = base + dev.at(teeth[None, :], l1, sap, tip)
        fin = np.isfinite(base)
        np.testing.assert_allclose(r[c][fin], want[fin], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(r[0], r[2])                  # cycle 38: the same pinion teeth


# -- the static contact solve -----------------------------------------------------------------

def _bisection_nnls(c, r, w):
    """
    Solve the contact by a second method, NNLS inside a bisection on delta.

    For a given delta the pair loads minimise 1/2 F^T C F - (delta - r)^T F over
    F >= 0, a non-negative least-squares problem with C = L L^T (scipy nnls, Lawson-Hanson);
    sum F(delta) increases with delta, so delta follows from sum F = W by brentq.
    """
    from scipy.linalg import cholesky, solve_triangular
    from scipy.optimize import brentq, nnls
    ok = np.isfinite(r)
    cc, rr = c[np.ix_(ok, ok)], r[ok]
    low = cholesky(cc, lower=True)

    def loads(delta):
        y = solve_triangular(low, delta - rr, lower=True)
        return nnls(low.T, y)[0]

    lo = np.min(rr)
    hi = np.max(rr) + w * np.max(np.sum(cc, axis=1))
    delta = brentq(lambda d: loads(d).sum() - w, lo, hi, xtol=1e-18, rtol=1e-14)
    f = np.zeros(r.size)
    f[ok] = loads(delta)
    return delta, f


def test_solve_contact_equals_quadratic_programme(paper, basis):
    geom = pair_geometry(paper)
    comp = tc.fe_compliance(basis, paper)
    rng = np.random.default_rng(1)
    ph = rng.uniform(0, 1, 12)
    c = tc.compliance_matrix(comp, geom, ph)
    r = tc.separations(paper, geom, ph, cycles=[0])[0] + rng.uniform(-2e-6, 2e-6, (12, 4))
    r = np.where(np.isfinite(tc.separations(paper, geom, ph, cycles=[0])[0]), r, np.inf)
    w = 1671.4
    delta, f = tc.solve_contact(c, r, w)
    for p in range(ph.size):
        d_ref, f_ref = _bisection_nnls(c[p], r[p], w)
        assert delta[p] == pytest.approx(d_ref, rel=1e-9)
        np.testing.assert_allclose(f[p], f_ref, rtol=0, atol=1e-7 * w)
        act = f[p] > 1e-6 * w
        gap = c[p] @ f[p] + np.where(np.isfinite(r[p]), r[p], 0.0) - delta[p]
        np.testing.assert_allclose(gap[act], 0.0, atol=1e-15)
        assert np.all(gap[np.isfinite(r[p]) & ~act] >= -1e-15)
    assert np.allclose(f.sum(axis=1), w, rtol=1e-12)


# -- the load-dependent line contact of the flanks -------------------------------------------

def _weber_by_quadrature(e, nu, b, force, r_eq, h, plane_strain=True):
    """
    Flattening (m) of a half-plane between surface and depth h under the Hertz pressure.

    Second route: the stresses on the load axis from Flamant's line-load solution integrated
    over p(x) = p0 sqrt(1 - x^2 / a^2) (a from the Hertz theory of two cylinders), then the
    strain eps_z (plane strain, or plane stress sigma_y = 0) integrated over the depth, both by
    scipy quad.
    """
    from scipy.integrate import quad
    e_star = e / (2.0 * (1.0 - nu ** 2)) if plane_strain else 0.5 * e
    q = force / b
    a = math.sqrt(4.0 * q * r_eq / (math.pi * e_star))
    p0 = 2.0 * q / (math.pi * a)

    def stresses(z):
        # Flamant: a line load P at x' gives on the axis sigma_z = -2 P z^3 / (pi rho^4),
        # sigma_x = -2 P x'^2 z / (pi rho^4), rho^2 = x'^2 + z^2 (Johnson eq. 2.15); over the
        # pressure with x' = a sin(t) (smooth integrand).
        if z == 0.0:
            return -p0, -p0

        def kernel(t, which):
            xp = a * math.sin(t)
            load = p0 * a * math.cos(t) ** 2
            rho4 = (xp * xp + z * z) ** 2
            return -2.0 * load * (z ** 3 if which == 'z' else xp * xp * z) / (math.pi * rho4)
        opts = {'limit': 400, 'epsabs': 0.0, 'epsrel': 1e-13}
        half = 0.5 * math.pi
        sz = 2.0 * quad(kernel, 0.0, half, args=('z',), **opts)[0]
        sx = 2.0 * quad(kernel, 0.0, half, args=('x',), **opts)[0]
        return sz, sx

    def eps_z(z):
        sz, sx = stresses(z)
        sy = nu * (sz + sx) if plane_strain else 0.0
        return (sz - nu * (sx + sy)) / e

    return -quad(eps_z, 0.0, h, points=[a, 3 * a, 10 * a], limit=400, epsabs=0.0,
                 epsrel=1e-12)[0]


def test_line_contact_is_webers_flattening_of_both_teeth(paper):
    geom = pair_geometry(paper)
    lc = tc.LineContact.of(paper, geom)
    e, nu, b = paper.material.youngs_modulus, paper.material.poisson_ratio, 0.02
    w_rated = tc.rated_normal_force(paper, geom)
    for s in (0.0, 0.37 * geom.path_of_contact, geom.path_of_contact):
        l1, l2 = tc.roll_lengths(geom, s)
        r_eq = l1 * l2 / (l1 + l2)
        h1 = tc.centreline_depth(geom.pinion, l1)
        h2 = tc.centreline_depth(geom.wheel, l2)
        for force in (0.1 * w_rated, w_rated, 2.0 * w_rated):
            ref = sum(_weber_by_quadrature(e, nu, b, force, r_eq, h) for h in (h1, h2))
            assert float(lc.approach(s, force)) == pytest.approx(ref, rel=1e-7)
            # Tangent against a central difference of the approach.
            dfd = (lc.approach(s, force * 1.0001) - lc.approach(s, force * 0.9999)) \
                / (2e-4 * force)
            assert float(lc.tangent(s, force)) == pytest.approx(float(dfd), rel=1e-6)
        ref = sum(_weber_by_quadrature(e, nu, b, w_rated, r_eq, h, False) for h in (h1, h2))
        thin = replace(lc, plane_strain=False)
        assert float(thin.approach(s, w_rated)) == pytest.approx(ref, rel=1e-7)
    # Log-nonlinear: softer per newton at lower load; the rated-load secant is 3-4 x the
    # load-independent linearisation 4 (1 - nu^2) / (pi E b) the model had before.
    c1 = lc.compliance(geom.pitch_point, w_rated)
    assert lc.compliance(geom.pitch_point, 0.5 * w_rated) > 1.05 * c1
    assert 3.0 < c1 / hertz_compliance(paper.material, b) < 4.0
    assert lc.approach(1e-3, 0.0) == 0.0
    with pytest.raises(ValueError, match='LineContact.poisson_ratio'):
        replace(lc, poisson_ratio=0.5)


def test_centreline_depth_is_the_fe_probe_datum(paper):
    from gear_twin.fe.static import _centreline_depth
    geom = pair_geometry(paper)
    for gear, gg in ((paper.pinion, geom.pinion), (paper.wheel, geom.wheel)):
        for radius in np.linspace(gg.base_radius * 1.02, gg.tip_radius, 5):
            dr = 1e-7
            radii = np.array([radius, radius - dr, radius + dr])
            p0, p_lo, p_hi = prof.involute_flank(gear, radii)
            t = p_hi - p_lo
            n = np.array([t[1], -t[0]]) / np.hypot(*t)
            n = n if np.dot(n, p0 - np.array([p0[0], 0.0])) > 0 else -n   # outward
            ref = _centreline_depth(p0, n, (0.0, 0.0), 0.0)
            roll = math.sqrt(radius ** 2 - gg.base_radius ** 2)
            assert float(tc.centreline_depth(gg, roll)) == pytest.approx(ref, rel=1e-6)


def _loaded_by_root_finding(c, r, w, lc, pos):
    """
    Second route for the nonlinear contact: every active set, scipy root on its equations.

    Unknowns (F_A, delta): (C F)_j + w_j(F_j) + r_j = delta on A, sum F = W (scipy.optimize
    root, hybr, residual < 1e-15 m); the set whose solution has F > 0 and no overlap of the
    other pairs is kept.
    """
    from scipy.optimize import root
    ok = np.flatnonzero(np.isfinite(r))
    for size in range(1, ok.size + 1):
        for sub in itertools.combinations(ok, size):
            sub = list(sub)

            def eqs(x):
                f = np.zeros(r.size)
                f[sub] = x[:-1] * w
                res = (c @ f)[sub] + lc.approach(pos[sub], f[sub]) + r[sub] - x[-1] * 1e-6
                return np.concatenate([res * 1e6, [f.sum() / w - 1.0]])
            share = np.full(size, w / size)
            guess = np.mean(r[sub] + np.diag(c)[sub] * share + lc.approach(pos[sub], share))
            x0 = np.concatenate([np.full(size, 1.0 / size), [1e6 * guess]])
            sol = root(eqs, x0, method='hybr', options={'xtol': 1e-13})
            if np.max(np.abs(sol.fun)) > 1e-9 or np.any(sol.x[:-1] <= 0.0):
                continue
            f = np.zeros(r.size)
            f[sub] = sol.x[:-1] * w
            delta = sol.x[-1] * 1e-6
            rest = [j for j in ok if j not in sub]
            if np.all((c @ f)[rest] + r[rest] >= delta - 1e-13):
                return delta, f
    raise AssertionError('no consistent active set')


def test_solve_loaded_equals_root_finding_per_active_set(paper, basis):
    geom = pair_geometry(paper)
    comp = tc.fe_compliance(basis, paper)
    rng = np.random.default_rng(3)
    ph = rng.uniform(0, 1, 10)
    st = tc.pair_state(paper, comp, geom, ph, [0])
    r = st.separation[0] + np.where(np.isfinite(st.separation[0]),
                                    rng.uniform(-1e-6, 1e-6, (10, 4)), 0.0)
    w = 1671.4
    delta, f, ch = tc.solve_loaded(st.compliance, r, w, comp.contact, st.position)
    for p in range(ph.size):
        d_ref, f_ref = _loaded_by_root_finding(st.compliance[p], r[p], w, comp.contact,
                                               st.position[p])
        assert delta[p] == pytest.approx(d_ref, rel=1e-9)
        np.testing.assert_allclose(f[p], f_ref, rtol=0, atol=1e-8 * w)
        # The nonlinear conditions themselves, to 1e-10 of delta.
        act = f[p] > 0.0
        res = (st.compliance[p] @ f[p] + comp.contact.approach(st.position[p], f[p])
               + np.where(np.isfinite(r[p]), r[p], 0.0) - delta[p])
        assert np.max(np.abs(res[act])) < 1e-10 * delta[p]
        np.testing.assert_allclose(ch[p][act] * f[p][act],
                                   comp.contact.approach(st.position[p][act], f[p][act]),
                                   rtol=1e-12)
    assert np.allclose(f.sum(axis=1), w, rtol=1e-12)


# -- compliance: FE unit loads vs potential energy --------------------------------------------

def test_fe_and_analytic_compliance_agree(paper, basis):
    geom = pair_geometry(paper)
    fe = tc.fe_compliance(basis, paper)
    an = tc.analytic_compliance(paper, geom)
    s = np.linspace(0.0, geom.path_of_contact, 9)
    ratio = an.bulk(s) / fe.bulk(s)
    # Measured 1.11-1.12 (coarse tet10 basis; plane-stress beam): the two methods within 15 %,
    # and the same shape along the path (ratio flat within 2 %); with the shared contact term
    # at the rated load the pair compliances 1.09-1.10.
    assert np.all((ratio > 0.95) & (ratio < 1.15)), ratio
    assert np.ptp(ratio) < 0.02 * ratio.mean(), ratio
    own = an.own(s, 1671.4) / fe.own(s, 1671.4)
    assert np.all((own > 1.0) & (own < ratio)), own
    # Blank twist (closed form) against the FE cross compliance: same order, FE larger (the
    # fixed bore and the tooth-root region of the rim, not only the disc).
    assert 0.5 < an.cross[0] / tc.series_compliance(fe) < 1.0
    # Mesh stiffness of the two routes within 6 %.
    k_fe = tc.ltca(paper, basis, loads=[1671.4]).stiffness_secant.mean()
    k_an = tc.ltca(paper, None, loads=[1671.4]).stiffness_secant.mean()
    assert k_an == pytest.approx(k_fe, rel=0.06)


def test_unmodified_ltca_stiffness_equals_fe_mesh_stiffness_curve(plain, basis):
    """Evidence 2: the same FE compliance, two routes, at the rated load."""
    geom = pair_geometry(plain)
    w = tc.rated_normal_force(plain, geom)
    res = tc.ltca(plain, basis, loads=[w], n_phase=400)
    # The same contact compliance on both routes: the FE curve (linear, two pairs on the
    # theoretical path) gets the flank contact's secant at the load each position carries in
    # the LTCA (slot 1 on the first base pitch, slot 2 beyond it).
    comp = tc.fe_compliance(basis, plain, geom)
    s_g = basis.s_grid
    first = s_g < geom.base_pitch
    load = np.where(first, np.interp(s_g / geom.base_pitch, res.phase, res.forces[0, :, 1]),
                    np.interp(s_g / geom.base_pitch - 1.0, res.phase, res.forces[0, :, 2]))
    contact = comp.contact.compliance(s_g, load)
    fe = mesh_stiffness_curve(s_g, basis.compliance, basis.cross_compliance,
                              geom.base_pitch, geom.path_of_contact, contact, n_phase=400)
    k = res.stiffness_secant[0]
    assert k.mean() == pytest.approx(fe.stiffness.mean(), rel=0.02)
    # Pointwise where the contact is that of the theoretical path (no extended contact) and
    # where the FE curve's cross term is not faded towards the grid point below p_b.
    on = res.forces[0] > 1e-9 * w
    s = res.position
    theoretical = ~np.any(on & ((s < 0) | (s > geom.path_of_contact)), axis=1)
    double = geom.double_contact(res.phase)
    theoretical &= ~(double & ~on[:, 2]) & ~(~double & on[:, 2])
    s_ok = basis.s_grid[basis.s_grid >= geom.base_pitch][0] - geom.base_pitch
    theoretical &= res.phase * geom.base_pitch >= s_ok
    assert theoretical.mean() > 0.7
    np.testing.assert_allclose(k[theoretical], fe.stiffness[theoretical], rtol=0.02)
    # Extended contact at the rated load: the contact runs beyond A and E.
    lo, hi = res.contact_extent[0]
    assert lo < -1e-4 and hi > geom.path_of_contact + 1e-4


def test_basis_fe_curve_is_the_loaded_curve_at_the_rated_load(paper, plain, basis):
    """The basis's FE curve (``tabulated``) has the LTCA's contact law at the rated load."""
    geom = pair_geometry(paper)
    w = tc.rated_normal_force(paper, geom)
    assert basis.stats()['mesh_stiffness_load'] == pytest.approx(w, rel=1e-12)
    s_g, pb = basis.s_grid, geom.base_pitch
    # A fixed point: each grid position's contact compliance at its own share of the load.
    share = np.where(s_g < pb,
                     np.interp(s_g / pb, basis.phase_grid, basis.load_share[:, 0]),
                     np.interp(s_g / pb - 1.0, basis.phase_grid, basis.load_share[:, 1]))
    contact = tc.LineContact.of(paper, geom).compliance(s_g, w * np.maximum(share, 0.05))
    again = mesh_stiffness_curve(s_g, basis.compliance, basis.cross_compliance, pb,
                                 geom.path_of_contact, contact)
    np.testing.assert_allclose(basis.mesh_stiffness, again.stiffness, rtol=1e-10)
    np.testing.assert_allclose(basis.load_share, again.load_share, rtol=0, atol=1e-10)
    # The load-independent Hertz term made the curve stiffer (the ~50 % too stiff pair).
    b = min(paper.pinion.face_width, paper.wheel.face_width)
    linear = mesh_stiffness_curve(s_g, basis.compliance, basis.cross_compliance, pb,
                                  geom.path_of_contact, hertz_compliance(paper.material, b))
    assert linear.mean > 1.05 * again.mean
    # Second route: the nonlinear LTCA of the unmodified pair, same basis, same load.
    res = tc.ltca(plain, basis, loads=[w], n_phase=400)
    assert res.stiffness_secant[0].mean() == pytest.approx(again.mean, rel=0.02)


def test_tip_relief_lowers_lste_and_the_chart_minimum_is_the_design_relief(paper, basis):
    amounts = np.arange(0.0, 8.01e-6, 0.5e-6)
    pp = tc.relief_chart(paper, amounts, basis=basis)
    design = paper.pinion.profile_modification.tip_relief
    assert amounts[np.argmin(pp)] == pytest.approx(design, abs=0.5e-6)
    assert pp.min() < 0.3 * pp[0]
    # More load needs more relief (the optimum moves up with the load).
    pp2 = tc.relief_chart(paper, amounts, basis=basis, load=2 * tc.rated_normal_force(paper))
    assert amounts[np.argmin(pp2)] > amounts[np.argmin(pp)]
    # Load sharing with relief: a pair's load, followed through the slots from the approach
    # zone to the recess zone, rises from zero and falls back to zero without a jump.
    res = tc.ltca(paper, basis, loads=[tc.rated_normal_force(paper)], n_phase=400)
    life = res.load_share[0].T.reshape(-1)            # slot 0, 1, 2, 3 over their phases
    assert life[0] == 0.0 and life[-1] == 0.0
    assert np.max(np.abs(np.diff(life))) < 0.05
    assert life.max() == pytest.approx(1.0)


# -- the PairTable ----------------------------------------------------------------------------

def test_pair_table_static_equals_ltca_without_coupling(paper):
    """Analytic compliance, coupling switched off: table and LTCA solve the same problem."""
    comp = tc.analytic_compliance(paper)
    comp = replace(comp, cross=np.zeros_like(comp.cross))
    geom = pair_geometry(paper)
    tab = tc.pair_table(paper, geom, comp=comp, n_cells=400)
    w = tc.rated_normal_force(paper, geom)
    cells = tab.phase
    mids = 0.5 * (cells + np.concatenate([cells[1:], [1.0]]))
    d_t, f_t = tc.table_static(tab, w, mids)
    r = tc.separations(paper, geom, mids, [0])[0]
    # The table's separation is linear per cell: within 2 nm of the exact one at 400 cells.
    r_t = tab.separation_at(mids)
    both = np.isfinite(r_t) & np.isfinite(r)
    assert both.sum() > 0.9 * np.isfinite(r_t).sum()
    assert np.max(np.abs(r_t[both] - r[both])) < 2e-9
    # The table is the contact linearised at the design loads (the nonlinear LTCA's): the
    # linear LTCA with that secant gives the same solution.
    s = tc.slot_positions(geom, mids)
    f_design = tc.design_loads(paper, geom, comp, mids, w)
    c = tc.compliance_matrix(comp, geom, mids)
    idx = np.arange(4)
    c[:, idx, idx] += comp.contact.compliance(s, np.maximum(f_design,
                                                            tc.CONTACT_LOAD_FLOOR * w))
    d_l, f_l = tc.solve_contact(c, r_t, w)
    np.testing.assert_allclose(d_t, d_l, rtol=1e-9)
    np.testing.assert_allclose(f_t, f_l, atol=1e-6 * w)
    # ... and the nonlinear LTCA itself, up to the table's separation chords (2 nm).
    d_n, f_n, _ = tc.solve_loaded(tc.compliance_matrix(comp, geom, mids), r, w, comp.contact,
                                  s)
    assert np.max(np.abs(d_t - d_n)) < 3e-9
    assert np.max(np.abs(f_t - f_n)) < 2e-3 * w
    # The kernel's own helper gives the same deflection.
    np.testing.assert_allclose([tab.static_deflection(w, p) for p in mids], d_t, rtol=1e-12)


def test_pair_table_with_fe_body_coupling_matches_coupled_ltca(paper, basis):
    if not tc._table_has_series():
        pytest.skip('gear_twin.model.pairs.PairTable has no series_compliance yet'
                    ' (dynamics branch)')
    geom = pair_geometry(paper)
    tab = tc.pair_table(paper, geom, basis=basis, n_cells=200)
    w = tc.rated_normal_force(paper, geom)
    res = tc.ltca(paper, basis, loads=[w], n_phase=200)
    d, f = tc.table_static(tab, w, res.phase)
    # Cell-constant pair stiffness and one c_s (the median cross compliance): within 0.2 % of
    # the deflection, the LSTE p-p (0.25 um with the design relief) within 10 %, loads 1 %.
    assert np.max(np.abs(d - res.lste[0])) < 2e-3 * np.mean(res.lste[0])
    assert np.ptp(d) == pytest.approx(res.lste_pp[0], rel=0.10)
    assert np.max(np.abs(f - res.forces[0])) < 0.01 * w


def test_pair_table_layout_and_deviation_cycles(paper):
    geom = pair_geometry(paper)
    tab = tc.pair_table(paper, geom)
    assert tab.n_slots == 4 and tab.n_cycles == 1
    assert list(tab.tooth_offset) == list(tc.SLOT_OFFSETS)
    # A and E and eps - 1 are cell boundaries; the approach slot touches only near phase 1.
    assert np.any(np.isclose(tab.phase, geom.contact_ratio - 1.0, atol=1e-12))
    fin = np.isfinite(tab.separation[0, 0, :, 0])
    assert np.all(tab.phase[fin] > 0.5)
    s0 = tab.position[0, fin, 0]
    np.testing.assert_allclose(tab.separation[0, 0, fin, 0],
                               tc.corner_gap(geom, s0)
                               + paper.wheel.profile_modification.tip_relief, rtol=1e-12)
    np.testing.assert_allclose(tab.position[1, :, 0], tab.phase * geom.base_pitch)
    gs = replace(paper, wheel=replace(paper.wheel, quality=replace(
        paper.wheel.quality, pattern='worst')))
    tab2 = tc.pair_table(gs, geom)
    assert tab2.n_cycles == 38 * 65
    assert np.ptp(tab2.separation[:, 1, 10, 0]) == pytest.approx(
        tc.iso1328_tolerances(gs.wheel, 6)[0], rel=0.2)


# -- configuration ----------------------------------------------------------------------------

def test_yaml_profile_modification_and_quality_validation(paper):
    d = gearset_to_dict(paper)
    assert gearset_from_dict(d) == paper                      # round trip
    cases = [
        ('pinion', 'profile_modification', {'tip_relief': 3e-4},
         'pinion.profile_modification.tip_relief = 0.0003: allowed range [0, 0.0002] m'),
        ('wheel', 'profile_modification', {'tip_relief': 1e-5, 'tip_relief_diameter': 0.5},
         'wheel.profile_modification.tip_relief_diameter = 0.5: allowed range'),
        ('pinion', 'profile_modification', {'tip_relief_length': 1e-3,
                                            'tip_relief_diameter': 0.115}, 'at most one'),
        ('pinion', 'profile_modification', {'tip_relief_length': 0.05},
         'tip_relief_length = 0.05: allowed range (0, 0.0155'),
        ('wheel', 'profile_modification', {'shape': 'cubic'}, 'allowed linear, parabolic'),
        ('wheel', 'profile_modification', {'tip_relieff': 1e-6}, 'unknown key(s) tip_relieff'),
        ('pinion', 'quality', {'grade': 0}, 'pinion.quality.grade = 0: allowed range [1, 12]'),
        ('wheel', 'quality', {'pattern': 'bad'}, 'wheel.quality.pattern'),
        ('wheel', 'quality', {'pitch_deviation': -1e-6},
         'wheel.quality.pitch_deviation = -1e-06: allowed range [0, 0.001] m'),
    ]
    for gear, key, value, words in cases:
        bad = gearset_to_dict(paper)
        bad[gear][key] = dict(bad[gear][key], **value)
        with pytest.raises(ConfigError) as exc:
            gearset_from_dict(bad)
        assert words in str(exc.value), str(exc.value)


def test_micro_geometry_does_not_change_the_fe_hash(paper):
    from gear_twin.fe.basis import fe_hash
    other = _modified(paper, tip_relief=9e-6, shape='parabolic')
    assert fe_hash(other, 'coarse', 2) == fe_hash(paper, 'coarse', 2)
    assert other.model.stiffness_model in ('square_wave', 'ltca')


# -- the engineer's tool ----------------------------------------------------------------------

def test_ltca_tool_prints_json_and_png(tmp_path, capsys, paper):
    from gear_twin.cli import ltca as ltca_tool
    js, png = tmp_path / 'a.json', tmp_path / 'a.png'
    rc = ltca_tool.main(['--config', str(CONFIG), '--relief-um', '0,2.5,5', '--speeds-rpm',
                         '100', '--json', str(js), '--png', str(png)])
    assert rc == 0
    out = capsys.readouterr().out
    for words in ('1. LSTE and mesh stiffness vs load', '2. Load sharing', '3. Tip-relief chart',
                  '4. Peak dynamic factor vs speed'):
        assert words in out
    import json
    a = json.loads(js.read_text())
    direct = tc.ltca(paper, loads=a['loads'])
    np.testing.assert_allclose(a['lste_pp'], direct.lste_pp, rtol=1e-12)
    chart = tc.relief_chart(paper, np.array([0.0, 2.5e-6, 5e-6]))
    np.testing.assert_allclose(a['relief_chart']['1'], chart, rtol=1e-12)
    # Quasi-static with the design relief: the pair dynamics stay within 5 % of the static load.
    assert 1.0 <= a['k_with_relief'][0] <= 1.05
    assert png.stat().st_size > 20000
    assert ltca_tool.main(['--config', str(CONFIG), '--relief-um', '0,500']) == 2
    assert '--relief-um' in capsys.readouterr().err


@pytest.mark.parametrize('source', ['analytic', 'fe'])
def test_adaptive_cells_hold_the_lste_and_load_sharing_of_the_fine_table(paper, basis, source):
    # The adaptive table (the default: k and r quadratic in a cell) against a 2000-cell
    # uniform table of the same pair: LSTE within 2 % of its peak-to-peak and 0.2 % of the
    # deflection, pair loads within 0.6 % of the load, at half, once and twice the rated load;
    # every cell within the stated tolerances of k and r on a grid of its own.
    geom = pair_geometry(paper)
    comp = tc.pair_compliance(paper, basis if source == 'fe' else None, geom)
    tab = tc.pair_table(paper, geom, comp=comp)
    fine = tc.pair_table(paper, geom, comp=comp, n_cells=2000)
    assert tab.n_cells < tc.table_cells(paper, geom, 100).size
    marks = tc._marks(paper, geom, tc.MAX_CORNER_GAP)
    assert all(np.min(np.abs(tab.phase - m)) < 1e-12 for m in marks)
    w = tc.rated_normal_force(paper, geom)
    ph = (np.arange(3000) + 0.5) / 3000
    for load in (0.5 * w, w, 2.0 * w):
        d0, f0 = tc.table_static(fine, load, ph)
        d, f = tc.table_static(tab, load, ph)
        err = np.max(np.abs(d - d0))
        assert err < 0.02 * np.ptp(d0) and err < 2e-3 * np.mean(d0)
        assert np.max(np.abs(f - f0)) < 6e-3 * load
    # Independent check of the cell tolerances on a fine grid inside every cell.
    c_s = tab.series_compliance
    for p in range(tab.n_cells):
        a, b = tab.phase[p], tab.cell_end[p]
        x = np.linspace(a, b, 41)
        s = tc.slot_positions(geom, x)
        k_exact = tc.table_stiffness(comp, s, tc.design_loads(paper, geom, comp, x, w), w, c_s)
        r_exact = tc.separations(paper, geom, x, [0], max_gap=np.inf)[0]
        for j in range(tab.n_slots):
            if not np.isfinite(tab.separation[0, j, p, 0]):
                continue
            k_tab = tab.stiffness_at(x[1:-1])[:, j]
            assert np.all(np.abs(k_tab - k_exact[1:-1, j])
                          <= 1.01 * tc.STIFFNESS_TOLERANCE * k_exact[1:-1, j])
            r_tab = tab.separation_at(x[1:-1])[:, j]
            tol = tc.SEPARATION_TOLERANCE * np.maximum(
                1.0, r_exact[1:-1, j] / tc.SEPARATION_REFERENCE)
            assert np.all(np.abs(r_tab - r_exact[1:-1, j]) <= 1.05 * tol + 1e-15)
