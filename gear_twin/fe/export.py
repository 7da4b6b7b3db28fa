"""
Export a ``GearMesh`` for other FE codes, so users can check the model with the solver they trust.

- CalculiX / Abaqus input (``write_inp``): nodes, C3D4 / C3D10 elements (per-body element sets),
  node sets, *MATERIAL, *SOLID SECTION, *BOUNDARY (all displacements fixed on the boundary sets,
  by default the bores, as in the paper) and a *STEP with *FREQUENCY for the first N modes.
  ``run_calculix`` runs ``ccx`` on it and reads the frequencies back from the .dat file.
- NASTRAN bulk data (``write_nastran``), SOL 103 (real eigenvalues): GRID* (large field, so the
  coordinates keep 10+ significant digits), CTETRA (4 or 10 nodes), MAT1, PSOLID, SPC1 on the
  boundary sets, EIGRL for N modes; fixed 8-character small fields elsewhere.
- gmsh .msh 4.1 (``write_msh``): the mesh as discrete entities, physical volumes ``pinion`` /
  ``wheel`` (or ``solid``) and physical surfaces for the bores and the flank / fillet / tip /
  root unions of each gear.

Node orders: gmsh / GearMesh tet10 = corners, edges 0-1, 1-2, 2-0, 0-3, 2-3, 1-3; Abaqus /
CalculiX C3D10 and NASTRAN CTETRA = corners, edges 1-2, 2-3, 3-1, 1-4, 2-4, 3-4 (1-based), so
the last two mid-edge nodes swap. Ids in the files are 1-based (node i -> i + 1, element
e -> e + 1). Units are the mesh's SI units (m, kg, s, Pa): frequencies come out in Hz.
"""

import math
from pathlib import Path
import shutil
import subprocess
import time

import numpy as np

#: GearMesh (gmsh) tet10 -> Abaqus/CalculiX/NASTRAN node order (and back: it is an involution).
TET10_TO_ABAQUS = np.array([0, 1, 2, 3, 4, 5, 6, 7, 9, 8])


def boundary_sets(mesh):
    """Names of the node sets fixed by default: the bores (``*_bore``) or ``fixed_end``."""
    names = sorted(n for n in mesh.node_sets if n.endswith('_bore'))
    if not names and 'fixed_end' in mesh.node_sets:
        names = ['fixed_end']
    if not names and 'inner_edge' in mesh.node_sets:
        names = ['inner_edge']
    return names


def _sets_to_write(mesh, node_sets, fixed):
    if node_sets == 'all':
        names = sorted(mesh.node_sets)
    elif node_sets == 'summary':
        names = sorted(n for n in mesh.node_sets if '_tooth' not in n)
    elif node_sets in ('bc', None):
        names = []
    else:
        names = list(node_sets)
    for n in list(names) + list(fixed):
        if n not in mesh.node_sets:
            raise ValueError(f'node set {n!r} not in the mesh; known: '
                             f'{", ".join(sorted(mesh.node_sets)[:12])} ...')
    out = list(dict.fromkeys(list(fixed) + names))
    return [n for n in out if mesh.node_sets[n].size > 0]


def _body_names(mesh):
    if mesh.metadata.get('kind') == 'gear_pair':
        return {0: 'pinion', 1: 'wheel'}
    return {0: 'solid', 1: 'solid1'}


def _ids_lines(ids, per_line):
    ids = np.asarray(ids, dtype=np.int64)
    return [', '.join(str(int(v)) for v in ids[i:i + per_line])
            for i in range(0, ids.size, per_line)]


def _inp_real(v):
    """
    Format a real in at most 20 characters (CalculiX reads no longer fields).

    The shortest exact representation when it fits, else 14 significant digits (1e-14 rel).
    """
    r = repr(float(v))
    if len(r) <= 20:
        return r
    return f'{v:.13e}'


