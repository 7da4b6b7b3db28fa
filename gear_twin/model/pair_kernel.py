"""
Compiled kernel of the pair-model mesh dynamics (eq. 18 with F(delta, phi) of a PairTable).

The mesh force of the pair model (see gear_twin.model.pairs) is

    F = sum_{j drive} k_j (delta - r_j) + sum_{j back} k_j (delta + b + r_j) + c x'

with delta = x - e(phi) (STE), the drive set the pairs with delta > r_j, the back set those
with -delta - b > r_j (b the total backlash; with b = 0 the back flank touches as soon as
delta < -r_j), and the damping c x' acting while any pair touches. Inside a piece (one phase
cell of the table, a fixed set of touching pairs) this is K x - K e - R(t) + c x' with
K = sum k_j constant and R quadratic in time (r_j quadratic in phase inside a cell, phase linear
in time inside a step): the same equation as the single-stiffness kernel (dynamics.py) with a
quadratic force term, solved in closed form (particular solution px0 + pxs s + pxq s^2).
A quadratic r_j follows the corner gap and a parabolic relief within 2 nm on cells ~2.5x
wider than a linear one needs, and the cells a step crosses set the kernel's cost. Pieces end at the table's cell boundaries (times from the
phase) and where a pair's gap (delta - r_j, or -delta - b - r_j on the back flank) changes sign,
located by a scan of the 5 Lobatto nodes of the piece (and of each gap's extremum between
nodes, as in dynamics.py, so a grazing pair is not stepped over) and a safeguarded Newton
iteration on the closed-form solution. After an event every pair is classified again by the
sign of its gap at the event.

Body modes: q_i'' + 2 zeta_i w_i q_i' + w_i^2 q_i = sum_j P_ij(phi) F_j(t), with F_j the force
of pair j (its spring force plus the share k_j / K of the damping force) and P_ij the modal
participation of a unit force at pair j's contact position, linear in phase inside a cell (the
model refines the table's cells until it is, see dynamics.pair_participation). The modal force
is smooth inside a piece, so the exponential quadrature of dynamics.py (degree 4 on the Lobatto
nodes against e^{lambda (h - s)}) applies unchanged, without kinks.

Cost of a piece (what a table-cell crossing adds; bench/dynamics.py). The method and its error
are those above; only the arithmetic is arranged to be cheap:
- mesh: e^{A s} at the four inner Lobatto nodes from two sin/cos/exp evaluations (at x1 h and
  h/2; the others by the double-angle and difference formulas, exact to rounding); full steps
  take them from a 256-entry cache hashed by cell and touching set and keyed by K (exact
  match, so a collision only recomputes);
- event scan: a pair flank is searched only if its gap can reach 0 at a node or its rate
  changes sign (bounds from the node extrema of delta and delta'); the search itself (Hermite
  grazing estimate, bisection, safeguarded Newton) is unchanged and out of line, with the
  classification after an event, so the hot loop stays small (measured: the inlined search made
  every piece ~2x slower in the mesh part through code size alone);
- modes: the quadrature's monomial coefficients b_m = h sum_n C[n, m] u_n are formed per
  touching pair (mode-free) and then mapped to the modes by the participation (p0, slope);
  phi_5(lambda h) is the Taylor series sum_q tq[q] (h / dt)^q with per-mode coefficients
  tq[q] = (lambda dt)^q / (q + 5)! precomputed (one real-times-complex multiply-add per term and
  mode; terms until the remainder bound is 1e-17 of phi_5, as before), phi_4..phi_0 by the
  stable downward recurrence fused with the propagation and the quadrature in one loop over
  the modes. The results equal the previous arrangement to rounding (~1e-16 relative).
What remains per crossing (measured, 20 modes) is the modal piece (~20 ns per mode: the
Taylor series of ~10-17 terms, the recurrence, the b_m mapping) and the mesh closed form of the
extra piece; both scale with the cells a step crosses, which the table's k tolerance sets.
"""

