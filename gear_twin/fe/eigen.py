"""
Sparse factorisations and the shift-invert eigen solve (K - w^2 M) q = 0.

Two interchangeable factorisations of a symmetric sparse matrix A:
- 'pardiso': Intel MKL PARDISO through pypardiso's ctypes binding, factorised once as a
  symmetric matrix (upper triangle, Cholesky for positive definite A); solves call the
  back-substitution phase directly, without pypardiso's per-call matrix hashing.
- 'scipy': SuperLU (scipy.sparse.linalg.splu), always available, slower on 3D meshes.
The eigen solve is ARPACK (scipy eigsh) in shift-invert mode with the factorisation of
K - sigma M as OPinv; modes are mass-normalised.
"""

from dataclasses import dataclass
import functools
import math
import os
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

SOLVERS = ('pardiso', 'scipy')


class FactorisationError(RuntimeError):
    """A factorisation failed (singular or indefinite matrix where it must not be)."""


@functools.lru_cache(maxsize=1)
def _mkl():
    """
    Return the MKL library and PARDISO entry point, looked up once (None without MKL).

    pypardiso's PyPardisoSolver searches the file system for libmkl_rt on every construction
    (a recursive glob of the environment: about 1.7 s each at the paper scale's many small
    factorisations); its ctypes function is taken once and reused by every factorisation.
    """
    try:
        import pypardiso
        solver = pypardiso.PyPardisoSolver()
    except (ImportError, OSError):
        return None
    return solver.libmkl, solver._mkl_pardiso, solver._pt_type


def pardiso_available():
    """Return True when pypardiso and its MKL library load."""
    return _mkl() is not None


def idle_threads(load=None, cores=None):
    """
    Return the MKL threads worth using now: the cores the load average leaves idle.

    cores: the cores this process may run on (os.sched_getaffinity); load: the 1-minute load
    average (os.getloadavg), of which one job may be this process itself (its own imports and
    meshing just before): threads = floor(cores - max(0, load - 1) + 0.5), clipped to
    1 .. cores. Measured at the paper scale (bench/modal.py, 2 cores): 2 threads take the
    cyclic precompute from 36.9 s to 29.7 s on an idle machine (load 0.7), while a 16k-dof
    complex factorisation took 1.94 s on 2 threads against 0.96 s on 1 with the other core
    busy (load ~4): hence the load test.
    """
    if cores is None:
        try:
            cores = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            cores = os.cpu_count() or 1
    if load is None:
        try:
            load = os.getloadavg()[0]
        except (AttributeError, OSError):
            load = float(cores)
    want = math.floor(cores - max(0.0, load - 1.0) + 0.5)
    return max(1, min(int(cores), int(want)))


def resolve_threads(threads):
    """Return threads as an int: 'auto' -> idle_threads(), else an int >= 1 (ValueError)."""
    if threads == 'auto':
        return idle_threads()
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ValueError(f'threads = {threads!r}: allowed "auto" or an integer >= 1'
                         ' (MKL threads of the factorisations)')
    return int(threads)


class mkl_threads:
    """
    Limit MKL (PARDISO) to n threads in this thread while the block runs (no-op without MKL).

    Many small factorisations (the cyclic sectors' harmonics, 10-30k dofs) run faster on one
    thread on a shared 2-core machine: measured 0.96 s against 1.94 s for a 16k-dof complex
    factorisation, 0.037 s against 0.135 s per back-substitution (load ~4).
    """

    def __init__(self, n):
        self.n = int(n)
        self._old = None

    def __enter__(self):
        lib = _mkl()
        if lib is not None and hasattr(lib[0], 'MKL_Set_Num_Threads_Local'):
            self._old = lib[0].MKL_Set_Num_Threads_Local(self.n)
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            _mkl()[0].MKL_Set_Num_Threads_Local(self._old)
        return False


