"""
``gear_twin_rate``: ISO 6336 rating of a gear set, FE and twin cross-checks, Campbell table.

Prints, for the operating point (default: the config's rating point):

1. the ISO 6336 rating (K_v method B, sigma_H, sigma_F with method-B Y_F / Y_S, safety factors);
2. FE quasi-static root stress (max over the mesh cycle at the nominal force, from the basis's
   unit-load solutions and load sharing) against ISO sigma_F0, with the ratio;
3. the twin's dynamic factor (max F_d / F_s in steady state, for each stiffness model) against
   ISO K_v, and the twin's dynamic root stress against ISO sigma_F;
4. the Campbell table: speeds at which mesh harmonics 1..4 meet the mesh mode and body modes.

Example::

    gear_twin_rate --config config/paper_gearset.yaml --basis paper_basis.npz
"""


import numpy as np


def _table(rows, header):
    """Format rows of (name, a, b, unit) as aligned text."""
    lines = [f'{header[0]:<44} {header[1]:>12} {header[2]:>12}  {header[3]}']
    for name, a, b, unit in rows:
        fa = '' if a is None else f'{a:12.4g}'
        fb = '' if b is None else f'{b:12.4g}'
        lines.append(f'{name:<44} {fa:>12} {fb:>12}  {unit}')
    return '\n'.join(lines)


def fe_root_stress(gearset, basis, force):
    """Return the FE quasi-static max root stress (pinion, wheel) over a mesh cycle (Pa)."""
    from gear_twin.model.stress import basis_tables, estimate
    tables = basis_tables(gearset, basis, n_modes=0)
    phase = np.linspace(0.0, 1.0, 4001, endpoint=False)
    out = estimate(tables, phase, np.full(phase.size, force))
    return float(out.root_pinion.max()), float(out.root_wheel.max())


def twin_dynamic_factor(gearset, basis, torque, speed, seconds=0.1, settle=0.05):
    """
    Run the twin at a steady operating point; return (K max, K rms-about-1, root max p, w).

    Starts from static equilibrium, discards settle seconds, evaluates the next seconds.
    """
    from gear_twin.twin.twin import Twin
    twin = Twin(gearset, basis)
    twin.reset(torque=torque)
    n_settle = int(round(settle * twin.rate))
    n = int(round(seconds * twin.rate))
    if n_settle:
        twin.advance(np.full(n_settle, torque), np.full(n_settle, speed))
    b = twin.advance(np.full(n, torque), np.full(n, speed))
    k = b.dynamic_factor
    return (float(k.max()), float(np.sqrt(np.mean((k - 1.0) ** 2))),
            float(b.root_stress_pinion.max()), float(b.root_stress_wheel.max()))
