"""
Static unit-load solutions of the constrained FE model and what follows from them.

- ``unit_load_vectors``: a 1 N normal force on each reference tooth at each contact position,
  spread by the mesh's consistent line-load weights.
- ``probe_matrix``: interpolation of nodal displacements at arbitrary points (FE shape functions).
- ``hertz_compliance``: linearised Hertzian contact compliance of a tooth pair (for comparison).
- ``mesh_stiffness_curve``: the mesh stiffness over one mesh cycle from the tooth + body
  compliance matrices of both gears in series with a contact compliance, load shared between the
  pairs in double contact by compatibility of deflection (both pairs sit on the same line of
  action, so they deflect by the same mesh deflection); ``loaded_mesh_stiffness_curve`` with the
  load-dependent flank contact at a load, ``rated_mesh_stiffness_curve`` the basis's curve. This
  is pure math on the stored compliance, so it lives in ``gear_twin.model.mesh_stiffness``
  (``compliance_curve`` ...), where a basis's curve is recomputed for another rating; the names
  here are the same functions.

Tooth + body deflection at a contact point is measured where the line of action crosses the tooth
centre line (half the tooth thickness below the loaded flank, on the same line of action): it has
the same lever arm r_b about the gear centre as the contact point, so it carries the tooth bending,
shear and body rotation, but not the singular local indentation under the load, which the
contact compliance (``tooth_contact.LineContact``: Weber's flattening to the centre lines) stands
for.
"""

from dataclasses import dataclass

from gear_twin.fe.assembly import (element_order, max_principal, nodal_stress, shape_functions,
                                   von_mises)
from gear_twin.model.mesh_stiffness import (  # noqa: F401 (the FE names of the model's math)
    compliance_curve as mesh_stiffness_curve, loaded_mesh_stiffness_curve, MeshStiffnessCurve,
    rated_mesh_stiffness_curve)
import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree


def locate(nodes, elements, points, k_search=32):
    """
    Element containing each point and its reference coordinates (xi, eta, zeta).

    Uses the corner nodes (affine map). Candidates are the elements with the nearest centroids
    (widened to 16 k_search for points not found at first); a point outside the mesh gets the
    element whose barycentric coordinates are least negative. Returns (element (p,),
    ref (p, 3), inside (p,)).
    """
    nodes = np.asarray(nodes, dtype=float)
    points = np.atleast_2d(np.asarray(points, dtype=float))
    corners = nodes[elements[:, :4]]
    tree = cKDTree(corners.mean(axis=1))

    def search(pts, k):
        k = min(k, len(elements))
        _, cand = tree.query(pts, k=k)
        cand = cand.reshape(len(pts), k)
        x0 = corners[cand, 0]                                        # (p, k, 3)
        mat = np.stack([corners[cand, 1] - x0, corners[cand, 2] - x0,
                        corners[cand, 3] - x0], -1)
        ref = np.linalg.solve(mat, (pts[:, None, :] - x0)[..., None])[..., 0]
        bary = np.concatenate([1.0 - ref.sum(-1, keepdims=True), ref], axis=-1)
        worst = bary.min(axis=-1)
        best = np.argmax(worst, axis=1)
        rows = np.arange(len(pts))
        return cand[rows, best], ref[rows, best], worst[rows, best]

    el, ref, worst = search(points, k_search)
    miss = np.nonzero(worst < -1e-9)[0]
    if miss.size:
        e2, r2, w2 = search(points[miss], 16 * k_search)
        better = w2 > worst[miss]
        el[miss[better]], ref[miss[better]], worst[miss[better]] = \
            e2[better], r2[better], w2[better]
    return el, ref, worst >= -1e-9


def probe_matrix(nodes, elements, points):
    """
    Sparse interpolation matrix P (3 p, 3 n): (P u)[3 j + i] is component i at points[j].

    Raises ValueError if a point lies outside the mesh.
    """
    elements = np.asarray(elements)
    order = element_order(elements)
    el, ref, inside = locate(nodes, elements, points)
    if not np.all(inside):
        bad = np.nonzero(~inside)[0][0]
        raise ValueError(f'probe point {np.asarray(points)[bad]} lies outside the mesh')
    n_fun = np.stack([shape_functions(order, r[None])[0][0] for r in ref])   # (p, nen)
    p, nen = n_fun.shape
    rows = (3 * np.arange(p)[:, None, None] + np.arange(3)[None, None, :]).repeat(nen, 1)
    cols = 3 * elements[el][:, :, None] + np.arange(3)[None, None, :]
    vals = np.repeat(n_fun[:, :, None], 3, axis=2)
    return sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())),
                         shape=(3 * p, 3 * len(nodes)))


def hertz_compliance(material, face_width):
    """
    Linearised Hertzian contact compliance of one tooth pair (m/N).

    1 / k_h with k_h = pi E b / (4 (1 - nu^2)) (Yang and Lin 1987, the load-independent
    linearisation used in potential-energy mesh-stiffness models), same material both gears.
    """
    e, nu = material.youngs_modulus, material.poisson_ratio
    return 4.0 * (1.0 - nu ** 2) / (np.pi * e * face_width)


