"""
Tooth stresses from the mesh force: FE root stress with modal correction, Hertz contact stress.

Root stress at the critical fillet point of the loaded tooth of gear g, pair j in contact at
path position s_j = (phi + j) p_b carrying the share w_j(phi) of the mesh force F (N):

    sigma_jg = w_j F u_g(s_j)  +  w_j [ sum_i psi_ig q_i  -  F sum_i psi_ig P_i(phi) / omega_i^2 ]

u_g(s) is the static FE unit-load solution (root_stress_unit of the basis: all modes, i.e. the
exact quasi-static stress), psi_ig the modal root stress (root_stress_modes), q_i the modal
coordinates that the dynamics integrate with the modal force P_i(phi) F, P_i(phi) =
sum_j w_j participation_i(s_j). The bracket is the mode-acceleration (static-correction) form:
only the dynamic excess q_i - P_i F / omega_i^2 of each kept mode is added to the complete
static solution, so a slowly varying load gives the static FE stress for any number of modes
and the truncation error falls as (Omega / omega_N)^2 with the highest mode kept. The dynamic
excess is computed at the root point of the reference tooth for the total mesh force and shared
between the pairs like the load (exact in single contact, where the root stress peaks).

Contact stress: Hertz line contact at each contact point, curvature radii = roll distances
T1Y, T2Y (involute), sigma_H = max_j sqrt(w_j F E* / (pi b R_j)).

The load shares w_j are the basis's FE shares at the gear set's rated load (recomputed from the
stored compliance when the basis was built at another rating: mesh_stiffness.basis_at_rated_load).

Without a basis the unit solutions are the ISO 6336-3 method B nominal stresses with the load
at each contact point (iso6336.root_stress_per_newton) and the pairs share the load equally in
double contact (the square-wave stiffness has equal pair stiffness); there are no body modes.

Everything is tabulated once over the mesh phase on two uniform grids that meet exactly at the
double -> single contact transition phi_c = eps_alpha - 1, so the per-sample estimate is one
compiled table look-up plus a (K, N) x (N, 2) product.
"""

from dataclasses import dataclass
import math

from gear_twin.model.geometry import pair_geometry
from gear_twin.model.iso6336 import root_stress_per_newton
from gear_twin.model.mesh_stiffness import basis_at_rated_load
import numba
import numpy as np

#: Table points per segment of the mesh cycle (double / single contact).
TABLE_POINTS = 1024
#: Columns of the phase table.
_COLUMNS = ('root_pinion_0', 'root_pinion_1', 'root_wheel_0', 'root_wheel_1', 'hertz',
            'static_modal_pinion', 'static_modal_wheel', 'share_0', 'share_1')


@dataclass(frozen=True, eq=False)
class StressTables:
    """Per-phase tables of the stress estimate (see the module docstring; SI units)."""

    phase_split: float          # phi_c = eps_alpha - 1
    n_a: int                    # table points in [0, phi_c]
    n_b: int                    # table points in [phi_c, 1]
    table: np.ndarray           # (n_a + n_b, 9) columns _COLUMNS, Pa per N or sqrt(Pa^2/N)
    modal_stress: np.ndarray    # (N, 2) psi_ig, Pa per unit modal coordinate
    frequencies: np.ndarray     # (N,) Hz of the kept modes
    source: str                 # 'fe' or 'iso'

    @property
    def n_modes(self):
        """Return the number of body modes in the estimate."""
        return self.modal_stress.shape[0]

    @property
    def phase(self):
        """Return the phase of each table row (-)."""
        return _table_phase(self.phase_split, self.n_a, self.n_b)


def _table_phase(split, n_a, n_b):
    """Phase nodes of the two segments, nudged inside their segment at phi_c."""
    eps = 1e-9
    a = np.linspace(0.0, max(split - eps, 0.0), n_a) if n_a else np.empty(0)
    b = np.linspace(min(split + eps, 1.0), 1.0, n_b)
    return np.concatenate([a, b])


