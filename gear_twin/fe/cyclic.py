"""
Cyclic-symmetry FE of a gear: one tooth sector per harmonic index instead of the whole ring.

A gear with an axisymmetric blank is z identical sectors (``gear_twin.fe.sector``). Its ring
displacement in copy j of the sector, written in that copy's rotated frame, is a sum of harmonics
u_j = (1/z) sum_k U_k e^{i k j alpha}, alpha = 2 pi / z, and each U_k lives on one sector with the
cyclic constraint between its cut faces

    U_right = e^{i k alpha} R(alpha) U_left        (R: rotation by alpha about the gear axis)

(the right face of copy j is the left face of copy j + 1). With the independent dofs V (interior,
left face; bore fixed) U = T_k V, T_k = T0 + e^{i k alpha} T1, and the sector matrices give the
Hermitian K_k = T_k^H K T_k = A0 + c A1 + conj(c) A1^T (c = e^{i k alpha}; A0 = T0^T K T0 +
T1^T K T1, A1 = T0^T K T1), the same for M. Harmonic k and z - k are complex conjugates, so
k = 0 .. floor(z/2) covers the ring. K_k is Hermitian positive definite with the bore fixed
(real symmetric for k = 0 and z/2) and is factorised as such (PARDISO mtype 4: one complex
factorisation of n_i dofs instead of a real one of 2 n_i, whose every eigenvalue would appear
twice); all harmonics share one sparsity pattern (``HarmonicMatrices``), so the symbolic
analysis is done once per gear. The modes come from a complex block shift-invert Lanczos.

Modes (``solve_gear_cyclic``): k = 0 and k = z/2 give single real modes; each other complex
mode V gives the degenerate pair of real standing waves Re(e^{i k j alpha} W) (cos) and
Im(e^{i k j alpha} W) (sin), W = e^{i theta} V. theta is chosen so that the cos wave carries the
most participation of the reference tooth over the contact positions (sum_s p_s^2, max when
2 theta = -arg sum_s c_s^2, c_s = V^T f_s) and the sin wave the least: the twin's view of the
pair. Ring mass normalisation: W scaled by sqrt(2 / z) (pair) or sqrt(1 / z) (single). The lowest
N over all k and both gears are kept, each labelled with its gear, nodal diameter k and wave.

Static unit loads on the reference tooth (copy 0) of the ring: F_k = f for every k (the load's
discrete Fourier transform), K_k U_k = T_k^H f with the same factorisation as the eigen solve of
k, and u_j = (1/z) [U_0 + sum_{0<k<z/2} 2 Re(e^{i k j alpha} U_k) + (-1)^j U_{z/2}]. This is
faster than the full-ring static solve: floor(z/2) + 1 sector factorisations of the
sector's dofs each cost a few per cent of one factorisation of the ring (3D fill grows faster
than linearly), and they are already made for the eigen solve.
"""

from dataclasses import dataclass
import math
import time

from gear_twin.fe import assembly, eigen
from gear_twin.fe import static as fs
from gear_twin.fe.sector import rotate_points, rotation_z
import numpy as np
import scipy.sparse as sp

WAVES = ('single', 'cos', 'sin')
PROBE_MARGIN = 1e-3     # modes up to this far above the cut are solved (converged) too


