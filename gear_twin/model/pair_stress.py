"""
Stress of each tooth pair of the pair model: root stress from its own load at its own position.

For the pair model (dynamics with a PairTable) every pair slot j carries its own force F_j
(dynamics' pair_force: spring + damping share) at its own contact position s_j (the table's
position, linear in phase inside a cell). Root stress of the pinion / wheel tooth of pair j at
the critical fillet point, in the mode-acceleration form of gear_twin.model.stress:

    sigma_jg = F_j u_g(s_j) + w_j [ sum_i psi_ig q_i - sum_k F_k c_g(s_k) ],   w_j = F_j / sum F

u_g the static unit root stress (FE root_stress_unit, or ISO 6336-3 method B per newton
without a basis), c_g(s) = sum_i psi_ig P_i(s) / omega_i^2 with P_i(s) the participation the
dynamics drove the modes with (so a slow load gives the static FE stress exactly), psi the
modal root stress. Hertz per pair: sigma_H,j = sqrt(|F_j| E* / (pi b R(s_j))), R the reduced
involute curvature radius at s_j (clipped to the path of contact: a tip-corner contact outside
it is rated at the path end). Positions outside the basis's s range take its end values.
The loaded-tooth outputs are the pair with the largest |sigma| per gear and the largest
sigma_H; the per-pair stresses (K, J, 2) feed the fatigue of each tooth (tooth of slot j in
mesh cycle n: pair m = n + tooth_offset[j]).
"""

from dataclasses import dataclass
import math

from gear_twin.model.geometry import pair_geometry
from gear_twin.model.iso6336 import root_stress_per_newton
import numba
import numpy as np


@dataclass(frozen=True, eq=False)
class PairStressTables:
    """Position tables of the per-pair stress estimate (SI)."""

    cph: np.ndarray            # (P + 1,) cell starts of the PairTable + 1.0
    position: np.ndarray       # (J, P, 2) contact position at cell start / end (m)
    tooth_offset: np.ndarray   # (J,) int64
    s_unit: np.ndarray         # (S,) m, grid of the unit stresses
    root_unit: np.ndarray      # (S, 2) Pa/N, pinion / wheel
    s_hertz: np.ndarray        # (SH,) m, grid of the Hertz factor over the path of contact
    hertz_unit: np.ndarray     # (SH, 1) sqrt(E* / (pi b R)) (Pa/sqrt(N))
    s_modal: np.ndarray        # (S2,) m, grid of the static modal correction
    static_modal: np.ndarray   # (S2, 2) c_g(s) Pa/N
    modal_stress: np.ndarray   # (N, 2) psi (Pa per unit modal coordinate)
    source: str                # 'fe' or 'iso'

    @property
    def n_modes(self):
        """Return the number of body modes in the estimate."""
        return self.modal_stress.shape[0]


def pair_stress_tables(gearset, model, basis=None, geom=None):
    """Build the per-pair stress tables of a pair-model MeshModel (FE with a basis, else ISO)."""
    from gear_twin.model.dynamics import _simplified_nodes

    table = model.pairs
    if table is None:
        raise ValueError('pair_stress_tables: the model has no PairTable (stiffness_model ltca)')
    geom = geom if geom is not None else pair_geometry(gearset)
    g_a = geom.path_of_contact
    mat = gearset.material
    b = min(gearset.pinion.face_width, gearset.wheel.face_width)
    e_star = mat.youngs_modulus / (2.0 * (1.0 - mat.poisson_ratio ** 2))
    n = model.n_modes
    if basis is None:
        s_unit = np.linspace(0.0, g_a, 161)
        root = root_stress_per_newton(gearset, s_unit, geom)
        psi = np.zeros((0, 2))
        s_modal, cm = np.array([0.0, g_a]), np.zeros((2, 2))
        source = 'iso'
    else:
        s_unit = np.asarray(basis.s_grid, dtype=float)
        root = np.asarray(basis.root_stress_unit, dtype=float)
        psi = np.asarray(basis.root_stress_modes, dtype=float)[:n].reshape(n, 2)
        source = 'fe'
        if n and model.pair_participation is not None:
            # The nodes pair_participation_from_basis kept: P is linear in s between them.
            tot = np.asarray(basis.participation, dtype=float).sum(axis=2)[:n]
            keep = _simplified_nodes(s_unit, tot, 1e-4)
            s_modal = s_unit[keep]
            omega2 = (2.0 * math.pi * model.modal.frequencies_hz[:n]) ** 2
            cm = (tot[:, keep].T / omega2) @ psi                     # (S2, 2)
        else:
            s_modal, cm = np.array([0.0, g_a]), np.zeros((2, 2))
            psi = np.zeros((0, 2))        # no pair-forced modes: no modal stress
    s_c = np.linspace(0.0, g_a, 161)
    red = geom.roll_distance_pinion(s_c) * geom.roll_distance_wheel(s_c) / (
        geom.roll_distance_pinion(s_c) + geom.roll_distance_wheel(s_c))
    hertz = np.sqrt(e_star / (math.pi * b * red))
    c = np.ascontiguousarray
    return PairStressTables(
        cph=c(np.concatenate([table.phase, [1.0]])), position=c(table.position),
        tooth_offset=c(table.tooth_offset, dtype=np.int64), s_unit=c(s_unit),
        root_unit=c(root, dtype=float), s_hertz=c(s_c), hertz_unit=c(hertz[:, None]),
        s_modal=c(s_modal),
        static_modal=c(cm, dtype=float), modal_stress=c(psi, dtype=float), source=source)


