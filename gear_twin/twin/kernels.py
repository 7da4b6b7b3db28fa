"""
The compiled (numba) kernels of the twin: compile them ahead of time, and say whether they are.

numba compiles every kernel on its first call and caches the machine code on disk (beside the
sources, or under ``NUMBA_CACHE_DIR``). On an empty cache that is tens of seconds of JIT
compilation (:data:`TYPICAL_COLD_S`, measured on the project's 2-core machine), so ``make
setup`` runs :func:`warm_up` once (``gear_twin_node --compile-only``) and the node reports
where it stands instead of silently stalling. No ROS imports.
"""

import os
import time

import numpy as np

#: Cold-cache compile time of :func:`warm_up` on the project's 2-core machine (s), for the
#: start-up message (bench/node.py measures it: ``cold_start_s``; :func:`compile_all` into an
#: empty cache took 60.1-74.8 s on 2026-12-18 at load ~1, 51.1-56.8 s before the
#: single-stiffness kernel's full-step path).
TYPICAL_COLD_S = 60.0


#: The kernels' entry points (module, function): the others are inlined into them.
ENTRY_POINTS = (('model.dynamics', '_kernel'), ('twin.twin', '_advance_windows'),
                ('twin.twin', '_check_block'), ('twin.inputs', '_resample2'),
                ('twin.windows', '_window_table'), ('model.fatigue', '_feed'),
                ('model.stress', '_estimate'), ('model.pair_kernel', 'pair_kernel'),
                ('model.pair_stress', '_estimate_pairs'), ('twin.pair_windows', '_pair_windows'))


def cache_state():
    """
    Return (cached, total): how many of the kernel entry points have a cache index on disk.

    ``cached < total`` means that some kernel compiles at its first call (a cold start).
    Reads numba's cache locations (a private attribute): if that fails, (0, 0).
    """
    import importlib
    cached = total = 0
    for mod, name in ENTRY_POINTS:
        try:
            d = getattr(importlib.import_module('gear_twin.' + mod), name)
            path = d._cache._cache_file._index_path
        except (AttributeError, ImportError):
            continue        # renamed or not compiled with cache=True: not counted
        total += 1
        cached += bool(os.path.exists(path))
    return cached, total


def cache_dir():
    """Return where numba caches the kernels (NUMBA_CACHE_DIR or beside the sources)."""
    return os.environ.get('NUMBA_CACHE_DIR') or os.path.join(
        os.path.dirname(os.path.dirname(__file__)), '*', '__pycache__')


def warm_up(core, torque, speed, steps=64, window=None, slow_path=True):
    """
    Run the compiled paths of a twin core once on a constant block, then reset the core.

    core: a gear_twin.twin.twin.Twin (or a core with ``advance`` and optionally
    ``advance_windows``); torque (N m), speed (rad/s): the constant input. slow_path: also
    ``advance`` + ``window_values`` (what the rerun viewer and replay run) besides
    ``advance_windows`` (the node's path); always when the core has no ``advance_windows``. The
    node's path already compiles all but two small kernels of the slow one (measured: 1.3 s of
    ~140 s, cold, load 14). Loads the kernels from the cache or compiles them. Return the seconds.
    """
    from gear_twin.twin.inputs import warm_up as warm_up_inputs
    from gear_twin.twin.windows import window_values
    start = time.perf_counter()
    warm_up_inputs()
    tq, sp = np.full(steps, float(torque)), np.full(steps, float(speed))
    fast = callable(getattr(core, 'advance_windows', None))
    if fast:
        core.advance_windows(tq, sp, window or steps)
    if slow_path or not fast:
        window_values(core.advance(tq, sp), 1)
    core.reset()
    return time.perf_counter() - start


def compile_all(gearset=None, basis=None):
    """
    Compile (or load) the kernels of the node and replay for a gear set; return seconds.

    Without a basis the twin runs without body modes; a small synthetic modal set is also run so
    the modal paths are compiled too (the kernels are typed by array dtype and rank, not by size,
    so any gear set and basis reuses them).
    """
    from gear_twin.model.params import load_gearset
    from gear_twin.model.resources import default_gearset_path
    from gear_twin.twin.twin import Twin
    start = time.perf_counter()
    gs = gearset if gearset is not None else load_gearset(default_gearset_path())
    r = gs.rating
    warm_up(Twin(gs, basis), r.torque, r.speed)
    # The loaded-tooth-contact model (ltca) and the single-stiffness models run different
    # kernels: compile both, so switching stiffness_model never means a cold start.
    other = 'square_wave' if gs.model.stiffness_model == 'ltca' else 'ltca'
    warm_up(Twin(gs.with_model(stiffness_model=other), basis), r.torque, r.speed)
    return time.perf_counter() - start