import math

import numba

FASTMATH = {'nsz', 'arcp', 'contract', 'afn', 'reassoc'}   # no 'nnan'/'ninf': NaNs propagate
NN = 5                        # Lobatto nodes per piece (compile-time constant)
GRAZE = 1e-9                  # m: gap extrema this close to a bound are checked exactly
TINY = 1e-200                 # transients below this are flushed to zero (no subnormals)
MAX_EVENTS = 64               # contact events per step before the step is forced through
PIECE_TAYLOR_TERMS = 60       # Taylor terms of phi_5 on a piece (the kernel's cap)
TQ_BINS = 64                  # bins of h / dt for the Taylor term count of a piece
N_CACHE = 256                 # cached node exponentials of full steps (hashed, keyed by K)

# error_model='numpy': no zero-divisor branches (they keep loops scalar; see dynamics.py).
_jit = numba.njit(cache=True, nogil=True, fastmath=FASTMATH, error_model='numpy',
                  _nrt=False)
_inline = numba.njit(cache=True, nogil=True, fastmath=FASTMATH, error_model='numpy',
                     inline='always', _nrt=False)


@_inline
def expm_params(k, c, m):
    """Return (a, b2, b) of the closed form e^{A s}: a = -c/2m, b2 = k/m - a^2, b = sqrt|b2|."""
    a = -0.5 * c / m
    b2 = k / m - a * a
    return a, b2, math.sqrt(abs(b2))


@_inline
def expm_at(a, b2, b, km, s):
    """
    Closed-form e^{A s} of A = [[0, 1], [-k/m, -c/m]] as (e11, e12, e21, e22).

    From expm_params (km = k/m): a piece computes them once (the inlined copies of one
    formula had each its square roots hoisted to every piece, measured).
    """
    if b2 > 0.0:
        cs = math.cos(b * s)
        sn = math.sin(b * s) / b
    elif b2 < 0.0:
        cs = math.cosh(b * s)
        sn = math.sinh(b * s) / b
    else:
        cs = 1.0
        sn = s
    ea = math.exp(a * s)
    return ea * (cs - a * sn), ea * sn, -ea * km * sn, ea * (cs + a * sn)


@_inline
def _expm_nodes(a, b2, b, km, h, x1, en):
    """
    e^{A s} at the inner Lobatto nodes s = (x1, 1/2, 1 - x1, 1) h into en[1:5] (rows e11..e22).

    Two sine/cosine/exponential evaluations (at x1 h and h / 2) instead of four: the others by
    the double-angle and difference formulas (underdamped; otherwise each node directly).
    a, b2, b from expm_params, km = k/m.
    """
    if b2 > 0.0:
        c1 = math.cos(b * x1 * h)
        s1 = math.sin(b * x1 * h)
        c2 = math.cos(0.5 * b * h)
        s2 = math.sin(0.5 * b * h)
        c4 = 1.0 - 2.0 * s2 * s2
        s4 = 2.0 * s2 * c2
        c3 = c4 * c1 + s4 * s1
        s3 = s4 * c1 - c4 * s1
        e1 = math.exp(a * x1 * h)
        e2 = math.exp(0.5 * a * h)
        e4 = e2 * e2
        e3 = e4 / e1
        ib = 1.0 / b
        for jn in range(1, 5):
            if jn == 1:
                cs, sn, ea = c1, s1 * ib, e1
            elif jn == 2:
                cs, sn, ea = c2, s2 * ib, e2
            elif jn == 3:
                cs, sn, ea = c3, s3 * ib, e3
            else:
                cs, sn, ea = c4, s4 * ib, e4
            en[jn, 0] = ea * (cs - a * sn)
            en[jn, 1] = ea * sn
            en[jn, 2] = -ea * km * sn
            en[jn, 3] = ea * (cs + a * sn)
    else:
        for jn in range(1, 5):
            xi = x1 if jn == 1 else (0.5 if jn == 2 else (1.0 - x1 if jn == 3 else 1.0))
            e11, e12, e21, e22 = expm_at(a, b2, b, km, xi * h)
            en[jn, 0] = e11
            en[jn, 1] = e12
            en[jn, 2] = e21
            en[jn, 3] = e22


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
def _state(s, free, ex, m, x0, v0, fa, ga, hx, hv, px0, pxs, pxq, xh_re, xh_im, omh):
    """
    Mesh state (x, x') at offset s of a piece (closed form, STE harmonics included).

    ex: (a, b2, b, k/m) of the piece's e^{A s} (expm_params).
    """
    if free:
        return (x0 + v0 * s + (0.5 * fa * s * s + ga * s * s * s / 6.0) / m,
                v0 + (fa * s + 0.5 * ga * s * s) / m)
    e11, e12, e21, e22 = expm_at(ex[0], ex[1], ex[2], ex[3], s)
    xj = e11 * hx + e12 * hv + px0 + (pxs + pxq * s) * s
    vj = e21 * hx + e22 * hv + pxs + 2.0 * pxq * s
    for hh in range(omh.size):
        cs = math.cos(omh[hh] * s)
        sn = math.sin(omh[hh] * s)
        xj += xh_re[hh] * sn + xh_im[hh] * cs
        vj += omh[hh] * (xh_re[hh] * cs - xh_im[hh] * sn)
    return xj, vj


