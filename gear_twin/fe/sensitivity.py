"""
Blank-geometry parameters on a fixed mesh topology, and semi-analytic eigenvalue sensitivities.

Morphing
    A gear's blank parameters (``PARAMETERS``: face width, bore radius, web thickness and offset,
    hub radius and width, rim radius) move the mesh nodes, not the topology. Every planar face of
    a gear lies on an axial *knot* (+-b/2, +-hub_width/2, offset +- t/2) and every cylinder of
    the blank on a radial knot (bore, hub, rim radius, and the root circle r_f, above which
    nothing moves). A parameter change moves the knots; the nodes follow by the piecewise-linear
    map between old and new knots, radially about the gear's axis and along z. Faces stay on
    their surfaces, so the morphed mesh is a mesh of the new geometry (the teeth only stretch
    along z with the face width). ``morph`` maps the base mesh to parameter values p;
    ``node_velocity`` is dX/dp (exact: the map is linear in the knots).

Sensitivities
    dK/dp and dM/dp on the morphed mesh are central differences of the assembled (isoparametric)
    element matrices along the node velocity, (K(X + h V) - K(X - h V)) / 2h with h = 1e-5 of the
    parameter (truncation O(h^2), relative ~1e-10; the rest of the chain is analytic). Then
    d(omega_i^2)/dp = phi_i^T (dK/dp - omega_i^2 dM/dp) phi_i for mass-normalised phi_i.
    Repeated eigenvalues (the cos / sin members of a nodal-diameter pair of a cyclic-symmetric
    mesh: relative gap below ``DEGENERATE_TOL``) have no individual derivative: the pair's
    subspace does; the derivatives of the cluster are the eigenvalues of the projected matrix
    Phi_c^T (dK - omega^2 dM) Phi_c, assigned in ascending order (``eigen_derivatives``).
    A parameter that keeps the rotational symmetry moves both members alike.

Mode classes (for pairing measured with computed modes without shapes)
    ``classify_modes`` labels each mode by gear, family (axial: out-of-plane displacement
    dominates; torsion: in-plane, 0 nodal diameters, tangential; in-plane: the rest), nodal
    diameters n (the circumferential harmonic with the most energy of the volume-weighted
    displacement about the gear's axis) and order within (gear, family, n); the two members of
    a pair share the order and are told apart as 'a' / 'b' (ascending frequency).
"""

from dataclasses import dataclass, replace
import math

from gear_twin.fe import assembly, eigen
from gear_twin.model.geometry import pair_geometry
import numpy as np

#: Free blank parameters of one gear: name -> (path in the Gear dataclass, needs a web).
PARAMETERS = {
    'face_width': ('face_width', False),
    'bore_radius': ('bore_radius', False),
    'web_thickness': ('web.thickness', True),
    'web_offset': ('web.offset', True),
    'hub_radius': ('web.hub_radius', True),
    'hub_width': ('web.hub_width', True),
    'rim_radius': ('web.rim_radius', True),
}
DEGENERATE_TOL = 1e-6     # relative gap of omega^2 below which two modes count as one pair
FD_STEP = 1e-5            # central-difference step of the element matrices, relative to p (-)
FAMILIES = ('axial', 'torsion', 'in-plane')


def gear_value(gear, name):
    """Value (m) of blank parameter name of a Gear."""
    path = PARAMETERS[name][0]
    if path == 'web.hub_width':
        return gear.hub_width
    obj = gear
    for part in path.split('.'):
        if obj is None:
            raise ValueError(f'{name}: the gear has no web (add a web: mapping to free it)')
        obj = getattr(obj, part)
    return float(obj)


def with_value(gear, name, value):
    """Return a copy of gear with blank parameter name set to value (m), validated."""
    path, needs_web = PARAMETERS[name]
    if needs_web:
        if gear.web is None:
            raise ValueError(f'{name}: the gear has no web (add a web: mapping to free it)')
        return replace(gear, web=replace(gear.web, **{path.split('.')[1]: float(value)}))
    return replace(gear, **{path: float(value)})


def knots(gear):
    """Radial (m, ascending) and axial (m, ascending) knots of a gear's blank (see the module)."""
    r_f = gear.root_radius
    if gear.web is None:
        return np.array([gear.bore_radius, r_f]), np.array([-0.5, 0.5]) * gear.face_width
    w = gear.web
    rad = np.array([gear.bore_radius, w.hub_radius, w.rim_radius, r_f])
    b, hw = gear.face_width, gear.hub_width
    ax = [-0.5 * b, 0.5 * b, w.offset - 0.5 * w.thickness, w.offset + 0.5 * w.thickness,
          -0.5 * hw, 0.5 * hw]
    return rad, np.array(ax)


