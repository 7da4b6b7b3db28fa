"""
Independent reference for the mesh dynamics: scipy's solve_ivp with contact events.

A second method for `gear_twin.model.dynamics.advance` (same model, inputs and holds), slow: for
the tests and bench/dynamics.py, never the real-time path.
"""

import math

import numpy as np


def solve_reference(model, state, torque, speed, method='DOP853', rtol=1e-10, atol=None,
                    max_step=np.inf):
    """
    Integrate the same model with scipy's solve_ivp: a second, independent method.

    Same inputs and holds as `advance` (first-order hold of torque and speed, phase linear
    within a step), the staircase stiffness split at its breakpoints, contact changes as
    terminal events. Returns dict of arrays: t, deflection, deflection_rate, force_dynamic,
    contact, modal_q (n, N), n_rhs. Does not modify the state.
    """
    from scipy.integrate import solve_ivp

    torque, n, dt, t0, tk, force, freq, phase_k = _input_grid(model, state, torque, speed)
    bp, levels = model.stiffness.staircase()
    ste = model.transmission_error
    ms = model.modal
    nm = model.n_modes
    m, c, b = model.equivalent_mass, model.mesh_damping, model.backlash
    if ms is not None:
        omega = 2.0 * np.pi * ms.frequencies_hz
        zeta = ms.damping_ratio
        part = ms.interpolant()

    def phase_at(t):
        if np.ndim(t):
            return np.interp(t, tk, phase_k)
        j = min(max(int((t - t0) / dt), 0), n - 1)
        return phase_k[j] + (phase_k[j + 1] - phase_k[j]) * ((t - tk[j]) / dt)

    def force_at(t):
        j = min(max(int((t - t0) / dt), 0), n - 1)
        return force[j] + (force[j + 1] - force[j]) * ((t - tk[j]) / dt)

    def gap(t, y):
        ph = phase_at(t)
        return y[0] - (0.0 if ste is None else float(ste(ph)))

    def gap_rate(t, y):
        if ste is None:
            return y[1]
        ph = phase_at(t)
        j = min(max(int((t - t0) / dt), 0), n - 1)
        rate = (phase_k[j + 1] - phase_k[j]) / dt
        h = np.arange(1, ste.amplitudes.size + 1)
        return y[1] - float(np.sum(ste.amplitudes * 2.0 * np.pi * h * rate
                                   * np.cos(2.0 * np.pi * h * ph + ste.phases)))

    def rhs_factory(level, regime):
        k = levels[level]
        d = -b if regime == -1 else 0.0

        def rhs(t, y):
            ph = phase_at(t)
            f_n = force_at(t)
            if regime == 0:
                fm = 0.0
            else:
                e = 0.0 if ste is None else float(ste(ph))
                fm = k * (y[0] - e - d) + c * y[1]
            dy = np.empty_like(y)
            dy[0] = y[1]
            dy[1] = (f_n - fm) / m
            if nm:
                q, qd = y[2:2 + nm], y[2 + nm:]
                p = part(ph)
                dy[2:2 + nm] = qd
                dy[2 + nm:] = p * fm - 2.0 * zeta * omega * qd - omega ** 2 * q
            return dy
        return rhs

    # Stiffness breakpoint times from the (piecewise-linear, increasing) unwrapped phase.
    cycles = np.arange(np.floor(phase_k[0]), np.ceil(phase_k[-1]) + 1.0)
    marks = (cycles[:, None] + bp[None, :]).ravel() if levels.size > 1 else np.zeros(0)
    if ms is not None and ms.interpolation == 'linear':
        # ... and the nodes of a linear participation (kinks: never stepped across).
        marks = np.concatenate([marks, (cycles[:, None] + ms.phase[None, :]).ravel()])
    marks = np.sort(marks[(marks > phase_k[0]) & (marks < phase_k[-1])])
    if np.all(np.diff(phase_k) > 0):
        t_marks = np.interp(marks, phase_k, tk)
    else:
        t_marks = np.zeros(0)
    edges = np.unique(np.concatenate([[tk[0]], t_marks, [tk[-1]]]))
    y = np.concatenate([[state.deflection, state.deflection_rate], state.modal_q,
                        state.modal_qd])
    regime = state.contact if b > 0.0 else 1
    res_t, res_y, res_r = [], [], []
    n_rhs = 0
    if atol is None:
        atol = np.concatenate([[1e-18, 1e-14], np.full(2 * nm, 1e-16)])
    for i in range(edges.size - 1):
        ta, tb = edges[i], edges[i + 1]
        ph_mid = phase_at(0.5 * (ta + tb)) % 1.0
        level = int(np.searchsorted(bp, ph_mid, side='right') - 1)
        fine_until = -np.inf
        while ta < tb:
            events = []
            if b > 0.0:
                def ev_zero(t, y):
                    return gap(t, y)

                def ev_back(t, y):
                    return gap(t, y) + b
                ev_zero.terminal = True
                ev_back.terminal = True
                if regime == 1:
                    ev_zero.direction = -1
                    events = [ev_zero]
                elif regime == -1:
                    ev_back.direction = 1
                    events = [ev_back]
                else:
                    ev_zero.direction = 1
                    ev_back.direction = -1
                    events = [ev_zero, ev_back]
                # Extrema of the gap (non-terminal): a grazing separation between two solver
                # steps shows as an extremum beyond a bound; that stretch is then re-solved
                # with small steps so the terminal event is caught.
                events.append(gap_rate)
            t_stop, step = tb, max_step
            fine = ta < fine_until
            if fine:
                t_stop = min(tb, fine_until)
                step = min(max_step, (t_stop - ta) / 400.0)
            sol = solve_ivp(rhs_factory(level, regime), (ta, t_stop), y, method=method,
                            rtol=rtol, atol=atol, events=events or None, dense_output=True,
                            max_step=step)
            if b > 0.0 and not fine:
                t_bad = None
                for tq, yq in zip(sol.t_events[-1], sol.y_events[-1]):
                    gq = gap(tq, yq)
                    if ((regime == 1 and gq < 0.0) or (regime == -1 and gq > -b)
                            or (regime == 0 and (gq > 0.0 or gq < -b))):
                        t_bad = tq
                        break
                if t_bad is not None and (sol.status != 1 or t_bad < sol.t[-1]):
                    before = sol.t[sol.t < t_bad]
                    t_prev = before[-1] if before.size else ta
                    after = sol.t[sol.t > t_bad]
                    n_rhs += sol.nfev
                    sel = (tk[1:] > ta) & (tk[1:] <= t_prev)
                    if np.any(sel):
                        res_t.append(tk[1:][sel])
                        res_y.append(sol.sol(tk[1:][sel]))
                        res_r.append(np.full(np.count_nonzero(sel), regime))
                    y = sol.sol(t_prev) if t_prev > ta else y
                    ta = t_prev
                    fine_until = after[0] if after.size else t_stop
                    continue
            n_rhs += sol.nfev
            t_end = sol.t[-1]
            sel = (tk[1:] > ta) & (tk[1:] <= t_end)
            ts = tk[1:][sel]
            if ts.size:
                res_t.append(ts)
                res_y.append(sol.sol(ts))
                res_r.append(np.full(ts.size, regime))
            y = sol.y[:, -1].copy()
            if sol.status == 1:
                term = events[:-1]          # the last one is the non-terminal gap rate
                hit = [j for j in range(len(term)) if sol.t_events[j].size
                       and sol.t_events[j][-1] >= sol.t[-1]]
                which = term[hit[0]]
                if regime != 0:
                    regime = 0
                else:
                    regime = 1 if which is events[0] else -1
            ta = t_end
    t_out = np.concatenate(res_t)
    y_out = np.concatenate(res_y, axis=1)
    r_out = np.concatenate(res_r)
    # Outputs at the samples, exactly as the kernel defines them.
    ph = phase_at(t_out) % 1.0
    k = levels[np.searchsorted(bp, ph, side='right') - 1]
    e = np.zeros_like(ph) if ste is None else ste(ph)
    d = np.where(r_out == -1, -b, 0.0)
    fd = np.where(r_out != 0, k * (y_out[0] - e - d) + c * y_out[1], 0.0)
    return {'t': t_out, 'deflection': y_out[0], 'deflection_rate': y_out[1],
            'force_dynamic': fd, 'contact': r_out, 'modal_q': y_out[2:2 + nm].T, 'n_rhs': n_rhs}