@_inline
def _gap(side, delta, rate, ra, rb, rc, s, backlash, f, cs, r0s, r1s, r2s):
    """
    Gap of a pair (sign: > 0 touching) on the drive (side 1) or back (side -1) flank, and rate.

    delta - r~ with the effective separation r~ = f r - c_s R of the touching set (f = 1 + c_s K,
    r = ra + rb s + rc s^2 the pair's separation, R = r0s + r1s s + r2s s^2 the set's force
    offset): the sign of delta_p - r with the pair deflection delta_p = (delta + c_s R) / f
    behind the series compliance c_s.
    """
    r = ra + (rb + rc * s) * s
    dr = rb + 2.0 * rc * s
    big_r = cs * (r0s + (r1s + r2s * s) * s)
    big_dr = cs * (r1s + 2.0 * r2s * s)
    if side == 1:
        return delta - f * r + big_r, rate - f * dr + big_dr
    return -delta - f * (backlash + r) - big_r, -rate - f * dr - big_dr


@_inline
def _sums(act, kk, ra, rb, rc, backlash):
    """Stiffness K, force offset R = r0s + r1s s + r2s s^2 (raw, before c_s) of the set."""
    kc = 0.0
    r0s = 0.0
    r1s = 0.0
    r2s = 0.0
    for j in range(act.size):
        if act[j] == 1:
            kc += kk[j]
            r0s += kk[j] * ra[j]
            r1s += kk[j] * rb[j]
            r2s += kk[j] * rc[j]
        elif act[j] == -1:
            kc += kk[j]
            r0s -= kk[j] * (backlash + ra[j])
            r1s -= kk[j] * rb[j]
            r2s -= kk[j] * rc[j]
    return kc, r0s, r1s, r2s


@_jit
def _flank_gap(sv, free, kc, ca, m, x, v, fa, g1, hx, hv, px0, pxs, pxq, xh_re, xh_im, omh,
               ste_a, ste_psi, pa, fbar, side, raj, rbj, rcj, backlash, fser, cs, r0s, r1s,
               r2s):
    """Gap of a pair flank and its rate at offset sv of a piece (closed form, STE included)."""
    ea_, eb2_, eb_ = expm_params(kc, ca, m)
    xm, vm = _state(sv, free, (ea_, eb2_, eb_, kc / m), m, x, v, fa, g1, hx, hv, px0, pxs,
                    pxq, xh_re, xh_im, omh)
    if ste_a.size > 0:
        xm -= _ste(ste_a, ste_psi, pa, fbar, sv, False)
        vm -= _ste(ste_a, ste_psi, pa, fbar, sv, True)
    return _gap(side, xm, vm, raj, rbj, rcj, sv, backlash, fser, cs, r0s, r1s, r2s)


