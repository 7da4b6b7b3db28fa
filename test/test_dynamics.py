"""Two-mass mesh dynamics: eq. 18/20, exact stepping, backlash events, modes, resumability."""

import math

from gear_twin.model.dynamics import (advance, build_model, characteristic_polynomial,
                                      characteristic_roots, characteristic_roots_numeric,
                                      DynamicsState, MeshModel, ModalSet, paper_matrices,
                                      static_deflection)
from gear_twin.model.mesh_stiffness import constant_curve, iso_mesh_stiffness, STAIRCASE_TOLERANCE
from gear_twin.model.params import ConfigError, Damping, load_gearset
from gear_twin.model.reference import solve_reference
from gear_twin.model.resources import default_gearset_path
import numpy as np
import pytest
from scipy.linalg import expm


@pytest.fixture(scope='module')
def gearset():
    # The subject of this module is the two-pair kernel (constant / square-wave / tabulated
    # stiffness, eq. 18) and its references (closed forms, solve_reference): the paper gear set
    # with the square wave named explicitly (its default is the pair model, ltca, whose kernel
    # test_pair_dynamics checks against solve_pair_reference).
    return load_gearset(default_gearset_path()).with_model(stiffness_model='square_wave')


def modes(n=3, phases=32):
    ph = np.arange(phases) / phases
    part = np.array([(0.3 - 0.1 * i) * (1.0 + 0.4 * np.cos(2 * np.pi * ph + i))
                     for i in range(n)])
    return ModalSet(np.array([1631.48, 2500.0, 7000.0][:n]), np.full(n, 0.02), ph, part)


def run(model, torque_samples, speed_samples, **reset):
    state = DynamicsState(model)
    if reset:
        state.reset(**reset)
    return advance(model, state, torque_samples, speed_samples), state


def test_eq20_roots_closed_form_numeric_and_state_matrix(gearset):
    model = build_model(gearset.with_model(stiffness_model='constant'))
    closed = characteristic_roots(model)
    numeric = characteristic_roots_numeric(model)
    mass, damp, stiff = paper_matrices(model)
    a = np.block([[np.zeros((2, 2)), np.eye(2)],
                  [-np.linalg.solve(mass, stiff), -np.linalg.solve(mass, damp)]])
    eig = np.linalg.eigvals(a)
    scale = abs(closed[2])
    for roots in (numeric, eig):
        roots = roots[np.argsort(-np.abs(roots))]
        # Mesh mode: the complex pair (-c +- sqrt(c^2 - 4 m_e c0)) / (2 m_e).
        pair = roots[:2][np.argsort(roots[:2].imag)]
        ref = closed[2:][np.argsort(closed[2:].imag)]
        np.testing.assert_allclose(pair, ref, rtol=1e-10)
        # Rigid rotation: the double root 0, found to sqrt(eps) as a double root must be.
        assert np.all(np.abs(roots[2:]) < 1e-7 * scale)
    # The polynomial is m1 m2 l^4 + (m1 + m2) k l^3 + (m1 + m2) c0 l^2 (double root 0).
    m1, m2 = model.reduced_mass_pinion, model.reduced_mass_wheel
    np.testing.assert_allclose(
        characteristic_polynomial(model),
        [m1 * m2, (m1 + m2) * model.mesh_damping, (m1 + m2) * model.mean_stiffness, 0, 0],
        rtol=1e-12, atol=1e-6)
    # Mesh mode: undamped natural frequency sqrt(c0 / m_e) of a few kHz (3967.5 Hz here).
    assert abs(closed[2]) / (2 * math.pi) == pytest.approx(model.natural_frequency_hz,
                                                           rel=1e-12)
    assert 2000.0 < model.natural_frequency_hz < 8000.0
    assert -closed[2].real / abs(closed[2]) == pytest.approx(0.05, rel=1e-12)


def test_static_deflection_f0_over_c0(gearset):
    model = build_model(gearset.with_model(stiffness_model='constant'))
    n = 4000
    t1 = gearset.rating.torque
    block, _ = run(model, np.full(n, t1), np.full(n, gearset.rating.speed))
    x0 = t1 / model.base_radius_pinion / model.mean_stiffness     # F0 / c0 = 4.027 um
    assert x0 == pytest.approx(1671.4 / 4.150e8, rel=5e-4)
    assert block.deflection[-1] == pytest.approx(x0, rel=1e-9)
    assert static_deflection(model, t1) == pytest.approx(x0, rel=1e-15)
    assert block.force_dynamic[-1] == pytest.approx(t1 / model.base_radius_pinion, rel=1e-9)
    assert block.dynamic_factor[-1] == pytest.approx(1.0, rel=1e-9)
    # The whole step response from rest: x0 [1 - e^{-z w t} (cos w_d t + z/sqrt(1-z^2) sin)].
    zeta, wn = model.damping_ratio, 2 * math.pi * model.natural_frequency_hz
    wd = wn * math.sqrt(1 - zeta ** 2)
    t = block.t
    step = x0 * (1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2)
                                               * np.sin(wd * t)))
    np.testing.assert_allclose(block.deflection, step, rtol=0, atol=1e-12 * x0)