@dataclass(frozen=True)
class CyclicOperators:
    """The sector matrices split for the cyclic constraint (see the module docstring)."""

    sector: object               # SectorMesh
    independent: np.ndarray      # (n_i,) sector dof indices of V (free, not on the right face)
    t0: sp.csr_matrix            # (3 n_s, n_i) identity on V
    t1: sp.csr_matrix            # (3 n_s, n_i) right-face dofs from the left-face ones, R(alpha)
    k0: sp.csr_matrix            # A0 of K
    k1: sp.csr_matrix            # A1 of K
    m0: sp.csr_matrix
    m1: sp.csr_matrix
    mass: float                  # sector mass (kg)

    @property
    def n_independent(self):
        """Return the number of independent (complex) dofs of the sector."""
        return int(self.independent.size)

    def harmonics(self):
        """Return the harmonic indices k = 0 .. floor(z/2)."""
        return range(self.sector.teeth // 2 + 1)

    def is_real(self, k):
        """Return True for k = 0 and k = z/2 (real constraint, single modes)."""
        z = self.sector.teeth
        return k == 0 or 2 * k == z

    def expand(self, k, v):
        """Sector displacement U = T_k V (3 n_s, ...) complex from V (n_i, ...) complex."""
        c = np.exp(2j * math.pi * k / self.sector.teeth)
        return self.t0 @ v + c * (self.t1 @ v)

    def reduce(self, k, f):
        """Reduced load T_k^H f (n_i, ...) complex of a sector load f (3 n_s, ...)."""
        c = np.exp(2j * math.pi * k / self.sector.teeth)
        return self.t0.T @ f + np.conj(c) * (self.t1.T @ f)


def cyclic_operators(sector, material):
    """Assemble the sector's K, M (material an assembly.Elasticity) and split them; return them."""
    sm = sector.mesh
    n = sm.n_nodes
    k_s = assembly.stiffness_matrix(sm.nodes, sm.elements, material)
    m_s = assembly.mass_matrix(sm.nodes, sm.elements, material)
    fixed = np.zeros(n, dtype=bool)
    fixed[sm.node_sets[f'{sector.gear}_bore']] = True
    bad = fixed[sector.left] != fixed[sector.right]
    if np.any(bad):
        raise ValueError(f'sector of the {sector.gear}: {int(bad.sum())} cut-face node pairs'
                         ' with one node on the bore and the other not')
    on_right = np.zeros(n, dtype=bool)
    on_right[sector.right] = True
    node_ok = ~fixed & ~on_right
    dof_ok = np.repeat(node_ok, 3)
    independent = np.nonzero(dof_ok)[0]
    col = np.full(3 * n, -1, dtype=np.int64)
    col[independent] = np.arange(independent.size)
    t0 = sp.csr_matrix((np.ones(independent.size), (independent, np.arange(independent.size))),
                       shape=(3 * n, independent.size))
    rot = rotation_z(sector.angle)
    pairs = ~fixed[sector.left]
    lft, rgt = sector.left[pairs], sector.right[pairs]
    rows, cols, vals = [], [], []
    for a in range(3):
        for b in range(3):
            if rot[a, b] == 0.0:
                continue
            rows.append(3 * rgt + a)
            cols.append(col[3 * lft + b])
            vals.append(np.full(lft.size, rot[a, b]))
    t1 = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(3 * n, independent.size))
    if np.any(np.concatenate(cols) < 0):
        raise RuntimeError('cyclic constraint: a left-face dof is not independent')

    def split(a):
        at1 = a @ t1
        a0 = (t0.T @ (a @ t0) + t1.T @ at1).tocsr()
        a1 = (t0.T @ at1).tocsr()
        return a0, a1

    k0, k1 = split(k_s)
    m0, m1 = split(m_s)
    return CyclicOperators(sector=sector, independent=independent, t0=t0.tocsr(),
                           t1=t1.tocsr(), k0=k0, k1=k1, m0=m0, m1=m1,
                           mass=float(m_s.sum() / 3.0))


@dataclass(frozen=True)
class CyclicModes:
    """Kept modes of one gear's cyclic solve (the lowest over all harmonics)."""

    omega2: np.ndarray           # (n,) rad^2/s^2 ascending
    nodal_diameter: np.ndarray   # (n,) int harmonic index k
    wave: np.ndarray             # (n,) int8 index into WAVES
    sector_shapes: np.ndarray    # (n, 3 n_s) complex W: copy j carries Re(e^{ikj alpha} W)
    residual: np.ndarray         # (n,) max eq. 12 residual of its harmonic's solve

    @property
    def frequencies_hz(self):
        """Natural frequencies (Hz)."""
        return np.sqrt(np.clip(self.omega2, 0.0, None)) / (2.0 * np.pi)


