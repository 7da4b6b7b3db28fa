"""
gear_twin_calibrate: fit the uncertain blank geometry to measured natural frequencies.

Thin front end over ``gear_twin.fe.calibrate`` (pairing rule, fit, uncertainty and the
calibrated YAML are documented there).
"""

import argparse
import json
from pathlib import Path
import shlex
import sys
import time

from gear_twin.fe import calibrate as cal
from gear_twin.model.params import ConfigError, load_gearset


def _parser():
    p = argparse.ArgumentParser(
        prog='gear_twin_calibrate',
        description='FE model updating: fit face width, bore, web, hub and rim of the gear '
                    'blanks to measured natural frequencies (bounded least squares with '
                    'analytic eigenvalue sensitivities on the coarse preset, confirmed on a '
                    'finer one), report uncertainty and identifiability, write a calibrated '
                    'gear-set YAML.')
    p.add_argument('--config', required=True, help='gear-set YAML to start from')
    p.add_argument('--measured', required=True,
                   help="measured natural frequencies in Hz, 'f1,f2,...'; each optionally "
                        "'f=label' to pair it with an FE mode, e.g. 1631.48=wheel/axial/1ND/1a")
    p.add_argument('--free', default='face_width,bore_radius',
                   help='parameters to fit: face_width, bore_radius, web_thickness, '
                        'web_offset, hub_radius, hub_width, rim_radius; gear.name for one gear, '
                        'a bare name for every gear with measured modes (default '
                        'face_width,bore_radius)')
    p.add_argument('--bounds', default='',
                   help='gear.name=lo:hi,... in m (default: plausible ranges, see '
                        'fe.calibrate.default_bounds)')
    p.add_argument('--sigma-pct', type=float, default=100 * cal.DEFAULT_SIGMA,
                   help='measurement uncertainty of each frequency, %% (default 0.5)')
    p.add_argument('--preset', default='coarse', help='mesh preset of the fit (default coarse)')
    p.add_argument('--confirm', default='medium',
                   help="preset that confirms the fit (default medium; 'none' to skip)")
    p.add_argument('--order', type=int, default=2, choices=(1, 2),
                   help='element order: 2 tet10 (default), 1 tet4')
    p.add_argument('--modes', type=int, default=None,
                   help='FE modes per gear to compute (default: measured + 6)')
    p.add_argument('--remesh-passes', type=int, default=1,
                   help='refits from a fresh mesh of the fitted blank (default 1)')
    p.add_argument('--cache', default='cache/calibrate',
                   help="solve cache directory (npz per FE solve; '' for none)")
    p.add_argument('--out', required=True, help='calibrated gear-set YAML to write')
    p.add_argument('--json', help='also write the result as JSON here')
    p.add_argument('--no-progress', action='store_true', help='no progress line')
    return p


class _Progress:
    """One stderr line per FE solve with the running time and an estimate of what is left."""

    def __init__(self, expected, quiet):
        self.expected = max(int(expected), 1)
        self.quiet = quiet
        self.done = 0
        self.t0 = time.perf_counter()

    def __call__(self, kind, seconds):
        self.done += 1
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        left = max(self.expected - self.done, 1) * el / self.done
        width = 24
        fill = min(width, int(width * self.done / self.expected))
        print(f'\r[{"#" * fill}{"." * (width - fill)}] FE solve {self.done}/~{self.expected}'
              f' ({seconds:.1f} s; {el:.0f} s so far, ~{left:.0f} s left)   ', end='',
              file=sys.stderr, flush=True)

    def close(self):
        if not self.quiet and self.done:
            print(file=sys.stderr)


def main(args=None):
    """Run gear_twin_calibrate (console script)."""
    argv = list(sys.argv if args is None else args)
    opts = _parser().parse_args(argv[1:])
    try:
        gearset = load_gearset(opts.config)
        measured = cal.parse_measured(opts.measured)
        bounds = cal.parse_bounds(opts.bounds)
        cache = opts.cache or None
        n_free_guess = len(opts.free.split(','))
        prog = _Progress(2 + 3 * (opts.remesh_passes + 1) * (n_free_guess + 3),
                         opts.no_progress)
        labels, start_modes = cal.pair_modes(gearset, measured, opts.preset, opts.order,
                                             opts.modes, cal.SolveCache(cache), 'scipy', prog)
        gears = sorted({lab.split('/', 1)[0] for lab in labels})
        params = cal.parse_free(opts.free, gears)
        result = cal.calibrate(gearset, measured, params, bounds, preset=opts.preset,
                               order=opts.order, n_modes=opts.modes,
                               sigma=opts.sigma_pct / 100.0, cache_dir=cache,
                               remesh_passes=opts.remesh_passes, progress=prog, labels=labels)
        if opts.confirm and opts.confirm != 'none':
            result = cal.confirm(result, opts.confirm, n_modes=opts.modes, progress=prog,
                                 cache_dir=cache)
        prog.close()
    except (ConfigError, cal.CalibrationError, OSError) as exc:
        print(f'gear_twin_calibrate: {exc}', file=sys.stderr)
        return 2
    print('lowest FE modes at the start geometry (' + opts.preset + '): ' + ', '.join(
        f'{lab} {f:.1f} Hz' for f, lab in start_modes[:len(measured) + 2]))
    for line in cal.report_lines(result):
        print(line)
    command = 'gear_twin_calibrate ' + ' '.join(shlex.quote(a) for a in argv[1:])
    cal.write_calibrated_yaml(opts.config, opts.out, result, command)
    print(f'wrote {opts.out}')
    if opts.json:
        Path(opts.json).write_text(json.dumps(cal.result_json(result), indent=1))
        print(f'wrote {opts.json}')
    worst = result.max_residual_pct
    if worst > 1.0:
        print(f'no blank within the bounds matches all measured frequencies within 1 %: the'
              f' closest has a largest residual of {worst:.2f} %')
    return 0


if __name__ == '__main__':
    sys.exit(main())