@_jit
def _classify(act, kk, ra, rb, rc, backlash, cs, delta, s, tol, keep):
    """
    Set every pair's state from the sign of its gaps at offset s (iterated to a fixed point).

    A gap within tol (0: exactly zero) keeps the pair's state; pair `keep` (>= 0) is not
    changed (the pair of a located event).
    """
    for it in range(act.size + 1):
        kc, r0s, r1s, r2s = _sums(act, kk, ra, rb, rc, backlash)
        f = 1.0 + cs * kc
        changed = False
        for j in range(act.size):
            if ra[j] == math.inf or j == keep:
                continue
            gd, _ = _gap(1, delta, 0.0, ra[j], rb[j], rc[j], s, backlash, f, cs, r0s, r1s,
                         r2s)
            gb, _ = _gap(-1, delta, 0.0, ra[j], rb[j], rc[j], s, backlash, f, cs, r0s, r1s,
                         r2s)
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
def _after_event(act, kk, ra, rb, rc, backlash, cs, de, h, slot, ev_side):
    """Set the pair states after the event of `slot` on flank `ev_side` at offset h."""
    leaving = act[slot] == ev_side
    act[slot] = 0 if leaving else ev_side
    _classify(act, kk, ra, rb, rc, backlash, cs, de, h, 0.0, slot)
    if leaving:
        # A pair leaving one flank may touch the other at once (zero backlash).
        kraw, r0s, r1s, r2s = _sums(act, kk, ra, rb, rc, backlash)
        gb, _ = _gap(-ev_side, de, 0.0, ra[slot], rb[slot], rc[slot], h, backlash,
                     1.0 + cs * kraw, cs, r0s, r1s, r2s)
        if gb > 0.0:
            act[slot] = -ev_side
            _classify(act, kk, ra, rb, rc, backlash, cs, de, h, 0.0, slot)