@dataclass(frozen=True)
class GearCyclicResult:
    """Everything one gear's cyclic solve gives: modes and static unit-load harmonics."""

    operators: CyclicOperators
    modes: CyclicModes
    static_harmonics: np.ndarray   # (K, 3 n_s, S) complex U_k of the unit loads, k = 0..z//2
    seconds: dict
    solver: str
    residual_mass: float
    residual_stiffness: float
    residual_equation: float
    factor_dofs: int               # largest factorised system
    skipped_harmonics: tuple = ()  # harmonics whose lowest mode was above the kept ones

    def static_sectors(self, copies=None):
        """Return the static unit-load displacements (J, 3 n_s, S) in the frames of copies j."""
        z = self.operators.sector.teeth
        copies = np.arange(z) if copies is None else np.asarray(copies)
        ks = np.arange(self.static_harmonics.shape[0])
        w = np.where((ks == 0) | (2 * ks == z), 1.0, 2.0) / z
        e = np.exp(2j * np.pi * np.outer(copies, ks) / z) * w[None, :]    # (J, K)
        shp = self.static_harmonics.shape
        u = (e @ self.static_harmonics.reshape(shp[0], -1)).real
        return u.reshape((len(copies),) + shp[1:])


def _pair_phase(v, f):
    """Phase theta of the cos wave: max sum_s Re(e^{i theta} v^T f_s)^2."""
    c = v @ f if f is not None and f.size else np.zeros(1)
    q = np.sum(c * c)
    return -0.5 * np.angle(q) if abs(q) > 1e-300 else 0.0


class HarmonicMatrices:
    """
    K_k and M_k of every harmonic on one fixed sparsity pattern (the union of A0, A1, A1^T).

    ``stiffness(k)`` / ``mass(k)``: the (n_i, n_i) Hermitian CSR matrices A0 + c A1 + conj(c)
    A1^T, c = e^{i k alpha}, real for k = 0 and z/2, complex otherwise; every harmonic has the
    same pattern (no entry dropped where c cancels it), so one symbolic analysis serves all of
    them (``eigen._PardisoFactor.refactor``). The six parts are stored aligned to that pattern,
    so a harmonic is three vector operations (no scatter), and ``upper(a)`` gives the upper
    triangle's data in the order the analysed factorisation holds it (no triu and sort per
    harmonic: together 0.28 s of each paper-scale harmonic at load 6).
    """

    def __init__(self, ops):
        self.ops = ops
        n = ops.n_independent
        mats = (ops.k0, ops.k1, ops.k1.T.tocsr(), ops.m0, ops.m1, ops.m1.T.tocsr())
        union = abs(mats[0]) + abs(mats[1]) + abs(mats[2]) + abs(mats[3]) + abs(mats[4]) \
            + abs(mats[5])
        union = sp.csr_matrix(union)
        union.sum_duplicates()
        union.sort_indices()
        rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(union.indptr))
        lin = rows * n + union.indices
        self._indptr, self._indices = union.indptr.copy(), union.indices.copy()
        self._upper = union.indices >= rows
        self._parts = []
        for a in mats:
            a = sp.csr_matrix(a)
            a.sum_duplicates()
            a.sort_indices()
            r = np.repeat(np.arange(n, dtype=np.int64), np.diff(a.indptr))
            aligned = np.zeros(union.indices.size)
            aligned[np.searchsorted(lin, r * n + a.indices)] = a.data
            self._parts.append(aligned)
        self.n = n

    def _build(self, k, first):
        z = self.ops.sector.teeth
        c = np.exp(2j * math.pi * k / z)
        a0, a1, a1t = self._parts[first:first + 3]
        if self.ops.is_real(k):
            data = a0 + c.real * (a1 + a1t)
        else:
            data = a0 + c * a1 + np.conj(c) * a1t
        return sp.csr_matrix((data, self._indices, self._indptr), shape=(self.n, self.n))

    def upper(self, a):
        """Return the upper-triangle data of a harmonic's matrix a (CSR order of its triu)."""
        return a.data[self._upper]

    def stiffness(self, k):
        """Return K_k (CSR, fixed pattern)."""
        return self._build(k, 0)

    def mass(self, k):
        """Return M_k (CSR, fixed pattern)."""
        return self._build(k, 3)


def _sign_fix(w):
    """Multiply W by -1 if the largest |Re| entry of sector copy 0 is negative."""
    r = w.real
    i = int(np.argmax(np.abs(r)))
    return -w if r[i] < 0.0 else w


