"""
Per-sample stress estimate throughput: sigma_F pinion + wheel + sigma_H with 20 body modes.

Compares the tabulated, compiled estimator (gear_twin.model.stress.estimate) with a naive reference
that evaluates the same formulas sample by sample in Python (np.interp on the basis arrays,
one interpolation per mode and pair), checks they agree, and prints the throughput.
Uses a real basis with --basis FILE, else a synthetic 20-mode basis with the paper pair's
geometry (the cost does not depend on the values). Last line:
``stress: samples_per_s=<x> modes=<k>``.
"""

import argparse
import math
import time
from types import SimpleNamespace

from gear_twin.model.geometry import pair_geometry
from gear_twin.model.iso6336 import root_stress_per_newton
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.model.stress import basis_tables, estimate
import numpy as np


def synthetic_basis(gearset, n_modes=20, seed=1):
    """Return a basis-like namespace with smooth random modal data (contract field names)."""
    geom = pair_geometry(gearset)
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, geom.path_of_contact, 41)
    x = s / geom.path_of_contact
    part = np.zeros((n_modes, s.size, 2))
    gear = np.arange(n_modes) % 2
    for i in range(n_modes):
        c = rng.normal(size=3)
        part[i, :, gear[i]] = 1e-2 * (c[0] + c[1] * x + c[2] * x ** 2)
    phase = np.linspace(0.0, 1.0, 256, endpoint=False)
    share = np.where(geom.double_contact(phase)[:, None], 0.5, np.array([1.0, 0.0]))
    rsm = np.zeros((n_modes, 2))
    rsm[np.arange(n_modes), gear] = rng.normal(size=n_modes) * 1e10
    return SimpleNamespace(
        frequencies=np.sort(rng.uniform(1600.0, 9000.0, n_modes)), s_grid=s,
        participation=part, phase_grid=phase, load_share=share,
        root_stress_unit=root_stress_per_newton(gearset, s, geom), root_stress_modes=rsm)


def naive(gearset, basis, n_modes, phase, force, q):
    """Evaluate the estimate sample by sample in Python (the reference implementation)."""
    geom = pair_geometry(gearset)
    mat = gearset.material
    e_star = mat.youngs_modulus / (2.0 * (1.0 - mat.poisson_ratio ** 2))
    b = gearset.pinion.face_width
    w2 = (2.0 * math.pi * np.asarray(basis.frequencies)[:n_modes]) ** 2
    psi = np.asarray(basis.root_stress_modes)[:n_modes]
    part = np.asarray(basis.participation)[:n_modes].sum(axis=2)
    out = np.empty((phase.size, 3))
    for k in range(phase.size):
        ph, f = phase[k] % 1.0, force[k]
        single = ph >= geom.contact_ratio - 1.0
        share = (1.0, 0.0) if single else (
            np.interp(ph, basis.phase_grid, basis.load_share[:, 0], period=1.0),
            np.interp(ph, basis.phase_grid, basis.load_share[:, 1], period=1.0))
        share = np.array(share) / sum(share)
        p_phi = np.zeros(n_modes)
        root = np.zeros((2, 2))
        hertz = 0.0
        for j in range(1 if single else 2):
            s = (ph + j) * geom.base_pitch
            for i in range(n_modes):
                p_phi[i] += share[j] * np.interp(s, basis.s_grid, part[i])
            for g in range(2):
                root[j, g] = share[j] * f * np.interp(s, basis.s_grid,
                                                      basis.root_stress_unit[:, g])
            r1, r2 = geom.roll_distance_pinion(s), geom.roll_distance_wheel(s)
            hertz = max(hertz, math.sqrt(share[j] * abs(f) * e_star * (r1 + r2)
                                         / (math.pi * b * r1 * r2)))
        dyn = q[k] @ psi - f * (p_phi / w2) @ psi
        for g in range(2):
            root[:, g] += share * dyn[g]
        for g in range(2):
            out[k, g] = root[0, g] if abs(root[0, g]) >= abs(root[1, g]) else root[1, g]
        out[k, 2] = hertz
    return out


def main():
    """Run the benchmark and print the figures; the last line is the summary."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--basis', default=None, help='modal basis .npz (default: synthetic)')
    ap.add_argument('--samples', type=int, default=1_000_000)
    ap.add_argument('--modes', type=int, default=20)
    args = ap.parse_args()
    gearset = load_gearset(default_gearset_path())
    if args.basis:
        from gear_twin.fe.basis import load_basis
        basis = load_basis(args.basis)
        source = args.basis
    else:
        basis = synthetic_basis(gearset, args.modes)
        source = 'synthetic'
    n = min(args.modes, len(basis.frequencies))
    tables = basis_tables(gearset, basis, n_modes=n)
    rng = np.random.default_rng(0)
    k = args.samples
    phase = np.mod(np.arange(k) * 0.0101, 1.0)
    force = 1671.4 * (1.0 + 0.2 * np.sin(np.arange(k) * 0.05))
    w = 2.0 * math.pi * np.asarray(basis.frequencies)[:n]
    q = rng.normal(size=(k, n)) * 1671.4 * 1e-2 / w ** 2
    estimate(tables, phase[:10], force[:10], q[:10])          # compile / warm up
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        out = estimate(tables, phase, force, q)
        best = min(best, time.perf_counter() - t0)
    fast = k / best
    m = 2000
    t0 = time.perf_counter()
    ref = naive(gearset, basis, n, phase[:m], force[:m], q[:m])
    slow = m / (time.perf_counter() - t0)
    got = np.stack([out.root_pinion[:m], out.root_wheel[:m], out.contact[:m]], axis=1)
    err = np.max(np.abs(got - ref), axis=0) / np.max(np.abs(ref), axis=0)
    print(f'basis: {source}, modes: {n}, samples: {k}')
    print(f'tabulated compiled estimator: {fast:.3e} samples/s ({best * 1e3:.1f} ms per run)')
    print(f'naive per-sample reference:   {slow:.3e} samples/s ({m} samples)')
    print(f'speed-up: {fast / slow:.0f}x; max relative difference (root p, root w, hertz): '
          + ', '.join(f'{e:.1e}' for e in err))
    print(f'stress: samples_per_s={fast:.3e} modes={n}')


if __name__ == '__main__':
    main()