# ---------------------------------------------------------------------------------------------
# Unit loads on the reference teeth of a gear-pair mesh (gear_twin.fe.mesh.GearMesh)

GEAR_NAMES = ('pinion', 'wheel')


def reference_teeth(gearset, geom):
    """
    Centre (2,) and centre-line angle (rad) of each gear's reference tooth 0.

    The placement of gear_twin.fe.mesh: pinion centre at the origin, tooth 0 at angle 0; wheel
    centre at (a, 0), tooth 0 at angle pi - pi / z2.
    """
    return (((0.0, 0.0), 0.0),
            ((geom.centre_distance, 0.0), np.pi - np.pi / gearset.wheel.teeth))


def _centreline_depth(point, normal, centre, angle):
    """Distance t >= 0 along -normal from point (2,) to the tooth centre line (ray at angle)."""
    e = np.array([np.cos(angle), np.sin(angle)])
    # point - t normal = centre + lam e  ->  [-normal, -e] [t, lam]^T = centre - point
    mat = np.column_stack([-normal, -e])
    t, _ = np.linalg.solve(mat, np.asarray(centre) - point)
    return t


def unit_load_vectors(mesh):
    """
    Nodal force vectors (3 n, 2, S) of a 1 N normal force on each reference tooth at each s.

    The force on gear g's tooth is -normal (the contact pushes into the drive flank), spread by
    the mesh's consistent line-load weights ``node_weights['g_contactiii']``.
    """
    s_count = mesh.s_grid.size
    f = np.zeros((3 * mesh.n_nodes, 2, s_count))
    for g, name in enumerate(GEAR_NAMES):
        for i in range(s_count):
            key = f'{name}_contact{i:03d}'
            if key not in mesh.node_sets:
                continue
            idx, w = mesh.node_sets[key], mesh.node_weights[key]
            d = -mesh.contact_normal[g, i]
            for c in range(3):
                np.add.at(f[:, g, i], 3 * idx + c, w * d[c])
    return f


def probe_points(mesh, geom, gear_index, centre, tooth_angle, face_width, n_z=9):
    """
    Probe points (2, S, n_z, 3) for the deflection of the loaded pair and of the pair behind.

    [0]: on the line of action through the contact point at s, on the reference tooth's centre
    line; [1]: the same for the tooth behind (contact at s - p_b, same line of action), NaN where
    s - p_b < 0. z samples span the face width (Gauss-Lobatto-like uniform grid, ends included).
    """
    s = mesh.s_grid
    pb = geom.base_pitch
    p = mesh.contact_point[gear_index, :, :2]
    n = mesh.contact_normal[gear_index, :, :2]
    sign = 1.0 if gear_index == 0 else -1.0            # roll length grows with s on the pinion
    depth = np.array([_centreline_depth(p[i], n[i], centre, tooth_angle) for i in range(s.size)])
    out = np.full((2, s.size, n_z, 3), np.nan)
    z = np.linspace(-0.5, 0.5, n_z) * face_width * (1.0 - 1e-6)
    for i in range(s.size):
        q0 = p[i] - depth[i] * n[i]
        out[0, i, :, :2] = q0
        out[0, i, :, 2] = z
        if s[i] - pb >= -1e-12:
            d_b = np.interp(s[i] - pb, s, depth)
            roll_shift = -sign * pb                    # change of gear g's roll length
            qb = p[i] + roll_shift * n[i] - d_b * n[i]
            out[1, i, :, :2] = qb
            out[1, i, :, 2] = z
    return out


@dataclass(frozen=True)
class UnitLoadResult:
    """Static unit-load results on both reference teeth (arrays over s_grid)."""

    s_grid: np.ndarray            # (S,) m
    compliance: np.ndarray        # (S, 2) m/N, tooth + body, no Hertz
    cross: np.ndarray             # (S, 2) m/N at the pair behind (NaN where s < p_b)
    root_point: np.ndarray        # (2, 3) m, critical fillet node of each reference tooth
    root_node: np.ndarray         # (2,) int64
    root_direction: np.ndarray    # (2, 3) principal direction there (at the critical load)
    root_stress_unit: np.ndarray  # (S, 2) Pa/N, normal stress along root_direction
    root_principal_unit: np.ndarray   # (S, 2) Pa/N, max principal stress at the root point
    surface_vm_unit: np.ndarray   # (S, 2, V) Pa/N von Mises at the surface vertices
    displacements: np.ndarray     # (3 n, 2, S) m/N full static fields


def _principal_direction(voigt):
    """Return the unit eigenvector of the largest principal stress of one Voigt stress (6,)."""
    xx, yy, zz, yz, xz, xy = voigt
    w, v = np.linalg.eigh(np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]))
    return v[:, -1]


def _project(voigt, d):
    """Return the normal stress d^T sigma d of Voigt stresses (..., 6) along unit d (3,)."""
    xx, yy, zz, yz, xz, xy = np.moveaxis(np.asarray(voigt), -1, 0)
    return (xx * d[0] ** 2 + yy * d[1] ** 2 + zz * d[2] ** 2
            + 2.0 * (yz * d[1] * d[2] + xz * d[0] * d[2] + xy * d[0] * d[1]))