class _Factors:
    """One factorisation per harmonic class (real k = 0, z/2; complex): analysed once each."""

    def __init__(self, solver):
        self.solver = solver
        self.made = {}

    def factor(self, a, real, upper=None):
        if self.solver != 'pardiso':
            return eigen.factorise(a, 'scipy', positive_definite=True), True
        old = self.made.get(real)
        if old is None:
            self.made[real] = eigen.factorise(a, 'pardiso', positive_definite=True)
            return self.made[real], False
        old.refactor(a, upper=upper)
        return old, False

    def free(self):
        for f in self.made.values():
            f.free()
        self.made = {}


def solve_gear_cyclic(sector, material, n_modes, unit_loads=None, solver='auto',
                      method='block', ops=None, progress=None, threshold=np.inf,
                      prune=True, threads=1):
    """
    Cyclic modal and static solve of one gear's sector over k = 0 .. floor(z/2).

    Each harmonic k is solved in its Hermitian complex form (k = 0, z/2: real symmetric) with
    one PARDISO factorisation of K_k (complex Hermitian positive definite, mtype 4; the
    symbolic analysis shared by all harmonics of the gear) and a block shift-invert Lanczos
    (``eigen.block_krylov_modes``, complex Hermitian) for its modes: n_modes for k = 0, z/2,
    ceil(n_modes / 2) complex modes (each a degenerate pair of standing waves) otherwise.
    unit_loads: (3 n_s, S) sector load vectors on the reference tooth (or None): solved with
    the same factorisation. solver: 'pardiso' or 'auto' (PARDISO when MKL loads), 'scipy'
    (every harmonic gets its own SuperLU: the fallback without MKL). threshold: omega2
    (rad^2/s^2) above which no mode is wanted (e.g. the other gear's n-th mode). Every
    harmonic is factorised (the static loads need all of them); each harmonic's Lanczos keeps
    only the modes below the n-th lowest kept so far (times 1 + PROBE_MARGIN), and stops once
    those and the first mode above that cut have converged; a harmonic with none below is
    listed in skipped_harmonics (prune=False: every harmonic's want modes): exact, the cut
    only falls as modes are added. method: 'block' (the only one; kept for the call
    signature of the full-ring path). threads: MKL threads for the factorisations (1: many
    small factorisations on a shared machine). Returns a
    GearCyclicResult with the n_modes lowest modes (fewer if threshold cuts them).
    """
    t0 = time.perf_counter()
    ops = cyclic_operators(sector, material) if ops is None else ops
    z = sector.teeth
    hm = HarmonicMatrices(ops)
    t_assemble = time.perf_counter() - t0
    use = 'pardiso' if solver in ('auto', 'pardiso') and eigen.pardiso_available() else 'scipy'
    facs = _Factors(use)
    cand = []                                  # (omega2, k, wave, W, residual)
    statics = []
    t_fac = t_eig = t_stat = 0.0
    res_m = res_k = res_e = 0.0
    skipped = []
    n_pair = int(math.ceil(n_modes / 2))
    last = n_modes
    prev = None
    with eigen.mkl_threads(threads), eigen.single_threaded_openblas():
        try:
            for k in ops.harmonics():
                real = ops.is_real(k)
                kk, mm = hm.stiffness(k), hm.mass(k)
                want = min(n_modes if real else n_pair, kk.shape[0] - 2)
                ta = time.perf_counter()
                fac, own = facs.factor(kk, real, upper=hm.upper(kk))
                tb = time.perf_counter()
                cut = _nth(cand, n_modes, threshold) if prune else np.inf
                # the modes below the n-th lowest kept so far (the cut only falls as modes are
                # added), each converged to 1e-12, and the first one above the cut to 1e-8
                # (none below it: the harmonic's eigen solve is skipped)
                # block size: a little more than the previous harmonic kept (speed only)
                # start: the previous harmonic's converged Ritz vectors (the shapes change
                # little from k to k + 1; speed only)
                out = {}
                w2, phi = eigen.block_krylov_modes(
                    kk, mm, want, fac.solve, tol=1e-12, block=min(max(last + 2, 4), 12),
                    cut=cut * (1.0 + PROBE_MARGIN) if np.isfinite(cut) else None,
                    start=None if prev is None else (prev.real if real else prev), out=out)
                prev = out.get('ritz')
                last = w2.size
                if w2.size == 0:
                    skipped.append(k)
                else:
                    r_m, r_k, r_e = eigen.orthogonality_residuals(kk, mm, phi, w2)
                    res_m, res_k, res_e = max(res_m, r_m), max(res_k, r_k), max(res_e, r_e)
                    resid = max(r_m, r_k)
                    for i in range(w2.size):
                        u = ops.expand(k, phi[:, i].astype(complex))
                        if real:
                            w = _sign_fix(u * math.sqrt(1.0 / z))
                            cand.append((w2[i], k, 0, w, resid))
                            continue
                        th = _pair_phase(u, unit_loads)
                        wc = _sign_fix(np.exp(1j * th) * u * math.sqrt(2.0 / z))
                        cand.append((w2[i], k, 1, wc, resid))
                        cand.append((w2[i], k, 2, _sign_fix(-1j * wc), resid))
                tc = time.perf_counter()
                if unit_loads is not None:
                    rhs = ops.reduce(k, unit_loads)
                    x = fac.solve(np.ascontiguousarray(rhs.real)) if real else fac.solve(rhs)
                    statics.append(ops.expand(k, np.asarray(x, dtype=complex)))
                td = time.perf_counter()
                if own:
                    fac.free()
                t_fac += tb - ta
                t_eig += tc - tb
                t_stat += td - tc
                if progress:
                    progress(k)
        finally:
            facs.free()
    cand.sort(key=lambda c: (c[0], c[1], c[2]))
    keep = [c for c in cand[:n_modes] if c[0] <= threshold * (1.0 + 1e-9)]
    modes = CyclicModes(omega2=np.array([c[0] for c in keep]),
                        nodal_diameter=np.array([c[1] for c in keep], dtype=np.int64),
                        wave=np.array([c[2] for c in keep], dtype=np.int8),
                        sector_shapes=np.array([c[3] for c in keep]),
                        residual=np.array([c[4] for c in keep]))
    stat = np.array(statics) if statics else np.zeros((0, 3 * sector.mesh.n_nodes, 0), complex)
    return GearCyclicResult(operators=ops, modes=modes, static_harmonics=stat,
                            seconds={'assemble': round(t_assemble, 3),
                                     'factorise': round(t_fac, 3), 'eigen': round(t_eig, 3),
                                     'static': round(t_stat, 3)},
                            solver=use, residual_mass=res_m, residual_stiffness=res_k,
                            residual_equation=res_e, factor_dofs=ops.n_independent,
                            skipped_harmonics=tuple(skipped))