class _PardisoFactor:
    """
    PARDISO factorisation of a symmetric (real) or Hermitian (complex) CSR matrix.

    Kept until free(). The symbolic analysis (METIS ordering) is done once; refactor(a) with a
    matrix of the same sparsity pattern redoes only the numeric factorisation (the cyclic
    harmonics share one pattern). inertia() gives the counts of positive and negative
    eigenvalues of an indefinite factorisation (Sylvester's law of inertia).
    """

    def __init__(self, a, positive_definite):
        lib = _mkl()
        if lib is None:
            raise FactorisationError('MKL PARDISO not available')
        _, self._func, self._pt_type = lib
        self.complex = np.iscomplexobj(a.data)
        upper = self._upper(a)
        if np.any(np.diff(upper.indptr) == 0):
            raise FactorisationError('matrix has empty rows (unconstrained dofs?)')
        if self.complex:
            self.mtype = 4 if positive_definite else -4     # Hermitian pd / indefinite
        else:
            self.mtype = 2 if positive_definite else -2
        self._pt = np.zeros(64, dtype=self._pt_type[1])
        self._perm = np.zeros(0, dtype=np.int32)
        # Non-default iparm: METIS nested dissection, no iterative refinement (the default
        # two refinement steps per solve made back-substitution 4x slower, for residuals that
        # are already ~1e-10), report nnz(L).
        iparm = np.zeros(64, dtype=np.int32)
        iparm[0], iparm[1], iparm[7], iparm[9], iparm[17] = 1, 2, 0, 8, -1
        self.iparm = iparm
        self._a = upper
        self._ia = (upper.indptr + 1).astype(np.int32)
        self._ja = (upper.indices + 1).astype(np.int32)
        self.n = a.shape[0]
        self._call(12, np.zeros((self.n, 1)))
        self.factor_nnz = int(iparm[17])

    def _upper(self, a):
        upper = sp.triu(sp.csr_matrix(a), format='csr')
        upper.sort_indices()
        upper.sum_duplicates()
        upper.data = np.ascontiguousarray(upper.data, dtype=complex if self.complex else float)
        return upper

    def refactor(self, a, upper=None):
        """
        Numeric factorisation of a (same sparsity pattern as the first matrix).

        upper: the data of a's upper triangle in the analysed pattern's order, when the caller
        has it (``cyclic.HarmonicMatrices.upper``): skips the triu and sort of a.
        """
        if upper is not None:
            if upper.shape != self._a.data.shape:
                raise ValueError(f'refactor: {upper.size} upper-triangle entries, the analysed'
                                 f' pattern has {self._a.data.size}')
            dtype = complex if self.complex else float
            self._a = sp.csr_matrix((np.ascontiguousarray(upper, dtype=dtype), self._a.indices,
                                     self._a.indptr), shape=self._a.shape)
            self._call(22, np.zeros((self.n, 1)))
            return
        upper = self._upper(a)
        if upper.nnz != self._a.nnz or not (np.array_equal(upper.indptr, self._a.indptr)
                                            and np.array_equal(upper.indices,
                                                               self._a.indices)):
            raise ValueError('refactor: the sparsity pattern differs from the analysed one')
        self._a = upper
        self._call(22, np.zeros((self.n, 1)))

    def inertia(self):
        """Return (positive, negative) eigenvalue counts of the factorised matrix."""
        return int(self.iparm[21]), int(self.iparm[22])

    def _call(self, phase, b):
        import ctypes
        dtype = np.complex128 if self.complex else np.float64
        b = np.asfortranarray(b, dtype=dtype)
        x = np.zeros_like(b)
        err = ctypes.c_int32(0)
        i32 = ctypes.POINTER(ctypes.c_int32)
        vp = ctypes.c_void_p
        self._func(self._pt.ctypes.data_as(ctypes.POINTER(self._pt_type[0])),
                   ctypes.byref(ctypes.c_int32(1)), ctypes.byref(ctypes.c_int32(1)),
                   ctypes.byref(ctypes.c_int32(self.mtype)), ctypes.byref(ctypes.c_int32(phase)),
                   ctypes.byref(ctypes.c_int32(self.n)), self._a.data.ctypes.data_as(vp),
                   self._ia.ctypes.data_as(i32), self._ja.ctypes.data_as(i32),
                   self._perm.ctypes.data_as(i32),
                   ctypes.byref(ctypes.c_int32(b.shape[1] if b.ndim == 2 else 1)),
                   self.iparm.ctypes.data_as(i32), ctypes.byref(ctypes.c_int32(0)),
                   b.ctypes.data_as(vp), x.ctypes.data_as(vp), ctypes.byref(err))
        if err.value != 0:
            hint = {-4: 'zero pivot (singular matrix)', -2: 'out of memory',
                    -3: 'reordering problem'}.get(err.value, 'see the MKL PARDISO manual')
            raise FactorisationError(f'PARDISO error {err.value}: {hint}')
        return x

    def solve(self, b):
        """Solve A x = b for b (n,) or (n, m)."""
        b = np.asarray(b)
        if not self.complex and np.iscomplexobj(b):
            return self.solve(b.real) + 1j * self.solve(b.imag)
        x = self._call(33, b.reshape(self.n, -1))
        return x.reshape(b.shape)

    def free(self):
        """Release PARDISO's memory."""
        self._call(-1, np.zeros((self.n, 1)))


