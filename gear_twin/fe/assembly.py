"""
Linear-elastic stiffness and consistent mass of 4- and 10-node tetrahedra, vectorised.

Degrees of freedom are node-major: dof 3 a + i is displacement component i (x, y, z) of node a.
Element node order is gmsh's: corners 0-3, then for tet10 the edge nodes on edges (0, 1), (1, 2),
(0, 2), (0, 3), (2, 3), (1, 3). Elements are isoparametric (curved tet10 edges are honoured).

Assembly works on 3 x 3 node blocks: the element blocks of all elements are computed with batched
matrix products, their node-pair keys are merged once (one sort, one COO -> CSR), and the block
sums form a BSR matrix that converts to CSR. Stiffness uses the 4-point rule (exact for affine
tet10, as CalculiX's C3D10), mass a 27-point conical-product rule (exact to degree 5, so the
consistent tet10 mass is exact for affine elements).
"""

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.special import roots_jacobi

# Edge nodes of the gmsh 10-node tetrahedron: local node 4 + k sits on edge TET10_EDGES[k].
TET10_EDGES = ((0, 1), (1, 2), (0, 2), (0, 3), (2, 3), (1, 3))
# Reference coordinates (xi, eta, zeta) of the tet10 nodes.
TET10_NODES_REF = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1],
                            [.5, 0, 0], [.5, .5, 0], [0, .5, 0], [0, 0, .5],
                            [0, .5, .5], [.5, 0, .5]], dtype=float)
_CHUNK = 16384


@dataclass(frozen=True)
class Elasticity:
    """Isotropic linear-elastic material: E (Pa), Poisson's ratio nu, density rho (kg/m^3)."""

    youngs_modulus: float
    poisson_ratio: float
    density: float

    def __post_init__(self):
        if not (self.youngs_modulus > 0 and -1.0 < self.poisson_ratio < 0.5
                and self.density > 0):
            raise ValueError(f'Elasticity: invalid E={self.youngs_modulus!r},'
                             f' nu={self.poisson_ratio!r}, rho={self.density!r}')

    @property
    def lame(self):
        """Lame constants (lambda, mu) in Pa."""
        e, nu = self.youngs_modulus, self.poisson_ratio
        return e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), e / (2.0 * (1.0 + nu))

    @classmethod
    def from_material(cls, material):
        """Build from a gear_twin.model.params.Material."""
        return cls(material.youngs_modulus, material.poisson_ratio, material.density)


def quadrature_tet4():
    """Return the 4-point rule on the unit tetrahedron (points (4, 3), weights summing to 1/6)."""
    a, b = 0.5854101966249685, 0.1381966011250105
    pts = np.array([[b, b, b], [a, b, b], [b, a, b], [b, b, a]])
    return pts, np.full(4, 1.0 / 24.0)


def quadrature_conical(n=3):
    """
    Return the n^3-point conical-product Gauss rule on the unit tetrahedron.

    Exact for polynomials of degree 2 n - 1 (Stroud's collapsed-coordinate construction).
    """
    x1, w1 = roots_jacobi(n, 2.0, 0.0)
    x2, w2 = roots_jacobi(n, 1.0, 0.0)
    x3, w3 = roots_jacobi(n, 0.0, 0.0)
    t1, t2, t3 = 0.5 * (1 + x1), 0.5 * (1 + x2), 0.5 * (1 + x3)
    w1, w2, w3 = w1 / 8.0, w2 / 4.0, w3 / 2.0
    a, b, c = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing='ij')
    a, b, c = a.ravel(), b.ravel(), c.ravel()
    x = t1[a]
    y = t2[b] * (1.0 - t1[a])
    z = t3[c] * (1.0 - t1[a]) * (1.0 - t2[b])
    return np.column_stack([x, y, z]), w1[a] * w2[b] * w3[c]


