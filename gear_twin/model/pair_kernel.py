"""
Compiled kernel of the pair-model mesh dynamics (eq. 18 with F(delta, phi) of a PairTable).

The mesh force of the pair model (see gear_twin.model.pairs) is

    F = sum_{j drive} k_j (delta - r_j) + sum_{j back} k_j (delta + b + r_j) + c x'

with delta = x - e(phi) (STE), the drive set the pairs with delta > r_j, the back set those
with -delta - b > r_j (b the total backlash; with b = 0 the back flank touches as soon as
delta < -r_j), and the damping c x' acting while any pair touches. The table gives k_j and r_j
quadratic in phase inside each cell (pairs.PairTable); the phase runs linearly in time inside a
step, so inside a piece (one cell, a fixed set of touching pairs) the set's stiffness K(s) is a
quadratic and its force offset R(s) = sum +-k_j r_j a quartic in the offset s, and the mesh
equation is linear with polynomial coefficients:

    f m x'' + f c x' + K x = f F_n + R + K e,    f = 1 + c_s K (series compliance c_s).

Its solution is an entire function of s; the kernel sums its Taylor series (``_series``: a
five-term recurrence per coefficient, in sigma = s / h, until two terms in a row are below
SERIES_TOL of the largest, ~15-20 terms at h |omega| <= 0.6; pieces are capped at
HCAP_OMEGA / omega_max, so a low internal rate splits steps instead of losing accuracy). That
is exact to rounding like the closed form it replaced (constant K, linear R), and it lets a
cell span a quadratic k_j: 11 cells per base pitch on the paper's pair for k within 0.1 %
where the piecewise-constant k needed 76 for 1 %, and the cells a step crosses set the cost.
Pieces end at the cell boundaries (times from the phase) and where a pair's gap (delta_p -
r_j, or -delta_p - b - r_j on the back flank) changes sign, located by a scan of the 5 Lobatto
nodes of the piece (and of each gap's extremum between nodes, as in dynamics.py, so a grazing
pair is not stepped over) and a safeguarded Newton iteration on the series. After an event
every pair is classified again by the sign of its gap at the event.

Body modes: q_i'' + 2 zeta_i w_i q_i' + w_i^2 q_i = sum_j P_ij(phi) F_j(t), with F_j the force
of pair j (its spring force plus the share k_j / K of the damping force) and P_ij the modal
participation of a unit force at pair j's contact position, piecewise linear in phase: linear
between a cell's ends and its kinks (dynamics.PairKinks: where the slot's position crosses a
node of the FE basis, which is linear in s between them). Each pair's segment line at the
piece start drives the exponential quadrature of dynamics.py (degree 4 on the Lobatto nodes
against e^{lambda (h - s)}); every kink a touching pair crosses inside the piece adds its
slope change exactly (_modal_kinks, as dynamics.py does for a 'linear' ModalSet), so pieces
end at cell boundaries and contact events only, not at kinks (~150-250 ns a kink at 20 modes
against ~350 ns for the extra piece a cell cut cost, measured on the twin's FE basis).

Cost of a piece (what a table-cell crossing or an event adds; bench/dynamics.py):
- mesh: the series (~5 multiply-adds per term; the five coefficients with polynomial forcing
  peeled out of the loop, whose forcing select otherwise halved its speed: ~60 against ~120 ns
  for 17 terms, measured), evaluated at the four inner Lobatto nodes in one loop of four
  independent Horner chains; a step that ends inside the cell the next one starts in carries
  its pair states over (no classification at the next step's start);
- event scan: a pair flank is searched only if its gap can reach 0 at a node or its rate
  changes sign (bounds from the node extrema of delta and delta' and the gap's own quartic);
  the search itself (Hermite grazing estimate, bisection, safeguarded Newton) is out of line,
  with the classification after an event, so the hot loop stays small;
- modes: the quadrature's monomial coefficients b_m = h sum_n C[n, m] u_n are formed per
  touching pair (mode-free) and then mapped to the modes by the participation (p0, slope):
  with at most two touching pairs inside the one loop over the modes that also runs the
  stable downward recurrence phi_4..phi_0, the propagation and the quadrature
  (modal_taylor_update_pairs; ~50 ns a piece at 20 modes against ~200 ns for the per-m
  loops); phi_5(lambda h) is the Taylor series sum_q tq[q] (h / dt)^q with per-mode
  coefficients tq[q] = (lambda dt)^q / (q + 5)! precomputed, two terms a pass over the modes
  (~80 ns at 14 terms and 20 modes); full steps take precomputed weights.
"""

import cmath
import math

from gear_twin.model.jit_options import FASTMATH, NoAliasCompiler
import numba
import numpy as np

NN = 5                        # Lobatto nodes per piece (compile-time constant)
GRAZE = 1e-9                  # m: gap extrema this close to a bound are checked exactly
LOBATTO_GAP = math.sqrt(21.0) / 14.0   # widest interval between two Lobatto nodes (of h)
TINY = 1e-200                 # transients below this are flushed to zero (no subnormals)
MAX_EVENTS = 64               # contact events per step before the step is forced through
PIECE_TAYLOR_TERMS = 60       # Taylor terms of phi_5 on a piece (the kernel's cap)
TQ_BINS = 64                  # bins of h / dt for the Taylor term count of a piece
NT_MAX = 40                   # Taylor terms of a piece's mesh series (the kernel's cap)
SERIES_TOL = 1e-18            # a series ends when two terms in a row are below this x the largest
HCAP_OMEGA = 1.0              # pieces no longer than this / omega_max (s): fast convergence
KINK_TAYLOR_LIMIT = 2.0       # |lambda| (h - s_k) up to this: Taylor series; above: closed form
KINK_BINS = 64                # bins of |lambda|_max (h - s_k) for the kink series' term count
RECIP2 = np.array([1.0 / ((n + 2) * (n + 1)) for n in range(NT_MAX)])   # a kernel constant

# error_model='numpy': no zero-divisor branches (they keep loops scalar; see dynamics.py).
# NoAliasCompiler: array arguments marked noalias (no runtime overlap checks before the loops
# over the modes; jit_options.py). Every caller passes distinct arrays.
_jit = numba.njit(cache=True, nogil=True, fastmath=FASTMATH, error_model='numpy',
                  _nrt=False, pipeline_class=NoAliasCompiler)
_inline = numba.njit(cache=True, nogil=True, fastmath=FASTMATH, error_model='numpy',
                     inline='always', _nrt=False)


@_inline
def hermite_extremum(ga_, gra, gb_, grb, ds_):
    """
    Extremum of the cubic Hermite interpolant of a gap between two nodes ds_ apart.

    From the gap and its rate at both ends (ga_, gra and gb_, grb): the estimate the kernels'
    grazing scans compare with GRAZE before refining an extremum exactly (both kernels).
    """
    m0 = gra * ds_
    m1 = grb * ds_
    qa = 6.0 * ga_ + 3.0 * m0 - 6.0 * gb_ + 3.0 * m1
    qb = -6.0 * ga_ - 4.0 * m0 + 6.0 * gb_ - 2.0 * m1
    qc = m0
    tt = 0.5
    if abs(qa) > 1e-300:
        disc = max(qb * qb - 4.0 * qa * qc, 0.0)
        q1 = (-qb + math.sqrt(disc)) / (2.0 * qa)
        q2 = (-qb - math.sqrt(disc)) / (2.0 * qa)
        tt = q1 if 0.0 <= q1 <= 1.0 else q2
    elif qb != 0.0:
        tt = -qc / qb
    tt = min(max(tt, 0.0), 1.0)
    return ((2 * tt ** 3 - 3 * tt ** 2 + 1) * ga_ + (tt ** 3 - 2 * tt ** 2 + tt) * m0
            + (-2 * tt ** 3 + 3 * tt ** 2) * gb_ + (tt ** 3 - tt ** 2) * m1)