def _interp(x, old, new):
    """Piecewise-linear map taking knots old to new (identity outside [old[0], old[-1]])."""
    order = np.argsort(old, kind='stable')
    o, n = old[order], new[order]
    keep = np.concatenate([[True], np.diff(o) > 1e-12 * max(1.0, abs(o).max())])
    o, n = o[keep], n[keep]
    y = np.interp(x, o, n)
    lo, hi = x < o[0], x > o[-1]
    y[lo] = x[lo] + (n[0] - o[0])
    y[hi] = x[hi] + (n[-1] - o[-1])
    return y


def morph_gear_nodes(nodes, centre, gear0, gear1):
    """Map nodes (k, 3) of a mesh of gear0 (centre (2,) m) onto the blank of gear1."""
    r0, z0 = knots(gear0)
    r1, z1 = knots(gear1)
    x = nodes[:, 0] - centre[0]
    y = nodes[:, 1] - centre[1]
    r = np.hypot(x, y)
    r_new = _interp(r, r0, r1)
    scale = np.where(r > 0.0, r_new / np.where(r > 0.0, r, 1.0), 1.0)
    out = nodes.copy()
    out[:, 0] = centre[0] + x * scale
    out[:, 1] = centre[1] + y * scale
    out[:, 2] = _interp(nodes[:, 2], z0, z1)
    return out


@dataclass(frozen=True)
class Parameter:
    """One free blank parameter: gear ('pinion' | 'wheel') and name (``PARAMETERS``)."""

    gear: str
    name: str

    def __post_init__(self):
        if self.gear not in ('pinion', 'wheel'):
            raise ValueError(f'parameter {self.gear}.{self.name}: gear must be pinion or wheel')
        if self.name not in PARAMETERS:
            raise ValueError(f'parameter {self.gear}.{self.name}: allowed names'
                             f' {", ".join(PARAMETERS)}')

    @property
    def label(self):
        """Return 'gear.name'."""
        return f'{self.gear}.{self.name}'


def with_values(gearset, params, values):
    """Return gearset with each Parameter set to its value (m); validated by the dataclasses."""
    gears = {'pinion': gearset.pinion, 'wheel': gearset.wheel}
    for p, v in zip(params, values):
        gears[p.gear] = with_value(gears[p.gear], p.name, v)
    return replace(gearset, pinion=gears['pinion'], wheel=gears['wheel'])


def gear_centres(gearset):
    """Axis positions (2,) m of pinion and wheel in the meshed placement."""
    return {'pinion': (0.0, 0.0), 'wheel': (pair_geometry(gearset).centre_distance, 0.0)}


def morph(mesh, gearset0, gearset1):
    """Nodes (n, 3) of mesh (made for gearset0) morphed onto the blanks of gearset1."""
    out = mesh.nodes.copy()
    centres = gear_centres(gearset0)
    for bid, name in enumerate(('pinion', 'wheel')):
        idx = np.unique(mesh.elements[mesh.body == bid])
        if idx.size:
            out[idx] = morph_gear_nodes(mesh.nodes[idx], centres[name],
                                        getattr(gearset0, name), getattr(gearset1, name))
    return out


def node_velocity(mesh, gearset0, gearset, param):
    """dX/dp (n, 3) m/m of the morphed nodes at gearset for one Parameter (exact)."""
    v = gear_value(getattr(gearset, param.gear), param.name)
    h = 1e-3 * v
    counts = []
    for g in (gearset0, gearset, with_values(gearset, [param], [v + h])):
        r, z = knots(getattr(g, param.gear))
        counts.append((np.unique(np.round(r, 12)).size, np.unique(np.round(z, 12)).size))
    if len(set(counts)) != 1:
        raise ValueError(f'{param.label} = {v:g} m sits where two faces of the blank meet (e.g.'
                         ' a hub width equal to the face width, a web as thick as the face'
                         '): changing it adds faces the mesh does not have; start from a blank'
                         ' where they differ')
    plus = morph(mesh, gearset0, with_values(gearset, [param], [v + h]))
    minus = morph(mesh, gearset0, with_values(gearset, [param], [v - h]))
    return (plus - minus) / (2.0 * h)     # the map is linear in the knots: exact