def _pair_tables(gearset, geom, phase, share, unit_root, n_split):
    """Fill the root, Hertz and share columns for given shares (P, 2) and unit root (s)->(.,2)."""
    mat = gearset.material
    b = min(gearset.pinion.face_width, gearset.wheel.face_width)
    e_star = mat.youngs_modulus / (2.0 * (1.0 - mat.poisson_ratio ** 2))
    table = np.zeros((phase.size, len(_COLUMNS)))
    s = (phase[:, None] + np.arange(2.0)) * geom.base_pitch      # phase in [0, 1]
    inside = s <= geom.path_of_contact * (1.0 + 1e-12)
    inside[n_split:, 1] = False       # single contact segment: only pair 0
    share = np.where(inside, share, 0.0)
    share /= np.maximum(share.sum(axis=1, keepdims=True), 1e-300)
    s_c = np.clip(s, 0.0, geom.path_of_contact)
    u = unit_root(s_c)                                    # (P, 2 pairs, 2 gears)
    for j in range(2):
        table[:, 0 + j] = share[:, j] * u[:, j, 0]
        table[:, 2 + j] = share[:, j] * u[:, j, 1]
    r1 = geom.roll_distance_pinion(s_c)
    r2 = geom.roll_distance_wheel(s_c)
    red = r1 * r2 / (r1 + r2)
    table[:, 4] = np.max(np.sqrt(share * e_star / (math.pi * b * red)), axis=1)
    table[:, 7:9] = share
    return table, s_c


def iso_tables(gearset, points=TABLE_POINTS):
    """Build the stress tables of the ISO fallback (no basis, no body modes)."""
    geom = pair_geometry(gearset)
    split = geom.contact_ratio - 1.0
    n_a = points if split > 1e-6 else 0
    phase = _table_phase(split, n_a, points)
    share = np.full((phase.size, 2), 0.5)
    # Nominal root stress per newton: tabulate on a fine s grid once (method B is scalar).
    s_grid = np.linspace(0.0, geom.path_of_contact, 161)
    per_n = root_stress_per_newton(gearset, s_grid, geom)        # (S, 2)

    def unit_root(s):
        out = np.empty(s.shape + (2,))
        for g in range(2):
            out[..., g] = np.interp(s, s_grid, per_n[:, g])
        return out

    table, _ = _pair_tables(gearset, geom, phase, share, unit_root, n_a)
    return StressTables(phase_split=split, n_a=n_a, n_b=points, table=table,
                        modal_stress=np.zeros((0, 2)), frequencies=np.zeros(0), source='iso')


def _find_modal_set(model):
    """Return the ModalSet held by a dynamics MeshModel (duck-typed), or None."""
    if model is None:
        return None
    for name in ('modal', 'modal_set', 'modes'):
        ms = getattr(model, name, None)
        if ms is not None and hasattr(ms, 'participation') and hasattr(ms, 'phase'):
            return ms
    return None