def _nth(cand, n, threshold):
    """Return the n-th lowest omega2 of the candidates, or threshold when lower (inf: none)."""
    if len(cand) < n:
        return threshold
    return min(threshold, sorted(c[0] for c in cand)[n - 1])


def expand_mode(result, i, ring_map, copies=None):
    """
    Full-ring displacement (n_ring, 3) in the global frame of kept mode i of a gear.

    ring_map: the RingMap of ``sector.ring_mesh`` (on demand: this is the mode-shape view's
    expansion; nothing of the kind is stored). copies: restrict to these ring copies (the other
    nodes are zero).
    """
    sector = result.operators.sector
    z, alpha = sector.teeth, sector.angle
    k = int(result.modes.nodal_diameter[i])
    w = result.modes.sector_shapes[i].reshape(-1, 3)
    out = np.zeros((ring_map.sector.size, 3))
    for j in (range(z) if copies is None else copies):
        loc = (np.exp(1j * k * j * alpha) * w).real
        out[ring_map.index[j]] = loc @ rotation_z(j * alpha).T
    return out


def counted_nodal_diameter(ring_shape, ring_map, z):
    """
    Nodal diameter of a full-ring shape (n_ring, 3) by counting sign changes around the ring.

    Takes the sector node and local-frame component with the largest amplitude around the ring,
    samples it in every copy and returns (number of circular sign changes) / 2 (the independent
    check of the harmonic labels).
    """
    alpha = 2.0 * math.pi / z
    n_s = ring_map.index.shape[1]
    loc = np.zeros((z, n_s, 3))
    for j in range(z):
        loc[j] = ring_shape[ring_map.index[j]] @ rotation_z(j * alpha)   # R^T u per row
    amp = np.sum(loc ** 2, axis=0)
    p, c = np.unravel_index(int(np.argmax(amp)), amp.shape)
    a = loc[:, p, c]
    sgn = np.sign(a)
    changes = int(np.sum(sgn != np.roll(sgn, -1)))
    return changes // 2