def write_inp(mesh, path, material, n_modes=20, fixed=None, node_sets='summary',
              shift_hz=None, node_output=True):
    """
    Write a CalculiX / Abaqus input file with a *FREQUENCY step; return the path.

    material: params.Material (E, nu, rho). fixed: node-set names whose three displacements are
    fixed (default ``boundary_sets(mesh)``: the bores). node_sets: 'summary' (all sets except
    the per-tooth ones), 'all', 'bc' (only the fixed ones) or a list of names. shift_hz: optional
    frequency shift of the eigensolver (Hz); None lets the solver choose (lowest modes).
    node_output: request the mode shapes (*NODE FILE U, written to the .frd file).
    """
    path = Path(path)
    if not isinstance(n_modes, int) or n_modes < 1:
        raise ValueError(f'n_modes = {n_modes!r}: must be an integer >= 1')
    fixed = boundary_sets(mesh) if fixed is None else list(fixed)
    names = _sets_to_write(mesh, node_sets, fixed)
    etype = 'C3D4' if mesh.order == 1 else 'C3D10'
    elems = mesh.elements if mesh.order == 1 else mesh.elements[:, TET10_TO_ABAQUS]
    lines = ['*HEADING', f'gear_twin FE model: {mesh.metadata.get("kind", "mesh")},'
             f' {mesh.n_nodes} nodes, {mesh.n_elements} {etype} elements, SI units (m, kg, s, Pa)',
             '*NODE, NSET=NALL']
    ids = np.arange(1, mesh.n_nodes + 1)
    lines.extend(f'{i}, {_inp_real(x)}, {_inp_real(y)}, {_inp_real(z)}' for i, (x, y, z) in
                 zip(ids.tolist(), mesh.nodes.tolist()))
    lines.append(f'*ELEMENT, TYPE={etype}, ELSET=EALL')
    e1 = elems + 1
    for k in range(mesh.n_elements):
        lines.append(f'{k + 1}, ' + ', '.join(map(str, e1[k].tolist())))
    bodies = _body_names(mesh)
    for b in np.unique(mesh.body).tolist():
        members = np.nonzero(mesh.body == b)[0] + 1
        lines.append(f'*ELSET, ELSET={bodies[b].upper()}')
        lines.extend(_ids_lines(members, 16))
    for n in names:
        lines.append(f'*NSET, NSET={n.upper()}')
        lines.extend(_ids_lines(mesh.node_sets[n] + 1, 16))
    lines += ['*MATERIAL, NAME=STEEL', '*ELASTIC',
              f'{_inp_real(material.youngs_modulus)}, {_inp_real(material.poisson_ratio)}',
              '*DENSITY', f'{_inp_real(material.density)}',
              '*SOLID SECTION, ELSET=EALL, MATERIAL=STEEL']
    if fixed:
        lines.append('*BOUNDARY')
        lines.extend(f'{n.upper()}, 1, 3' for n in fixed)
    lines += ['*STEP', '*FREQUENCY',
              f'{n_modes}' if shift_hz is None else f'{n_modes}, , {shift_hz!r}',
              *(('*NODE FILE', 'U') if node_output else ()), '*END STEP', '']
    path.write_text('\n'.join(lines))
    return path