@_inline
def _cell(cph, n_cells, guess, ph):
    """Index of the cell holding phase ph: forward from guess, else by bisection."""
    if 0 <= guess < n_cells and cph[guess] <= ph:
        g = guess
        while g + 1 < n_cells and cph[g + 1] <= ph:
            g += 1
        return g
    lo = 0
    hi = n_cells
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if cph[mid] <= ph:
            lo = mid
        else:
            hi = mid
    return lo


@_inline
def _ste(ste_a, ste_psi, pa, fbar, s, deriv):
    """STE e (deriv False) or de/dt (deriv True) at offset s of a piece starting at phase pa."""
    total = 0.0
    for h in range(ste_a.size):
        w = 2.0 * math.pi * (h + 1)
        arg = w * (pa + fbar * s) + ste_psi[h]
        if deriv:
            total += ste_a[h] * w * fbar * math.cos(arg)
        else:
            total += ste_a[h] * math.sin(arg)
    return total


@_inline
def _ste_series(ste_a, ste_psi, pa, fbar, h, es):
    """Taylor coefficients es[q] of the STE e(pa + fbar s) in sigma = s / h (whole array)."""
    for q in range(es.size):
        es[q] = 0.0
    for hh in range(ste_a.size):
        w = 2.0 * math.pi * (hh + 1)
        th = w * pa + ste_psi[hh]
        sn = math.sin(th)
        cn = math.cos(th)
        wh = w * fbar * h
        cq = ste_a[hh]
        for q in range(es.size):
            # d^q/dsigma^q sin(th + wh sigma) / q! = wh^q / q! sin(th + q pi / 2)
            rq = q % 4
            es[q] += cq * (sn if rq == 0 else (cn if rq == 1 else (-sn if rq == 2 else -cn)))
            cq *= wh / (q + 1)


@_inline
def _series(ta, x, v, h, m, ca, cs, kp, rp, fa, g1, es, nh):
    """
    Taylor coefficients ta[n] of the mesh deflection over a piece in sigma = s / h; their count.

    The piece's equation f m x'' + f c x' + K x = f (fa + g1 s) + R + K e with K(s) (kp, degree
    2), R(s) (rp, degree 4) the touching set's stiffness and force offset and f = 1 + c_s K
    (series compliance), e the STE (es, nh > 0): polynomial coefficients, so the Taylor
    coefficients follow from a recurrence of five terms each; x(0) = x, x'(0) = v. The series
    is exact (an entire function: no radius limit); the terms are summed until two in a row
    are below SERIES_TOL of the largest (h |omega| <= HCAP_OMEGA: at most ~20 terms). Written
    as b_n+2 = p_n - a_n b_n+1 with p_n, a_n free of b_n+1, so one multiply-add per term is on
    the critical path.
    """
    mm = m / (h * h)
    cd = ca / h
    k0 = kp[0]
    k1 = kp[1] * h
    k2 = kp[2] * h * h
    f0 = 1.0 + cs * k0
    f1 = cs * k1
    f2 = cs * k2
    fn1 = g1 * h
    h2 = h * h
    den0 = 1.0 / (f0 * mm)
    # Forcing of the first five coefficients (the polynomial part).
    q0 = f0 * fa + rp[0]
    q1 = f0 * fn1 + f1 * fa + rp[1] * h
    q2 = f1 * fn1 + f2 * fa + rp[2] * h2
    q3 = f2 * fn1 + rp[3] * h2 * h
    q4 = rp[4] * h2 * h2
    ta[0] = x
    ta[1] = v * h
    big = abs(ta[0]) + abs(ta[1])
    bm2 = 0.0               # b_{n-2}
    bm1 = 0.0               # b_{n-1}
    b0 = ta[0]              # b_n
    b1 = ta[1]              # b_{n+1}
    # The five coefficients with polynomial forcing, then the homogeneous rest in a loop of
    # its own (a forcing select inside the one loop kept it from being scheduled: 2x slower).
    for n in range(5):
        fl = float(n)
        g = q0 if n == 0 else (q1 if n == 1 else (q2 if n == 2 else (q3 if n == 3 else q4)))
        if nh > 0:
            g += k0 * es[n] + (k1 * es[n - 1] if n >= 1 else 0.0) \
                + (k2 * es[n - 2] if n >= 2 else 0.0)
        dn = den0 * RECIP2[n]
        an = (f0 * cd * (fl + 1.0) + f1 * mm * (fl + 1.0) * fl) * dn
        bn = k0 + f1 * cd * fl + f2 * mm * fl * (fl - 1.0)
        cn = k1 + f2 * cd * (fl - 1.0)
        b = (g - bn * b0 - cn * bm1 - k2 * bm2) * dn - an * b1
        ta[n + 2] = b
        bm2 = bm1
        bm1 = b0
        b0 = b1
        b1 = b
        ab = abs(b)
        if ab > big:
            big = ab
    if abs(b1) + abs(b0) <= SERIES_TOL * big:
        return 7
    nt = ta.size
    for n in range(5, ta.size - 2):
        fl = float(n)
        g = 0.0
        if nh > 0:
            g = k0 * es[n] + k1 * es[n - 1] + k2 * es[n - 2]
        dn = den0 * RECIP2[n]
        an = (f0 * cd * (fl + 1.0) + f1 * mm * (fl + 1.0) * fl) * dn
        bn = k0 + f1 * cd * fl + f2 * mm * fl * (fl - 1.0)
        cn = k1 + f2 * cd * (fl - 1.0)
        b = (g - bn * b0 - cn * bm1 - k2 * bm2) * dn - an * b1
        ta[n + 2] = b
        bm2 = bm1
        bm1 = b0
        b0 = b1
        b1 = b
        ab = abs(b)
        if ab > big:
            big = ab
        if ab + abs(b0) <= SERIES_TOL * big:
            nt = n + 3
            break
    return nt


@_inline
def _at(ta, nt, sig, hinv):
    """Deflection and its rate (x, x') at sigma = s / h of the series ta[:nt] (Horner)."""
    xv = ta[nt - 1]
    dv = (nt - 1) * ta[nt - 1]
    for q in range(nt - 2, -1, -1):
        xv = xv * sig + ta[q]
        if q > 0:
            dv = dv * sig + q * ta[q]
    return xv, dv * hinv


@_inline
def _set_at(cs, kp, rp, s):
    """(f, f', c_s R, c_s R') at offset s: f = 1 + c_s K of the touching set (kp, rp)."""
    kv = kp[0] + (kp[1] + kp[2] * s) * s
    dk = kp[1] + 2.0 * kp[2] * s
    rv = rp[0] + s * (rp[1] + s * (rp[2] + s * (rp[3] + s * rp[4])))
    dr = rp[1] + s * (2.0 * rp[2] + s * (3.0 * rp[3] + s * 4.0 * rp[4]))
    return 1.0 + cs * kv, cs * dk, cs * rv, cs * dr


@_inline
def _gap(side, delta, rate, rj, drj, f, df, big_r, big_dr, backlash):
    """
    Gap of a pair (sign: > 0 touching) on the drive (side 1) or back (side -1) flank, and rate.

    delta + c_s R - f r_j: the sign of delta_p - r_j with the pair deflection
    delta_p = (delta + c_s R) / f behind the series compliance c_s (f = 1 + c_s K, K and R the
    touching set's stiffness and force offset; (f, df, big_r, big_dr) from _set_at, r_j and
    its rate drj at the same offset).
    """
    if side == 1:
        return delta - f * rj + big_r, rate - df * rj - f * drj + big_dr
    return (-delta - f * (backlash + rj) - big_r,
            -rate - df * (backlash + rj) - f * drj - big_dr)


@_inline
def _sums_at(act, ka, kb, kq, ra, rb, rc, backlash, s):
    """Stiffness K and force offset R (raw, before c_s) of the touching set at offset s."""
    kv = 0.0
    rv = 0.0
    for j in range(act.size):
        if act[j] != 0:
            kj = ka[j] + (kb[j] + kq[j] * s) * s
            rj = ra[j] + (rb[j] + rc[j] * s) * s
            kv += kj
            rv += kj * rj if act[j] == 1 else -kj * (backlash + rj)
    return kv, rv