def test_eq18_two_masses_match_the_relative_coordinate(gearset):
    # Integrate the full 4-state eq. 18 (x1, x2) exactly (Van Loan, first-order hold) and
    # compare x1 - x2 with the kernel's mesh deflection under a varying torque.
    model = build_model(gearset.with_model(stiffness_model='constant'))
    mass, damp, stiff = paper_matrices(model)
    dt, n = model.dt, 600
    torque = 89.5 + 40.0 * np.sin(2 * np.pi * 700.0 * dt * np.arange(1, n + 1))
    force = np.concatenate([[torque[0]], torque]) / model.base_radius_pinion  # first sample held
    a = np.block([[np.zeros((2, 2)), np.eye(2)],
                  [-np.linalg.solve(mass, stiff), -np.linalg.solve(mass, damp)]])
    b = np.concatenate([np.zeros(2), np.linalg.solve(mass, [1.0, -1.0])])
    big = np.zeros((6, 6))
    big[:4, :4] = a * dt
    big[:4, 4] = b * dt
    big[4, 5] = 1.0
    e = expm(big)
    phi, g0, g1 = e[:4, :4], e[:4, 4], e[:4, 5]
    y = np.zeros(4)
    rel = np.empty(n)
    for k in range(n):
        y = phi @ y + g0 * force[k] + g1 * (force[k + 1] - force[k])
        rel[k] = y[0] - y[1]
    block, _ = run(model, torque, np.full(n, 80.0), torque=None)
    np.testing.assert_allclose(block.deflection, rel, rtol=0, atol=1e-10 * np.abs(rel).max())
    # The centre of mass m1 x1 + m2 x2 does not move (the double root 0 of eq. 20).
    m1, m2 = model.reduced_mass_pinion, model.reduced_mass_wheel
    assert abs(m1 * y[0] + m2 * y[1]) < 1e-9 * (m1 + m2) * abs(y[0])


def test_frequency_response_sweep_through_resonance(gearset):
    # F = F0 + F1 sin(Omega t) with F1 = c0 a (STE harmonic), constant speed: the response must
    # be x = F0 / c0 + Im(F1 e^{i Omega t} / (c0 - m Omega^2 + i c Omega)), amplitude and phase.
    # The linear model: no backlash (at resonance the 1 um STE would separate the teeth).
    gs = gearset.with_model(stiffness_model='constant', transmission_error=(1e-6,), backlash=0.0)
    model = build_model(gs)
    m, c, c0 = model.equivalent_mass, model.mesh_damping, model.mean_stiffness
    wn = math.sqrt(c0 / m)
    t1 = gearset.rating.torque
    f0 = t1 / model.base_radius_pinion
    n = 400
    for ratio in (0.2, 0.5, 0.8, 0.95, 1.0, 1.05, 1.2, 1.6, 2.0):
        omega_mesh = ratio * wn
        speed = omega_mesh / model.pinion_teeth           # Omega = z1 omega1
        h = c0 * 1e-6 / complex(c0 - m * omega_mesh ** 2, c * omega_mesh)
        state = DynamicsState(model)
        state.reset(torque=t1, speed=speed)
        state.deflection = f0 / c0 + h.imag
        state.deflection_rate = omega_mesh * h.real
        block = advance(model, state, np.full(n, t1), np.full(n, speed))
        t = block.t
        design = np.column_stack([np.ones(n), np.sin(omega_mesh * t), np.cos(omega_mesh * t)])
        coef = np.linalg.lstsq(design, block.deflection, rcond=None)[0]
        amp = math.hypot(coef[1], coef[2])
        phase = math.atan2(coef[2], coef[1])
        assert coef[0] == pytest.approx(f0 / c0, rel=1e-9)
        assert amp == pytest.approx(abs(h), rel=1e-6), ratio
        assert phase == pytest.approx(math.atan2(h.imag, h.real), abs=1e-6), ratio
        np.testing.assert_allclose(block.deflection, f0 / c0 + (h * np.exp(1j * omega_mesh * t)
                                                                ).imag,
                                   rtol=0, atol=1e-7 * abs(h))