def read_inp(path):
    """
    Read back the nodes, elements and node sets of an .inp written by write_inp.

    Returns dict(nodes (n, 3), elements (e, k) 0-based in GearMesh (gmsh) order, etype,
    node_sets {lower-case name: 0-based ids}, elsets, boundary [(set, first, last)],
    frequency_modes). A small reader for this file layout (one data line per element), not a
    general Abaqus parser.
    """
    text = Path(path).read_text().splitlines()
    nodes, elems, nsets, elsets, bnd = {}, {}, {}, {}, []
    etype, modes, block, name = None, None, None, None
    for raw in text:
        line = raw.strip()
        if not line or line.startswith('**'):
            continue
        if line.startswith('*'):
            kw = [p.strip() for p in line[1:].split(',')]
            key = kw[0].upper()
            opts = {p.split('=')[0].strip().upper(): p.split('=')[1].strip()
                    for p in kw[1:] if '=' in p}
            block, name = key, None
            if key == 'ELEMENT':
                etype = opts['TYPE'].upper()
            elif key == 'NSET':
                name = opts['NSET'].lower()
                nsets[name] = []
            elif key == 'ELSET':
                name = opts['ELSET'].lower()
                elsets[name] = []
            continue
        vals = [v.strip() for v in line.split(',')]
        if block == 'NODE':
            nodes[int(vals[0])] = [float(v) for v in vals[1:4]]
        elif block == 'ELEMENT':
            elems[int(vals[0])] = [int(v) for v in vals[1:] if v]
        elif block == 'NSET':
            nsets[name].extend(int(v) for v in vals if v)
        elif block == 'ELSET':
            elsets[name].extend(int(v) for v in vals if v)
        elif block == 'BOUNDARY':
            bnd.append((vals[0].lower(), int(vals[1]), int(vals[2])))
        elif block == 'FREQUENCY':
            modes = int(vals[0])
    nid = np.array(sorted(nodes))
    if not np.array_equal(nid, np.arange(1, nid.size + 1)):
        raise ValueError(f'{path}: node ids are not 1..n')
    eid = np.array(sorted(elems))
    el = np.array([elems[i] for i in eid], dtype=np.int64) - 1
    if etype == 'C3D10':
        el = el[:, TET10_TO_ABAQUS]
    return {'nodes': np.array([nodes[i] for i in nid]), 'elements': el, 'etype': etype,
            'node_sets': {k: np.array(v, dtype=np.int64) - 1 for k, v in nsets.items()},
            'elsets': {k: np.array(v, dtype=np.int64) - 1 for k, v in elsets.items()},
            'boundary': bnd, 'frequency_modes': modes}


def read_ccx_frequencies(dat_path):
    """Frequencies (Hz, from the CYCLES/TIME column) of the eigenvalue table of a ccx .dat file."""
    text = Path(dat_path).read_text()
    i = text.find('E I G E N V A L U E   O U T P U T')
    if i < 0:
        raise ValueError(f'{dat_path}: no eigenvalue output (did ccx finish?)')
    freqs = []
    for line in text[i:].splitlines()[1:]:
        parts = line.split()
        if len(parts) == 5 and parts[0].isdigit():
            freqs.append(float(parts[3]))
        elif freqs and (not parts or not parts[0].isdigit()):
            break
    return np.array(freqs)


def run_calculix(mesh, material, n_modes=10, workdir='.', name='gear_twin_modal', threads=2,
                 ccx=None, timeout=3600.0, node_output=False):
    """
    Write the .inp, run CalculiX on it and return (frequencies_hz, seconds, inp_path).

    seconds is the wall time of ccx alone. node_output=False (default) skips writing the mode
    shapes to the .frd file, so that the time is that of the eigen solution.

    ccx: the executable (default: ``ccx`` on PATH). Raises FileNotFoundError when CalculiX is
    not installed (Debian: apt-get install calculix-ccx) and RuntimeError, with the end of its
    log, when it fails.
    """
    exe = ccx or shutil.which('ccx')
    if exe is None:
        raise FileNotFoundError('CalculiX (ccx) not found: apt-get install calculix-ccx')
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    inp = write_inp(mesh, workdir / f'{name}.inp', material, n_modes=n_modes, node_sets='bc',
                    node_output=node_output)
    env = {'OMP_NUM_THREADS': str(threads), 'CCX_NPROC_EQUATION_SOLVER': str(threads),
           'PATH': '/usr/bin:/bin'}
    t0 = time.perf_counter()
    res = subprocess.run([exe, '-i', name], cwd=workdir, capture_output=True, text=True,
                         timeout=timeout, env=env)
    seconds = time.perf_counter() - t0
    dat = workdir / f'{name}.dat'
    if res.returncode != 0 or not dat.exists():
        raise RuntimeError(f'ccx failed (exit {res.returncode}): {res.stdout[-2000:]}'
                           f'{res.stderr[-1000:]}')
    try:
        return read_ccx_frequencies(dat), seconds, inp
    except ValueError:
        raise RuntimeError(f'ccx produced no frequencies: {res.stdout[-2000:]}') from None