@_inline
def _set_poly(act, ka, kb, kq, ra, rb, rc, backlash, kp, rp):
    """Coefficients in s of the touching set's K (kp, degree 2) and R = sum +-k_j r_j (rp, 4)."""
    for q in range(3):
        kp[q] = 0.0
    for q in range(5):
        rp[q] = 0.0
    for j in range(act.size):
        if act[j] == 0:
            continue
        kp[0] += ka[j]
        kp[1] += kb[j]
        kp[2] += kq[j]
        sg = 1.0 if act[j] == 1 else -1.0
        p0 = ra[j] if act[j] == 1 else backlash + ra[j]
        rp[0] += sg * ka[j] * p0
        rp[1] += sg * (ka[j] * rb[j] + kb[j] * p0)
        rp[2] += sg * (ka[j] * rc[j] + kb[j] * rb[j] + kq[j] * p0)
        rp[3] += sg * (kb[j] * rc[j] + kq[j] * rb[j])
        rp[4] += sg * kq[j] * rc[j]


@_jit
def _flank_gap(sv, ta, nt, hser, ste_a, ste_psi, pa, fbar, side, raj, rbj, rcj, backlash, cs,
               kp, rp):
    """Gap of a pair flank and its rate at offset sv of a piece (its series, STE included)."""
    xm, vm = _at(ta, nt, sv / hser, 1.0 / hser)
    if ste_a.size > 0:
        xm -= _ste(ste_a, ste_psi, pa, fbar, sv, False)
        vm -= _ste(ste_a, ste_psi, pa, fbar, sv, True)
    f, df, br, dbr = _set_at(cs, kp, rp, sv)
    return _gap(side, xm, vm, raj + (rbj + rcj * sv) * sv, rbj + 2.0 * rcj * sv, f, df, br,
                dbr, backlash)


@_jit
def _classify(act, ka, kb, kq, ra, rb, rc, backlash, cs, delta, s, tol, keep):
    """
    Set every pair's state from the sign of its gaps at offset s (iterated to a fixed point).

    A gap within tol (0: exactly zero) keeps the pair's state; pair `keep` (>= 0) is not
    changed (the pair of a located event).
    """
    for it in range(act.size + 1):
        kv, rv = _sums_at(act, ka, kb, kq, ra, rb, rc, backlash, s)
        f = 1.0 + cs * kv
        changed = False
        for j in range(act.size):
            if ra[j] == math.inf or j == keep:
                continue
            rj = ra[j] + (rb[j] + rc[j] * s) * s
            gd, _ = _gap(1, delta, 0.0, rj, 0.0, f, 0.0, cs * rv, 0.0, backlash)
            gb, _ = _gap(-1, delta, 0.0, rj, 0.0, f, 0.0, cs * rv, 0.0, backlash)
            new = act[j]
            if gd > tol:
                new = 1
            elif gb > tol:
                new = -1
            elif (act[j] == 1 and gd < -tol) or (act[j] == -1 and gb < -tol):
                new = 0
            if new != act[j]:
                act[j] = new
                changed = True
        if not changed:
            break


@_inline
def modal_taylor_update(prn, pin, zr, zi, bm, ifact, er, ei):
    """
    Update eta <- phi_0(z) eta + sum_m phi_(m+1)(z) b_m of every mode, given phi_5(z).

    The downward recurrence phi_k = z phi_(k+1) + 1/k!, the propagation and the quadrature in
    one straight loop over the modes (vectorises); transients below TINY are flushed.
    """
    b0 = bm[0]
    b1 = bm[1]
    b2 = bm[2]
    b3 = bm[3]
    b4 = bm[4]
    f4 = ifact[4]
    f3 = ifact[3]
    f2 = ifact[2]
    for i in range(zr.size):
        zr_ = zr[i]
        zi_ = zi[i]
        qr = prn[i]
        qi = pin[i]
        ar = qr * b4[i]
        ai = qi * b4[i]
        qr, qi = zr_ * qr - zi_ * qi + f4, zr_ * qi + zi_ * qr
        ar += qr * b3[i]
        ai += qi * b3[i]
        qr, qi = zr_ * qr - zi_ * qi + f3, zr_ * qi + zi_ * qr
        ar += qr * b2[i]
        ai += qi * b2[i]
        qr, qi = zr_ * qr - zi_ * qi + f2, zr_ * qi + zi_ * qr
        ar += qr * b1[i]
        ai += qi * b1[i]
        qr, qi = zr_ * qr - zi_ * qi + 1.0, zr_ * qi + zi_ * qr
        ar += qr * b0[i]
        ai += qi * b0[i]
        qr, qi = zr_ * qr - zi_ * qi + 1.0, zr_ * qi + zi_ * qr
        ar += qr * er[i] - qi * ei[i]
        ai += qr * ei[i] + qi * er[i]
        er[i] = ar if abs(ar) >= TINY else 0.0
        ei[i] = ai if abs(ai) >= TINY else 0.0


@_inline
def modal_taylor_update_pairs(prn, pin, lam_re, lam_im, h, abm, ja, jb, n_touch, pa0, psa, pb0,
                              psb, ifact, er, ei):
    """
    modal_taylor_update of a piece with at most two touching pairs, b_m formed in the loop.

    b_m of mode i = sum over the pairs j in (ja, jb) of p0_j[i] abm[j, 0, m] + ps_j[i]
    abm[j, 1, m] (abm: the mode-free monomial coefficients of each pair's force and of the
    force times the phase), and z = lambda h: one loop over the modes with no b_m arrays (the
    per-m loops and their set-up cost more than the arithmetic at 20 modes).
    """
    a0 = abm[ja, 0, 0] if n_touch > 0 else 0.0
    a1 = abm[ja, 0, 1] if n_touch > 0 else 0.0
    a2 = abm[ja, 0, 2] if n_touch > 0 else 0.0
    a3 = abm[ja, 0, 3] if n_touch > 0 else 0.0
    a4 = abm[ja, 0, 4] if n_touch > 0 else 0.0
    c0 = abm[ja, 1, 0] if n_touch > 0 else 0.0
    c1 = abm[ja, 1, 1] if n_touch > 0 else 0.0
    c2 = abm[ja, 1, 2] if n_touch > 0 else 0.0
    c3 = abm[ja, 1, 3] if n_touch > 0 else 0.0
    c4 = abm[ja, 1, 4] if n_touch > 0 else 0.0
    d0 = abm[jb, 0, 0] if n_touch > 1 else 0.0
    d1 = abm[jb, 0, 1] if n_touch > 1 else 0.0
    d2 = abm[jb, 0, 2] if n_touch > 1 else 0.0
    d3 = abm[jb, 0, 3] if n_touch > 1 else 0.0
    d4 = abm[jb, 0, 4] if n_touch > 1 else 0.0
    e0 = abm[jb, 1, 0] if n_touch > 1 else 0.0
    e1 = abm[jb, 1, 1] if n_touch > 1 else 0.0
    e2 = abm[jb, 1, 2] if n_touch > 1 else 0.0
    e3 = abm[jb, 1, 3] if n_touch > 1 else 0.0
    e4 = abm[jb, 1, 4] if n_touch > 1 else 0.0
    f4 = ifact[4]
    f3 = ifact[3]
    f2 = ifact[2]
    for i in range(lam_re.size):
        qa = pa0[i]
        sa = psa[i]
        qb = pb0[i]
        sb = psb[i]
        b0 = qa * a0 + sa * c0 + qb * d0 + sb * e0
        b1 = qa * a1 + sa * c1 + qb * d1 + sb * e1
        b2 = qa * a2 + sa * c2 + qb * d2 + sb * e2
        b3 = qa * a3 + sa * c3 + qb * d3 + sb * e3
        b4 = qa * a4 + sa * c4 + qb * d4 + sb * e4
        zr_ = lam_re[i] * h
        zi_ = lam_im[i] * h
        qr = prn[i]
        qi = pin[i]
        ar = qr * b4
        ai = qi * b4
        qr, qi = zr_ * qr - zi_ * qi + f4, zr_ * qi + zi_ * qr
        ar += qr * b3
        ai += qi * b3
        qr, qi = zr_ * qr - zi_ * qi + f3, zr_ * qi + zi_ * qr
        ar += qr * b2
        ai += qi * b2
        qr, qi = zr_ * qr - zi_ * qi + f2, zr_ * qi + zi_ * qr
        ar += qr * b1
        ai += qi * b1
        qr, qi = zr_ * qr - zi_ * qi + 1.0, zr_ * qi + zi_ * qr
        ar += qr * b0
        ai += qi * b0
        qr, qi = zr_ * qr - zi_ * qi + 1.0, zr_ * qi + zi_ * qr
        ar += qr * er[i] - qi * ei[i]
        ai += qr * ei[i] + qi * er[i]
        er[i] = ar if abs(ar) >= TINY else 0.0
        ei[i] = ai if abs(ai) >= TINY else 0.0


