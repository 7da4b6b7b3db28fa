"""
Independent reference for the mesh dynamics: scipy's solve_ivp with contact events.

A second method for `gear_twin.dynamics.advance` (same model, inputs and holds), slow: for the
tests and bench/dynamics.py, never the real-time path.
"""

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
