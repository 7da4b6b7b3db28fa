"""gear_twin_view: a rerun recording of a modal basis (mode shapes, stress fields)."""

import argparse
import logging
from pathlib import Path
import sys

from gear_twin.viz.view import write_basis_recording
import numpy as np


def build_parser():
    """Return the command-line parser of gear_twin_view."""
    parser = argparse.ArgumentParser(
        prog='gear_twin_view',
        description='Write a rerun recording (.rrd) of a gear_twin modal basis: animated mode'
                    ' shapes labelled with their frequencies, and the mode table.')
    parser.add_argument('basis', type=Path, help='modal basis file (.npz, gear_twin_precompute)')
    parser.add_argument('--out', type=Path, default=None,
                        help='recording to write (default: the basis file with suffix .rrd)')
    parser.add_argument('--config', type=Path, default=None,
                        help='gear set YAML: checks the basis against it, places the gears in'
                             ' mesh and draws the line of action')
    parser.add_argument('--connect', metavar='ADDRESS', default=None,
                        help='also stream to a running viewer (host:port or rerun+http URL)')
    parser.add_argument('--frames', type=int, default=24,
                        help='animation frames per mode period (default 24)')
    parser.add_argument('--amplitude', type=float, default=0.08,
                        help='peak mode displacement shown, as a fraction of the gear radius'
                             ' (default 0.08)')
    return parser


def main(argv=None):
    """Run gear_twin_view; return the process exit code."""
    args = build_parser().parse_args(argv)
    from gear_twin.fe.basis import BasisError, load_basis
    from gear_twin.model.params import ConfigError, load_gearset
    try:
        gearset = load_gearset(args.config) if args.config is not None else None
        basis = load_basis(args.basis, gearset)
    except (BasisError, ConfigError, OSError) as exc:
        print(f'gear_twin_view: {exc}', file=sys.stderr)
        return 2
    if args.frames < 2 or not args.amplitude > 0.0:
        print('gear_twin_view: --frames must be >= 2 and --amplitude > 0', file=sys.stderr)
        return 2
    out = args.out if args.out is not None else args.basis.with_suffix('.rrd')
    # The logger's own warning would repeat the message printed below.
    logging.getLogger('gear_twin.viz.logger').addHandler(logging.NullHandler())
    logger = write_basis_recording(basis, out, gearset=gearset, address=args.connect,
                                   mode_frames=args.frames, mode_amplitude=args.amplitude)
    freq = np.asarray(basis.frequencies)
    span = f'{freq[0]:.1f} .. {freq[-1]:.1f} Hz' if freq.size else 'no modes'
    print(f'gear_twin_view: wrote {out} ({freq.size} modes, {span},'
          f' {len(basis.surface_vertices)} surface vertices)')
    if logger.error:
        print(f'gear_twin_view: {logger.error}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