# ---------------------------------------------------------------------------------------------
# Post-processing of one gear on the sector: what the basis stores

def sector_unit_analysis(result, gearset, geom, material):
    """
    Compliance, cross compliance and root stresses (as static.unit_load_analysis) from the sector.

    Returns a dict with compliance (S,), cross (S,), root_node, root_point (3,), root_direction
    (3,), root_stress_unit (S,), root_principal_unit (S,) of this gear.
    """
    sector = result.operators.sector
    sm = sector.mesh
    g, name = sector.gear_index, sector.gear
    z, alpha = sector.teeth, sector.angle
    s_count = sm.s_grid.size
    b = (gearset.pinion if g == 0 else gearset.wheel).face_width
    pts = fs.probe_points(sm, geom, g, sector.centre, sector.tooth_angle, b)   # (2, S, nz, 3)
    nz = pts.shape[2]
    ok = np.isfinite(pts[..., 0])
    flat = pts[ok]
    # ring copy each probe point lies in, and its image in copy 0
    ang = np.arctan2(flat[:, 1] - sector.centre[1], flat[:, 0] - sector.centre[0])
    rel = np.angle(np.exp(1j * (ang - sector.tooth_angle)))
    copy = np.rint(rel / alpha).astype(np.int64)
    copies = np.unique(copy)
    u = result.static_sectors(copies % z)                        # (J, 3 n_s, S)
    which = np.broadcast_to(np.arange(s_count)[None, :, None], ok.shape)[ok]
    n3 = np.zeros((len(flat), 3))
    n3[:, :2] = np.broadcast_to(sm.contact_normal[g][None, :, None, :2], ok.shape + (2,))[ok]
    defl = np.zeros(len(flat))
    for jj, j in enumerate(copies):
        sel = np.nonzero(copy == j)[0]
        back = rotate_points(flat[sel], -j * alpha, sector.centre)
        pm = fs.probe_matrix(sm.nodes, sm.elements, back)
        val = (pm @ u[jj]).reshape(len(sel), 3, s_count)                    # local frame
        val = val[np.arange(len(sel)), :, which[sel]] @ rotation_z(j * alpha).T
        defl[sel] = -np.einsum('pi,pi->p', val, n3[sel])
    full = np.full(ok.shape, np.nan)
    full[ok] = defl
    wz = np.ones(nz)
    wz[[0, -1]] = 0.5
    wz /= wz.sum()
    fil = np.union1d(sm.node_sets.get(f'{name}_tooth000_fillet_drive', []),
                     sm.node_sets.get(f'{name}_tooth000_fillet_coast', [])).astype(np.int64)
    u0 = result.static_sectors([0])[0]
    sig = assembly.nodal_stress(sm.nodes, sm.elements, material, u0, fil)     # (k, 6, S)
    pr = assembly.max_principal(sig, axis=1)
    k_best, j_best = np.unravel_index(np.argmax(pr), pr.shape)
    direction = fs._principal_direction(sig[k_best, :, j_best])
    return {'compliance': full[0] @ wz, 'cross': full[1] @ wz, 'root_node': int(fil[k_best]),
            'root_point': sm.nodes[fil[k_best]].copy(), 'root_direction': direction,
            'root_stress_unit': fs._project(sig[k_best].T, direction),
            'root_principal_unit': pr[k_best]}


def _voigt_to_tensor(v):
    xx, yy, zz, yz, xz, xy = np.moveaxis(v, -1, 0)
    return np.stack([np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1),
                     np.stack([xz, yz, zz], -1)], -2)