def unit_load_analysis(mesh, gearset, geom, material, solve, free, surface_vertices,
                       progress=None):
    """
    Solve the unit loads on both reference teeth and post-process them.

    solve(b) solves the reduced K x = b for (n_free, m) right-hand sides (one factorisation);
    free: free dof indices; material: an assembly.Elasticity; surface_vertices (V,) node indices
    for the von Mises field. Returns a UnitLoadResult.
    """
    n_dof = 3 * mesh.n_nodes
    s_count = mesh.s_grid.size
    f = unit_load_vectors(mesh).reshape(n_dof, 2 * s_count)
    u = np.zeros((n_dof, 2 * s_count))
    u[free] = solve(f[free])
    u = u.reshape(n_dof, 2, s_count)
    if progress:
        progress('static solved')
    teeth = reference_teeth(gearset, geom)
    compliance = np.full((s_count, 2), np.nan)
    cross = np.full((s_count, 2), np.nan)
    root_node = np.zeros(2, dtype=np.int64)
    root_dir = np.zeros((2, 3))
    root_unit = np.zeros((s_count, 2))
    root_pr = np.zeros((s_count, 2))
    vm = np.zeros((s_count, 2, len(surface_vertices)), dtype=np.float32)
    on_body = np.zeros((2, mesh.n_nodes), dtype=bool)
    for g in range(2):
        on_body[g, np.unique(mesh.elements[mesh.body == g])] = True
    for g, name in enumerate(GEAR_NAMES):
        if not np.any(mesh.body == g):
            continue
        centre, angle = teeth[g]
        b = (gearset.pinion if g == 0 else gearset.wheel).face_width
        pts = probe_points(mesh, geom, g, centre, angle, b)             # (2, S, nz, 3)
        nz = pts.shape[2]
        ok = np.isfinite(pts[..., 0])
        flat = pts[ok]
        pm = probe_matrix(mesh.nodes, mesh.elements, flat)
        val = (pm @ u[:, g, :]).reshape(len(flat), 3, s_count)          # (p, 3, S)
        # value of point p under load case j: only the diagonal load case matters
        which = np.broadcast_to(np.arange(s_count)[None, :, None], ok.shape)[ok]
        n3 = np.zeros((len(flat), 3))
        n3[:, :2] = np.broadcast_to(mesh.contact_normal[g][None, :, None, :2],
                                    ok.shape + (2,))[ok]
        defl = -np.einsum('pi,pi->p', val[np.arange(len(flat)), :, which], n3)
        full = np.full(ok.shape, np.nan)
        full[ok] = defl
        wz = np.ones(nz)
        wz[[0, -1]] = 0.5
        wz /= wz.sum()
        compliance[:, g] = full[0] @ wz
        cross[:, g] = full[1] @ wz
        # Root stress at the reference tooth's fillets (both sides; tension side wins).
        fil = np.union1d(mesh.node_sets.get(f'{name}_tooth000_fillet_drive', []),
                         mesh.node_sets.get(f'{name}_tooth000_fillet_coast', [])).astype(np.int64)
        if fil.size == 0:
            raise ValueError(f'mesh has no fillet node sets for the {name} reference tooth')
        sig = nodal_stress(mesh.nodes, mesh.elements, material, u[:, g, :], fil)   # (k, 6, S)
        pr = max_principal(sig, axis=1)                                       # (k, S)
        k_best, j_best = np.unravel_index(np.argmax(pr), pr.shape)
        root_node[g] = fil[k_best]
        root_dir[g] = _principal_direction(sig[k_best, :, j_best])
        root_unit[:, g] = _project(sig[k_best].T, root_dir[g])
        root_pr[:, g] = pr[k_best]
        if progress:
            progress(f'{name} root stress')
        verts = np.asarray(surface_vertices)
        mine = on_body[g, verts]
        if np.any(mine):
            sv = nodal_stress(mesh.nodes, mesh.elements[mesh.body == g], material, u[:, g, :],
                              verts[mine])
            vm[:, g, mine] = von_mises(sv, axis=1).T.astype(np.float32)
    return UnitLoadResult(s_grid=mesh.s_grid.copy(), compliance=compliance, cross=cross,
                          root_point=mesh.nodes[root_node], root_node=root_node,
                          root_direction=root_dir, root_stress_unit=root_unit,
                          root_principal_unit=root_pr, surface_vm_unit=vm,
                          displacements=u)


def modal_root_stress(mesh, material, shapes_full, root_node, root_direction):
    """Stress (N, 2) along root_direction at each root node per unit modal coordinate."""
    out = np.zeros((shapes_full.shape[1], len(root_node)))
    for g, (node, d) in enumerate(zip(root_node, root_direction)):
        sig = nodal_stress(mesh.nodes, mesh.elements, material, shapes_full, [node])[0]  # (6, N)
        out[:, g] = _project(sig.T, d)
    return out