@_jit
def _modal_piece_upward(zr, zi, pr, pi, ifact, bm, er, ei):
    """Modal update of a piece with large |lambda h| (low internal rate): upward phi_k."""
    for i in range(zr.size):
        ez = math.exp(zr[i])
        pr[0, i] = ez * math.cos(zi[i])
        pi[0, i] = ez * math.sin(zi[i])
        den = zr[i] * zr[i] + zi[i] * zi[i]
        for jn in range(NN):
            ar = pr[jn, i] - ifact[jn]
            ai = pi[jn, i]
            pr[jn + 1, i] = (ar * zr[i] + ai * zi[i]) / den
            pi[jn + 1, i] = (ai * zr[i] - ar * zi[i]) / den
    for i in range(zr.size):
        a = pr[0, i] * er[i] - pi[0, i] * ei[i]
        ei[i] = pr[0, i] * ei[i] + pi[0, i] * er[i]
        er[i] = a
        ar = er[i]
        ai = ei[i]
        for mm in range(NN):
            ar += pr[mm + 1, i] * bm[mm, i]
            ai += pi[mm + 1, i] * bm[mm, i]
        er[i] = ar if abs(ar) >= TINY else 0.0
        ei[i] = ai if abs(ai) >= TINY else 0.0


@_jit
def _after_event(act, ka, kb, kq, ra, rb, rc, backlash, cs, de, h, slot, ev_side):
    """Set the pair states after the event of `slot` on flank `ev_side` at offset h."""
    leaving = act[slot] == ev_side
    act[slot] = 0 if leaving else ev_side
    _classify(act, ka, kb, kq, ra, rb, rc, backlash, cs, de, h, 0.0, slot)
    if leaving:
        # A pair leaving one flank may touch the other at once (zero backlash).
        kv, rv = _sums_at(act, ka, kb, kq, ra, rb, rc, backlash, h)
        rj = ra[slot] + (rb[slot] + rc[slot] * h) * h
        gb, _ = _gap(-ev_side, de, 0.0, rj, 0.0, 1.0 + cs * kv, 0.0, cs * rv, 0.0, backlash)
        if gb > 0.0:
            act[slot] = -ev_side
            _classify(act, ka, kb, kq, ra, rb, rc, backlash, cs, de, h, 0.0, slot)


@_jit
def _first_event(act, ra, rb, rc, gscan, gcand, svals, nj, ta, nt, hser, ste_a, ste_psi, pa,
                 fbar, backlash, cs, kp, rp, dt):
    """
    Return (offset, slot, side) of the first contact event of the piece (slot -1: none).

    Scans the node intervals of the candidate flanks (gcand) in order for a gap that changes
    sign at a node or, grazing, at an extremum between two nodes (Hermite estimate, refined by
    bisection on the gap rate), then locates the root by safeguarded Newton on the piece's
    series. Out of line: it runs on a small fraction of the pieces.
    """
    slot = -1
    ev_side = 0
    best = 1e300
    for jn in range(1, NN):
        s_lo = svals[jn - 1]
        s_hi = svals[jn]
        fa_, dfa, bra, dbra = _set_at(cs, kp, rp, s_lo)
        fb_, dfb, brb, dbrb = _set_at(cs, kp, rp, s_hi)
        for j in range(nj):
            for si in range(2):
                if gcand[j, si] == 0:
                    continue
                side = 1 - 2 * si
                # Gap on this side: > 0 touching. Current: touching iff act == side.
                inside = act[j] == side
                ga_, gra = _gap(side, gscan[0, jn - 1], gscan[1, jn - 1],
                                ra[j] + (rb[j] + rc[j] * s_lo) * s_lo, rb[j] + 2.0 * rc[j] * s_lo,
                                fa_, dfa, bra, dbra, backlash)
                gb_, grb = _gap(side, gscan[0, jn], gscan[1, jn],
                                ra[j] + (rb[j] + rc[j] * s_hi) * s_hi, rb[j] + 2.0 * rc[j] * s_hi,
                                fb_, dfb, brb, dbrb, backlash)
                crossed = (gb_ < 0.0) if inside else (gb_ > 0.0)
                e_lo = s_lo
                e_hi = s_hi
                if not crossed:
                    # Grazing: an extremum of the gap towards 0 between the nodes.
                    towards = (gra < 0.0 < grb) if inside else (gra > 0.0 > grb)
                    if not towards:
                        continue
                    ext = hermite_extremum(ga_, gra, gb_, grb, s_hi - s_lo)
                    if (ext > GRAZE) if inside else (ext < -GRAZE):
                        continue
                    # Refine the extremum by bisection on the gap rate.
                    a_lo = s_lo
                    a_hi = s_hi
                    for it in range(60):
                        sm = 0.5 * (a_lo + a_hi)
                        gm, grm = _flank_gap(sm, ta, nt, hser, ste_a, ste_psi, pa, fbar,
                                             side, ra[j], rb[j], rc[j], backlash, cs, kp,
                                             rp)
                        if (grm < 0.0) == inside:
                            a_lo = sm
                        else:
                            a_hi = sm
                        if a_hi - a_lo <= 1e-15 * dt:
                            break
                    gm, grm = _flank_gap(a_lo, ta, nt, hser, ste_a, ste_psi, pa, fbar, side,
                                         ra[j], rb[j], rc[j], backlash, cs, kp, rp)
                    if (gm >= 0.0) if inside else (gm <= 0.0):
                        continue
                    e_hi = a_lo
                # Root of the gap in (e_lo, e_hi]: safeguarded Newton, far side.
                lo = e_lo
                hi = e_hi
                sx = 0.5 * (lo + hi)
                root = hi
                sg = 1.0 if inside else -1.0
                for it in range(100):
                    gm, grm = _flank_gap(sx, ta, nt, hser, ste_a, ste_psi, pa, fbar, side,
                                         ra[j], rb[j], rc[j], backlash, cs, kp, rp)
                    g = sg * gm
                    gd = sg * grm
                    if g > 0.0:
                        lo = sx
                    else:
                        hi = sx
                    sn_ = sx - g / gd if gd != 0.0 else 0.5 * (lo + hi)
                    if not (lo < sn_ < hi):
                        sn_ = 0.5 * (lo + hi)
                    if abs(sn_ - sx) <= 1e-14 * dt or hi - lo <= 1e-14 * dt:
                        root = sn_ if lo < sn_ < hi else hi
                        break
                    sx = sn_
                    root = hi
                # The event time must be past the crossing (the gap on the far
                # side), so that the pair's new state holds after it.
                for it in range(8):
                    if root >= hi:
                        root = hi
                        break
                    gm, _ = _flank_gap(root, ta, nt, hser, ste_a, ste_psi, pa, fbar, side,
                                       ra[j], rb[j], rc[j], backlash, cs, kp, rp)
                    if sg * gm < 0.0:
                        break
                    root = root + 1e-15 * dt * (4 ** it)
                if root < best:
                    best = root
                    slot = j
                    ev_side = side
        if slot >= 0:
            break
    return best, slot, ev_side