# ---------------------------------------------------------------------------------------------
# NASTRAN

def nastran_real(value, width=8):
    """
    Format a real for a NASTRAN fixed field of the given width, as precisely as it fits.

    Candidates: fixed point ('7850.', '.3') and the compact exponent form without 'E'
    (2.1e11 -> '2.1+11'), each with as many digits as the width allows; the more precise (then
    the shorter) wins. Always contains a decimal point (NASTRAN reads '1' as an integer).
    """
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f'nastran_real: {value!r} is not finite')
    if v == 0.0:
        return '0.'
    cands = []
    sign = 1 if v < 0.0 else 0
    mag = math.floor(math.log10(abs(v)))
    int_digits = max(mag + 1, 1)
    dec = width - sign - int_digits - 1
    if dec >= 0:
        f = _trim(f'{v:.{dec}f}')
        if len(f) <= width and f not in ('.', '-.') and _nastran_to_float(f) != 0.0:
            cands.append(f)
    for exp in (mag, mag + 1):   # rounding may carry into the next decade
        k = width - sign - 2 - (len(str(abs(exp))) + 1)
        if k >= 0:
            mant, ex = f'{v:.{k}E}'.split('E')
            c = f'{_trim(mant)}{"+" if int(ex) >= 0 else "-"}{abs(int(ex))}'
            if len(c) <= width:
                cands.append(c)
    if not cands:
        raise ValueError(f'nastran_real: {value!r} does not fit in {width} characters')
    return min(cands, key=lambda c: (abs(_nastran_to_float(c) - v), len(c)))


def _trim(text):
    """Drop trailing zeros after the decimal point and a leading zero before it."""
    if '.' not in text:
        text += '.'
    text = text.rstrip('0')
    if text.startswith('0.'):
        text = text[1:]
    elif text.startswith('-0.'):
        text = '-' + text[2:]
    return text


def _nastran_to_float(text):
    """Parse a NASTRAN real field ('2.1+11', '1.5-3', '1.E5', '.5', '-.3')."""
    t = text.strip().upper().replace('D', 'E')
    if 'E' not in t:
        i = max(t.rfind('+'), t.rfind('-'))
        if i > 0:
            t = t[:i] + 'E' + t[i:]
    try:
        return float(t)
    except ValueError:
        raise ValueError(f'not a NASTRAN real: {text!r}') from None


def _card(fields):
    """Small-field card lines: 8-character fields, 8 data fields per line, blank continuations."""
    name, data = fields[0], list(fields[1:])
    lines = []
    head = f'{name:<8s}'
    while True:
        chunk, data = data[:8], data[8:]
        lines.append(head + ''.join(f'{str(f):>8s}' if not isinstance(f, str)
                                    else f'{f:>8s}' for f in chunk))
        if not data:
            break
        head = ' ' * 8
    return lines


