"""
``gear_twin_ltca``: the loaded tooth contact analysis of a gear set, as an engineer reads it.

Prints (no ROS needed):

1. LSTE and mesh stiffness at several loads (0.25 .. 2 x the rated F_bn): mean and peak-to-peak
   LSTE, mean / min / max mesh stiffness (secant W / (delta - NLTE)), where contact starts and
   ends along the line of action (extended contact beyond A and E);
2. load sharing and LSTE over one mesh cycle at the rated load;
3. the tip-relief chart: LSTE peak-to-peak against C_a (both gears) at 0.5, 1 and 2 x rated;
4. with ``--speeds``: the peak dynamic factor K vs speed with the gear set's relief and without,
   from the mesh dynamics integrating the pair model (``dynamics.with_pairs``, no body modes).

``--png`` draws the same in one PNG (``plot.ltca_png``), ``--json`` writes the numbers.

Example::

    gear_twin_ltca --config config/paper_gearset.yaml --basis basis.npz --speeds 100,800,2000
"""

from dataclasses import replace
import math

from gear_twin.model import tooth_contact as tc
from gear_twin.model.geometry import pair_geometry
import numpy as np

LOAD_FACTORS = (0.25, 0.5, 1.0, 1.5, 2.0)
CHART_LOADS = (0.5, 1.0, 2.0)


def without_relief(gearset):
    """Return the gear set with tip and root relief removed on both gears."""
    out = {}
    for name in ('pinion', 'wheel'):
        g = getattr(gearset, name)
        out[name] = replace(g, profile_modification=replace(
            g.profile_modification, tip_relief=0.0, root_relief=0.0))
    return replace(gearset, **out)


def dynamic_factor_vs_speed(gearset, speeds, basis=None, torque=None, settle=None,
                            seconds=None):
    """
    Peak dynamic factor max F_d / F_s (-) at each pinion speed (rad/s), rated torque by default.

    Mesh dynamics with the PairTable of the gear set (no body modes), started in static
    equilibrium; settle / seconds default to 6 and 6 mesh periods (at least 20 ms each).
    """
    from gear_twin.model.dynamics import advance, build_model, DynamicsState, with_pairs
    torque = gearset.rating.torque if torque is None else float(torque)
    gs = gearset.with_model(stiffness_model='ltca', n_modes=0)
    model = build_model(gs, basis=basis)          # 'ltca': the pair model of pair_table
    if model.pairs is None:
        model = with_pairs(model, tc.pair_table(gs, basis=basis))
    out = []
    for w in np.atleast_1d(speeds):
        period = 2.0 * math.pi / (gearset.pinion.teeth * w)
        t_s = max(6 * period, 0.02) if settle is None else settle
        t_m = max(6 * period, 0.02) if seconds is None else seconds
        state = DynamicsState(model)
        state.reset(torque=torque, speed=float(w))
        n_s = int(round(t_s / model.dt))
        n_m = int(round(t_m / model.dt))
        advance(model, state, np.full(n_s, torque), np.full(n_s, float(w)))
        b = advance(model, state, np.full(n_m, torque), np.full(n_m, float(w)))
        out.append(float(np.max(b.dynamic_factor)))
    return np.array(out)


def analyse(gearset, basis=None, speeds=None, relief_um=None, n_phase=200):
    """Return a dict of every figure the tool prints (SI units, JSON-able)."""
    geom = pair_geometry(gearset)
    comp = tc.pair_compliance(gearset, basis, geom)
    f_rated = tc.rated_normal_force(gearset, geom)
    loads = np.array(LOAD_FACTORS) * f_rated
    res = tc.ltca(gearset, loads=loads, n_phase=n_phase, geom=geom, comp=comp)
    amounts = (np.arange(0.0, 10.01, 1.0) if relief_um is None
               else np.asarray(relief_um, dtype=float)) * 1e-6
    chart = {f'{x:g}': tc.relief_chart(gearset, amounts, basis=basis, load=x * f_rated,
                                       n_phase=n_phase).tolist() for x in CHART_LOADS}
    i_rated = int(np.argmin(np.abs(loads - f_rated)))
    out = {
        'gearset': gearset.name, 'source': res.source,
        'tip_relief': [gearset.pinion.profile_modification.tip_relief,
                       gearset.wheel.profile_modification.tip_relief],
        'rated_force': f_rated, 'path_of_contact': geom.path_of_contact,
        'series_compliance': tc.series_compliance(comp),
        'loads': loads.tolist(),
        'lste_mean': res.lste.mean(axis=1).tolist(), 'lste_pp': res.lste_pp.tolist(),
        'stiffness_mean': res.stiffness_secant.mean(axis=1).tolist(),
        'stiffness_min': res.stiffness_secant.min(axis=1).tolist(),
        'stiffness_max': res.stiffness_secant.max(axis=1).tolist(),
        'contact_start': res.contact_extent[:, 0].tolist(),
        'contact_end': res.contact_extent[:, 1].tolist(),
        'phase': res.phase.tolist(), 'lste': res.lste.tolist(),
        'load_share_rated': res.load_share[i_rated].tolist(),
        'position': res.position.tolist(),
        'relief_amounts': amounts.tolist(), 'relief_chart': chart,
    }
    if speeds is not None and len(speeds):
        w = np.asarray(speeds, dtype=float)
        out['speeds'] = w.tolist()
        out['k_with_relief'] = dynamic_factor_vs_speed(gearset, w, basis).tolist()
        out['k_without_relief'] = dynamic_factor_vs_speed(without_relief(gearset), w,
                                                          basis).tolist()
    return out