def test_torque_input_sinusoid_converges_second_order(gearset):
    # A sampled torque is held first-order (linear between samples): the error of the
    # steady-state amplitude against the analytical response falls as dt^2.
    errs = []
    for rate in (50e3, 100e3):
        gs = gearset.with_model(stiffness_model='constant', internal_rate=rate)
        model = build_model(gs)
        m, c, c0 = model.equivalent_mass, model.mesh_damping, model.mean_stiffness
        om = 0.9 * math.sqrt(c0 / m)
        n = int(0.02 * rate)
        t = np.arange(1, n + 1) / rate
        torque = 89.5 + 10.0 * np.sin(om * t)
        h = 10.0 / model.base_radius_pinion / complex(c0 - m * om ** 2, c * om)
        block, _ = run(model, torque, np.full(n, 80.0), torque=89.5)
        tail = slice(n // 2, None)
        design = np.column_stack([np.ones(n), np.sin(om * t), np.cos(om * t)])[tail]
        coef = np.linalg.lstsq(design, block.deflection[tail], rcond=None)[0]
        errs.append(abs(math.hypot(coef[1], coef[2]) / abs(h) - 1.0))
    assert errs[0] < 0.02
    assert 3.5 < errs[0] / errs[1] < 4.5


def test_energy_is_conserved_without_damping_across_backlash_events(gearset):
    gs = gearset.with_model(stiffness_model='constant', backlash=20e-6)
    gs = type(gs)(**{**gs.__dict__, 'damping': Damping(mesh_damping_ratio=0.0)})
    model = build_model(gs)
    assert model.mesh_damping == 0.0
    m, k, b = model.equivalent_mass, model.mean_stiffness, model.backlash
    t1 = gearset.rating.torque
    f = t1 / model.base_radius_pinion
    state = DynamicsState(model)
    state.reset(torque=t1, speed=80.0)
    state.deflection_rate = 0.5       # m/s: enough to open the gap and hit the back flank
    n = 3000
    block = advance(model, state, np.full(n, t1), np.full(n, 80.0))
    x, v = block.deflection, block.deflection_rate
    pot = np.where(x > 0, 0.5 * k * x ** 2, np.where(x < -b, 0.5 * k * (x + b) ** 2, 0.0))
    energy = 0.5 * m * v ** 2 + pot - f * x
    e0 = 0.5 * m * 0.5 ** 2 + 0.5 * k * (f / k) ** 2 - f * (f / k)
    assert np.any(block.contact == 0) and np.any(block.contact == -1)
    np.testing.assert_allclose(energy, e0, rtol=1e-9)


def test_mean_of_time_varying_stiffness_is_c_gamma_alpha(gearset):
    model = build_model(gearset)
    iso = iso_mesh_stiffness(gearset)
    assert model.stiffness.mean == pytest.approx(iso.mesh, rel=1e-13)
    assert model.mean_stiffness == pytest.approx(iso.mesh, rel=1e-13)
    # Time average of the stiffness the dynamics actually used, at an incommensurate speed.
    n = 50000
    block, _ = run(model, np.full(n, 89.5), np.full(n, 83.1234567), torque=89.5)
    assert np.mean(block.stiffness) == pytest.approx(iso.mesh, rel=2e-3)
    # Phase advances by z1 omega / (2 pi) dt per step.
    dphi = np.diff(np.unwrap(block.mesh_phase * 2 * np.pi)) / (2 * np.pi)
    np.testing.assert_allclose(dphi, 38 * 83.1234567 / (2 * np.pi) * model.dt, rtol=1e-9)


def test_block_size_invariance_with_every_option(gearset):
    gs = gearset.with_model(backlash=40e-6, transmission_error=(0.5e-6, 0.2e-6))
    model = build_model(gs, modal=modes(3))
    n = 3000
    t = np.arange(1, n + 1) * model.dt
    torque = 89.5 * (1 + 0.3 * np.sin(2 * np.pi * 50 * t))
    speed = np.linspace(600.0, 700.0, n)
    one, _ = run(model, torque, speed, torque=89.5)
    state = DynamicsState(model)
    state.reset(torque=89.5)
    parts, i = [], 0
    for size in (1, 7, 333, 2, 1000, 10000):
        parts.append(advance(model, state, torque[i:i + size], speed[i:i + size]))
        i += size
    assert i >= n
    for key in ('t', 'mesh_phase', 'deflection', 'deflection_rate', 'force_dynamic',
                'contact', 'modal_q'):
        np.testing.assert_array_equal(np.concatenate([getattr(p, key) for p in parts]),
                                      getattr(one, key), err_msg=key)
    assert np.any(one.contact == 0)    # the case does lose contact


def test_backlash_against_solve_ivp_with_events(gearset):
    # Near the mesh resonance the teeth separate; compare with a DOP853 reference that
    # treats contact changes as terminal events.
    gs = gearset.with_model(backlash=50e-6)
    model = build_model(gs)
    n = 800
    speed = np.full(n, 6100.3 * math.pi / 30)
    torque = np.full(n, 89.5)
    block, _ = run(model, torque, speed, torque=89.5)
    state = DynamicsState(model)
    state.reset(torque=89.5)
    ref = solve_reference(model, state, torque, speed, rtol=1e-11)
    assert 0.1 < np.mean(block.contact == 0) < 0.9
    np.testing.assert_array_equal(block.contact, ref['contact'])
    for key in ('deflection', 'force_dynamic'):
        err = np.max(np.abs(getattr(block, key) - ref[key])) / np.max(np.abs(ref[key]))
        assert err < 1e-8, key


def near_resonance_with_reference(model):
    """Run 250 steps at 6100.3 rpm (contact loss) and solve_ivp on them: (block, reference)."""
    n = 250
    speed = np.full(n, 6100.3 * math.pi / 30)
    torque = np.full(n, 89.5)
    block, _ = run(model, torque, speed, torque=89.5)
    state = DynamicsState(model)
    state.reset(torque=89.5)
    ref = solve_reference(model, state, torque, speed, rtol=1e-10)
    assert np.any(block.contact == 0)
    return block, ref


def test_modal_oscillators_against_solve_ivp(gearset):
    gs = gearset.with_model(backlash=50e-6)
    model = build_model(gs, modal=modes(3))
    block, ref = near_resonance_with_reference(model)
    err = np.max(np.abs(block.modal_q - ref['modal_q']), axis=0) / np.max(
        np.abs(ref['modal_q']), axis=0)
    assert np.all(err < 1e-6), err
    # Quasi-static check of the modal force: q_i -> P_i F / w_i^2 at rest under constant load.
    still = build_model(gearset.with_model(stiffness_model='constant'), modal=modes(3))
    block, _ = run(still, np.full(6000, 89.5), np.zeros(6000), torque=0.0, speed=0.0)
    f = 89.5 / still.base_radius_pinion
    q_static = still.modal(0.0) * f / (2 * np.pi * still.modal.frequencies_hz) ** 2
    np.testing.assert_allclose(block.modal_q[-1], q_static, rtol=1e-6)


def wide_modes(n=22, interpolation='spline', phases=32):
    """Return n modes 1.6-9 kHz (enough for the kernels' vector loops over the modes)."""
    ph = np.arange(phases) / phases
    i = np.arange(n)[:, None]
    part = (0.05 + 0.015 * i) * (1.0 + 0.4 * np.cos(2 * np.pi * ph[None, :] + i))
    return ModalSet(np.linspace(1600.0, 9000.0, n), np.full(n, 0.02), ph, part, interpolation)


@pytest.mark.parametrize('interpolation', ['spline', 'linear'])
def test_many_modes_through_resonance_against_solve_ivp(gearset, interpolation):
    # 22 modes (vector loops with a remainder), backlash, contact loss, full steps inside and
    # across participation intervals, stiffness breakpoints and contact events (pieces).
    gs = gearset.with_model(backlash=50e-6, n_modes=22)
    model = build_model(gs, modal=wide_modes(22, interpolation))
    block, ref = near_resonance_with_reference(model)
    f_err = np.max(np.abs(block.force_dynamic - ref['force_dynamic'])) / np.max(
        np.abs(ref['force_dynamic']))
    assert f_err < 1e-6, f_err
    err = np.max(np.abs(block.modal_q - ref['modal_q']), axis=0) / np.max(
        np.abs(ref['modal_q']), axis=0)
    assert np.all(err < 1e-6), err


@pytest.mark.parametrize('k, c, m, h', [(4.15e8, 1660.0, 0.668, 13.7e-6),
                                        (1.0e4, 1660.0, 0.668, 13.7e-6),
                                        (0.0, 1660.0, 0.668, 13.7e-6),
                                        (0.5, 1.0, 0.5, 0.3)])
def test_piece_node_exponentials_equal_scipy_expm(k, c, m, h):
    # _k_expm_nodes (e^{A s} at a piece's inner Lobatto nodes by the addition theorems) against
    # scipy's expm: under-damped (the mesh in contact, c and m of the paper's pair),
    # over-damped (a soft spring), k = 0 (cosh and sinh of the damping alone) and critically
    # damped (b^2 = k/m - (c/2m)^2 exactly 0: the closed form's third branch).
    from gear_twin.model.dynamics import _k_expm_nodes, _k_expm_params, LOBATTO
    a, b2, b = _k_expm_params.py_func(k, c, m)
    assert (b2 == 0.0) == (k == 0.5)
    en = np.full((5, 4), np.nan)
    _k_expm_nodes.py_func(a, b2, b, k / m, h, en)
    big = np.array([[0.0, 1.0], [-k / m, -c / m]])
    for j in range(1, 5):
        ref = expm(big * LOBATTO[j] * h)
        np.testing.assert_allclose(en[j].reshape(2, 2), ref, rtol=0,
                                   atol=1e-14 * np.max(np.abs(ref)))


def kernel_run(model, torque, speed, full_steps):
    """Run the single-stiffness kernel once from rest at torque[0]: (out, contact, q, count)."""
    from gear_twin.model.dynamics import _kernel, kernel_args
    state = DynamicsState(model)
    state.reset(torque=torque[0], speed=speed[0])
    n = torque.size
    out, contact, q = np.empty((7, n)), np.empty(n, dtype=np.int8), np.empty((n, model.n_modes))
    args = kernel_args(model, state, torque, speed, out, contact, q, full_steps=full_steps)
    _kernel(*args)
    return out, contact, q, int(args[-1][0])


@pytest.mark.parametrize('interpolation, phases', [('spline', 32), ('linear', 8)])
def test_full_step_path_equals_the_general_loop(gearset, interpolation, phases):
    # The kernel's full-step path (straight-line code for steps without a breakpoint, STE or
    # 'linear' node inside) against the general loop alone, on a sweep through the mesh
    # resonance with a small backlash (impacts on both flanks: steps on the drive flank, the
    # back flank, separated and with events) and 22 modes: equal to rounding, and both paths
    # taken. Spline: steps inside one participation interval and across its ends; linear: 8
    # nodes, so that some steps cross none (a step crossing a node takes the general loop).
    gs = gearset.with_model(backlash=2e-6, n_modes=22)
    model = build_model(gs, modal=wide_modes(22, interpolation, phases))
    n = 3000
    t = np.arange(1, n + 1) * model.dt
    speed = (5900.0 + 400.0 * t / t[-1]) * math.pi / 30
    torque = 89.5 * (1.0 + 0.05 * np.sin(2 * np.pi * 30.0 * t))
    out_f, contact_f, q_f, n_f = kernel_run(model, torque, speed, True)
    out_g, contact_g, q_g, n_g = kernel_run(model, torque, speed, False)
    assert n_g == 0
    assert 0.3 * n < n_f < 0.95 * n, n_f        # and the general loop took the rest
    assert all(np.count_nonzero(contact_g == c) > 100 for c in (-1, 0, 1))
    np.testing.assert_array_equal(contact_f, contact_g)
    force = out_g[5]
    assert np.max(np.abs(out_f[5] - force)) < 1e-12 * np.max(np.abs(force))
    assert np.max(np.abs(out_f[3] - out_g[3])) < 1e-12 * np.max(np.abs(out_g[3]))
    assert np.max(np.abs(q_f - q_g)) < 1e-12 * np.max(np.abs(q_g))
    # With an STE every step takes the general loop (the harmonics' particular solutions).
    ste = build_model(gs.with_model(transmission_error=(2e-6, 0.5e-6)),
                      modal=wide_modes(22, interpolation, phases))
    assert kernel_run(ste, torque[:200], speed[:200], True)[3] == 0


def test_low_load_dynamic_factor_is_one_and_flagged(gearset):
    model = build_model(gearset)
    block, _ = run(model, np.zeros(100), np.full(100, 80.0))
    assert np.all(block.dynamic_factor == 1.0) and np.all(block.low_load)
    assert np.all(np.isfinite(block.force_dynamic))


def test_tabulated_stiffness_from_a_basis(gearset):
    class Basis:
        phase_grid = np.linspace(0.0, 1.0, 40, endpoint=False)
        mesh_stiffness = 4e8 + 1e8 * np.cos(2 * np.pi * phase_grid)

    model = build_model(gearset.with_model(stiffness_model='tabulated'), basis=Basis())
    assert model.mean_stiffness == pytest.approx(4e8, rel=1e-12)
    block, _ = run(model, np.full(2000, 89.5), np.full(2000, 10.0), torque=89.5)
    # Slow mesh (60 Hz mesh frequency): F_d follows the applied force within the staircase's
    # level steps (at most 2 STAIRCASE_TOLERANCE of the mean per cell boundary; each step
    # rings lightly damped: 1.1 % measured at tolerance 5e-3).
    assert np.max(np.abs(block.dynamic_factor[-1000:] - 1.0)) < 3.0 * STAIRCASE_TOLERANCE
    # ... and the stepping is exact for that staircase (independent solve_ivp reference).
    state = DynamicsState(model)
    state.reset(torque=89.5)
    ref = solve_reference(model, state, np.full(300, 89.5), np.full(300, 10.0), rtol=1e-11)
    np.testing.assert_allclose(block.deflection[:300], ref['deflection'], rtol=1e-8)


def test_bad_parameters_rejected_with_field_names(gearset):
    good = build_model(gearset)
    with pytest.raises(ConfigError, match='MeshModel.reduced_mass_pinion'):
        MeshModel(reduced_mass_pinion=-1.0, reduced_mass_wheel=1.0,
                  stiffness=constant_curve(1e8), mesh_damping=10.0, base_radius_pinion=0.05,
                  pinion_teeth=20)
    with pytest.raises(ConfigError, match='MeshModel.backlash'):
        MeshModel(reduced_mass_pinion=1.0, reduced_mass_wheel=1.0,
                  stiffness=constant_curve(1e8), mesh_damping=10.0, base_radius_pinion=0.05,
                  pinion_teeth=20, backlash=-1e-6)
    with pytest.raises(ValueError, match='damping_ratio'):
        ModalSet([1000.0], [1.5], [0.0], [[1.0]])
    with pytest.raises(ValueError, match='participation'):
        ModalSet([1000.0, 2000.0], [0.02, 0.02], [0.0, 0.5], [[1.0, 1.0]])
    with pytest.raises(ValueError, match='frequencies_hz'):
        ModalSet([-5.0], [0.02], [0.0], [[1.0]])
    state = DynamicsState(good)
    with pytest.raises(ValueError, match='speed'):
        advance(good, state, np.ones(3), -np.ones(3))
    with pytest.raises(ValueError, match='same length'):
        advance(good, state, np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match='finite'):
        advance(good, state, np.array([1.0, np.nan]), np.ones(2))
    with pytest.raises(ConfigError, match='gear.face_width'):
        gearset.pinion.__class__(**{**gearset.pinion.__dict__, 'face_width': 0.0})
    with pytest.raises(ConfigError, match='model.backlash'):
        gearset.with_model(backlash=-1e-6)


def test_grazing_separation_between_nodes_is_caught(gearset):
    # Undamped, constant stiffness, backlash: start in static equilibrium with a velocity that
    # makes the gap dip 1 nm below zero for ~1.8 us, less than the node spacing (dt/4 = 5 us).
    gs = gearset.with_model(stiffness_model='constant', backlash=20e-6)
    gs = type(gs)(**{**gs.__dict__, 'damping': Damping(mesh_damping_ratio=0.0)})
    model = build_model(gs)
    k, m = model.mean_stiffness, model.equivalent_mass
    x_s = 89.5 / model.base_radius_pinion / k
    amp = x_s + 1e-9
    n = 25
    state = DynamicsState(model)
    state.reset(torque=89.5, speed=80.0)
    state.deflection_rate = -amp * math.sqrt(k / m)
    ref_state = DynamicsState(model)
    ref_state.reset(torque=89.5, speed=80.0)
    ref_state.deflection_rate = state.deflection_rate
    block = advance(model, state, np.full(n, 89.5), np.full(n, 80.0))
    ref = solve_reference(model, ref_state, np.full(n, 89.5), np.full(n, 80.0), rtol=1e-12)
    np.testing.assert_allclose(block.deflection, ref['deflection'], rtol=0,
                               atol=1e-9 * x_s)
    # Without the separation the motion would stay the pure sine; the 1.8 us free flight
    # shifts it by ~1.5e-5 x_s (measured), 1e6 times the kernel's difference from the reference.
    w = math.sqrt(k / m)
    sine = x_s - amp * np.sin(w * block.t)
    assert np.max(np.abs(sine - ref['deflection'])) > 5e-6 * x_s


def step_modes(interpolation='linear', width=2e-9, frequencies=(8200.0, 3100.0)):
    # Two modes whose participation steps by +8 % over `width` of phase at phase 0.5 and by
    # -5 % at 0.8 (like a load-share step where a pair leaves or enters), smooth elsewhere.
    ph = np.sort(np.concatenate([np.arange(16) / 16, [0.5 + width, 0.8 + width]]))
    smooth = 1.0 + 0.1 * np.sin(2 * np.pi * ph)
    steps = 1.0 + 0.08 * (ph > 0.5 + width / 2) - 0.05 * (ph > 0.8 + width / 2)
    part = np.array([0.2 * smooth * steps, -0.1 * smooth * steps])
    return ModalSet(list(frequencies), [0.02, 0.05], ph, part, interpolation)


def modal_reference(model, phase0, speed, torque, n):
    # Independent reference: mesh and modes through solve_ivp (DOP853), constant speed, the
    # piecewise-linear P(phi) by np.interp, the run cut at every participation node so that
    # the integrator never steps across a kink.
    from scipy.integrate import solve_ivp
    ms, ste = model.modal, model.transmission_error
    m, c = model.equivalent_mass, model.mesh_damping
    bp, levels = model.stiffness.staircase()
    w = 2 * np.pi * ms.frequencies_hz
    z = ms.damping_ratio
    fz = speed * model.pinion_teeth / (2 * np.pi)
    f = torque / model.base_radius_pinion
    t_out = np.arange(1, n + 1) * model.dt
    nodes = (np.floor(phase0) + np.arange(0.0, np.ceil(fz * t_out[-1]) + 2.0)[:, None]
             + np.concatenate([ms.phase, bp])[None, :]).ravel()
    cuts = np.sort(nodes[nodes > phase0] - phase0) / fz
    edges = np.concatenate([[0.0], cuts[cuts < t_out[-1]], [t_out[-1]]])

    def p_of(t):
        return np.array([np.interp((phase0 + fz * t) % 1.0, ms.phase, row, period=1.0)
                         for row in ms.participation])

    def rhs(t, y):
        ph = phase0 + fz * t
        e = float(ste(ph))
        k = levels[np.searchsorted(bp, ph % 1.0, side='right') - 1]
        fm = k * (y[0] - e) + c * y[1]
        q, qd = y[2:4], y[4:6]
        return np.concatenate([[y[1], (f - fm) / m], qd, p_of(t) * fm - 2 * z * w * qd
                               - w ** 2 * q])
    e0 = float(ste(phase0))
    y = np.concatenate([[f / model.stiffness(phase0) + e0, 0.0], p_of(0.0) * f / w ** 2,
                        [0.0, 0.0]])
    q_out = np.empty((n, 2))
    for a, b in zip(edges[:-1], edges[1:]):
        sol = solve_ivp(rhs, (a, b) if b > a else (a, a + 1e-15), y, method='DOP853', rtol=1e-12,
                        atol=[1e-18, 1e-14, 1e-18, 1e-18, 1e-14, 1e-14], dense_output=True)
        sel = (t_out > a) & (t_out <= b)
        if np.any(sel):
            q_out[sel] = sol.sol(t_out[sel])[2:4].T
        y = sol.y[:, -1]
    return q_out


def test_step_like_participation_slow_load_is_static_and_matches_solve_ivp(gearset):
    # A step of the modal force within 2e-9 of phase: the linear participation is integrated
    # exactly across its nodes. (The spline through these samples reaches 1e5 times the
    # static response, measured.)
    model = build_model(gearset.with_model(stiffness_model='constant'), modal=step_modes())
    n, speed, t1 = 3000, 0.5, 89.5           # mesh frequency 3 Hz: the steps cross at ~0.45
    block, _ = run(model, np.full(n, t1), np.full(n, speed), torque=t1, phase=0.44,
                   speed=speed)
    f = t1 / model.base_radius_pinion
    w2 = (2 * np.pi * model.modal.frequencies_hz) ** 2
    static = model.modal(block.mesh_phase) * f / w2
    assert block.mesh_phase[0] < 0.5 < block.mesh_phase[-1] < 0.8
    # The step response overshoots by at most the step (lightly damped); then it settles.
    assert np.max(np.abs(block.modal_q[:, 0])) < static[0, 0] * (1.0 + 2 * 0.08)
    # Settled: static up to the quasi-static lag 2 zeta P' / (omega P) of the smooth part
    # (~1e-5 for mode 2 here).
    np.testing.assert_allclose(block.modal_q[-1], static[-1], rtol=3e-5)
    # ... and it follows the static response through the step (the load is slow).
    lag = np.abs(block.modal_q - static) / np.abs(static[0])
    assert np.max(lag[-1000:]) < 1e-4


def test_step_like_participation_against_solve_ivp_at_speed(gearset):
    # Square-wave stiffness (its breakpoints split the steps: pieces of any length) + STE;
    # permanent contact, as the reference assumes.
    gs = gearset.with_model(stiffness_model='square_wave', transmission_error=(0.5e-6,),
                            backlash=0.0)
    # A 30 kHz mode (|lambda dt| = 3.8) takes the closed-form path at the nodes.
    for width, freqs in ((2e-9, (8200.0, 3100.0)), (1e-3, (8200.0, 3100.0)),
                         (2e-9, (8200.0, 30000.0))):
        model = build_model(gs, modal=step_modes('linear', width, freqs))
        n, speed, t1 = 300, 800.0 * math.pi / 30.0, 89.5
        state = DynamicsState(model)
        state.reset(torque=t1, phase=0.3, speed=speed)
        # The reference starts from the same state (static deflection + STE, static modes).
        block = advance(model, state, np.full(n, t1), np.full(n, speed))
        ref = modal_reference(model, 0.3, speed, t1, n)
        err = np.max(np.abs(block.modal_q - ref), axis=0) / np.max(np.abs(ref), axis=0)
        assert np.all(err < 1e-6), (width, err)
        assert np.max(np.abs(block.modal_q[:, 0])) > 1.05 * abs(ref[0, 0])


def test_tabulated_fe_like_curve_against_solve_ivp_on_the_linear_curve(gearset):
    # An FE-like curve: 200 samples, double/single contact levels 5.2e8 / 3.2e8 N/m (the step
    # spread over one sample interval by the linear interpolation) and a 5 % ripple. The
    # reference integrates the linear curve itself (no staircase), cut at every sample.
    from scipy.integrate import solve_ivp

    class Basis:
        phase_grid = np.arange(200) / 200
        mesh_stiffness = (np.where(phase_grid < 0.75, 5.2e8, 3.2e8)
                          * (1 + 0.05 * np.sin(2 * np.pi * phase_grid)))

    model = build_model(gearset.with_model(stiffness_model='tabulated'), basis=Basis())
    curve = model.stiffness
    bp, levels = curve.staircase()
    assert np.sum(levels * np.diff(np.concatenate([bp, [1.0]]))) == pytest.approx(
        np.mean(Basis.mesh_stiffness), rel=1e-13)                 # mean kept exactly
    assert bp.size < 120                                          # 448 cells before
    n, speed, t1 = 1000, 800.0 * math.pi / 30.0, 89.5
    block, _ = run(model, np.full(n, t1), np.full(n, speed), torque=t1, speed=speed)
    m, c = model.equivalent_mass, model.mesh_damping
    fz = speed * model.pinion_teeth / (2 * math.pi)
    f = t1 / model.base_radius_pinion
    t_out = block.t
    nodes = (np.arange(0.0, 12.0)[:, None] + curve.phase[None, :]).ravel()
    cuts = np.sort(nodes[nodes > 0.0]) / fz
    edges = np.concatenate([[0.0], cuts[cuts < t_out[-1]], [t_out[-1]]])

    def rhs(t, y):
        return [y[1], (f - float(curve(fz * t)) * y[0] - c * y[1]) / m]
    y = [f / float(curve(0.0)), 0.0]
    x_ref, v_ref = np.empty(n), np.empty(n)
    for a, b in zip(edges[:-1], edges[1:]):
        sol = solve_ivp(rhs, (a, b), y, method='DOP853', rtol=1e-11, atol=[1e-18, 1e-14],
                        dense_output=True)
        sel = (t_out > a) & (t_out <= b)
        if np.any(sel):
            x_ref[sel], v_ref[sel] = sol.sol(t_out[sel])
        y = sol.y[:, -1]
    f_ref = curve(fz * t_out) * x_ref + c * v_ref
    # Level within STAIRCASE_TOLERANCE of the curve: force error a few times that (1.5e-2
    # of F_s measured at 5e-3; the old 256-cell staircase: 0.27), deflection below it.
    assert np.max(np.abs(block.force_dynamic - f_ref)) / f < 4.0 * STAIRCASE_TOLERANCE
    assert np.max(np.abs(block.deflection - x_ref)) / np.max(x_ref) < 2.0 * STAIRCASE_TOLERANCE


def test_simplified_linear_participation_within_tolerance():
    ph = np.arange(200) / 200
    part = np.array([np.interp(ph, [0, 0.3, 0.3001, 0.7, 1], [1.0, 1.2, 0.9, 1.1, 1.0]),
                     0.5 + 0.1 * np.sin(2 * np.pi * ph)])
    full = ModalSet([2000.0, 5000.0], [0.02, 0.02], ph, part, 'linear')
    slim = full.simplified(1e-3)
    assert slim.interpolation == 'linear' and slim.phase.size < 60
    fine = np.linspace(0.0, 1.0, 20001)
    dev = np.abs(slim(fine) - full(fine)) / np.max(np.abs(part), axis=1)
    assert np.max(dev) <= 1e-3 * (1 + 1e-9)
    # The kept nodes are samples; the corners of the piecewise-linear first mode survive.
    assert np.all(np.isin(slim.phase, ph))
    assert 0.3 in slim.phase and 0.7 in slim.phase


_BASELINE_SCRIPT = """
from gear_twin.model import dynamics
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.twin.twin import Twin
import importlib.util, sys
import numpy as np
spec = importlib.util.spec_from_file_location('bench_node', sys.argv[1])
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
gs = load_gearset(default_gearset_path()).with_model(stiffness_model='square_wave')
cases = [(gs, np.full(2500, gs.rating.torque), np.full(2500, gs.rating.speed)),
         (gs.with_model(backlash=50e-6, transmission_error=[1.0e-6, 3.0e-7]),
          np.full(10000, 0.3 * gs.rating.torque), np.linspace(2000.0, 6000.0, 10000) * np.pi / 30)]
for i, (g, torque, speed) in enumerate(cases):
    twin = Twin(g, mod.synthetic_basis(g, 20))
    twin.state.reset(torque=torque[0], speed=speed[0])
    out = dynamics.advance(twin.model, twin.state, torque, speed)
    np.save(sys.argv[2] + str(i) + '.npy', np.vstack([out.force_dynamic, out.contact,
                                                     out.modal_q.T]))
"""


def test_kernel_on_a_baseline_x86_64_build_equals_the_host_build(tmp_path):
    """
    The kernel compiled for plain x86-64 (SSE2, no FMA) gives the host build's result.

    Its floating-point contraction differs: 1 - nu / span of a participation node just before
    the piece end rounded to exactly 0 there and the kink term divided by it (ZeroDivisionError
    after 45 blocks of the 20-mode basis); fixed by computing (span - nu) / span. Cases: the
    rated point, and 50 um backlash with two STE harmonics through a speed ramp (~440 contact
    changes, which must all agree). Runs in a subprocess with its own numba cache (~13 s).
    """
    import os
    from pathlib import Path
    import subprocess
    import sys
    bench = Path(__file__).resolve().parents[1] / 'bench' / 'node.py'
    results = {}
    for name, extra in (('baseline', {'NUMBA_CPU_NAME': 'x86-64', 'NUMBA_CPU_FEATURES': '',
                                      'NUMBA_CACHE_DIR': str(tmp_path / 'cache')}),
                        ('host', {})):
        env = dict(os.environ, **extra)
        target = tmp_path / name
        proc = subprocess.run([sys.executable, '-c', _BASELINE_SCRIPT, str(bench), str(target)],
                              env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        results[name] = [np.load(f'{target}{i}.npy', allow_pickle=False) for i in range(2)]
    for case, (base, host) in enumerate(zip(results['baseline'], results['host'])):
        assert base.shape == host.shape and base.shape[0] == 22
        assert np.all(np.isfinite(base))
        assert np.array_equal(base[1], host[1])             # contact state, sample by sample
        if case == 1:
            assert 100 < np.count_nonzero(np.diff(host[1])) < 5000
        scale = np.max(np.abs(host), axis=1, keepdims=True)
        assert np.max(np.abs(base - host) / np.where(scale > 0, scale, 1.0)) < 1e-9
