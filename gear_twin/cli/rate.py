"""gear_twin_rate: ISO 6336 rating, FE vs ISO root stress, Campbell table of a gear set."""

import argparse
import json
import math
import sys

from gear_twin.model.params import ConfigError, load_gearset
from gear_twin.twin.rate import _table, fe_root_stress, twin_dynamic_factor
import numpy as np


def main(argv=None):
    """Entry point of gear_twin_rate."""
    ap = argparse.ArgumentParser(
        prog='gear_twin_rate',
        description='ISO 6336 rating, FE and twin cross-checks and Campbell table of a gear set')
    ap.add_argument('--config', required=True, help='gear-set YAML file')
    ap.add_argument('--basis', default=None, help='modal basis .npz from gear_twin_precompute')
    ap.add_argument('--power', type=float, default=None, help='power (W); default: rating')
    ap.add_argument('--speed-rpm', type=float, default=None,
                    help='pinion speed (rpm); default: rating')
    ap.add_argument('--grade', type=int, default=6, choices=range(1, 13),
                    help='ISO 1328 accuracy grade for K_v (default 6)')
    ap.add_argument('--max-rpm', type=float, default=None,
                    help='top of the Campbell speed range (default: rating x max_speed_factor)')
    ap.add_argument('--seconds', type=float, default=0.1,
                    help='simulated steady-state time for the twin dynamic factor (s)')
    ap.add_argument('--no-twin', action='store_true', help='skip the twin simulation')
    ap.add_argument('--sweep-rpm', default=None,
                    help='comma-separated pinion speeds (rpm): ISO K_v vs twin K at each, at the'
                         ' rated torque (e.g. 800,2000,4000,6265,8000)')
    ap.add_argument('--k-h-beta', type=float, default=None,
                    help='ISO 6336 face load factor K_Hbeta for contact (>= 1, default 1)')
    ap.add_argument('--k-f-beta', type=float, default=None,
                    help='face load factor K_Fbeta for the root (>= 1; default K_Hbeta^N_F '
                         'of ISO 6336-3 when --k-h-beta is given, else 1)')
    ap.add_argument('--k-h-alpha', type=float, default=None,
                    help='transverse load factor K_Halpha for contact (>= 1, default 1)')
    ap.add_argument('--k-f-alpha', type=float, default=None,
                    help='transverse load factor K_Falpha for the root (>= 1, default 1)')
    ap.add_argument('--tip-relief-um', type=float, default=None,
                    help='tip relief C_a (um) for ISO 6336-1 K_v method B (default: the '
                         'running-in amount C_ay, i.e. no relief)')
    ap.add_argument('--json', default=None, help='also write the figures to this JSON file '
                    '(stable keys; each ISO row {label, pinion, wheel, unit})')
    args = ap.parse_args(argv)
    try:
        gearset = load_gearset(args.config)
    except ConfigError as exc:
        print(f'gear_twin_rate: {exc}', file=sys.stderr)
        return 2
    basis = None
    if args.basis:
        from gear_twin.fe.basis import BasisError, load_basis
        try:
            basis = load_basis(args.basis, gearset, config=args.config)
        except BasisError as exc:
            print(f'gear_twin_rate: {exc}', file=sys.stderr)
            return 2
    from gear_twin.model.iso6336 import rate_gearset
    from gear_twin.model.resonance import campbell, modes_of
    from gear_twin.model.dynamics import build_model
    power = gearset.rating.power if args.power is None else args.power
    speed = gearset.rating.speed if args.speed_rpm is None else args.speed_rpm * math.pi / 30.0
    try:
        factors = {'k_h_beta': args.k_h_beta, 'k_f_beta': args.k_f_beta,
                   'k_h_alpha': args.k_h_alpha, 'k_f_alpha': args.k_f_alpha,
                   'tip_relief': None if args.tip_relief_um is None
                   else args.tip_relief_um * 1e-6}
        rating = rate_gearset(gearset, power, speed, accuracy_grade=args.grade, **factors)
    except ValueError as exc:
        print(f'gear_twin_rate: {exc}', file=sys.stderr)
        return 2
    report = {'gearset': gearset.name, 'power_w': power, 'speed_rpm': speed * 30.0 / math.pi}
    print(f'gear set {gearset.name}: P = {power / 1e3:.3g} kW at n1 = '
          f'{speed * 30.0 / math.pi:.1f} rpm, T1 = {rating.torque:.2f} N m, '
          f'F_t = {rating.tangential_force:.1f} N, F_bn = {rating.normal_force:.1f} N')
    print(f'ISO 6336 (K_A = {rating.k_a:g}, K_Hbeta = {rating.k_h_beta:.4g}, K_Fbeta = '
          f'{rating.k_f_beta:.4g}, K_Halpha = {rating.k_h_alpha:.4g}, K_Falpha = '
          f'{rating.k_f_alpha:.4g}, C_a = {rating.tip_relief * 1e6:.3g} um, ISO 1328 grade '
          f'{rating.accuracy_grade}, life {rating.life_cycles[0]:.3g} / '
          f'{rating.life_cycles[1]:.3g} cycles)')
    print(_table(rating.rows(), ('quantity', 'pinion', 'wheel', 'unit')))
    report['iso'] = {key: {'label': label, 'pinion': a, 'wheel': b, 'unit': unit}
                     for key, label, a, b, unit in rating.table()}
    # FE vs ISO root stress.
    print()
    print('FE quasi-static root stress vs ISO 6336-3 sigma_F0 (nominal force F_bn)')
    if basis is None:
        print('  no basis given: build one with gear_twin_precompute --config '
              f'{args.config} --out <file.npz> and pass --basis <file.npz>')
    else:
        fe = fe_root_stress(gearset, basis, rating.normal_force)
        rows = [('FE root stress (max principal, critical fillet)', fe[0] * 1e-6, fe[1] * 1e-6,
                 'MPa'),
                ('ISO sigma_F0 (method B)', rating.sigma_f0[0] * 1e-6,
                 rating.sigma_f0[1] * 1e-6, 'MPa'),
                ('ratio FE / ISO', fe[0] / rating.sigma_f0[0], fe[1] / rating.sigma_f0[1], '-'),
                ('ISO sigma_F0 (tip load, Y_eps)', rating.sigma_f0_tip[0] * 1e-6,
                 rating.sigma_f0_tip[1] * 1e-6, 'MPa'),
                ('ratio FE / ISO tip-load variant', fe[0] / rating.sigma_f0_tip[0],
                 fe[1] / rating.sigma_f0_tip[1], '-')]
        print(_table(rows, ('quantity', 'pinion', 'wheel', 'unit')))
        report['fe_root_stress_pa'] = list(fe)
        report['fe_over_iso_sigma_f0'] = [fe[0] / rating.sigma_f0[0],
                                          fe[1] / rating.sigma_f0[1]]
    # Twin dynamic factor vs ISO K_v.
    if not args.no_twin:
        print()
        print(f'twin dynamic factor vs ISO K_v = {rating.dynamic.k_v:.4f} '
              f'({rating.dynamic.region}, N = {rating.dynamic.resonance_ratio:.4f}); twin: '
              f'max F_d / F_s over {args.seconds:g} s of steady state, no STE unless configured')
        models = (['constant', 'square_wave'] + (['tabulated'] if basis is not None else [])
                  + ['ltca'])
        rows = []
        report['twin'] = {}
        for kind in models:
            gs = gearset.with_model(stiffness_model=kind)
            k_max, k_rms, r_p, r_w = twin_dynamic_factor(gs, basis, rating.torque, speed,
                                                         args.seconds)
            rows.append((f'K twin ({kind})', k_max, None, '-'))
            rows.append((f'  ratio K twin / ISO K_v ({kind})', k_max / rating.dynamic.k_v,
                         None, '-'))
            rows.append((f'  max root stress twin ({kind})', r_p * 1e-6, r_w * 1e-6, 'MPa'))
            rows.append(('  ratio to ISO sigma_F', r_p / rating.sigma_f[0],
                         r_w / rating.sigma_f[1], '-'))
            report['twin'][kind] = {'k_max': k_max, 'k_rms_about_1': k_rms,
                                    'root_max_pa': [r_p, r_w]}
        rows.append(('ISO K_v', rating.dynamic.k_v, None, '-'))
        rows.append(('ISO sigma_F = sigma_F0 K_A K_v', rating.sigma_f[0] * 1e-6,
                     rating.sigma_f[1] * 1e-6, 'MPa'))
        print(_table(rows, ('quantity', 'pinion', 'wheel', 'unit')))
    if args.sweep_rpm:
        try:
            rpms = [float(x) for x in args.sweep_rpm.split(',') if x.strip()]
        except ValueError:
            print(f'gear_twin_rate: --sweep-rpm {args.sweep_rpm!r}: expected numbers',
                  file=sys.stderr)
            return 2
        print()
        kind = gearset.model.stiffness_model
        print(f'speed sweep at T1 = {rating.torque:.2f} N m ({kind} stiffness): ISO K_v vs twin'
              ' K = max F_d / F_s')
        print(f'{"n1 (rpm)":>10} {"N":>8} {"ISO region":>16} {"ISO K_v":>9} {"twin K":>9}'
              f' {"ratio":>7}')
        report['sweep'] = []
        for rpm in rpms:
            w = rpm * math.pi / 30.0
            if not w > 0.0:
                continue
            iso = rate_gearset(gearset, rating.torque * w, w, accuracy_grade=args.grade,
                               **factors)
            k_max = twin_dynamic_factor(gearset, basis, rating.torque, w, args.seconds)[0]
            print(f'{rpm:10.0f} {iso.dynamic.resonance_ratio:8.3f} {iso.dynamic.region:>16}'
                  f' {iso.k_v:9.3f} {k_max:9.3f} {k_max / iso.k_v:7.3f}')
            report['sweep'].append({'rpm': rpm, 'iso_k_v': iso.k_v, 'twin_k': k_max,
                                    'region': iso.dynamic.region})
    # Campbell table.
    model = build_model(gearset, basis=basis)
    modes = modes_of(gearset, model, basis)
    top = (args.max_rpm * math.pi / 30.0 if args.max_rpm
           else gearset.rating.speed * gearset.rating.max_speed_factor)
    table = campbell(modes, gearset.pinion.teeth, np.linspace(0.0, top, 201))
    print()
    print(f'Campbell table: speed n1 (rpm) at which h x z1 n1 / 60 meets a mode '
          f'(range 0..{top * 30.0 / math.pi:.0f} rpm; * = inside)')
    print(f'{"mode":<28} {"f (Hz)":>9}' + ''.join(f' {f"{h} x":>10}' for h in table.harmonics))
    for m, name in enumerate(table.mode_names):
        cells = ''
        for j in range(table.harmonics.size):
            rpm = table.crossing_speeds[m, j] * 30.0 / math.pi
            mark = '*' if rpm <= top * 30.0 / math.pi else ' '
            cells += f' {rpm:9.0f}{mark}'
        print(f'{name:<28} {table.mode_frequencies[m]:9.1f}{cells}')
    report['campbell'] = {'modes': list(table.mode_names),
                          'frequencies_hz': table.mode_frequencies.tolist(),
                          'crossing_rpm': (table.crossing_speeds * 30.0 / math.pi).tolist()}
    if args.json:
        with open(args.json, 'w') as fh:
            json.dump(report, fh, indent=1, default=float)
    return 0


if __name__ == '__main__':
    sys.exit(main())