def shape_functions(order, pts):
    """
    Shape functions and their reference gradients at reference points.

    Returns N (q, nen) and dN (q, nen, 3) for order 1 (tet4) or 2 (tet10, gmsh order).
    """
    pts = np.atleast_2d(np.asarray(pts, dtype=float))
    q = pts.shape[0]
    lam = np.column_stack([1.0 - pts.sum(axis=1), pts])          # barycentric (q, 4)
    dlam = np.array([[-1.0, -1.0, -1.0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])   # (4, 3)
    if order == 1:
        return lam, np.broadcast_to(dlam, (q, 4, 3)).copy()
    if order != 2:
        raise ValueError(f'element order {order!r}: allowed 1 (tet4) or 2 (tet10)')
    n = np.empty((q, 10))
    dn = np.empty((q, 10, 3))
    n[:, :4] = lam * (2.0 * lam - 1.0)
    dn[:, :4] = (4.0 * lam - 1.0)[:, :, None] * dlam[None]
    for k, (i, j) in enumerate(TET10_EDGES):
        n[:, 4 + k] = 4.0 * lam[:, i] * lam[:, j]
        dn[:, 4 + k] = 4.0 * (lam[:, i, None] * dlam[j] + lam[:, j, None] * dlam[i])
    return n, dn


def element_order(elements):
    """Return 1 for (e, 4) and 2 for (e, 10) connectivity, else raise ValueError."""
    nen = np.shape(elements)[1]
    if nen not in (4, 10):
        raise ValueError(f'elements have {nen} nodes: allowed 4 (tet4) or 10 (tet10)')
    return 1 if nen == 4 else 2


def _det_inv3(jac):
    """Return determinants and inverses of stacked 3 x 3 matrices (..., 3, 3) by cofactors."""
    a, b, c = jac[..., 0, 0], jac[..., 0, 1], jac[..., 0, 2]
    d, e, f = jac[..., 1, 0], jac[..., 1, 1], jac[..., 1, 2]
    g, h, i = jac[..., 2, 0], jac[..., 2, 1], jac[..., 2, 2]
    c00, c01, c02 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c00 + b * c01 + c * c02
    inv = np.empty_like(jac)
    inv[..., 0, 0], inv[..., 1, 0], inv[..., 2, 0] = c00, c01, c02
    inv[..., 0, 1] = c * h - b * i
    inv[..., 1, 1] = a * i - c * g
    inv[..., 2, 1] = b * g - a * h
    inv[..., 0, 2] = b * f - c * e
    inv[..., 1, 2] = c * d - a * f
    inv[..., 2, 2] = a * e - b * d
    return det, inv / det[..., None, None]


def _jacobian(xe, dn, need_grad=True):
    """
    Physical gradients (e, q, nen, 3) and det J (e, q) of elements xe (e, nen, 3).

    A curved tet10 whose map folds (det J <= 0 at a quadrature point, which gmsh can produce
    when it snaps mid-edge nodes onto a strongly curved boundary of a coarse mesh) is evaluated
    with straight edges instead (subparametric, still conforming); only a degenerate straight
    tetrahedron raises ValueError. See curved_fallback_count.
    """
    e, nen, _ = xe.shape
    q = dn.shape[0]
    dnt = dn.transpose(1, 0, 2).reshape(nen, q * 3)
    jac = np.matmul(xe.transpose(0, 2, 1), dnt).reshape(e, 3, q, 3).transpose(0, 2, 1, 3)
    if nen == 10:
        bad = np.nonzero(np.linalg.det(jac).min(axis=1) <= 0.0)[0]
        if bad.size:
            c = xe[bad, :4]
            lin = np.stack([c[:, 1] - c[:, 0], c[:, 2] - c[:, 0], c[:, 3] - c[:, 0]], axis=-1)
            jac = jac.copy()
            jac[bad] = lin[:, None]
    det, inv = _det_inv3(jac)                              # jac[e, q, i, j] = dx_i / dxi_j
    if np.any(det <= 0.0):
        bad = np.unique(np.nonzero(det <= 0.0)[0])
        raise ValueError(f'{bad.size} element(s) with non-positive Jacobian (first: {bad[0]});'
                         ' inverted or degenerate tetrahedra')
    if not need_grad:
        return None, det
    return np.matmul(dn[None], inv), det


def curved_fallback_count(nodes, elements):
    """Return how many tet10 elements fold at a quadrature point and use straight edges."""
    elements = np.asarray(elements)
    if elements.shape[1] != 10:
        return 0
    pts = np.vstack([quadrature_tet4()[0], quadrature_conical(3)[0]])
    _, dn = shape_functions(2, pts)
    count = 0
    for start in range(0, len(elements), _CHUNK):
        xe = np.asarray(nodes, dtype=float)[elements[start:start + _CHUNK]]
        dnt = dn.transpose(1, 0, 2).reshape(10, -1)
        jac = np.matmul(xe.transpose(0, 2, 1), dnt).reshape(len(xe), 3, len(pts), 3)
        count += int(np.sum(np.linalg.det(jac.transpose(0, 2, 1, 3)).min(axis=1) <= 0.0))
    return count


def _block_pattern(elements, n_nodes):
    """Return node-pair CSR pattern (indptr, indices) and, per element pair, its slot index."""
    nen = elements.shape[1]
    rows = np.repeat(elements, nen, axis=1).ravel().astype(np.int64)
    cols = np.tile(elements, (1, nen)).ravel().astype(np.int64)
    keys = rows * n_nodes + cols
    uniq, slot = np.unique(keys, return_inverse=True)
    r = uniq // n_nodes
    indices = (uniq - r * n_nodes).astype(np.int32)
    indptr = np.zeros(n_nodes + 1, dtype=np.int64)
    np.cumsum(np.bincount(r, minlength=n_nodes), out=indptr[1:])
    return indptr, indices, slot.reshape(len(elements), nen * nen)


def _element_stiffness_blocks(xe, order, lam, mu):
    """
    Return the element stiffness components.

    A list of 9 arrays (e, nen * nen): entry 3 i + j holds k[e, (a, i), (b, j)] at position
    a * nen + b.
    """
    if order == 1:
        pts, w = np.full((1, 3), 0.25), np.array([1.0 / 6.0])
    else:
        pts, w = quadrature_tet4()
    _, dn = shape_functions(order, pts)
    grad, det = _jacobian(xe, dn)
    e, q, nen, _ = grad.shape
    g = np.ascontiguousarray(grad.transpose(0, 3, 2, 1)).reshape(e, 3 * nen, q)
    gw = g * (det * w[None, :])[:, None, :]
    d = np.matmul(gw, g.transpose(0, 2, 1)).reshape(e, 3, nen, 3, nen)   # (e, i, a, j, b)
    tr = mu * (d[:, 0, :, 0] + d[:, 1, :, 1] + d[:, 2, :, 2])
    out = []
    for i in range(3):
        for j in range(3):
            c = lam * d[:, i, :, j] + mu * d[:, j, :, i]
            if i == j:
                c += tr
            out.append(c.reshape(e, nen * nen))
    return out


def _element_mass_scalar(xe, order, rho):
    """Scalar consistent element mass (e, nen * nen): rho int N_a N_b dV."""
    pts, w = quadrature_conical(3)
    n, dn = shape_functions(order, pts)
    _, det = _jacobian(xe, dn, need_grad=False)
    nn = (n[:, :, None] * n[:, None, :]).reshape(len(w), -1)
    return rho * ((det * w[None, :]) @ nn)


def _assemble_blocks(elements, n_nodes, compute, ncomp):
    """Sum element blocks (compute(chunk) -> ncomp arrays (e, nen * nen)) into node-pair slots."""
    indptr, indices, slot = _block_pattern(elements, n_nodes)
    data = np.zeros((ncomp, indices.size))
    for start in range(0, len(elements), _CHUNK):
        blocks = compute(slice(start, start + _CHUNK))
        s = slot[start:start + _CHUNK].ravel()
        for c in range(ncomp):
            data[c] += np.bincount(s, weights=blocks[c].ravel(), minlength=indices.size)
    return indptr, indices, data.T


def stiffness_matrix(nodes, elements, material):
    """
    Assemble the global stiffness matrix K (CSR, 3 n x 3 n, N/m).

    nodes (n, 3) m, elements (e, 4|10) int; material an Elasticity.
    """
    nodes = np.asarray(nodes, dtype=float)
    elements = np.asarray(elements)
    order = element_order(elements)
    lam, mu = material.lame

    def compute(sl):
        return _element_stiffness_blocks(nodes[elements[sl]], order, lam, mu)

    n = len(nodes)
    indptr, indices, data = _assemble_blocks(elements, n, compute, 9)
    k = sp.bsr_matrix((np.ascontiguousarray(data).reshape(-1, 3, 3), indices, indptr),
                      shape=(3 * n, 3 * n))
    k = k.tocsr()
    k.sort_indices()
    return k


def mass_matrix(nodes, elements, material):
    """Assemble the consistent mass matrix M (CSR, 3 n x 3 n, kg)."""
    nodes = np.asarray(nodes, dtype=float)
    elements = np.asarray(elements)
    order = element_order(elements)

    def compute(sl):
        return [_element_mass_scalar(nodes[elements[sl]], order, material.density)]

    n = len(nodes)
    indptr, indices, data = _assemble_blocks(elements, n, compute, 1)
    ms = sp.csr_matrix((data[:, 0], indices, indptr), shape=(n, n))
    m = sp.kron(ms, sp.identity(3, format='csr'), format='csr')
    m.sort_indices()
    return m


def element_volumes(nodes, elements):
    """Return the volume of each element (e,) in m^3 (isoparametric, exact for affine)."""
    nodes = np.asarray(nodes, dtype=float)
    elements = np.asarray(elements)
    order = element_order(elements)
    pts, w = quadrature_conical(2)
    _, dn = shape_functions(order, pts)
    _, det = _jacobian(nodes[elements], dn)
    return det @ w


def free_dofs(n_nodes, fixed_nodes):
    """Return the sorted free dof indices when all three components of fixed_nodes are fixed."""
    mask = np.ones(3 * n_nodes, dtype=bool)
    fixed_nodes = np.asarray(fixed_nodes, dtype=np.int64)
    for c in range(3):
        mask[3 * fixed_nodes + c] = False
    return np.nonzero(mask)[0]


def reduce_matrix(a, free):
    """Return a[free][:, free] (CSR), i.e. the matrix with fixed dofs eliminated."""
    a = a.tocsr()
    return a[free][:, free].tocsr()


def nodal_stress(nodes, elements, material, u, node_subset=None):
    """
    Average nodal stresses from element stresses at the element nodes.

    u (3 n,) or (3 n, m) displacement(s). Returns Voigt stresses (k, 6, m) in Pa, order
    xx, yy, zz, yz, xz, xy, at node_subset (k,) (default: all nodes), each the unweighted average
    over the elements that contain the node (standard nodal averaging); (k, 6) for a single u.
    Only elements touching node_subset are evaluated.
    """
    nodes = np.asarray(nodes, dtype=float)
    elements = np.asarray(elements)
    u = np.asarray(u, dtype=float)
    single = u.ndim == 1
    n = len(nodes)
    u = u.reshape(n, 3, -1)
    m = u.shape[2]
    order = element_order(elements)
    nen = elements.shape[1]
    if node_subset is None:
        node_subset = np.arange(n)
    node_subset = np.asarray(node_subset, dtype=np.int64)
    local = np.full(n, -1, dtype=np.int64)
    local[node_subset] = np.arange(node_subset.size)
    sel = np.nonzero((local[elements] >= 0).any(axis=1))[0]
    lam, mu = material.lame
    _, dn = shape_functions(order, TET10_NODES_REF[:nen])
    k = node_subset.size
    acc = np.zeros((k, 6 * m))
    count = np.zeros(k)
    chunk = max(256, _CHUNK // max(1, m // 4))
    for start in range(0, sel.size, chunk):
        es = elements[sel[start:start + chunk]]
        ne = len(es)
        grad, _ = _jacobian(nodes[es], dn)                      # (e, p, a, j)
        gt = grad.transpose(0, 1, 3, 2).reshape(ne, nen * 3, nen)   # rows (p, j)
        h = np.matmul(gt, u[es].reshape(ne, nen, 3 * m)).reshape(ne, nen, 3, 3, m)
        # h[e, p, j, i, m] = du_i / dx_j at element node p
        tr = h[:, :, 0, 0] + h[:, :, 1, 1] + h[:, :, 2, 2]
        s = np.empty((ne, nen, 6, m))
        for c, (i, j) in enumerate(((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))):
            s[:, :, c] = mu * (h[:, :, i, j] + h[:, :, j, i])
            if i == j:
                s[:, :, c] += lam * tr
        rows = local[es.ravel()]
        keep = rows >= 0
        op = sp.csr_matrix((np.ones(int(keep.sum())), (rows[keep], np.nonzero(keep)[0])),
                           shape=(k, ne * nen))
        acc += op @ s.reshape(ne * nen, 6 * m)
        count += np.bincount(rows[keep], minlength=k)
    out = (acc / np.maximum(count, 1.0)[:, None]).reshape(k, 6, m)
    return out[..., 0] if single else out


def von_mises(stress, axis=-1):
    """Return the von Mises stress (Pa) of Voigt stresses whose components lie on axis."""
    xx, yy, zz, yz, xz, xy = np.moveaxis(np.asarray(stress), axis, 0)
    return np.sqrt(0.5 * ((xx - yy) ** 2 + (yy - zz) ** 2 + (zz - xx) ** 2)
                   + 3.0 * (yz ** 2 + xz ** 2 + xy ** 2))


def max_principal(stress, axis=-1):
    """Return the maximum principal stress (Pa) of Voigt stresses whose components lie on axis."""
    xx, yy, zz, yz, xz, xy = np.moveaxis(np.asarray(stress), axis, 0)
    t = np.stack([np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1),
                  np.stack([xz, yz, zz], -1)], -2)
    return np.linalg.eigvalsh(t)[..., -1]


# ---------------------------------------------------------------------------------------------
# Structured reference meshes (verification cases; gear meshes come from gear_twin.fe.mesh)

def structured_box(lengths, divisions, origin=(0.0, 0.0, 0.0)):
    """
    Return (nodes, tet4 elements) of a box split into hexahedra, each cut into 6 tetrahedra.

    The Kuhn split along the main diagonal is conforming across neighbouring cells.
    """
    nx, ny, nz = (int(d) for d in divisions)
    axes = [np.linspace(o, o + length, d + 1)
            for o, length, d in zip(origin, lengths, (nx, ny, nz))]
    x, y, z = np.meshgrid(*axes, indexing='ij')
    nodes = np.column_stack([x.ravel(), y.ravel(), z.ravel()])

    def nid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing='ij')
    i, j, k = i.ravel(), j.ravel(), k.ravel()
    c = np.stack([nid(i + a, j + b, k + d) for a, b, d in
                  ((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0),
                   (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1))], axis=1)
    kuhn = ((0, 1, 2, 6), (0, 2, 3, 6), (0, 3, 7, 6), (0, 7, 4, 6), (0, 4, 5, 6), (0, 5, 1, 6))
    tets = np.concatenate([c[:, list(t)] for t in kuhn])
    return nodes, orient_positive(nodes, tets)