def write_nastran(mesh, path, material, n_modes=20, fixed=None, title='gear_twin modal'):
    """
    Write a NASTRAN SOL 103 deck (executive + case control + bulk data); return the path.

    All displacements of the fixed node sets (default: the bores) are constrained by SPC1
    (components 123; solid elements have no rotational stiffness).
    """
    path = Path(path)
    if not isinstance(n_modes, int) or n_modes < 1:
        raise ValueError(f'n_modes = {n_modes!r}: must be an integer >= 1')
    fixed = boundary_sets(mesh) if fixed is None else list(fixed)
    out = ['SOL 103', 'CEND', f'TITLE = {title}', 'ECHO = NONE', 'METHOD = 1', 'SPC = 1',
           'DISPLACEMENT(PLOT) = ALL', 'BEGIN BULK']
    out += _card(['EIGRL', 1, '', '', n_modes])
    out += _card(['MAT1', 1, nastran_real(material.youngs_modulus), '',
                  nastran_real(material.poisson_ratio), nastran_real(material.density)])
    out += _card(['PSOLID', 1, 1])
    for i, (x, y, z) in enumerate(mesh.nodes.tolist(), start=1):
        out.append(f'GRID*   {i:>16d}{0:>16d}{nastran_real(x, 16):>16s}'
                   f'{nastran_real(y, 16):>16s}')
        out.append(f'*       {nastran_real(z, 16):>16s}')
    elems = (mesh.elements if mesh.order == 1 else mesh.elements[:, TET10_TO_ABAQUS]) + 1
    for k, row in enumerate(elems.tolist(), start=1):
        out += _card(['CTETRA', k, 1] + row)
    for n in fixed:
        ids = mesh.node_sets[n]
        if ids.size:
            out += _card(['SPC1', 1, 123] + (ids + 1).tolist())
    out.append('ENDDATA')
    path.write_text('\n'.join(out) + '\n')
    return path


def read_nastran(path):
    """
    Read a small/large fixed-field deck written by write_nastran back into arrays.

    Returns dict(nodes (n, 3), elements (e, k) 0-based GearMesh order, spc (sorted 0-based node
    ids), cards {name: count}, e, nu, rho, n_modes). Checks that every line has at most 80
    characters and every field its fixed width.
    """
    lines = Path(path).read_text().splitlines()
    start = lines.index('BEGIN BULK') + 1
    cards = []
    for ln in lines[start:]:
        if ln.startswith('ENDDATA'):
            break
        if len(ln) > 80:
            raise ValueError(f'{path}: line longer than 80 characters: {ln!r}')
        if ln.startswith('*'):
            cards[-1][1].extend(ln[8 + 16 * i:8 + 16 * (i + 1)] for i in range(4)
                                if len(ln) > 8 + 16 * i)
        elif ln.startswith(' ' * 8):
            cards[-1][1].extend(ln[8 + 8 * i:16 + 8 * i] for i in range(8) if len(ln) > 8 + 8 * i)
        elif ln[:8].rstrip().endswith('*'):
            cards.append([ln[:8].strip(), [ln[8 + 16 * i:8 + 16 * (i + 1)] for i in range(4)
                                           if len(ln) > 8 + 16 * i]])
        else:
            cards.append([ln[:8].strip(), [ln[8 + 8 * i:16 + 8 * i] for i in range(8)
                                           if len(ln) > 8 + 8 * i]])
    nodes, elems, spc, counts = {}, {}, [], {}
    res = {}
    for name, f in cards:
        counts[name] = counts.get(name, 0) + 1
        f = [x.strip() for x in f]
        if name == 'GRID*':
            nodes[int(f[0])] = [_nastran_to_float(f[2]), _nastran_to_float(f[3]),
                                _nastran_to_float(f[4])]
        elif name == 'CTETRA':
            elems[int(f[0])] = [int(v) for v in f[2:] if v]
        elif name == 'SPC1':
            spc.extend(int(v) for v in f[2:] if v)
        elif name == 'MAT1':
            res.update(e=_nastran_to_float(f[1]), nu=_nastran_to_float(f[3]),
                       rho=_nastran_to_float(f[4]))
        elif name == 'EIGRL':
            res['n_modes'] = int(f[3])
    nid = sorted(nodes)
    el = np.array([elems[i] for i in sorted(elems)], dtype=np.int64) - 1
    if el.shape[1] == 10:
        el = el[:, TET10_TO_ABAQUS]
    res.update(nodes=np.array([nodes[i] for i in nid]), elements=el,
               spc=np.unique(np.array(spc, dtype=np.int64) - 1), cards=counts)
    return res


# ---------------------------------------------------------------------------------------------
# gmsh .msh