def basis_tables(gearset, basis, n_modes=None, model=None, points=TABLE_POINTS):
    """
    Build the stress tables from an FE ModalBasis (fields as in docs/architecture.md).

    n_modes: body modes kept (default gearset.model.n_modes, at most the basis's). With the
    dynamics model given, its ModalSet participation P_i(phi) is used for the static
    correction so that it matches the force that drives q exactly. The load shares are the
    basis's at the gear set's rated load (mesh_stiffness.basis_at_rated_load).
    """
    geom = pair_geometry(gearset)
    basis = basis_at_rated_load(gearset, basis, geom)
    split = geom.contact_ratio - 1.0
    n_a = points if split > 1e-6 else 0
    phase = _table_phase(split, n_a, points)
    s_grid = np.asarray(basis.s_grid, dtype=float)
    ph_grid = np.asarray(basis.phase_grid, dtype=float)
    ls = np.asarray(basis.load_share, dtype=float)
    share = np.stack([np.interp(np.mod(phase, 1.0), ph_grid, ls[:, j], period=1.0)
                      for j in range(2)], axis=1)
    rsu = np.asarray(basis.root_stress_unit, dtype=float)

    def unit_root(s):
        out = np.empty(s.shape + (2,))
        for g in range(2):
            out[..., g] = np.interp(s, s_grid, rsu[:, g])
        return out

    table, s_c = _pair_tables(gearset, geom, phase, share, unit_root, n_a)
    n_total = len(basis.frequencies)
    n = gearset.model.n_modes if n_modes is None else int(n_modes)
    n = max(0, min(n, n_total))
    freqs = np.asarray(basis.frequencies, dtype=float)[:n]
    psi = np.asarray(basis.root_stress_modes, dtype=float)[:n].reshape(n, 2)
    if n:
        w_sh = table[:, 7:9]
        ms = _find_modal_set(model)
        if ms is not None and np.asarray(ms.participation).shape[0] >= n:
            pp = np.asarray(ms.participation, dtype=float)[:n]
            mp = np.asarray(ms.phase, dtype=float)
            p_phi = np.stack([np.interp(np.mod(phase, 1.0), mp, pp[i], period=1.0)
                              for i in range(n)], axis=1)          # (P, N)
        else:
            part = np.asarray(basis.participation, dtype=float)[:n].sum(axis=2)  # (N, S)
            p_phi = np.zeros((phase.size, n))
            for j in range(2):
                pj = np.stack([np.interp(s_c[:, j], s_grid, part[i]) for i in range(n)], axis=1)
                p_phi += w_sh[:, j:j + 1] * pj
        omega2 = (2.0 * math.pi * freqs) ** 2
        table[:, 5:7] = (p_phi / omega2) @ psi
    return StressTables(phase_split=split, n_a=n_a, n_b=points, table=table,
                        modal_stress=np.ascontiguousarray(psi), frequencies=freqs, source='fe')


@numba.njit(cache=True, fastmath=False)
def _estimate(phase, force, q, split, n_a, n_b, table, psi, pair_out, root_out, hertz_out):
    """Per-sample kernel: table look-up, mode-acceleration correction, Hertz."""
    n_modes = psi.shape[0]
    for k in range(phase.shape[0]):
        fk = force[k]
        ok = math.isfinite(phase[k]) and math.isfinite(fk)
        for m in range(n_modes):
            if not math.isfinite(q[k, m]):
                ok = False
        if not ok:                       # last guard: no NaN leaves the core
            pair_out[k, 0, 0] = 0.0
            pair_out[k, 1, 0] = 0.0
            pair_out[k, 0, 1] = 0.0
            pair_out[k, 1, 1] = 0.0
            root_out[k, 0] = 0.0
            root_out[k, 1] = 0.0
            hertz_out[k] = 0.0
            continue
        ph = phase[k] - math.floor(phase[k])
        if ph < split and n_a > 1:
            u = ph / split * (n_a - 1)
            i = int(u)
            if i > n_a - 2:
                i = n_a - 2
            row = i
        else:
            u = (ph - split) / (1.0 - split) * (n_b - 1)
            i = int(u)
            if i > n_b - 2:
                i = n_b - 2
            if i < 0:
                i = 0
            row = n_a + i
        f = u - i
        g0 = 1.0 - f
        r0 = table[row]
        r1 = table[row + 1]
        dyn0 = 0.0
        dyn1 = 0.0
        for m in range(n_modes):
            dyn0 += psi[m, 0] * q[k, m]
            dyn1 += psi[m, 1] * q[k, m]
        dyn0 -= fk * (g0 * r0[5] + f * r1[5])
        dyn1 -= fk * (g0 * r0[6] + f * r1[6])
        w0 = g0 * r0[7] + f * r1[7]
        w1 = g0 * r0[8] + f * r1[8]
        p0 = fk * (g0 * r0[0] + f * r1[0]) + w0 * dyn0
        p1 = fk * (g0 * r0[1] + f * r1[1]) + w1 * dyn0
        q0 = fk * (g0 * r0[2] + f * r1[2]) + w0 * dyn1
        q1 = fk * (g0 * r0[3] + f * r1[3]) + w1 * dyn1
        pair_out[k, 0, 0] = p0
        pair_out[k, 1, 0] = p1
        pair_out[k, 0, 1] = q0
        pair_out[k, 1, 1] = q1
        root_out[k, 0] = p0 if abs(p0) >= abs(p1) else p1
        root_out[k, 1] = q0 if abs(q0) >= abs(q1) else q1
        hertz_out[k] = math.sqrt(abs(fk)) * (g0 * r0[4] + f * r1[4])