class _SuperLUFactor:
    """SuperLU factorisation (scipy), the always-available fallback."""

    def __init__(self, a):
        try:
            self._lu = sla.splu(a.tocsc(), permc_spec='MMD_AT_PLUS_A',
                                options={'SymmetricMode': True})
        except RuntimeError as exc:
            raise FactorisationError(f'SuperLU: {exc}') from None
        self.n = a.shape[0]

    def solve(self, b):
        """Solve A x = b for b (n,) or (n, m) (complex b or A: complex x)."""
        b = np.asarray(b)
        if np.iscomplexobj(b) and self._lu.U.dtype.kind != 'c':
            return self._lu.solve(np.ascontiguousarray(b.real)) + \
                1j * self._lu.solve(np.ascontiguousarray(b.imag))
        return self._lu.solve(b.astype(self._lu.U.dtype, copy=False))

    def free(self):
        """Drop the factors."""
        self._lu = None


def factorise(a, solver='pardiso', positive_definite=True):
    """
    Factorise the symmetric sparse matrix a with 'pardiso' or 'scipy' (SuperLU).

    Returns an object with solve(b) and free(). 'pardiso' falls back to SuperLU only if the
    MKL library cannot be loaded; a numerical failure is raised as FactorisationError.
    """
    if solver not in SOLVERS:
        raise ValueError(f'solver {solver!r}: allowed {", ".join(SOLVERS)}')
    a = sp.csr_matrix(a)
    if solver == 'pardiso' and pardiso_available():
        return _PardisoFactor(a, positive_definite)
    return _SuperLUFactor(a)


@dataclass(frozen=True)
class ModalResult:
    """Eigenpairs of (K - w^2 M) q = 0: mass-normalised shapes on the matrices' dofs."""

    omega2: np.ndarray           # (k,) eigenvalues w^2 (rad^2/s^2), ascending
    shapes: np.ndarray           # (ndof, k) mass-normalised modes
    residual_mass: float         # max |Phi^T M Phi - I|
    residual_stiffness: float    # max |Phi^T K Phi - diag(w^2)| / w^2 (scaled per column)
    residual_equation: float     # max ||K phi - w^2 M phi|| / ||K phi||
    solver: str
    seconds_factorise: float
    seconds_solve: float

    @property
    def frequencies_hz(self):
        """Natural frequencies (Hz); negative round-off eigenvalues give 0."""
        return np.sqrt(np.clip(self.omega2, 0.0, None)) / (2.0 * np.pi)


def orthogonality_residuals(k, m, phi, omega2, floor=None):
    """
    Return the paper's eq. 12 residuals of the modes phi (ndof, k).

    (max |Phi^T M Phi - I|, max |Phi^T K Phi - diag(w^2)| / max(w_j^2, floor), max relative
    equation residual). floor defaults to 1e-6 of the largest w^2 (rigid modes have w^2 ~ 0).
    """
    kp, mp = k @ phi, m @ phi
    ph = phi.conj().T
    gm = ph @ mp
    gk = ph @ kp
    if floor is None:
        floor = 1e-6 * max(float(np.max(np.abs(omega2))), 1e-300)
    scale = np.maximum(np.abs(omega2), floor)
    r_m = float(np.max(np.abs(gm - np.eye(len(omega2)))))
    r_k = float(np.max(np.abs(gk - np.diag(omega2)) / np.sqrt(scale[:, None] * scale[None, :])))
    res = kp - mp * omega2[None, :]
    denom = np.maximum(np.linalg.norm(kp, axis=0), floor * np.linalg.norm(mp, axis=0))
    r_e = float(np.max(np.linalg.norm(res, axis=0) / denom))
    return r_m, r_k, r_e


class single_threaded_openblas:
    """
    Limit OpenBLAS to one thread while ARPACK iterates (no-op without threadpoolctl).

    ARPACK's reorthogonalisation is BLAS-2 on tall, thin blocks (memory bound): on 2 shared
    cores OpenBLAS threads only spin against the PARDISO (MKL) solves, measured 4x slower.
    The same holds for the block Lanczos of the cyclic harmonics: its small eigh and
    Gram-Schmidt products took 8x longer with 2 OpenBLAS threads at load 7 (6.1 s against
    0.73 s for 10 modes of a 6.5k-dof harmonic).
    """

    def __enter__(self):
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:
            self._ctx = None
            return self
        self._ctx = ThreadpoolController().select(internal_api='openblas').limit(limits=1)
        return self

    def __exit__(self, *exc):
        if self._ctx is not None:
            self._ctx.restore_original_limits()
        return False