def write_msh(mesh, path, surfaces=None, binary=False):
    """
    Write the mesh as a gmsh .msh 4.1 file; return the path.

    One discrete volume per body (physical volumes named after the bodies) holding its nodes and
    tetrahedra, and one discrete surface per surface node set (physical surface of that name)
    holding the boundary faces whose nodes all lie in the set. surfaces: names of those sets;
    default the boundary sets (bores) and the per-gear unions (drive, coast, fillets, tip, root).
    """
    from gear_twin.fe.mesh import _Session

    path = Path(path)
    if surfaces is None:
        surfaces = boundary_sets(mesh) + sorted(
            n for n in mesh.node_sets if '_tooth' not in n and '_contact' not in n
            and n not in boundary_sets(mesh) and not n.endswith(('_end', '_edge')))
    fixed = list(surfaces)
    etype = 4 if mesh.order == 1 else 11
    ftype = 2 if mesh.order == 1 else 9
    bodies = _body_names(mesh)
    with _Session('export') as gmsh:
        tag_of_body = {}
        for b in np.unique(mesh.body).tolist():
            vt = gmsh.model.addDiscreteEntity(3)
            tag_of_body[b] = vt
            el = np.nonzero(mesh.body == b)[0]
            nd = np.unique(mesh.elements[el])
            gmsh.model.mesh.addNodes(3, vt, (nd + 1).tolist(), mesh.nodes[nd].ravel().tolist())
            gmsh.model.mesh.addElementsByType(vt, etype, (el + 1).tolist(),
                                              (mesh.elements[el] + 1).ravel().tolist())
            gmsh.model.addPhysicalGroup(3, [vt], name=bodies[b])
        next_id = mesh.n_elements + 1
        if mesh.surface_faces is not None:
            for n in fixed:
                member = np.zeros(mesh.n_nodes, dtype=bool)
                member[mesh.node_sets[n]] = True
                sel = np.all(member[mesh.surface_faces], axis=1)
                if not np.any(sel):
                    continue
                st = gmsh.model.addDiscreteEntity(2)
                faces = mesh.surface_faces[sel]
                ids = list(range(next_id, next_id + faces.shape[0]))
                next_id += faces.shape[0]
                gmsh.model.mesh.addElementsByType(st, ftype, ids, (faces + 1).ravel().tolist())
                gmsh.model.addPhysicalGroup(2, [st], name=n)
        gmsh.option.setNumber('Mesh.MshFileVersion', 4.1)
        gmsh.option.setNumber('Mesh.Binary', 1 if binary else 0)
        gmsh.write(str(path))
    return path


def read_msh(path):
    """Read a .msh back with gmsh: dict(nodes (n, 3) by tag - 1, elements (e, k), groups)."""
    from gear_twin.fe.mesh import _Session

    with _Session('import') as gmsh:
        gmsh.open(str(path))
        tags, coords, _ = gmsh.model.mesh.getNodes()
        tags = np.asarray(tags, dtype=np.int64)
        nodes = np.zeros((int(tags.max()), 3))
        nodes[tags - 1] = np.asarray(coords).reshape(-1, 3)
        out = {'nodes': nodes, 'groups': {}}
        for etype, k in ((4, 4), (11, 10)):
            et, en = gmsh.model.mesh.getElementsByType(etype)
            if len(et):
                order = np.argsort(et)
                out['elements'] = (np.asarray(en, dtype=np.int64).reshape(-1, k) - 1)[order]
        for dim, ptag in gmsh.model.getPhysicalGroups():
            name = gmsh.model.getPhysicalName(dim, ptag)
            ents = gmsh.model.getEntitiesForPhysicalGroup(dim, ptag)
            nt = [np.concatenate(gmsh.model.mesh.getElements(dim, int(e))[2])
                  for e in ents]
            out['groups'][name] = (dim, np.unique(np.concatenate(nt)).astype(np.int64) - 1
                                   if nt else np.zeros(0, dtype=np.int64))
    return out