def ring_surface_fields(result, ring, ring_map, material, want_vm=True):
    """
    Surface fields of the full ring from the sector solution.

    Returns (vertices (V,) ring node indices, mode shapes (n, V, 3) global frame, von Mises per
    unit load (S, V) or None). Nodal-averaged stresses at vertices shared by two copies (on the
    cut faces' edges) average the elements of both copies, as the full ring does.
    """
    sector = result.operators.sector
    sm = sector.mesh
    z, alpha = sector.teeth, sector.angle
    verts = np.unique(ring.surface_triangles)
    sec, loc = ring_map.sector[verts], ring_map.node[verts]
    nm = result.modes.nodal_diameter.size
    shapes = np.zeros((nm, verts.size, 3))
    for i in range(nm):
        k = int(result.modes.nodal_diameter[i])
        w = result.modes.sector_shapes[i].reshape(-1, 3)
        ph = np.exp(1j * k * alpha * sec)
        lu = (ph[:, None] * w[loc]).real
        c, s = np.cos(sec * alpha), np.sin(sec * alpha)
        shapes[i, :, 0] = c * lu[:, 0] - s * lu[:, 1]
        shapes[i, :, 1] = s * lu[:, 0] + c * lu[:, 1]
        shapes[i, :, 2] = lu[:, 2]
    if not want_vm or result.static_harmonics.size == 0:
        return verts, shapes, None
    s_count = result.static_harmonics.shape[2]
    sverts = np.unique(np.concatenate([np.unique(loc), sector.left]))
    u = result.static_sectors()                                     # (z, 3 n_s, S)
    uu = np.transpose(u, (1, 0, 2)).reshape(3 * sm.n_nodes, z * s_count)   # columns (j, s)
    op = assembly.nodal_stress_operator(sm.nodes, sm.elements, material, sverts)
    sig = (op @ uu).reshape(sverts.size, 6, z, s_count)
    count = np.bincount(sm.elements.ravel(), minlength=sm.n_nodes).astype(float)
    pos = np.full(sm.n_nodes, -1, dtype=np.int64)
    pos[sverts] = np.arange(sverts.size)
    stress = sig[pos[loc], :, sec, :]                               # (V, 6, S) local frame
    partner = np.full(sm.n_nodes, -1, dtype=np.int64)
    partner[sector.right] = sector.left
    shared = np.nonzero(partner[loc] >= 0)[0]
    if shared.size:
        rot = rotation_z(alpha)
        p_r, p_l = loc[shared], partner[loc[shared]]
        nxt = (sec[shared] + 1) % z
        a = _voigt_to_tensor(np.moveaxis(stress[shared], 1, -1))          # (h, S, 3, 3)
        bl = _voigt_to_tensor(np.moveaxis(sig[pos[p_l], :, nxt, :], 1, -1))
        bl = rot @ bl @ rot.T                                            # into copy j's frame
        cr, cl = count[p_r][:, None, None, None], count[p_l][:, None, None, None]
        t = (a * cr + bl * cl) / (cr + cl)
        stress[shared] = np.moveaxis(np.stack([t[..., 0, 0], t[..., 1, 1], t[..., 2, 2],
                                               t[..., 1, 2], t[..., 0, 2], t[..., 0, 1]], -1),
                                     -1, 1)
    vm = assembly.von_mises(stress, axis=1).T                        # (S, V)
    return verts, shapes, vm


# ---------------------------------------------------------------------------------------------
# CalculiX's own cyclic-symmetry modal analysis of the same sector (the independent check)

