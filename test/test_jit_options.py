"""jit_options.NoAliasCompiler: the kernels' array arguments reach LLVM marked noalias."""

from gear_twin.model.jit_options import FASTMATH, NoAliasCompiler
import numba
import numpy as np


def _scale(a, b):
    for i in range(a.size):
        a[i] = 2.0 * b[i]


def _define_lines(dispatcher):
    """Return the `define` lines of the compiled function (not numba's Python wrappers)."""
    ir = dispatcher.inspect_llvm(dispatcher.signatures[0])
    return [ln for ln in ir.splitlines()
            if ln.startswith('define') and '_scale' in ln and 'cpython' not in ln
            and 'cfunc' not in ln]


def test_noalias_compiler_marks_every_array_pointer():
    # If a numba upgrade dropped Flags.noalias (or renamed the pipeline), the kernels would
    # silently get their runtime overlap checks back (~10-15 % slower, bench/dynamics.py).
    plain = numba.njit(fastmath=FASTMATH, _nrt=False)(_scale)
    marked = numba.njit(fastmath=FASTMATH, _nrt=False, pipeline_class=NoAliasCompiler)(_scale)
    a, b = np.zeros(5), np.arange(5.0)
    plain(a, b)
    c = np.zeros(5)
    marked(c, b)
    np.testing.assert_array_equal(a, 2.0 * b)
    np.testing.assert_array_equal(c, a)
    (p,), (m,) = _define_lines(plain), _define_lines(marked)
    # numba marks its own return and exception pointers noalias in both; the marked function
    # adds every pointer of the two arrays (meminfo, parent, data).
    assert m.count('noalias') >= p.count('noalias') + 6, (p, m)
    assert p.count('noalias') <= 2, p