def estimate_pairs(tables, phase, pair_force, modal_q=None):
    """
    Return (root (K, 2), hertz (K,), pairs (K, J, 2)) Pa for phases (K,) and pair forces (K, J).

    Non-finite inputs give 0 stress at those samples (last guard: no NaN leaves the core).
    """
    phase = np.ascontiguousarray(phase, dtype=float)
    pf = np.ascontiguousarray(pair_force, dtype=float)
    k = phase.size
    n = tables.n_modes
    q = np.zeros((k, n)) if modal_q is None or n == 0 else np.ascontiguousarray(
        np.asarray(modal_q, dtype=float)[:, :n])
    nj = tables.position.shape[0]
    if pf.shape != (k, nj):
        raise ValueError(f'estimate_pairs: pair_force shape {pf.shape}, expected ({k}, {nj})')
    pairs = np.empty((k, nj, 2))
    root = np.empty((k, 2))
    hertz = np.empty(k)
    _estimate_pairs(phase, pf, q, tables.cph, tables.position, tables.s_unit, tables.root_unit,
                    tables.s_hertz, tables.hertz_unit, tables.s_modal, tables.static_modal,
                    tables.modal_stress, pairs, root, hertz)
    return root, hertz, pairs


@numba.njit(cache=True, inline='always')
def _lerp(x, grid, values, col):
    """Linear interpolation of values[:, col] on grid at x, clipped to the grid's range."""
    n = grid.shape[0]
    if x <= grid[0]:
        return values[0, col]
    if x >= grid[n - 1]:
        return values[n - 1, col]
    lo = 0
    hi = n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if grid[mid] <= x:
            lo = mid
        else:
            hi = mid
    w = (x - grid[lo]) / (grid[hi] - grid[lo])
    return values[lo, col] + (values[hi, col] - values[lo, col]) * w


@numba.njit(cache=True)
def _estimate_pairs(phase, pf, q, cph, pos, s_u, ru, s_h, hu, s_m, cm, psi, pairs, root,
                    hertz):
    """Per-sample kernel of estimate_pairs."""
    n_modes = psi.shape[0]
    nj = pos.shape[0]
    n_cells = cph.shape[0] - 1
    for k in range(phase.shape[0]):
        ok = math.isfinite(phase[k])
        total = 0.0
        for j in range(nj):
            if not math.isfinite(pf[k, j]):
                ok = False
            total += pf[k, j]
        for m in range(n_modes):
            if not math.isfinite(q[k, m]):
                ok = False
        if not ok:
            for j in range(nj):
                pairs[k, j, 0] = 0.0
                pairs[k, j, 1] = 0.0
            root[k, 0] = 0.0
            root[k, 1] = 0.0
            hertz[k] = 0.0
            continue
        ph = phase[k] - math.floor(phase[k])
        lo = 0
        hi = n_cells
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if cph[mid] <= ph:
                lo = mid
            else:
                hi = mid
        w = (ph - cph[lo]) / (cph[lo + 1] - cph[lo])
        dyn0 = 0.0
        dyn1 = 0.0
        for m in range(n_modes):
            dyn0 += psi[m, 0] * q[k, m]
            dyn1 += psi[m, 1] * q[k, m]
        for j in range(nj):
            f = pf[k, j]
            if f != 0.0:
                s = pos[j, lo, 0] + (pos[j, lo, 1] - pos[j, lo, 0]) * w
                dyn0 -= f * _lerp(s, s_m, cm, 0)
                dyn1 -= f * _lerp(s, s_m, cm, 1)
        best0 = 0.0
        best1 = 0.0
        best_h = 0.0
        for j in range(nj):
            f = pf[k, j]
            if f == 0.0:
                pairs[k, j, 0] = 0.0
                pairs[k, j, 1] = 0.0
                continue
            s = pos[j, lo, 0] + (pos[j, lo, 1] - pos[j, lo, 0]) * w
            share = f / total if total != 0.0 else 0.0
            p = f * _lerp(s, s_u, ru, 0) + share * dyn0
            g = f * _lerp(s, s_u, ru, 1) + share * dyn1
            pairs[k, j, 0] = p
            pairs[k, j, 1] = g
            if abs(p) > abs(best0):
                best0 = p
            if abs(g) > abs(best1):
                best1 = g
            hz = math.sqrt(abs(f)) * _lerp(s, s_h, hu, 0)      # clipped to the path
            if hz > best_h:
                best_h = hz
        root[k, 0] = best0
        root[k, 1] = best1
        hertz[k] = best_h