@dataclass(frozen=True)
class StressSamples:
    """Stress estimate per sample (Pa)."""

    root_pinion: np.ndarray    # (K,) loaded pinion tooth, critical fillet point
    root_wheel: np.ndarray     # (K,)
    contact: np.ndarray        # (K,) Hertz, max over the pairs in contact
    pairs: np.ndarray          # (K, 2, 2) [sample, pair j, gear g] root stress of each pair


def estimate(tables, phase, force, modal_q=None, pairs_out=None):
    """
    Estimate root and contact stress for mesh phase (K,), mesh force (K,) N, modal q (K, N).

    Non-finite inputs give 0 stress at those samples (inputs are validated upstream; this is
    the last guard so no NaN leaves the core). pairs_out: optional reused float (>= K, 2, 2)
    C-contiguous buffer that the pairs result is written to (a view of its first K rows).
    """
    phase = np.ascontiguousarray(phase, dtype=float)
    force = np.ascontiguousarray(force, dtype=float)
    n = tables.n_modes
    if modal_q is None or n == 0:
        q = np.zeros((phase.size, n))
    else:
        q = np.asarray(modal_q, dtype=float)
        if q.ndim != 2 or q.shape[0] != phase.size or q.shape[1] < n:
            raise ValueError(f'stress.estimate: modal_q shape {q.shape}, expected '
                             f'({phase.size}, >= {n})')
        q = q[:, :n] if q.shape[1] > n else q
        if q.strides[1] != q.itemsize:
            q = np.ascontiguousarray(q)
    k = phase.size
    if (pairs_out is not None and pairs_out.dtype == np.float64 and pairs_out.ndim == 3
            and pairs_out.shape[0] >= k and pairs_out.shape[1:] == (2, 2)
            and pairs_out.flags.c_contiguous):
        pairs = pairs_out[:k]
    else:
        pairs = np.empty((k, 2, 2))
    root = np.empty((k, 2))
    hertz = np.empty(k)
    _estimate(phase, force, q, tables.phase_split, tables.n_a, tables.n_b, tables.table,
              tables.modal_stress, pairs, root, hertz)
    return StressSamples(root_pinion=root[:, 0], root_wheel=root[:, 1], contact=hertz,
                         pairs=pairs)


def von_mises_field(gearset, basis, phase, force, gear=0):
    """
    Return the quasi-static von Mises field (V,) float32 (Pa) on the basis surface.

    Superposes w_j F vm_unit(s_j) of the pairs in contact on gear gear's vertices (scalar
    superposition of the two unit fields: exact in single contact, an upper bound in double
    contact). Dynamic amplification enters through the force F (no modal stress tensors).
    The load shares are the basis's at the gear set's rated load (basis_at_rated_load).
    """
    geom = pair_geometry(gearset)
    basis = basis_at_rated_load(gearset, basis, geom)
    ph = float(np.mod(phase, 1.0))
    s_grid = np.asarray(basis.s_grid, dtype=float)
    vm = np.asarray(basis.surface_vm_unit)[:, gear, :]       # (S, V)
    ls = np.asarray(basis.load_share, dtype=float)
    out = np.zeros(vm.shape[1], dtype=np.float64)
    for j in range(2):
        s = (ph + j) * geom.base_pitch
        if s > geom.path_of_contact or (j == 1 and ph >= geom.contact_ratio - 1.0):
            continue
        w = float(np.interp(ph, basis.phase_grid, ls[:, j], period=1.0))
        i = int(np.clip(np.searchsorted(s_grid, s) - 1, 0, s_grid.size - 2))
        t = (s - s_grid[i]) / (s_grid[i + 1] - s_grid[i])
        out += w * float(force) * ((1.0 - t) * vm[i] + t * vm[i + 1])
    out = np.where(np.isfinite(out), np.abs(out), 0.0)
    return out.astype(np.float32)


def make_tables(gearset, basis=None, model=None, n_modes=None):
    """Return the FE tables when a basis is given, else the ISO fallback tables."""
    if basis is None:
        return iso_tables(gearset)
    return basis_tables(gearset, basis, n_modes=n_modes, model=model)