def orient_positive(nodes, tets):
    """Return tet4 connectivity with nodes 1 and 2 swapped where the volume is negative."""
    tets = np.array(tets, dtype=np.int64)
    x = nodes[tets]
    vol = np.einsum('ei,ei->e', np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), x[:, 3] - x[:, 0])
    neg = vol < 0
    tets[neg, 1], tets[neg, 2] = tets[neg, 2].copy(), tets[neg, 1].copy()
    return tets


def tet4_to_tet10(nodes, tets, mapping=None):
    """
    Add edge midpoints to a tet4 mesh, giving a tet10 mesh in gmsh node order.

    mapping, if given, maps parametric coordinates (k, 3) to physical ones: nodes and tets then
    live in parameter space, and midpoints are mapped from there (curved, isoparametric edges).
    """
    tets = np.asarray(tets, dtype=np.int64)
    n = len(nodes)
    edges = np.stack([np.sort(tets[:, list(e)], axis=1) for e in TET10_EDGES], axis=1)
    keys = edges[..., 0] * n + edges[..., 1]
    uniq, inv = np.unique(keys.ravel(), return_inverse=True)
    a, b = uniq // n, uniq % n
    mid = 0.5 * (nodes[a] + nodes[b])
    allp = np.vstack([nodes, mid])
    if mapping is not None:
        allp = mapping(allp)
    elements = np.hstack([tets, n + inv.reshape(-1, 6)])
    return allp, elements