@_jit
def _first_event(act, ra, rb, rc, gscan, gcand, svals, nj, free, kc, ca, m, x, v, fa, g1, hx, hv,
                 px0, pxs, pxq, xh_re, xh_im, omh, ste_a, ste_psi, pa, fbar, backlash, fser, cs,
                 r0s, r1s, r2s, dt):
    """
    Return (offset, slot, side) of the first contact event of the piece (slot -1: none).

    Scans the node intervals of the candidate flanks (gcand) in order for a gap that changes
    sign at a node or, grazing, at an extremum between two nodes (Hermite estimate, refined by
    bisection on the gap rate), then locates the root by safeguarded Newton on the closed
    form. Out of line: it runs on a small fraction of the pieces.
    """
    slot = -1
    ev_side = 0
    best = 1e300
    for jn in range(1, NN):
        s_lo = svals[jn - 1]
        s_hi = svals[jn]
        for j in range(nj):
            for si in range(2):
                if gcand[j, si] == 0:
                    continue
                side = 1 - 2 * si
                # Gap on this side: > 0 touching. Current: touching iff act == side.
                inside = act[j] == side
                ga_, gra = _gap(side, gscan[0, jn - 1], gscan[1, jn - 1], ra[j], rb[j],
                                rc[j], s_lo, backlash, fser, cs, r0s, r1s, r2s)
                gb_, grb = _gap(side, gscan[0, jn], gscan[1, jn], ra[j], rb[j], rc[j],
                                s_hi, backlash, fser, cs, r0s, r1s, r2s)
                crossed = (gb_ < 0.0) if inside else (gb_ > 0.0)
                e_lo = s_lo
                e_hi = s_hi
                if not crossed:
                    # Grazing: an extremum of the gap towards 0 between the nodes.
                    towards = (gra < 0.0 < grb) if inside else (gra > 0.0 > grb)
                    if not towards:
                        continue
                    ds_ = s_hi - s_lo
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
                    ext = ((2 * tt ** 3 - 3 * tt ** 2 + 1) * ga_
                           + (tt ** 3 - 2 * tt ** 2 + tt) * m0
                           + (-2 * tt ** 3 + 3 * tt ** 2) * gb_
                           + (tt ** 3 - tt ** 2) * m1)
                    if (ext > GRAZE) if inside else (ext < -GRAZE):
                        continue
                    # Refine the extremum by bisection on the gap rate.
                    a_lo = s_lo
                    a_hi = s_hi
                    for it in range(60):
                        sm = 0.5 * (a_lo + a_hi)
                        gm, grm = _flank_gap(sm, free, kc, ca, m, x, v, fa, g1, hx, hv, px0,
                                             pxs, pxq, xh_re, xh_im, omh, ste_a, ste_psi, pa,
                                             fbar, side, ra[j], rb[j], rc[j], backlash,
                                             fser, cs, r0s, r1s, r2s)
                        if (grm < 0.0) == inside:
                            a_lo = sm
                        else:
                            a_hi = sm
                        if a_hi - a_lo <= 1e-15 * dt:
                            break
                    gm, grm = _flank_gap(a_lo, free, kc, ca, m, x, v, fa, g1, hx, hv, px0,
                                         pxs, pxq, xh_re, xh_im, omh, ste_a, ste_psi, pa, fbar,
                                         side, ra[j], rb[j], rc[j], backlash, fser, cs,
                                         r0s, r1s, r2s)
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
                    gm, grm = _flank_gap(sx, free, kc, ca, m, x, v, fa, g1, hx, hv, px0,
                                         pxs, pxq, xh_re, xh_im, omh, ste_a, ste_psi, pa, fbar,
                                         side, ra[j], rb[j], rc[j], backlash, fser, cs,
                                         r0s, r1s, r2s)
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
                    gm, _ = _flank_gap(root, free, kc, ca, m, x, v, fa, g1, hx, hv, px0,
                                       pxs, pxq, xh_re, xh_im, omh, ste_a, ste_psi, pa, fbar,
                                       side, ra[j], rb[j], rc[j], backlash, fser, cs, r0s,
                                       r1s, r2s)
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