def _pair_spring(k, r, delta, cs):
    """Pair spring forces (list) of one flank at deflection delta: k_j max(0, delta_p - r_j)."""
    ok = [j for j in range(len(k)) if r[j] != math.inf and k[j] > 0.0]
    if cs > 0.0 and ok:
        # delta_p + c_s sum_j k_j max(0, delta_p - r_j) = delta: the touching count n whose
        # candidate lies between the n-th and (n+1)-th smallest separation.
        order = sorted(ok, key=lambda j: r[j])
        bounds = [-math.inf] + [r[j] for j in order] + [math.inf]
        ks = sr = 0.0
        for count in range(len(order) + 1):
            if count:
                ks += k[order[count - 1]]
                sr += k[order[count - 1]] * r[order[count - 1]]
            cand = (delta + cs * sr) / (1.0 + cs * ks)
            if bounds[count] <= cand <= bounds[count + 1]:
                delta = cand
                break
    return [k[j] * max(0.0, delta - r[j]) if j in ok else 0.0 for j in range(len(k))]


def solve_pair_reference(model, state, torque, speed, method='DOP853', rtol=1e-10,
                         atol=None):
    """
    Integrate the pair model (MeshModel with `pairs`) with scipy's solve_ivp: a second method.

    The right-hand side evaluates F(delta, phi) = sum_j k_j max(0, delta_p - r_j) (drive flank)
    and its mirror on the back flank straight from the PairTable's cell values (k_j and r_j by
    Lagrange interpolation through the cell's start, middle and end values: a different form
    from the kernel's Taylor coefficients; no touching-set bookkeeping),
    the damping c x' while any pair touches, and the body modes forced by each pair's force at
    its participation (piecewise linear in phase: evaluated at the ends of each segment from
    the cell's start and end values and the PairKinks' hats, linear in between). Segments end
    at the samples, the table's cell boundaries and the participation's kinks; every
    pair's gap on either flank is a terminal event (the force has a kink there, the damping a
    step). Same inputs and holds as `advance`. Returns dict of arrays: t, deflection,
    deflection_rate, force_dynamic, contact, pair_force (n, J), modal_q (n, N), n_rhs.
    Does not modify the state.
    """
    from scipy.integrate import solve_ivp

    from gear_twin.model.dynamics import (_pair_participation_table, pair_kinks,
                                          participation_in_cell)

    table = model.pairs
    torque, n, dt, t0, tk, force, freq, phase_k = _input_grid(model, state, torque, speed)
    cycle0 = state.mesh_cycle
    ste = model.transmission_error
    nm, nj = model.n_modes, table.n_slots
    m, c, b, cs = model.equivalent_mass, model.mesh_damping, model.backlash, \
        table.series_compliance
    cell_end = table.cell_end
    if nm:
        omega = 2.0 * np.pi * model.modal.frequencies_hz
        zeta = model.modal.damping_ratio
        pp = _pair_participation_table(model)
        kinks = pair_kinks(model)
    kink_phase = np.zeros(0) if not nm or kinks is None else np.unique(kinks.phase)

    def participation(cell, u):
        return participation_in_cell(table, pp, kinks, cell, u)

    def step_of(t):
        return min(max(int((t - t0) / dt), 0), n - 1)

    def phase_at(t):
        j = step_of(t)
        return phase_k[j] + (phase_k[j + 1] - phase_k[j]) * ((t - tk[j]) / dt)

    def cell_constants(cell, cyc):
        cc = cyc % table.n_cycles
        kpts = [[float(v) for v in table.stiffness[cc, j, cell]] for j in range(nj)]
        pts = [[float(v) for v in table.separation[cc, j, cell]] for j in range(nj)]
        width = cell_end[cell] - table.phase[cell]
        return kpts, pts, float(table.phase[cell]), width

    def cell_values(t, const):
        kpts, pts, start, width = const
        ph = phase_at(t)
        u = ph - math.floor(ph) - start
        if u < -0.5:                             # wrapped at the end of the last cell
            u += 1.0
        # Quadratic through the cell's start, middle and end values (Lagrange form).
        w = u / width
        lag = (2.0 * (w - 0.5) * (w - 1.0), -4.0 * w * (w - 1.0), 2.0 * w * (w - 0.5))
        r = [sum(lg * p for lg, p in zip(lag, pts[j])) if pts[j][0] != math.inf
             else math.inf for j in range(nj)]
        k = [sum(lg * p for lg, p in zip(lag, kpts[j])) for j in range(nj)]
        e = 0.0 if ste is None else float(ste(ph))
        return k, r, e, u / width

    def forces(t, y, const):
        k, r, e, w = cell_values(t, const)
        delta = y[0] - e
        fd = _pair_spring(k, r, delta, cs)
        fb = _pair_spring(k, r, -delta - b, cs)
        touch = [fd[j] > 0.0 or fb[j] > 0.0 for j in range(nj)]
        ksum = sum(k[j] for j in range(nj) if touch[j])
        damp = c * y[1] / ksum if ksum > 0.0 else 0.0
        fj = np.array([fd[j] - fb[j] + (k[j] * damp if touch[j] else 0.0) for j in range(nj)])
        flag = 1 if max(fd) > 0.0 else (-1 if max(fb) > 0.0 else 0)
        return fj, w, flag

    def rhs_factory(cell, const, seg):
        # seg: (phase at the segment start and end, P (J, N) there): the segments end at the
        # kinks too, so P is linear in phase inside one.
        ph_a, ph_b, p_a, p_b = seg

        def rhs(t, y):
            j = step_of(t)
            f_n = force[j] + (force[j + 1] - force[j]) * ((t - tk[j]) / dt)
            fj, w, _ = forces(t, y, const)
            dy = np.empty_like(y)
            dy[0] = y[1]
            dy[1] = (f_n - np.sum(fj)) / m
            if nm:
                q, qd = y[2:2 + nm], y[2 + nm:]
                lin = (phase_at(t) - ph_a) / (ph_b - ph_a) if ph_b > ph_a else 0.0
                p = p_a + (p_b - p_a) * lin                                      # (J, N)
                dy[2:2 + nm] = qd
                dy[2 + nm:] = fj @ p - 2.0 * zeta * omega * qd - omega ** 2 * q
            return dy
        return rhs

    def events_factory(const):
        evs = []
        for j in range(nj):
            if const[1][j][0] == math.inf or max(const[0][j]) <= 0.0:
                continue
            for side in (1, -1):
                def ev(t, y, j=j, side=side):
                    k, r, e, w = cell_values(t, const)
                    delta = y[0] - e
                    d = delta if side == 1 else -delta - b
                    f = _pair_spring(k, r, d, cs)
                    return (d - cs * sum(f)) - r[j]
                ev.terminal = True
                evs.append(ev)
        return evs

    # Segment edges: samples, the table's cell boundaries and the participation's kinks (from
    # the unwrapped phase).
    cycles = np.arange(np.floor(phase_k[0]), np.ceil(phase_k[-1]) + 1.0)
    marks = (cycles[:, None] + np.concatenate([table.phase, kink_phase])[None, :]).ravel()
    marks = np.sort(marks[(marks > phase_k[0]) & (marks < phase_k[-1])])
    t_marks = np.interp(marks, phase_k, tk) if np.all(np.diff(phase_k) > 0) else np.zeros(0)
    edges = np.unique(np.concatenate([tk, t_marks]))
    y = np.concatenate([[state.deflection, state.deflection_rate], state.modal_q,
                        state.modal_qd])
    if atol is None:
        atol = np.concatenate([[1e-18, 1e-14], np.full(2 * nm, 1e-16)])
    out = {name: np.zeros(n) for name in ('deflection', 'deflection_rate', 'force_dynamic')}
    contact = np.zeros(n, dtype=np.int8)
    pair_force = np.zeros((n, nj))
    modal_q = np.zeros((n, nm))
    n_rhs = 0
    k_out = 0
    for i in range(edges.size - 1):
        ta, tb = edges[i], edges[i + 1]
        ph_mid = phase_at(0.5 * (ta + tb))
        cyc = int(np.floor(ph_mid)) + cycle0
        cell = int(np.searchsorted(table.phase, ph_mid - np.floor(ph_mid), side='right') - 1)
        const = cell_constants(cell, cyc)
        seg = None
        if nm:
            ph_a, ph_b = phase_at(ta), phase_at(tb)
            base = np.floor(ph_mid) + table.phase[cell]
            seg = (ph_a, ph_b, participation(cell, ph_a - base),
                   participation(cell, ph_b - base))
        rhs, evs = rhs_factory(cell, const, seg), events_factory(const)
        while ta < tb:
            sol = solve_ivp(rhs, (ta, tb), y, method=method, rtol=rtol, atol=atol,
                            events=evs, first_step=min(dt / 8.0, tb - ta))
            n_rhs += sol.nfev
            y = sol.y[:, -1].copy()
            t_end = sol.t[-1]
            if sol.status == 1 and t_end <= ta + 1e-12 * dt:
                # An event right at the segment start (a pair on its bound): step over it.
                t_end = min(tb, ta + 1e-9 * dt)
                y = y + rhs(ta, y) * (t_end - ta)
            ta = t_end if sol.status == 1 else tb
        while k_out < n and tk[k_out + 1] <= tb * (1.0 + 1e-15):
            if abs(tk[k_out + 1] - tb) <= 1e-9 * dt:
                # The sample's own cell (a sample on a cell end belongs to the next cell).
                ph = phase_at(tb)
                cyc_s = int(np.floor(ph)) + cycle0
                cell_s = int(np.searchsorted(table.phase, ph - np.floor(ph), side='right') - 1)
                fj, _, flag = forces(tb, y, cell_constants(cell_s, cyc_s))
                out['deflection'][k_out] = y[0]
                out['deflection_rate'][k_out] = y[1]
                out['force_dynamic'][k_out] = np.sum(fj)
                pair_force[k_out] = fj
                contact[k_out] = flag
                modal_q[k_out] = y[2:2 + nm]
            k_out += 1
    return {'t': tk[1:], **out, 'contact': contact, 'pair_force': pair_force,
            'modal_q': modal_q, 'n_rhs': n_rhs}


def _input_grid(model, state, torque, speed):
    """
    Return the first-order-hold input on the sample grid both references integrate over.

    (torque (n,), n, dt, t0, the sample times tk (n + 1,), the mesh force F = T / r_b1 and the
    mesh frequency (n + 1,) with the state's last sample first, the mesh phase at tk (n + 1,)).
    """
    torque = np.asarray(torque, dtype=float)
    speed = np.asarray(speed, dtype=float)
    n = torque.size
    dt = model.dt
    t0 = state.time
    tk = t0 + dt * np.arange(n + 1)
    t_last = state.last_torque if state.last_torque is not None else torque[0]
    w_last = state.last_speed if state.last_speed is not None else speed[0]
    force = np.concatenate([[t_last], torque]) / model.base_radius_pinion
    freq = np.concatenate([[w_last], speed]) * model.pinion_teeth / (2.0 * np.pi)
    steps = 0.5 * dt * (freq[1:] + freq[:-1])
    phase_k = state.mesh_phase + np.concatenate([[0.0], np.cumsum(steps)])
    return torque, n, dt, t0, tk, force, freq, phase_k
