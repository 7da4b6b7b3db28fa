"""Rerun logging throughput of gear_twin.viz.logger.RerunLogger for a 1e6-sample TwinBlock."""

import math
from pathlib import Path
import sys
import tempfile
import time
from types import SimpleNamespace

from gear_twin.model.geometry import pair_geometry
from gear_twin.model.params import load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.viz.logger import RerunLogger
from gear_twin.viz.series import SERIES
import numpy as np
import rerun as rr


def block(gearset, n, rate=50e3):
    """Return a TwinBlock-like namespace of n samples at the rated point."""
    g = pair_geometry(gearset)
    t = (np.arange(n) + 1) / rate
    f_mesh = g.pinion.teeth * gearset.rating.speed / (2 * math.pi)
    ripple = 1 + 0.2 * np.sin(2 * math.pi * f_mesh * t)
    f_s = gearset.rating.torque / g.pinion.base_radius
    arrays = {s.field: ripple * (k + 1) for k, s in enumerate(SERIES)}
    arrays.update(t=t, mesh_phase=np.mod(f_mesh * t, 1.0), force_dynamic=f_s * ripple,
                  contact=np.ones(n, np.int8))
    return SimpleNamespace(damage_pinion=1e-9, damage_wheel=1e-9, life_remaining_pinion=1e9,
                           life_remaining_wheel=1e9, warnings=(), **arrays)


def run(gearset, data, basis, directory, **kw):
    """Log data once; return (seconds in log_block, seconds until close, bytes)."""
    path = Path(directory) / 'bench.rrd'
    logger = RerunLogger(basis=basis, path=path, gearset=gearset, **kw)
    t0 = time.perf_counter()
    logger.log_block(data)
    t1 = time.perf_counter()
    logger.close()
    t2 = time.perf_counter()
    return t1 - t0, t2 - t0, path.stat().st_size, logger.mesh_updates


def main():
    """Print the figures and the final `bench_viewer:` line."""
    gearset = load_gearset(default_gearset_path())
    basis = None
    if len(sys.argv) > 1:
        from gear_twin.fe.basis import load_basis
        basis = load_basis(sys.argv[1])
    n = 1_000_000
    data = block(gearset, n)
    with tempfile.TemporaryDirectory() as tmp:
        call, total, size, updates = run(gearset, data, basis, tmp)
        print(f'full rate : {n} samples x {len(SERIES)} series, {updates} mesh updates'
              f' (V={0 if basis is None else len(basis.surface_vertices)}):'
              f' log_block {call:.2f} s, to close {total:.2f} s, {size / 1e6:.0f} MB')
        dcall, dtotal, dsize, _ = run(gearset, data, basis, tmp, max_series_hz=5000.0)
        print(f'decimated : max_series_hz=5000: log_block {dcall:.2f} s, to close'
              f' {dtotal:.2f} s, {dsize / 1e6:.0f} MB')
        m = 5000
        rec = rr.RecordingStream('peer')
        rec.set_sinks(rr.FileSink(str(Path(tmp) / 'peer.rrd')))
        t0 = time.perf_counter()
        for i in range(m):
            rec.set_time('stamp', duration=float(data.t[i]))
            for s in SERIES:
                rec.log(s.entity, rr.Scalars(float(getattr(data, s.field)[i])))
        rec.flush()
        peer = m / (time.perf_counter() - t0)
    rate = n / total
    print(f'per-sample rr.log peer: {peer:.0f} samples/s')
    print(f'bench_viewer: samples_per_s={rate:.3g} blocking_samples_per_s={n / call:.3g}'
          f' decimated_samples_per_s={n / dtotal:.3g} per_sample_log_per_s={peer:.3g}'
          f' ratio={rate / peer:.0f} realtime_factor={rate / 50e3:.1f}'
          f' mb_per_1e6={size / 1e6:.0f}')


if __name__ == '__main__':
    main()