@_jit
def pair_kernel(dt, m, c, backlash, cs, rb1inv, z1_2pi, cph, kt, r0t, rst, rqt, okt, ste_a,
                ste_psi,
                lam_re, lam_im, omega_d, p0t, pst, wr, wi, edr, edi, nodes, cmat, ifact,
                st, act, er, ei, torque, speed, out, pair_out, contact_out, modal_q,
                xs, vs, svals, ra, rb, rc, kk, xh_re, xh_im, omh, uu, bm, pr, pi, zr, zi,
                ecache, ckey, tq_re, tq_im, tq_n, fjn, abm, enode, gscan, gcand):
    """
    Advance the pair model over a block (see the module docstring; arrays updated in place).

    cph (P + 1,) cell starts + 1.0; kt, r0t, rst, okt (C, J, P): stiffness, separation at the
    cell start, its slope per unit phase, 1 where the pair can touch; p0t, pst (J, P, N):
    participation at the cell start and its slope per unit phase. st: time, phase, x, x', last
    torque, last speed, contact flag, mesh cycle; act (J,) int8 pair states (1 drive, 0 open,
    -1 back flank). out (8, n): t, phase, mesh frequency, x, x', force, contact stiffness,
    mesh cycle; pair_out (n, J) pair forces (N).
    """
    n_steps = torque.size
    n_cells = cph.size - 1
    n_cyc = kt.shape[0]
    nj = kt.shape[1]
    nn = NN
    nm = lam_re.size
    nh = ste_a.size
    gap_tol = 1e-18
    lam_abs_max = 0.0
    for i in range(nm):
        lam_abs_max = max(lam_abs_max, math.hypot(lam_re[i], lam_im[i]))
    n_cache = ckey.size

    t = st[0]
    phi0 = st[1]
    x = st[2]
    v = st[3]
    f_prev = st[4] * rb1inv
    fz_prev = st[5] * z1_2pi
    cycle = st[7]
    cl = -1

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
        classify = True          # classify the pairs from their gaps (tolerant) at the start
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
            pa = phi0 + fbar * tau
            fa = f_prev + g1 * tau
            cc = int(cycle + base) % n_cyc
            w0 = pa - base - cph[lev]           # phase since the cell start
            e_a = 0.0
            if nh > 0:
                e_a = _ste(ste_a, ste_psi, pa, fbar, 0.0, False)
            d_a = x - e_a
            for j in range(nj):
                kk[j] = kt[cc, j, lev]
                if okt[cc, j, lev] and kk[j] > 0.0:
                    # r_j = r0 + r1 u + r2 u^2 in the phase u since the cell start,
                    # u = w0 + fbar s: ra + rb s + rc s^2 in the offset s of the piece.
                    r2_ = rqt[cc, j, lev]
                    ra[j] = r0t[cc, j, lev] + (rst[cc, j, lev] + r2_ * w0) * w0
                    rb[j] = (rst[cc, j, lev] + 2.0 * r2_ * w0) * fbar
                    rc[j] = r2_ * fbar * fbar
                else:
                    ra[j] = math.inf
                    rb[j] = 0.0
                    rc[j] = 0.0
                    act[j] = 0
            if classify:
                _classify(act, kk, ra, rb, rc, backlash, cs, d_a, 0.0, gap_tol, -1)
                classify = False
            # Contact stiffness and force ramp of the touching set; behind the series
            # compliance: F = (K delta - R) / f, f = 1 + c_s K.
            kraw, r0s, r1s, r2s = _sums(act, kk, ra, rb, rc, backlash)
            fser = 1.0 + cs * kraw
            kc = kraw / fser
            free = not kc > 0.0
            ca = 0.0 if free else c
            # e^{A s} parameters of the piece (one square root for every node).
            ea_, eb2_, eb_ = expm_params(kc, ca, m)
            ex = (ea_, eb2_, eb_, kc / m)
            hx = 0.0
            hv = 0.0
            px0 = 0.0
            pxs = 0.0
            pxq = 0.0
            if not free:
                # Particular solution of K x + c x' + m x'' = G0 + G1 s + G2 s^2 + K e with
                # G = fa + g1 s + R(s) / f: x_p = px0 + pxs s + pxq s^2.
                pxq = r2s / fser / kc
                pxs = (g1 + r1s / fser - 2.0 * c * pxq) / kc
                px0 = (fa + r0s / fser - c * pxs - 2.0 * m * pxq) / kc
                sx0 = px0
                sv0 = pxs
                for hh in range(nh):
                    om = 2.0 * math.pi * (hh + 1) * fbar
                    arg = 2.0 * math.pi * (hh + 1) * pa + ste_psi[hh]
                    amp = ste_a[hh] * complex(math.cos(arg), math.sin(arg))
                    xc = kc * amp / complex(kc - m * om * om, c * om)
                    xh_re[hh] = xc.real
                    xh_im[hh] = xc.imag
                    omh[hh] = om
                    sx0 += xc.imag
                    sv0 += om * xc.real
                hx = x - sx0
                hv = v - sv0
                if abs(hx) < TINY:
                    hx = 0.0
                if abs(hv) < TINY:
                    hv = 0.0
            nh_use = 0 if free else nh
            full = (tau == 0.0) and (not at_bp)
            slot = -1
            ev_side = 0
            for attempt in range(2):
                xs[0] = x
                vs[0] = v
                svals[0] = 0.0
                # Node exponentials: of a full step from the cache (hashed by cell and touching
                # set, keyed by the contact stiffness), of a piece from two sin/cos/exp.
                ec = enode
                if not free and nh_use == 0:
                    if full:
                        hk = lev * 97 + cc * 7919
                        for j in range(nj):
                            if act[j] != 0:
                                hk += 1 << (j % 16)
                        ec = ecache[hk % n_cache]
                        if ckey[hk % n_cache] != kc:
                            ckey[hk % n_cache] = kc
                            _expm_nodes(ea_, eb2_, eb_, ex[3], dt, nodes[1], ec)
                    else:
                        _expm_nodes(ea_, eb2_, eb_, ex[3], h, nodes[1], ec)
                for jn in range(1, nn):
                    s = nodes[jn] * h
                    svals[jn] = s
                    if not free and nh_use == 0:
                        xs[jn] = ec[jn, 0] * hx + ec[jn, 1] * hv + px0 + (pxs + pxq * s) * s
                        vs[jn] = ec[jn, 2] * hx + ec[jn, 3] * hv + pxs + 2.0 * pxq * s
                    else:
                        xs[jn], vs[jn] = _state(s, free, ex, m, x, v, fa, g1, hx, hv,
                                                px0, pxs, pxq, xh_re[:nh_use],
                                                xh_im[:nh_use],
                                                omh[:nh_use])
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
                for j in range(nj):
                    for si in range(2):
                        side = 1 - 2 * si
                        gcand[j, si] = 0
                        if ra[j] == math.inf or act[j] == -side:
                            continue
                        # Gap = side * delta + q(s), rate = side * delta' + q'(s), q quadratic:
                        # its range over [0, h] from the ends and the vertex.
                        q0, q1 = _gap(side, 0.0, 0.0, ra[j], rb[j], rc[j], 0.0, backlash, fser,
                                      cs, r0s, r1s, r2s)
                        qh, q1h = _gap(side, 0.0, 0.0, ra[j], rb[j], rc[j], h, backlash, fser,
                                       cs, r0s, r1s, r2s)
                        q_lo = min(q0, qh)
                        q_hi = max(q0, qh)
                        if (q1 < 0.0) != (q1h < 0.0):
                            sv_ = q1 * h / (q1 - q1h)
                            qv = q0 + 0.5 * q1 * sv_
                            q_lo = min(q_lo, qv)
                            q_hi = max(q_hi, qv)
                        lo_ = (d_lo if side == 1 else -d_hi) + q_lo
                        hi_ = (d_hi if side == 1 else -d_lo) + q_hi
                        rlo = (v_lo if side == 1 else -v_hi) + min(q1, q1h)
                        rhi = (v_hi if side == 1 else -v_lo) + max(q1, q1h)
                        reach = (lo_ <= 0.0) if act[j] == side else (hi_ >= 0.0)
                        if reach or (rlo <= 0.0 <= rhi):
                            gcand[j, si] = 1
                            n_cand += 1
                best = 1e300
                slot = -1
                if n_cand > 0:
                    best, slot, ev_side = _first_event(
                        act, ra, rb, rc, gscan, gcand, svals, nj, free, kc, ca, m, x, v, fa,
                        g1, hx, hv, px0, pxs, pxq, xh_re[:nh_use], xh_im[:nh_use],
                        omh[:nh_use], ste_a, ste_psi, pa, fbar, backlash, fser, cs, r0s, r1s,
                        r2s, dt)
                if slot < 0:
                    break
                h = best
                at_bp = False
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
                    damp_share = c * vs[jn] / kraw if not free else 0.0
                    # Pair deflection behind the series compliance.
                    dj = (dj + cs * (r0s + (r1s + r2s * s) * s)) / fser
                    fjn[nj, jn] = w0 + fbar * s
                    for j in range(nj):
                        if act[j] == 1:
                            fjn[j, jn] = kk[j] * (dj - ra[j] - (rb[j] + rc[j] * s) * s
                                                  + damp_share)
                        elif act[j] == -1:
                            fjn[j, jn] = kk[j] * (dj + backlash + ra[j]
                                                  + (rb[j] + rc[j] * s) * s + damp_share)
                # Touching pairs of a full step: up to two take the one-loop update below.
                ja = -1
                jb = -1
                n_touch = 0
                for j in range(nj):
                    if act[j] != 0:
                        n_touch += 1
                        if ja < 0:
                            ja = j
                        else:
                            jb = j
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
                    pa0 = p0t[ja, lev]
                    psa = pst[ja, lev]
                    pb0 = p0t[jb, lev]
                    psb = pst[jb, lev]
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
                            p0 = p0t[j, lev]
                            ps = pst[j, lev]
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
                    for mm in range(NN):
                        bmm = bm[mm]
                        for i in range(nm):
                            bmm[i] = 0.0
                        for j in range(nj):
                            if act[j] == 0:
                                continue
                            a_ = abm[j, 0, mm]
                            b_ = abm[j, 1, mm]
                            p0 = p0t[j, lev]
                            ps = pst[j, lev]
                            for i in range(nm):
                                bmm[i] += p0[i] * a_ + ps[i] * b_
                    for i in range(nm):
                        zr[i] = lam_re[i] * h
                        zi[i] = lam_im[i] * h
                    zmax = lam_abs_max * h
                    if zmax <= 1.5:
                        # phi_5(lambda h) = sum_q tq[q] (h / dt)^q, tq[q] = (lambda dt)^q / (q+5)!;
                        # the term count of the bin of h / dt (tabulated for its upper end).
                        th = h / dt
                        n_terms = tq_n[min(int(th * TQ_BINS), TQ_BINS - 1)]
                        prn = pr[nn]
                        pin = pi[nn]
                        for i in range(nm):
                            prn[i] = tq_re[0, i]
                            pin[i] = 0.0
                        thq = 1.0
                        for q in range(1, n_terms):
                            thq *= th
                            tr = tq_re[q]
                            ti = tq_im[q]
                            for i in range(nm):
                                prn[i] += tr[i] * thq
                                pin[i] += ti[i] * thq
                        modal_taylor_update(prn, pin, zr, zi, bm, ifact, er, ei)
                    else:
                        _modal_piece_upward(zr, zi, pr, pi, ifact, bm, er, ei)
            x = xs[nn - 1]
            v = vs[nn - 1]
            if slot >= 0:
                # Contact event: every pair classified again by the sign of its gap here.
                tau = tau + h
                n_events += 1
                de = x
                if nh > 0:
                    de -= _ste(ste_a, ste_psi, pa, fbar, h, False)
                _after_event(act, kk, ra, rb, rc, backlash, cs, de, h, slot, ev_side)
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
        kraw = 0.0
        r0s = 0.0
        for j in range(nj):
            if act[j] != 0 and okt[cc, j, cl]:
                kj = kt[cc, j, cl]
                u_ = phi1 - cph[cl]
                rj = r0t[cc, j, cl] + (rst[cc, j, cl] + rqt[cc, j, cl] * u_) * u_
                kraw += kj
                r0s += kj * rj if act[j] == 1 else -kj * (backlash + rj)
        fser = 1.0 + cs * kraw
        kc = kraw / fser
        dp = (d1 + cs * r0s) / fser
        share = c * v / kraw if kraw > 0.0 else 0.0
        fdyn = 0.0
        flag = 0
        for j in range(nj):
            fj = 0.0
            if act[j] != 0 and okt[cc, j, cl]:
                u_ = phi1 - cph[cl]
                rj = r0t[cc, j, cl] + (rst[cc, j, cl] + rqt[cc, j, cl] * u_) * u_
                if act[j] == 1:
                    fj = kt[cc, j, cl] * (dp - rj + share)
                    flag = 1
                else:
                    fj = kt[cc, j, cl] * (dp + backlash + rj + share)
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
            modal_q[step, i] = ei[i] / omega_d[i]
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