def report(a):
    """Format the analysis dict as text."""
    um, mm = 1e6, 1e3
    lines = [f'Loaded tooth contact of {a["gearset"]} ({a["source"]} compliance; tip relief'
             f' pinion {a["tip_relief"][0] * um:.2f} um, wheel {a["tip_relief"][1] * um:.2f} um;'
             f' body compliance in series c_s = {a["series_compliance"]:.3e} m/N)',
             f'rated normal force F_bn = {a["rated_force"]:.1f} N, path of contact A..E ='
             f' 0..{a["path_of_contact"] * mm:.3f} mm', '',
             '1. LSTE and mesh stiffness vs load',
             f'{"load (N)":>10} {"x rated":>8} {"LSTE mean (um)":>15} {"LSTE p-p (um)":>14}'
             f' {"k mean (N/m)":>13} {"k min":>10} {"k max":>10} {"contact from (mm)":>18}'
             f' {"to (mm)":>9}']
    for i, w in enumerate(a['loads']):
        lines.append(f'{w:10.1f} {w / a["rated_force"]:8.2f} {a["lste_mean"][i] * um:15.3f}'
                     f' {a["lste_pp"][i] * um:14.3f} {a["stiffness_mean"][i]:13.4e}'
                     f' {a["stiffness_min"][i]:10.3e} {a["stiffness_max"][i]:10.3e}'
                     f' {a["contact_start"][i] * mm:18.3f} {a["contact_end"][i] * mm:9.3f}')
    i_r = int(np.argmin(np.abs(np.array(a['loads']) - a['rated_force'])))
    lines += ['', '2. Load sharing over one mesh cycle at the rated load (slots: approach,'
              ' path, path/recess, far recess)',
              f'{"phase":>6} {"LSTE (um)":>10} ' + ' '.join(f'{"s" + str(j) + " (mm)":>9}'
                                                            f' {"share" + str(j):>7}'
                                                            for j in range(4))]
    phase = np.array(a['phase'])
    step = max(1, phase.size // 20)
    for p in range(0, phase.size, step):
        cells = ' '.join(f'{a["position"][p][j] * mm:9.3f} {a["load_share_rated"][p][j]:7.3f}'
                         for j in range(4))
        lines.append(f'{phase[p]:6.3f} {a["lste"][i_r][p] * um:10.3f} {cells}')
    lines += ['', '3. Tip-relief chart: LSTE peak-to-peak (um) vs C_a on both gears (linear'
              ' or the configured shape and start)',
              f'{"C_a (um)":>9} ' + ' '.join(f'{x + " x rated":>12}' for x in
                                             a['relief_chart'])]
    for i, ca in enumerate(a['relief_amounts']):
        row = ' '.join(f'{a["relief_chart"][x][i] * um:12.3f}' for x in a['relief_chart'])
        lines.append(f'{ca * um:9.2f} {row}')
    if 'speeds' in a:
        lines += ['', '4. Peak dynamic factor vs speed (pair model, mesh dynamics, rated'
                  ' torque)', f'{"rpm":>8} {"K with relief":>14} {"K without":>10}']
        for w, k1, k0 in zip(a['speeds'], a['k_with_relief'], a['k_without_relief']):
            lines.append(f'{w * 30.0 / math.pi:8.0f} {k1:14.3f} {k0:10.3f}')
    return '\n'.join(lines)
