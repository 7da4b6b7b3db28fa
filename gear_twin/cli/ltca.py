"""gear_twin_ltca: loaded tooth contact tables, tip-relief chart, K vs speed (thin main)."""

import argparse
import json
import math
import sys

from gear_twin.model.ltca import analyse, report
from gear_twin.model.params import ConfigError, load_gearset


def main(argv=None):
    """Entry point of gear_twin_ltca."""
    ap = argparse.ArgumentParser(prog='gear_twin_ltca',
                                 description='loaded tooth contact analysis of a gear set')
    ap.add_argument('--config', required=True, help='gear-set YAML file')
    ap.add_argument('--basis', default=None,
                    help='modal basis .npz (FE compliance); default: the analytic method')
    ap.add_argument('--speeds-rpm', '--speeds', dest='speeds', default=None,
                    help='comma-separated pinion speeds (rpm) for K vs speed, e.g. 100,800,2000')
    ap.add_argument('--relief-um', default=None,
                    help='comma-separated C_a values (um) of the tip-relief chart (default 0..10)')
    ap.add_argument('--png', default=None, help='also draw the analysis into this PNG')
    ap.add_argument('--json', default=None, help='also write the figures to this JSON file')
    args = ap.parse_args(argv)
    try:
        gearset = load_gearset(args.config)
        speeds = relief = None
        if args.speeds:
            speeds = [float(v) * math.pi / 30.0 for v in args.speeds.split(',') if v.strip()]
            if any(not (math.isfinite(v) and v > 0.0) for v in speeds):
                raise ConfigError(f'--speeds-rpm = {args.speeds!r}: every speed must be > 0 rpm')
        if args.relief_um:
            relief = [float(v) for v in args.relief_um.split(',') if v.strip()]
            if any(not (0.0 <= v <= 200.0) for v in relief):
                raise ConfigError(f'--relief-um = {args.relief_um!r}: allowed range [0, 200] um')
        basis = None
        if args.basis:
            from gear_twin.fe.basis import BasisError, load_basis
            try:
                basis = load_basis(args.basis)
            except BasisError as exc:
                raise ConfigError(str(exc)) from None
    except (ConfigError, ValueError) as exc:
        print(f'gear_twin_ltca: {exc}', file=sys.stderr)
        return 2
    a = analyse(gearset, basis, speeds, relief)
    print(report(a))
    if args.json:
        with open(args.json, 'w') as fh:
            json.dump(a, fh, indent=1)
    if args.png:
        from gear_twin.viz.plot import ltca_png
        print(f'PNG: {ltca_png(args.png, a)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