def _m_orthonormalise(x, m, mx=None):
    """
    Return an M-orthonormal basis of the columns of x (rank-revealing, via eigh) and M times it.

    mx: M @ x when already known (saves the sparse product).
    """
    mx = m @ x if mx is None else mx
    g = x.conj().T @ mx
    g = 0.5 * (g + g.conj().T)
    w, v = np.linalg.eigh(g)
    keep = w > 1e-12 * w.max()
    tr = v[:, keep] / np.sqrt(w[keep])
    return x @ tr, mx @ tr


def block_krylov_modes(k, m, n_modes, solve, tol=1e-12, block=None, max_blocks=40,
                       seed=12345, cut=None, cut_tol=1e-8, far=2.0, far_tol=1e-4, start=None,
                       out=None):
    """
    Lowest modes of (K - w^2 M) phi = 0 by block shift-invert Lanczos with Rayleigh-Ritz.

    k is the (shifted) stiffness K - shift M, solve its factorisation; real symmetric or complex
    Hermitian K and M. The subspace grows by one block solve(M X) per step (multiple
    right-hand sides: a sparse direct back-substitution costs little more for 20 vectors than
    for one, being bound by reading the factor), fully M-reorthogonalised (classical
    Gram-Schmidt twice, against the stored M B so that each step needs one sparse product
    with M). The projected operator T = B^H M K^-1 M B comes from the same solves; its largest
    Ritz values are 1 / w^2. The iteration stops when the n_modes Ritz values change by less
    than tol (relative) between steps; the Ritz vectors then get one more inverse-iteration
    step (one block solve, which removes the high-frequency round-off that dominates
    ||K phi - w^2 M phi||) and a final Rayleigh-Ritz on that block.

    cut (rad^2/s^2, optional): only the modes with w^2 <= cut are wanted (at most n_modes);
    the iteration then stops once those Ritz values have converged to tol and the next one
    (the first above the cut, which bounds what is left out) to cut_tol, or to far_tol when
    its value is above far x cut (it only has to show that nothing lies below the cut: the
    Ritz values of K^-1 M approach 1 / w^2 from below, so w^2 only falls as the iteration goes
    on, and a value twice the cut that changes by 1e-4 per step is not about to halve).
    start (n, j), optional: the first j start vectors (e.g. the lowest modes of the previous
    harmonic, same dofs), the rest of the block random. out (dict, optional): gets 'ritz', the
    converged Ritz vectors including the probe one (a start for the next harmonic). Returns
    (w^2 (j,), phi (n, j)), phi M-orthonormal, j = n_modes (fewer, possibly 0, with a cut).
    """
    n = k.shape[0]
    b = int(block or min(max(n_modes, 8), 24))
    rng = np.random.default_rng(seed)
    cplx = np.iscomplexobj(k.data) or np.iscomplexobj(m.data)
    rand = rng.standard_normal((n, b))
    if cplx:
        rand = rand + 1j * rng.standard_normal((n, b))
    if start is not None and np.asarray(start).size:
        given = np.asarray(start).reshape(n, -1)[:, :b]
        rand[:, :given.shape[1]] = given * (np.linalg.norm(rand[:, 0])
                                            / np.linalg.norm(given, axis=0))
    x = solve(m @ rand)
    basis = np.empty((n, 0), dtype=complex if cplx else float)
    mbasis = basis.copy()
    t = np.zeros((0, 0), dtype=basis.dtype)
    old = None
    first = n_modes + b if cut is None else b
    for _ in range(max_blocks):
        for _pass in range(2):
            if basis.shape[1]:
                x = x - basis @ (mbasis.conj().T @ x)
        x, mx = _m_orthonormalise(x, m)
        if x.shape[1] == 0:
            break
        basis = np.hstack([basis, x])
        mbasis = np.hstack([mbasis, mx])
        w_new = solve(mx)                                     # K^-1 M x
        col = mbasis.conj().T @ w_new                         # (D, b) = B^H M K^-1 M x
        d, nb = basis.shape[1], x.shape[1]
        grown = np.zeros((d, d), dtype=basis.dtype)
        grown[:d - nb, :d - nb] = t
        grown[:, d - nb:] = col
        grown[d - nb:, :] = col.conj().T
        t = grown
        if d >= first:
            theta, y = np.linalg.eigh(0.5 * (t + t.conj().T))
            theta, y = theta[::-1], y[:, ::-1]
            if cut is None:
                n_want, n_conv = n_modes, n_modes
                tols = np.full(n_conv, tol)
            else:
                below = int(np.sum(1.0 / theta[:n_modes] <= cut))
                n_want, n_conv = below, min(n_modes, below + 1)
                probe = np.where(1.0 / theta[:n_conv] > far * cut, far_tol, cut_tol)
                tols = np.where(np.arange(n_conv) < below, tol, probe)
            if n_conv + b // 2 <= d and old is not None and old.size >= n_conv and np.all(
                    np.abs(theta[:n_conv] - old[:n_conv]) <= tols * np.abs(theta[:n_conv])):
                if out is not None:
                    out['ritz'] = basis @ y[:, :max(n_conv, 1)]
                if n_want == 0:
                    return np.zeros(0), np.zeros((n, 0), dtype=basis.dtype)
                y = y[:, :n_conv + b // 2]
                z, _ = _m_orthonormalise(solve(m @ (basis @ y)), m)       # purify
                z, _ = _m_orthonormalise(z, m)
                kz = z.conj().T @ (k @ z)
                w, v = np.linalg.eigh(0.5 * (kz + kz.conj().T))
                if cut is not None:
                    n_want = min(n_modes, int(np.sum(w[:n_conv] <= cut)))
                return w[:n_want], z @ v[:, :n_want]
            old = theta
        x = w_new
    raise RuntimeError(f'block Lanczos: Ritz values not converged after {basis.shape[1]}'
                       ' vectors')


def modes(k, m, n_modes, solver='pardiso', shift=0.0, tol=1e-10, progress=None, factor=None,
          method='arpack'):
    """
    Compute the n_modes lowest modes of (K - w^2 M) q = 0 by shift-invert about shift (rad^2/s^2).

    shift must lie below the first eigenvalue so that K - shift M is positive definite; use a
    small negative shift for a free (unconstrained) body. progress(stage) is called with
    'factorise' and 'solve' as they start. factor: an existing factorise() result of
    K - shift M to reuse (it is not freed); otherwise one is made and freed. method: 'arpack'
    (scipy eigsh, shift-invert mode, OPinv = the factorisation; tol on the Ritz values) or
    'block' (block_krylov_modes; tol on the Ritz-value changes, at most 1e-12). Returns a
    ModalResult.
    """
    if n_modes < 1:
        raise ValueError(f'n_modes = {n_modes!r}: must be >= 1')
    ndof = k.shape[0]
    if n_modes >= ndof - 1:
        raise ValueError(f'n_modes = {n_modes}: must be below the number of free dofs - 1'
                         f' ({ndof - 1})')
    k = sp.csr_matrix(k)
    m = sp.csr_matrix(m)
    if progress:
        progress('factorise')
    t0 = time.perf_counter()
    fac = factor if factor is not None else factorise((k - shift * m).tocsr(), solver,
                                                      positive_definite=shift <= 0.0)
    t1 = time.perf_counter()
    if progress:
        progress('solve')
    if method == 'block':
        ks = (k - shift * m).tocsr() if shift else k
        w, phi = block_krylov_modes(ks, m, n_modes, fac.solve, tol=min(tol, 1e-12))
        w = w + shift
    elif method == 'arpack':
        op = sla.LinearOperator((ndof, ndof), matvec=fac.solve, matmat=fac.solve,
                                dtype=np.float64)
        ncv = min(ndof - 1, max(2 * n_modes + 1, n_modes + 20))
        v0 = np.random.default_rng(12345).standard_normal(ndof)
        with single_threaded_openblas():
            w, phi = sla.eigsh(k, k=n_modes, M=m, sigma=shift, which='LM', OPinv=op, tol=tol,
                               ncv=ncv, v0=v0)
    else:
        raise ValueError(f'method {method!r}: allowed arpack, block')
    t2 = time.perf_counter()
    if factor is None:
        fac.free()
    order = np.argsort(w)
    w, phi = w[order], phi[:, order]
    phi = phi / np.sqrt(np.einsum('ij,ij->j', phi, m @ phi))[None, :]
    big = np.argmax(np.abs(phi), axis=0)                 # deterministic sign: largest entry > 0
    phi *= np.sign(phi[big, np.arange(phi.shape[1])])[None, :]
    r_m, r_k, r_e = orthogonality_residuals(k, m, phi, w)
    used = 'pardiso' if isinstance(fac, _PardisoFactor) else 'scipy'
    return ModalResult(omega2=w, shapes=phi, residual_mass=r_m, residual_stiffness=r_k,
                       residual_equation=r_e, solver=used, seconds_factorise=t1 - t0,
                       seconds_solve=t2 - t1)