@_inline
def kink_integral_closed(lr, li, h, yy, gco):
    """
    sum_b gco[b] int_0^Y e^{z y} (Y - y) y^b dy of one mode (z = lambda h), in closed form.

    With E_m = int_0^Y e^{z y} y^m dy = (Y^m e^{zY} - m E_{m-1}) / z (upward: stable for
    |z Y| > 2, where the kinks' Taylor series would need many terms); the kink term of a piece
    (this kernel's _modal_kinks and dynamics.py's 'linear' ModalSet) is h^2 times it.
    """
    zc = complex(lr * h, li * h)
    ez = cmath.exp(zc * yy)
    em = (ez - 1.0) / zc
    ym = 1.0
    tot = 0.0j
    for b in range(NN):
        ym *= yy
        en = (ym * ez - (b + 1.0) * em) / zc
        tot += gco[b] * (yy * em - en)
        em = en
    return tot


@_jit
def _kink_closed(h, yy, lim, lam_re, lam_im, gco, acc):
    """Kink integral of the modes with |lambda| > lim (h Y |lambda| > the Taylor range)."""
    h2 = h * h
    for i in range(lam_re.size):
        if math.hypot(lam_re[i], lam_im[i]) > lim:
            tot = kink_integral_closed(lam_re[i], lam_im[i], h, yy, gco)
            acc[i] = tot.real * h2
            acc[lam_re.size + i] = tot.imag * h2


@_jit
def _modal_kinks(j, g, w0, span, h, dt, fbar, fjn, kwt, kapt, gmat, tk2, rcoef, tk_n, lam_re,
                 lam_im, lam_abs_max, gco, wd, acc, er, ei):
    """
    Add the participation kinks of pair j crossed inside the piece (segment g on) to eta.

    As dynamics.py does for a 'linear' ModalSet, per pair: the piece took the line of the
    segment at its start; at a kink at offset s_k (phase u_k = w0 + fbar s_k) the slope in
    time changes by kappa fbar, which adds kappa fbar int_{s_k}^h e^{lambda (h - s)}
    (s - s_k) F_j(s) ds with F_j the node interpolant of the pair's force. With y = 1 - s / h,
    Y = 1 - s_k / h and F_j(1 - y) = sum_b g_b y^b: h^2 sum_d (lambda h)^d / d! w_d,
    w_d = sum_b g_b Y^(d+b+2) / ((d+b+1) (d+b+2)), summed with (lambda dt)^d / d! (tk2: real
    parts, then imaginary parts: one loop of 2 N) and (h / dt)^d folded into w_d, as many
    terms as |lambda|_max h Y needs (tk_n, by bins of it up to min(|lambda|_max dt,
    KINK_TAYLOR_LIMIT)); modes with |lambda| h Y > KINK_TAYLOR_LIMIT by the exact upward
    recurrence E_m = int_0^Y e^{z y} y^m dy = (Y^m e^{zY} - m E_(m-1)) / z (_kink_closed).
    Out of line: a piece crosses a kink rarely (~150 ns a kink at 20 modes).
    """
    nn = NN
    nm = lam_re.size
    n2 = 2 * nm
    nd = tk2.shape[0]
    nbin = tk_n.size
    zcap = min(lam_abs_max * dt, KINK_TAYLOR_LIMIT)
    for b in range(nn):
        a_ = 0.0
        for jn in range(nn):
            a_ += gmat[b, jn] * fjn[j, nn - 1 - jn]
        gco[b] = a_
    ratio = h / dt
    w_end = w0 + span
    while kwt[j, g] < w_end:
        yy = (w_end - kwt[j, g]) / span           # in (0, 1]
        n_d = nd
        if zcap > 0.0:
            n_d = tk_n[min(int(min(lam_abs_max * h * yy, zcap) / zcap * nbin), nbin - 1)]
        # w_d (h / dt)^d h^2 = q_d sum_b g_b Y^b / ((d+b+1) (d+b+2)), q_d = h^2 Y^2 (Y h / dt)^d
        # (q_d in two interleaved chains: the powers are the critical path).
        gy0 = gco[0]
        gy1 = gco[1] * yy
        gy2 = gco[2] * yy * yy
        gy3 = gco[3] * (yy * yy * yy)
        gy4 = gco[4] * (yy * yy) * (yy * yy)
        xq = ratio * yy
        xq2 = xq * xq
        qa = h * h * yy * yy
        qb = qa * xq
        d = 0
        while d + 1 < n_d:
            wd[d] = qa * (gy0 * rcoef[d] + gy1 * rcoef[d + 1] + gy2 * rcoef[d + 2]
                          + gy3 * rcoef[d + 3] + gy4 * rcoef[d + 4])
            wd[d + 1] = qb * (gy0 * rcoef[d + 1] + gy1 * rcoef[d + 2] + gy2 * rcoef[d + 3]
                              + gy3 * rcoef[d + 4] + gy4 * rcoef[d + 5])
            qa *= xq2
            qb *= xq2
            d += 2
        if d < n_d:
            wd[d] = qa * (gy0 * rcoef[d] + gy1 * rcoef[d + 1] + gy2 * rcoef[d + 2]
                          + gy3 * rcoef[d + 3] + gy4 * rcoef[d + 4])
        # n_d >= 2 (tk_n): the first two terms set acc.
        w_a = wd[0]
        w_b = wd[1]
        ta = tk2[0]
        tb = tk2[1]
        for i in range(n2):
            acc[i] = ta[i] * w_a + tb[i] * w_b
        d = 2
        while d + 1 < n_d:
            # Two terms a pass over the modes.
            w_a = wd[d]
            w_b = wd[d + 1]
            ta = tk2[d]
            tb = tk2[d + 1]
            for i in range(n2):
                acc[i] += ta[i] * w_a + tb[i] * w_b
            d += 2
        if d < n_d:
            w_a = wd[d]
            ta = tk2[d]
            for i in range(n2):
                acc[i] += ta[i] * w_a
        lim = KINK_TAYLOR_LIMIT / (h * yy)
        if lam_abs_max > lim:
            _kink_closed(h, yy, lim, lam_re, lam_im, gco, acc)
        kap = kapt[j, g]
        for i in range(nm):
            kp = kap[i] * fbar
            er[i] += kp * acc[i]
            ei[i] += kp * acc[nm + i]
        g += 1