def matrix_derivatives(nodes, elements, material, velocity, step):
    """(dK/dp, dM/dp) as central differences of the assembled matrices along velocity."""
    kp = assembly.stiffness_matrix(nodes + step * velocity, elements, material)
    km = assembly.stiffness_matrix(nodes - step * velocity, elements, material)
    mp = assembly.mass_matrix(nodes + step * velocity, elements, material)
    mm = assembly.mass_matrix(nodes - step * velocity, elements, material)
    return (kp - km) / (2.0 * step), (mp - mm) / (2.0 * step)


def clusters(omega2, tol=DEGENERATE_TOL):
    """Return groups (lists of indices) of consecutive eigenvalues within relative gap tol."""
    out = [[0]]
    for i in range(1, len(omega2)):
        if abs(omega2[i] - omega2[out[-1][-1]]) <= tol * max(abs(omega2[i]), 1e-30):
            out[-1].append(i)
        else:
            out.append([i])
    return out


def eigen_derivatives(phi, omega2, dk, dm, tol=DEGENERATE_TOL):
    """
    d(omega^2)/dp (k,) of mass-normalised modes phi (ndof, k) for dK/dp = dk, dM/dp = dm.

    Distinct eigenvalues: phi_i^T (dk - omega_i^2 dm) phi_i. A cluster of repeated eigenvalues
    (relative gap <= tol): the ascending eigenvalues of Phi_c^T (dk - omega^2 dm) Phi_c.
    """
    kphi = dk @ phi
    mphi = dm @ phi
    out = np.zeros(len(omega2))
    for c in clusters(omega2, tol):
        lam = float(np.mean(omega2[c]))
        d = phi[:, c].T @ (kphi[:, c] - lam * mphi[:, c])
        if len(c) == 1:
            out[c[0]] = d[0, 0]
        else:
            out[c] = np.linalg.eigvalsh(0.5 * (d + d.T))
    return out


def node_weights(nodes, elements, n_nodes):
    """Volume share (m^3) of each node: element volume / nodes per element, summed."""
    vol = assembly.element_volumes(nodes, elements)
    w = np.zeros(n_nodes)
    np.add.at(w, elements.ravel(), np.repeat(vol / elements.shape[1], elements.shape[1]))
    return w