def write_ccx_cyclic_inp(sector, path, material, n_modes, nd_min=0, nd_max=None):
    """
    Write the sector as a CalculiX deck with ``*CYCLIC SYMMETRY MODEL``; return the path.

    The cut faces are node surfaces tied by ``*TIE, CYCLIC SYMMETRY`` (right face dependent,
    left face independent; bore nodes, fixed, are left out of both), the axis through the gear
    centre along z, the bore fixed;
    ``*FREQUENCY`` asks n_modes per nodal diameter, ``*SELECT CYCLIC SYMMETRY MODES`` the nodal
    diameters nd_min .. nd_max (default floor(z/2)). material: params.Material.
    """
    from dataclasses import replace
    from pathlib import Path

    from gear_twin.fe import export
    sm = sector.mesh
    bore = f'{sector.gear}_bore'
    keep = ~np.isin(sector.left, sm.node_sets[bore])     # fixed nodes: no cyclic MPC on them
    sets = dict(sm.node_sets, cyc_left=np.sort(sector.left[keep]),
                cyc_right=np.sort(sector.right[keep]))
    mesh = replace(sm, node_sets=sets)
    nd_max = sector.teeth // 2 if nd_max is None else nd_max
    path = export.write_inp(mesh, Path(path), material, n_modes=n_modes, fixed=[bore],
                            node_sets=[bore, 'cyc_left', 'cyc_right'], node_output=False)
    text = Path(path).read_text()
    cx, cy = sector.centre
    cards = ['*SURFACE, NAME=SLEFT, TYPE=NODE', 'CYC_LEFT',
             '*SURFACE, NAME=SRIGHT, TYPE=NODE', 'CYC_RIGHT',
             '*TIE, NAME=CYC, CYCLIC SYMMETRY', 'SRIGHT, SLEFT',
             f'*CYCLIC SYMMETRY MODEL, N={sector.teeth}, NGRAPH=1, TIE=CYC',
             f'{cx!r}, {cy!r}, 0., {cx!r}, {cy!r}, 1.', '*STEP']
    text = text.replace('*STEP\n', '\n'.join(cards) + '\n', 1)
    text = text.replace('*FREQUENCY\n' + f'{n_modes}\n',
                        '*FREQUENCY\n' + f'{n_modes}\n' + '*SELECT CYCLIC SYMMETRY MODES,'
                        f' NMIN={int(nd_min)}, NMAX={int(nd_max)}\n', 1)
    Path(path).write_text(text)
    return path


def read_ccx_cyclic_frequencies(dat_path):
    """
    Frequencies per nodal diameter of a CalculiX cyclic-symmetry run: {k: (n,) Hz ascending}.

    CalculiX solves the datum sector doubled (cos and sin parts), so each eigenvalue of a nodal
    diameter is listed twice; the list returned holds each once (for 0 < k < z/2 it stands for
    the pair of standing waves, for k = 0 and z/2 for one mode).
    """
    from pathlib import Path
    text = Path(dat_path).read_text()
    if 'E I G E N V A L U E   O U T P U T' not in text:
        raise ValueError(f'{dat_path}: no eigenvalue output (did ccx finish?)')
    found = {}
    for block in text.split('E I G E N V A L U E   O U T P U T')[1:]:
        for line in block.splitlines():
            parts = line.split()
            if len(parts) == 6 and parts[0].isdigit() and parts[1].isdigit():
                found.setdefault(int(parts[0]), []).append(float(parts[4]))
            elif parts and parts[0] in ('P', 'E'):
                break
    out = {}
    for k, f in found.items():
        f = np.sort(np.array(f))
        if f.size % 2:
            raise ValueError(f'{dat_path}: nodal diameter {k}: {f.size} eigenvalues, expected'
                             ' pairs')
        out[k] = f[0::2]
    return out


def ring_frequencies(per_diameter, teeth, n):
    """Return the n lowest ring frequencies (Hz) and their nodal diameters from {k: (m,) Hz}."""
    rows = []
    for k, f in per_diameter.items():
        mult = 1 if (k == 0 or 2 * k == teeth) else 2
        rows.extend((float(x), int(k)) for x in f for _ in range(mult))
    rows.sort()
    rows = rows[:n]
    return np.array([r[0] for r in rows]), np.array([r[1] for r in rows], dtype=np.int64)


def ccx_modes_needed(nodal_diameter):
    """*FREQUENCY count that gives CalculiX every kept mode: 2 x (highest rank within a k + 1)."""
    nd = np.asarray(nodal_diameter)
    rank = 0
    for k in np.unique(nd):
        # pairs count once in CalculiX's distinct list
        m = int(np.sum(nd == k))
        rank = max(rank, m if k == 0 else int(math.ceil(m / 2)))
    return 2 * (rank + 1)