@_jit
def pair_kernel(dt, m, c, backlash, cs, rb1inv, z1_2pi, hcap, cph, k0t, kst, kqt, r0t, rst, rqt,
                okt, ste_a, ste_psi, lam_re, lam_im, inv_omega_d, p0t, pst, wr, wi, edr, edi,
                nodes, cmat, ifact, st, act, er, ei, torque, speed, out, pair_out, contact_out,
                modal_q, xs, vs, svals, ra, rb, rc, ka, kb, kq, kend, rend, kp, rp, ta, es, uu, bm,
                pr, pi, zr, zi, tq_re, tq_im, tq_n, fjn, abm, gscan, gcand, segst, kwt, kapt, gmat,
                tk2, rcoef, tk_n, gseg, gco, wd, kacc):
    """
    Advance the pair model over a block (see the module docstring; arrays updated in place).

    cph (P + 1,) cell starts + 1.0; k0t, kst, kqt and r0t, rst, rqt (C, J, P): stiffness and
    separation as k0 + k1 u + k2 u^2 in the phase u since the cell start; okt (C, J, P) 1 where
    the pair can touch; p0t, pst (J, G, N): the participation's line p0 + ps u of each segment
    (u the phase since the cell start), segst (J, P + 1) each cell's first segment, kwt (J, G)
    where a segment ends at a kink (inf: the cell end) and kapt (J, G, N) its slope change per
    unit phase (dynamics._pair_segments); gmat, tk2 (lambda dt)^d / d! (re then im, (D, 2N)),
    rcoef, tk_n: the kink integral's tables (dynamics._build_tables' G, T, R; term counts);
    hcap: the longest piece (s) the series takes (HCAP_OMEGA / omega_max). st:
    time, phase, x, x', last torque, last speed, contact flag, mesh cycle; act (J,) int8 pair
    states (1 drive, 0 open, -1 back flank). out (8, n): t, phase, mesh frequency, x, x',
    force, contact stiffness, mesh cycle; pair_out (n, J) pair forces (N).
    """
    n_steps = torque.size
    n_cells = cph.size - 1
    n_cyc = k0t.shape[0]
    nj = k0t.shape[1]
    nn = NN
    nm = lam_re.size
    nh = ste_a.size
    gap_tol = 1e-18
    lam_abs_max = 0.0
    for i in range(nm):
        lam_abs_max = max(lam_abs_max, math.hypot(lam_re[i], lam_im[i]))

    t = st[0]
    phi0 = st[1]
    x = st[2]
    v = st[3]
    f_prev = st[4] * rb1inv
    fz_prev = st[5] * z1_2pi
    cycle = st[7]
    cl = -1
    # The pair states carry over from one step to the next when the step ended inside the cell
    # the next one starts in (same cycle): its last piece's event scan covered the step end.
    # The first step of a block, a step that ended on a cell boundary and a step forced through
    # after MAX_EVENTS classify the pairs again from their gaps.
    carry = False

    for step in range(n_steps):
        f_cur = torque[step] * rb1inv
        fz_cur = speed[step] * z1_2pi
        fbar = 0.5 * (fz_prev + fz_cur)
        g1 = (f_cur - f_prev) / dt
        # Cell of the step start (the cell of the last sample, found there).
        lev = _cell(cph, n_cells, cl, phi0)
        base = 0.0
        tau = 0.0
        n_events = 0
        classify = not carry     # classify the pairs from their gaps (tolerant) at the start
        while tau < dt:
            tau_bp = 1e300
            if fbar > 0.0:
                tau_bp = (base + cph[lev + 1] - phi0) / fbar
            at_bp = tau_bp < dt
            if at_bp and tau_bp <= tau:
                lev += 1
                if lev == n_cells:
                    lev = 0
                    base += 1.0
                classify = True
                continue
            h = tau_bp - tau if at_bp else dt - tau
            capped = h > hcap
            if capped:
                h = hcap
                at_bp = False
            pa = phi0 + fbar * tau
            fa = f_prev + g1 * tau
            cc = int(cycle + base) % n_cyc
            w0 = pa - base - cph[lev]           # phase since the cell start
            e_a = 0.0
            if nh > 0:
                e_a = _ste(ste_a, ste_psi, pa, fbar, 0.0, False)
            d_a = x - e_a
            # k_j and r_j in the offset s of the piece (u = w0 + fbar s): a + b s + q s^2.
            for j in range(nj):
                if okt[cc, j, lev] and k0t[cc, j, lev] > 0.0:
                    k1_ = kst[cc, j, lev]
                    k2_ = kqt[cc, j, lev]
                    ka[j] = k0t[cc, j, lev] + (k1_ + k2_ * w0) * w0
                    kb[j] = (k1_ + 2.0 * k2_ * w0) * fbar
                    kq[j] = k2_ * fbar * fbar
                    r1_ = rst[cc, j, lev]
                    r2_ = rqt[cc, j, lev]
                    ra[j] = r0t[cc, j, lev] + (r1_ + r2_ * w0) * w0
                    rb[j] = (r1_ + 2.0 * r2_ * w0) * fbar
                    rc[j] = r2_ * fbar * fbar
                else:
                    ka[j] = 0.0
                    kb[j] = 0.0
                    kq[j] = 0.0
                    ra[j] = math.inf
                    rb[j] = 0.0
                    rc[j] = 0.0
                    act[j] = 0
            if classify:
                _classify(act, ka, kb, kq, ra, rb, rc, backlash, cs, d_a, 0.0, gap_tol, -1)
                classify = False
            # Stiffness K(s) and force offset R(s) of the touching set; behind the series
            # compliance F = (K delta - R) / f, f = 1 + c_s K.
            _set_poly(act, ka, kb, kq, ra, rb, rc, backlash, kp, rp)
            free = True
            for j in range(nj):
                if act[j] != 0:
                    free = False
            ca = 0.0 if free else c
            # The piece's Taylor series in sigma = s / hser (hser: the piece before events).
            hser = h
            nh_use = 0 if free else nh
            if nh_use > 0:
                _ste_series(ste_a, ste_psi, pa, fbar, hser, es)
            nt = _series(ta, x, v, hser, m, ca, cs, kp, rp, fa, g1, es, nh_use)
            hinv = 1.0 / hser
            full = (tau == 0.0) and (not at_bp) and (not capped)
            slot = -1
            ev_side = 0
            for attempt in range(2):
                xs[0] = x
                vs[0] = v
                svals[0] = 0.0
                # The four inner nodes together (independent Horner chains).
                s1 = nodes[1] * h
                s2 = nodes[2] * h
                s3 = nodes[3] * h
                s4 = nodes[4] * h
                g1_ = s1 * hinv
                g2_ = s2 * hinv
                g3_ = s3 * hinv
                g4_ = s4 * hinv
                top = ta[nt - 1]
                x1_ = top
                x2_ = top
                x3_ = top
                x4_ = top
                d1_ = (nt - 1) * top
                d2_ = d1_
                d3_ = d1_
                d4_ = d1_
                for q in range(nt - 2, 0, -1):
                    tq_ = ta[q]
                    qt_ = q * tq_
                    x1_ = x1_ * g1_ + tq_
                    x2_ = x2_ * g2_ + tq_
                    x3_ = x3_ * g3_ + tq_
                    x4_ = x4_ * g4_ + tq_
                    d1_ = d1_ * g1_ + qt_
                    d2_ = d2_ * g2_ + qt_
                    d3_ = d3_ * g3_ + qt_
                    d4_ = d4_ * g4_ + qt_
                t0_ = ta[0]
                xs[1] = x1_ * g1_ + t0_
                xs[2] = x2_ * g2_ + t0_
                xs[3] = x3_ * g3_ + t0_
                xs[4] = x4_ * g4_ + t0_
                vs[1] = d1_ * hinv
                vs[2] = d2_ * hinv
                vs[3] = d3_ * hinv
                vs[4] = d4_ * hinv
                svals[1] = s1
                svals[2] = s2
                svals[3] = s3
                svals[4] = s4
                if attempt == 1 or n_events >= MAX_EVENTS:
                    break
                # Scan the node intervals in order for a pair whose gap changes sign (at a
                # node or, grazing, at an extremum between two nodes). First every gap and
                # rate: a flank can have an event only if its gap can reach 0 at a node or its
                # rate changes sign (bounds from the node extrema of delta and delta').
                for jn in range(nn):
                    dl = xs[jn]
                    vl = vs[jn]
                    if nh > 0:
                        dl -= _ste(ste_a, ste_psi, pa, fbar, svals[jn], False)
                        vl -= _ste(ste_a, ste_psi, pa, fbar, svals[jn], True)
                    gscan[0, jn] = dl
                    gscan[1, jn] = vl
                d_lo = d_hi = gscan[0, 0]
                v_lo = v_hi = gscan[1, 0]
                for jn in range(1, nn):
                    d_lo = min(d_lo, gscan[0, jn])
                    d_hi = max(d_hi, gscan[0, jn])
                    v_lo = min(v_lo, gscan[1, jn])
                    v_hi = max(v_hi, gscan[1, jn])
                n_cand = 0
                # A cheap bound on how far any gap can move over the piece: the node range of
                # delta, |delta'| h (between nodes) and the drift of f = 1 + c_s K and c_s R
                # (per flank the drift of its r); a flank farther than that from 0 on its own
                # side keeps its state and is not looked at further.
                fq0 = 1.0 + cs * kp[0]
                fq1 = cs * kp[1]
                fq2 = cs * kp[2]
                d_f = abs(fq1) * h + abs(fq2) * h * h
                d_r = cs * (abs(rp[1]) + (abs(rp[2]) + (abs(rp[3]) + abs(rp[4]) * h) * h)
                            * h) * h
                move = (d_hi - d_lo) + max(abs(v_lo), abs(v_hi)) * h + d_r + 2.0 * GRAZE
                for j in range(nj):
                    for si in range(2):
                        side = 1 - 2 * si
                        gcand[j, si] = 0
                        if ra[j] == math.inf or act[j] == -side:
                            continue
                        # Gap = side * delta + q(s), q = -f (r_j [+ b]) +- c_s R, a quartic:
                        # its range over [0, h] from its linear part and a bound on the rest.
                        p0_ = ra[j] if side == 1 else backlash + ra[j]
                        sr = cs if side == 1 else -cs
                        q0 = -fq0 * p0_ + sr * rp[0]
                        g0 = (gscan[0, 0] if side == 1 else -gscan[0, 0]) + q0
                        d_p = (abs(rb[j]) + abs(rc[j]) * h) * h
                        far = move + (fq0 + d_f) * d_p + d_f * abs(p0_)
                        if (g0 > far) if act[j] == side else (g0 < -far):
                            continue
                        q1 = -(fq0 * rb[j] + fq1 * p0_) + sr * rp[1]
                        q2 = -(fq0 * rc[j] + fq1 * rb[j] + fq2 * p0_) + sr * rp[2]
                        q3 = -(fq1 * rc[j] + fq2 * rb[j]) + sr * rp[3]
                        q4 = -fq2 * rc[j] + sr * rp[4]
                        rest = (abs(q2) + (abs(q3) + abs(q4) * h) * h) * h * h
                        drest = (2.0 * abs(q2) + (3.0 * abs(q3) + 4.0 * abs(q4) * h) * h) * h
                        lo_ = (d_lo if side == 1 else -d_hi) + q0 + min(0.0, q1 * h) - rest
                        hi_ = (d_hi if side == 1 else -d_lo) + q0 + max(0.0, q1 * h) + rest
                        rlo = (v_lo if side == 1 else -v_hi) + q1 - drest
                        rhi = (v_hi if side == 1 else -v_lo) + q1 + drest
                        reach = (lo_ <= 0.0) if act[j] == side else (hi_ >= 0.0)
                        # A rate that changes sign: a grazing extremum between two nodes, at
                        # most slack beyond the node range (|rate| <= G over a node interval of
                        # at most 0.327 h), searched only if it can come within GRAZE of 0.
                        slack = 0.5 * max(abs(rlo), abs(rhi)) * LOBATTO_GAP * h
                        graze = ((lo_ - slack <= GRAZE) if act[j] == side
                                 else (hi_ + slack >= -GRAZE))
                        if reach or (rlo <= 0.0 <= rhi and graze):
                            gcand[j, si] = 1
                            n_cand += 1
                best = 1e300
                slot = -1
                if n_cand > 0:
                    best, slot, ev_side = _first_event(
                        act, ra, rb, rc, gscan, gcand, svals, nj, ta, nt, hser, ste_a, ste_psi,
                        pa, fbar, backlash, cs, kp, rp, dt)
                if slot < 0:
                    break
                h = best
                at_bp = False
                capped = False
                full = False
            # Mesh force of each pair at the nodes, and the modal oscillators over the piece.
            if nm > 0:
                # Force of each touching pair at the nodes (fjn[j]) and the phase since the
                # cell start (fjn[nj]); the modal force is sum_j (p0_j + ps_j w) F_j.
                for jn in range(nn):
                    s = svals[jn]
                    dj = xs[jn]
                    if nh > 0:
                        dj -= _ste(ste_a, ste_psi, pa, fbar, s, False)
                    fs_, _, brs, _ = _set_at(cs, kp, rp, s)
                    kv = kp[0] + (kp[1] + kp[2] * s) * s
                    damp_share = c * vs[jn] / kv if not free else 0.0
                    # Pair deflection behind the series compliance.
                    dj = (dj + brs) / fs_
                    fjn[nj, jn] = w0 + fbar * s
                    for j in range(nj):
                        if act[j] != 0:
                            kj = ka[j] + (kb[j] + kq[j] * s) * s
                            rj = ra[j] + (rb[j] + rc[j] * s) * s
                            if act[j] == 1:
                                fjn[j, jn] = kj * (dj - rj + damp_share)
                            else:
                                fjn[j, jn] = kj * (dj + backlash + rj + damp_share)
                # Touching pairs of a full step: up to two take the one-loop update below.
                # Each touching pair's participation segment at the piece start (its cell's
                # first, past the kinks at or before w0): its line holds over the piece, the
                # kinks crossed inside it are added exactly after the update.
                ja = -1
                jb = -1
                n_touch = 0
                n_kink = 0
                span = fbar * h
                for j in range(nj):
                    if act[j] != 0:
                        n_touch += 1
                        if ja < 0:
                            ja = j
                        else:
                            jb = j
                        g = segst[j, lev]
                        while kwt[j, g] <= w0:
                            g += 1
                        gseg[j] = g
                        if kwt[j, g] < w0 + span:
                            n_kink += 1
                if full and n_touch <= 2:
                    # eta <- e^{lambda dt} eta + sum_n W_n u_n in one loop over the modes, with
                    # u_n = sum_j F_jn (p0_j + ps_j w_n) of the (at most two) touching pairs
                    # formed in registers (a missing pair: zero forces on pair a's rows).
                    if ja < 0:
                        ja = 0
                    fa0 = fjn[ja, 0] if n_touch > 0 else 0.0
                    fa1 = fjn[ja, 1] if n_touch > 0 else 0.0
                    fa2 = fjn[ja, 2] if n_touch > 0 else 0.0
                    fa3 = fjn[ja, 3] if n_touch > 0 else 0.0
                    fa4 = fjn[ja, 4] if n_touch > 0 else 0.0
                    fb0 = fjn[jb, 0] if n_touch > 1 else 0.0
                    fb1 = fjn[jb, 1] if n_touch > 1 else 0.0
                    fb2 = fjn[jb, 2] if n_touch > 1 else 0.0
                    fb3 = fjn[jb, 3] if n_touch > 1 else 0.0
                    fb4 = fjn[jb, 4] if n_touch > 1 else 0.0
                    if jb < 0:
                        jb = ja
                    w0_ = fjn[nj, 0]
                    w1_ = fjn[nj, 1]
                    w2_ = fjn[nj, 2]
                    w3_ = fjn[nj, 3]
                    w4_ = fjn[nj, 4]
                    ga0 = fa0 * w0_
                    ga1 = fa1 * w1_
                    ga2 = fa2 * w2_
                    ga3 = fa3 * w3_
                    ga4 = fa4 * w4_
                    gb0 = fb0 * w0_
                    gb1 = fb1 * w1_
                    gb2 = fb2 * w2_
                    gb3 = fb3 * w3_
                    gb4 = fb4 * w4_
                    pa0 = p0t[ja, gseg[ja]]
                    psa = pst[ja, gseg[ja]]
                    pb0 = p0t[jb, gseg[jb]]
                    psb = pst[jb, gseg[jb]]
                    for i in range(nm):
                        qa = pa0[i]
                        sa = psa[i]
                        qb = pb0[i]
                        sb = psb[i]
                        u0 = fa0 * qa + ga0 * sa + fb0 * qb + gb0 * sb
                        u1 = fa1 * qa + ga1 * sa + fb1 * qb + gb1 * sb
                        u2 = fa2 * qa + ga2 * sa + fb2 * qb + gb2 * sb
                        u3 = fa3 * qa + ga3 * sa + fb3 * qb + gb3 * sb
                        u4 = fa4 * qa + ga4 * sa + fb4 * qb + gb4 * sb
                        ar = edr[i] * er[i] - edi[i] * ei[i]
                        ai = edr[i] * ei[i] + edi[i] * er[i]
                        ar += wr[0, i] * u0 + wr[1, i] * u1 + wr[2, i] * u2 + wr[3, i] * u3 \
                            + wr[4, i] * u4
                        ai += wi[0, i] * u0 + wi[1, i] * u1 + wi[2, i] * u2 + wi[3, i] * u3 \
                            + wi[4, i] * u4
                        er[i] = ar if abs(ar) >= TINY else 0.0
                        ei[i] = ai if abs(ai) >= TINY else 0.0
                elif full:
                    for jn in range(nn):
                        uj = uu[jn]
                        wph = fjn[nj, jn]
                        for i in range(nm):
                            uj[i] = 0.0
                        for j in range(nj):
                            if act[j] == 0:
                                continue
                            fj = fjn[j, jn]
                            p0 = p0t[j, gseg[j]]
                            ps = pst[j, gseg[j]]
                            for i in range(nm):
                                uj[i] += fj * (p0[i] + ps[i] * wph)
                    for i in range(nm):
                        ar = edr[i] * er[i] - edi[i] * ei[i]
                        ai = edr[i] * ei[i] + edi[i] * er[i]
                        for jn in range(NN):
                            ar += wr[jn, i] * uu[jn, i]
                            ai += wi[jn, i] * uu[jn, i]
                        er[i] = ar if abs(ar) >= TINY else 0.0
                        ei[i] = ai if abs(ai) >= TINY else 0.0
                else:
                    # Monomial coefficients b_m of the modal force (sum_n C[n, m] u_n h),
                    # formed per touching pair (mode-free) and then per mode.
                    for j in range(nj):
                        if act[j] == 0:
                            continue
                        for mm in range(NN):
                            sa = 0.0
                            sb = 0.0
                            for jn in range(NN):
                                cf = cmat[jn, mm] * fjn[j, jn]
                                sa += cf
                                sb += cf * fjn[nj, jn]
                            abm[j, 0, mm] = sa * h
                            abm[j, 1, mm] = sb * h
                    zmax = lam_abs_max * h
                    taylor = zmax <= 1.5
                    if taylor:
                        # phi_5(lambda h) = sum_q tq[q] (h / dt)^q, tq[q] = (lambda dt)^q / (q+5)!;
                        # the term count of the bin of h / dt (tabulated for its upper end); two
                        # terms a pass over the modes.
                        th = h / dt
                        n_terms = tq_n[min(int(th * TQ_BINS), TQ_BINS - 1)]
                        prn = pr[nn]
                        pin = pi[nn]
                        for i in range(nm):
                            prn[i] = tq_re[0, i]
                            pin[i] = 0.0
                        thq = 1.0
                        q = 1
                        while q + 1 < n_terms:
                            t1 = thq * th
                            t2 = t1 * th
                            tr = tq_re[q]
                            ti = tq_im[q]
                            tr2 = tq_re[q + 1]
                            ti2 = tq_im[q + 1]
                            for i in range(nm):
                                prn[i] += tr[i] * t1 + tr2[i] * t2
                                pin[i] += ti[i] * t1 + ti2[i] * t2
                            thq = t2
                            q += 2
                        if q < n_terms:
                            t1 = thq * th
                            tr = tq_re[q]
                            ti = tq_im[q]
                            for i in range(nm):
                                prn[i] += tr[i] * t1
                                pin[i] += ti[i] * t1
                    if taylor and n_touch <= 2:
                        jb_ = jb if n_touch > 1 else ja
                        ja_ = ja if n_touch > 0 else 0
                        jb_ = jb_ if n_touch > 0 else 0
                        ga_ = gseg[ja_]
                        gb_ = gseg[jb_]
                        modal_taylor_update_pairs(pr[nn], pi[nn], lam_re, lam_im, h, abm, ja_,
                                                  jb_, n_touch, p0t[ja_, ga_], pst[ja_, ga_],
                                                  p0t[jb_, gb_], pst[jb_, gb_], ifact, er, ei)
                    else:
                        for mm in range(NN):
                            bmm = bm[mm]
                            for i in range(nm):
                                bmm[i] = 0.0
                            for j in range(nj):
                                if act[j] == 0:
                                    continue
                                a_ = abm[j, 0, mm]
                                b_ = abm[j, 1, mm]
                                p0 = p0t[j, gseg[j]]
                                ps = pst[j, gseg[j]]
                                for i in range(nm):
                                    bmm[i] += p0[i] * a_ + ps[i] * b_
                        for i in range(nm):
                            zr[i] = lam_re[i] * h
                            zi[i] = lam_im[i] * h
                        if taylor:
                            modal_taylor_update(pr[nn], pi[nn], zr, zi, bm, ifact, er, ei)
                        else:
                            _modal_piece_upward(zr, zi, pr, pi, ifact, bm, er, ei)
                if n_kink > 0:
                    for j in range(nj):
                        if act[j] != 0 and kwt[j, gseg[j]] < w0 + span:
                            _modal_kinks(j, gseg[j], w0, span, h, dt, fbar, fjn, kwt, kapt,
                                         gmat, tk2, rcoef, tk_n, lam_re, lam_im, lam_abs_max,
                                         gco, wd, kacc, er, ei)
            x = xs[nn - 1]
            v = vs[nn - 1]
            if slot >= 0:
                # Contact event: every pair classified again by the sign of its gap here.
                tau = tau + h
                n_events += 1
                de = x
                if nh > 0:
                    de -= _ste(ste_a, ste_psi, pa, fbar, h, False)
                _after_event(act, ka, kb, kq, ra, rb, rc, backlash, cs, de, h, slot, ev_side)
            elif capped:
                tau = tau + h
            elif at_bp:
                tau = tau_bp
                lev += 1
                if lev == n_cells:
                    lev = 0
                    base += 1.0
                classify = True
            else:
                tau = dt
        # Outputs at the sample (end of the step).
        t = t + dt
        phi_end = phi0 + fbar * dt
        wraps = math.floor(phi_end)
        phi1 = phi_end - wraps
        cycle_out = cycle + wraps
        # The pair set at the sample: the table cell of phi1 (a step ending exactly on a
        # boundary has not crossed it inside the loop).
        cl = _cell(cph, n_cells, lev if wraps <= base else 0, phi1)
        cc = int(cycle_out) % n_cyc
        d1 = x
        if nh > 0:
            d1 -= _ste(ste_a, ste_psi, phi1, 0.0, 0.0, False)
        # Same cell and cycle as the last piece: its k_j and r_j at its end (offset h), else the
        # table's at phi1.
        carry = cl == lev and wraps == base and n_events < MAX_EVENTS
        kraw = 0.0
        r0s = 0.0
        u_ = phi1 - cph[cl]
        for j in range(nj):
            kj = 0.0
            rj = 0.0
            if act[j] != 0 and okt[cc, j, cl]:
                if carry:
                    kj = ka[j] + (kb[j] + kq[j] * h) * h
                    rj = ra[j] + (rb[j] + rc[j] * h) * h
                else:
                    kj = k0t[cc, j, cl] + (kst[cc, j, cl] + kqt[cc, j, cl] * u_) * u_
                    rj = r0t[cc, j, cl] + (rst[cc, j, cl] + rqt[cc, j, cl] * u_) * u_
                kraw += kj
                r0s += kj * rj if act[j] == 1 else -kj * (backlash + rj)
            kend[j] = kj
            rend[j] = rj
        fser = 1.0 + cs * kraw
        kc = kraw / fser
        dp = (d1 + cs * r0s) / fser
        share = c * v / kraw if kraw > 0.0 else 0.0
        fdyn = 0.0
        flag = 0
        for j in range(nj):
            fj = 0.0
            if act[j] != 0 and okt[cc, j, cl]:
                kj = kend[j]
                rj = rend[j]
                if act[j] == 1:
                    fj = kj * (dp - rj + share)
                    flag = 1
                else:
                    fj = kj * (dp + backlash + rj + share)
                    if flag == 0:
                        flag = -1
            pair_out[step, j] = fj
            fdyn += fj
        out[0, step] = t
        out[1, step] = phi1
        out[2, step] = fz_cur
        out[3, step] = x
        out[4, step] = v
        out[5, step] = fdyn
        out[6, step] = kc
        out[7, step] = cycle_out
        contact_out[step] = flag
        for i in range(nm):
            modal_q[step, i] = ei[i] * inv_omega_d[i]
        phi0 = phi1
        cycle = cycle_out
        f_prev = f_cur
        fz_prev = fz_cur
    st[0] = t
    st[1] = phi0
    st[2] = x
    st[3] = v
    st[4] = torque[n_steps - 1]
    st[5] = speed[n_steps - 1]
    flag = 0
    for j in range(nj):
        if act[j] == 1:
            flag = 1
        elif act[j] == -1 and flag == 0:
            flag = -1
    st[6] = flag
    st[7] = cycle