def classify_modes(nodes, node_gear, weights, shapes, omega2, centres, teeth, n_max=12,
                   pair_gap=0.02):
    """
    Label modes by (gear, family, nodal diameters, order, member); see the module docstring.

    nodes (n, 3) m, node_gear (n,) 0 pinion / 1 wheel (-1: none), weights (n,) m^3, shapes
    (3n, k) full-dof mode shapes, omega2 (k,), centres {gear: (2,)}, teeth {gear: z}. Returns a
    list of dicts: gear, family, nd, order, member ('' single, 'a' / 'b' pair members), label,
    axial_share, nd_share.
    """
    k = shapes.shape[1]
    u = shapes.reshape(-1, 3, k)
    out = []
    for i in range(k):
        en = [np.sum(weights[node_gear == g][:, None] * u[node_gear == g, :, i] ** 2)
              for g in (0, 1)]
        g = int(np.argmax(en))
        name = ('pinion', 'wheel')[g]
        sel = node_gear == g
        x = nodes[sel, 0] - centres[name][0]
        y = nodes[sel, 1] - centres[name][1]
        th = np.arctan2(y, x)
        c, s = np.cos(th), np.sin(th)
        ui = u[sel, :, i]
        ur = c * ui[:, 0] + s * ui[:, 1]
        ut = -s * ui[:, 0] + c * ui[:, 1]
        uz = ui[:, 2]
        w = weights[sel]
        tot = np.sum(w * (ur ** 2 + ut ** 2 + uz ** 2))
        axial = float(np.sum(w * uz ** 2) / tot)
        nmax = min(n_max, teeth[name] // 2)
        # the harmonics of the family's own components: a coarse mesh mixes nearby modes of
        # other families a little, which must not decide the nodal diameters
        comps = (uz,) if axial > 0.5 else (ur, ut)
        e = np.zeros(nmax + 1)
        for n in range(nmax + 1):
            ph = np.exp(-1j * n * th)
            amp = sum(abs(np.sum(w * comp * ph)) ** 2 for comp in comps)
            e[n] = amp * (1.0 if n == 0 else 4.0)
        nd = int(np.argmax(e))
        if axial > 0.5:
            family = 'axial'
        elif nd == 0 and np.sum(w * ut ** 2) > np.sum(w * ur ** 2):
            family = 'torsion'
        else:
            family = 'in-plane'
        out.append({'gear': name, 'family': family, 'nd': nd, 'axial_share': axial,
                    'nd_share': float(e[nd] / max(e.sum(), 1e-300)),
                    'frequency_hz': math.sqrt(max(omega2[i], 0.0)) / (2.0 * math.pi)})
    counts, last = {}, {}
    for i, m in enumerate(out):
        key = (m['gear'], m['family'], m['nd'])
        prev = last.get(key)
        if (m['nd'] > 0 and prev is not None and out[prev]['member'] == 'a'
                and m['frequency_hz'] <= (1.0 + pair_gap) * out[prev]['frequency_hz']):
            m['order'], m['member'] = out[prev]['order'], 'b'
        else:
            counts[key] = counts.get(key, 0) + 1
            m['order'], m['member'] = counts[key], 'a' if m['nd'] > 0 else ''
        last[key] = i
    for m in out:
        m['label'] = f"{m['gear']}/{m['family']}/{m['nd']}ND/{m['order']}{m['member']}"
    return out


@dataclass(frozen=True)
class GearModes:
    """Modes of a morphed mesh with their parameter sensitivities."""

    omega2: np.ndarray          # (k,) rad^2/s^2
    frequencies: np.ndarray     # (k,) Hz
    d_omega2: np.ndarray        # (k, P) d(omega^2)/dp, rad^2/s^2 per m
    d_frequency: np.ndarray     # (k, P) df/dp, Hz per m
    classes: list               # classify_modes output, one dict per mode
    residual_equation: float    # max ||K phi - w^2 M phi|| / ||K phi||


def solve_morphed(mesh, gearset0, gearset, params, n_modes, gears=('pinion', 'wheel'),
                  solver='pardiso', derivatives=True, tol=DEGENERATE_TOL):
    """
    Modes and sensitivities of mesh (made for gearset0) morphed onto gearset.

    Bores fixed (as the paper). params: Parameters whose derivatives to compute (a parameter of
    a gear not in the mesh has zero derivative). Returns GearModes.
    """
    mat = assembly.Elasticity.from_material(gearset.material)
    nodes = morph(mesh, gearset0, gearset)
    k_full = assembly.stiffness_matrix(nodes, mesh.elements, mat)
    m_full = assembly.mass_matrix(nodes, mesh.elements, mat)
    fixed = np.concatenate([mesh.node_sets[f'{g}_bore'] for g in gears
                            if f'{g}_bore' in mesh.node_sets])
    free = assembly.free_dofs(mesh.n_nodes, fixed)
    k = assembly.reduce_matrix(k_full, free)
    m = assembly.reduce_matrix(m_full, free)
    res = eigen.modes(k, m, n_modes, solver=solver)
    d_omega2 = np.zeros((n_modes, len(params)))
    for j, p in enumerate(params):
        if not derivatives:
            break
        v = node_velocity(mesh, gearset0, gearset, p)
        if not np.any(v):
            continue
        step = FD_STEP * gear_value(getattr(gearset, p.gear), p.name)
        dk, dm = matrix_derivatives(nodes, mesh.elements, mat, v, step)
        d_omega2[:, j] = eigen_derivatives(res.shapes, res.omega2,
                                           assembly.reduce_matrix(dk, free),
                                           assembly.reduce_matrix(dm, free), tol)
    f = res.frequencies_hz
    d_f = d_omega2 / (8.0 * math.pi ** 2 * np.maximum(f, 1e-30))[:, None]
    full = np.zeros((3 * mesh.n_nodes, n_modes))
    full[free] = res.shapes
    node_gear = np.full(mesh.n_nodes, -1, dtype=np.int64)
    for bid in (0, 1):
        node_gear[np.unique(mesh.elements[mesh.body == bid])] = bid
    w = node_weights(nodes, mesh.elements, mesh.n_nodes)
    classes = classify_modes(nodes, node_gear, w, full, res.omega2, gear_centres(gearset),
                             {'pinion': gearset.pinion.teeth, 'wheel': gearset.wheel.teeth})
    return GearModes(omega2=res.omega2, frequencies=f, d_omega2=d_omega2, d_frequency=d_f,
                     classes=classes, residual_equation=res.residual_equation)
