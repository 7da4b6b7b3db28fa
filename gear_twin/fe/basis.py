"""
The modal-basis file of a gear set: one ``.npz`` written by ``gear_twin_precompute``.

Loaded with ``allow_pickle=False`` only; every array is checked (presence, dtype, shape, finite
values), as are the format version and the hash of the FE inputs. Anything wrong raises
``BasisError`` naming the file, the problem and the command that rebuilds the file; a corrupt
or truncated file is such an error, never a crash.

Hashes: ``params.config_hash`` covers the whole gear set, including damping and model options
that do not change the FE model. The basis is keyed instead by ``fe_hash(gearset, ...)``, which
covers only what the FE results depend on: both gears, the elastic material constants and
density, the centre distance, the mesh preset and element order, the number of modes and of
contact positions, and the file format version. ``modal_damping`` is not an FE result: it is
stored from the config at build time and replaced by the given gear set's
``damping.modal_damping_ratio`` when ``load_basis`` receives one.

The mesh-stiffness curve and load shares (``phase_grid``, ``mesh_stiffness``, ``load_share``) are
not FE results either: they are the FE compliance with the load-dependent flank contact at one
load, the rated normal force F_bn of the config at build time, recorded as ``design_load`` (N).
The rating is left out of the hash, so a basis serves every rating: ``load_basis`` with a gear set
(and every model-layer user, ``mesh_stiffness.basis_at_rated_load``) recomputes the curve from
the stored compliance at the gear set's own F_bn when it differs, with a logged warning. A file
written before ``design_load`` existed loads with ``design_load = NaN`` (unknown): its curve is
recomputed the same way wherever a gear set is known, never used as if it were at the gear
set's load; the warning names the file, the field and the rebuild command that records it. The
stored compliance is all the curve needs, so rejecting such a file would only cost an FE
rebuild for the same numbers.
"""

from dataclasses import asdict, dataclass, fields, replace
import hashlib
import json
import math
import os
from pathlib import Path
import struct
import zipfile
import zlib

from gear_twin.model.mesh_stiffness import basis_at_rated_load
import numpy as np

FORMAT_VERSION = 1
REBUILD = 'gear_twin_precompute --config {config} --out {path}'


class BasisError(RuntimeError):
    """A modal-basis file that is missing, unreadable, inconsistent or for another gear set."""


def _fe_gear(gear):
    """Return the gear's fields the FE depends on: not its micro-geometry (relief, accuracy)."""
    d = asdict(gear)
    d.pop('profile_modification', None)
    d.pop('quality', None)
    return d


def fe_hash(gearset, preset, order, n_modes=None, n_contact=21):
    """
    SHA-256 (16 hex chars) of exactly what the FE model and its results depend on.

    gearset: params.GearSet; preset: mesh preset name; order: 1 or 2; n_modes (default
    gearset.model.n_modes); n_contact: number of load positions along the path of contact.
    """
    mat = gearset.material
    data = {
        'format_version': FORMAT_VERSION,
        'pinion': _fe_gear(gearset.pinion), 'wheel': _fe_gear(gearset.wheel),
        'material': {'youngs_modulus': mat.youngs_modulus, 'poisson_ratio': mat.poisson_ratio,
                     'density': mat.density},
        'centre_distance': gearset.centre_distance,
        'preset': str(preset), 'order': int(order),
        'n_modes': int(gearset.model.n_modes if n_modes is None else n_modes),
        'n_contact': int(n_contact),
    }
    text = json.dumps(data, sort_keys=True, separators=(',', ':'), default=float)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ModalBasis:
    """FE modal basis of a gear pair (SI; docs/architecture.md, "Contract: modal basis")."""

    frequencies: np.ndarray          # (N,) Hz ascending
    modal_damping: np.ndarray        # (N,) damping ratio
    mode_gear: np.ndarray            # (N,) int8, 0 pinion 1 wheel
    s_grid: np.ndarray               # (S,) m along the path of contact
    participation: np.ndarray        # (N, S, 2) Phi_i^T f per N at s on gear g's reference tooth
    compliance: np.ndarray           # (S, 2) m/N tooth + body, no Hertz
    cross_compliance: np.ndarray     # (S, 2) m/N at the pair behind (s - p_b), 0 where s < p_b
    phase_grid: np.ndarray           # (P,) mesh phase in [0, 1)
    mesh_stiffness: np.ndarray       # (P,) N/m
    load_share: np.ndarray           # (P, 2)
    root_stress_unit: np.ndarray     # (S, 2) Pa/N
    root_point: np.ndarray           # (2, 3) m
    root_direction: np.ndarray       # (2, 3) unit principal direction of root_stress_unit
    root_stress_modes: np.ndarray    # (N, 2) Pa per unit modal coordinate
    surface_vertices: np.ndarray     # (V, 3) m
    surface_triangles: np.ndarray    # (T, 3) int32
    surface_vertex_gear: np.ndarray  # (V,) int8
    surface_mode_shapes: np.ndarray  # (N, V, 3) float32, m per unit modal coordinate
    surface_vm_unit: np.ndarray      # (S, 2, V) float32 Pa/N
    format_version: int
    config_hash: str                 # fe_hash of the inputs
    gearset_hash: str                # params.config_hash of the whole config at build time
    software: str                    # JSON
    mesh_stats: str                  # JSON
    design_load: float = math.nan    # N, F_bn of mesh_stiffness / load_share; NaN unknown

    @property
    def n_modes(self):
        """Return the number of modes N."""
        return int(self.frequencies.size)

    def stats(self):
        """Return mesh_stats parsed from JSON."""
        return json.loads(self.mesh_stats)

    def mesh_participation(self, contact_positions, load_share):
        """
        Modal force (..., N) per newton of total mesh force.

        contact_positions (..., 2) m (NaN for a pair out of mesh), load_share (..., 2): the
        mesh force acts on the pinion tooth and, reversed in sense but along the same normal
        of the wheel's flank, on the wheel tooth (participation already holds each gear's own
        sign). Uses the reference-tooth values at each s (cyclic approximation).
        """
        pos = np.asarray(contact_positions, dtype=float)
        share = np.nan_to_num(np.asarray(load_share, dtype=float))
        out = np.zeros(pos.shape[:-1] + (self.n_modes,))
        tot = self.participation.sum(axis=2)                     # (N, S)
        for j in range(pos.shape[-1]):
            s = pos[..., j]
            ok = np.isfinite(s)
            val = np.stack([np.interp(np.where(ok, s, 0.0), self.s_grid, row) for row in tot],
                           axis=-1)
            out += np.where(ok[..., None], val * share[..., j, None], 0.0)
        return out


# name -> (dtype kind, shape spec); shape letters: N modes, S positions, P phases, V vertices,
# T triangles; integers are fixed sizes.
_SPEC = {
    'frequencies': ('f', ('N',)),
    'modal_damping': ('f', ('N',)),
    'mode_gear': ('i', ('N',)),
    's_grid': ('f', ('S',)),
    'participation': ('f', ('N', 'S', 2)),
    'compliance': ('f', ('S', 2)),
    'cross_compliance': ('f', ('S', 2)),
    'phase_grid': ('f', ('P',)),
    'mesh_stiffness': ('f', ('P',)),
    'load_share': ('f', ('P', 2)),
    'root_stress_unit': ('f', ('S', 2)),
    'root_point': ('f', (2, 3)),
    'root_direction': ('f', (2, 3)),
    'root_stress_modes': ('f', ('N', 2)),
    'surface_vertices': ('f', ('V', 3)),
    'surface_triangles': ('i', ('T', 3)),
    'surface_vertex_gear': ('i', ('V',)),
    'surface_mode_shapes': ('f', ('N', 'V', 3)),
    'surface_vm_unit': ('f', ('S', 2, 'V')),
}
_DTYPES = {'mode_gear': np.int8, 'surface_triangles': np.int32, 'surface_vertex_gear': np.int8,
           'surface_mode_shapes': np.float32, 'surface_vm_unit': np.float32}
_STRINGS = ('config_hash', 'gearset_hash', 'software', 'mesh_stats')


def _fail(path, what, config='<yaml>'):
    raise BasisError(f'{path}: {what}. Rebuild it with: '
                     + REBUILD.format(config=config, path=path))


def save_basis(path, basis):
    """Write basis to path (.npz, compressed) atomically; validate it first."""
    path = Path(path)
    data = {f.name: getattr(basis, f.name) for f in fields(basis)}
    _validate(path, data)
    _design_load(path, data['design_load'])
    arrays = {}
    for name, (kind, _) in _SPEC.items():
        arrays[name] = np.asarray(getattr(basis, name), dtype=_DTYPES.get(name, np.float64))
    arrays['format_version'] = np.asarray(int(basis.format_version), dtype=np.int64)
    arrays['design_load'] = np.asarray(float(basis.design_load), dtype=np.float64)
    for name in _STRINGS:
        arrays[name] = np.asarray(str(getattr(basis, name)))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + '.tmp.npz')
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _validate(path, data, config='<yaml>'):
    """Check dtypes, consistent shapes and finite values; raise BasisError otherwise."""
    sizes = {}
    for name, (kind, spec) in _SPEC.items():
        a = np.asarray(data[name])
        if a.dtype.kind not in (('f',) if kind == 'f' else ('i', 'u')):
            _fail(path, f'array {name!r} has dtype {a.dtype}, expected'
                        f' {"float" if kind == "f" else "integer"}', config)
        if a.ndim != len(spec):
            _fail(path, f'array {name!r} has shape {a.shape}, expected {len(spec)} dimensions'
                        f' {spec}', config)
        for dim, want in zip(a.shape, spec):
            if isinstance(want, int):
                if dim != want:
                    _fail(path, f'array {name!r} has shape {a.shape}, expected {spec}', config)
            elif sizes.setdefault(want, dim) != dim:
                _fail(path, f'array {name!r} has shape {a.shape}: size {want} = {dim} disagrees'
                            f' with {sizes[want]} from the other arrays', config)
        if kind == 'f' and not np.all(np.isfinite(a)):
            _fail(path, f'array {name!r} has {int(np.sum(~np.isfinite(a)))} non-finite values',
                  config)
    for key in ('N', 'S', 'P', 'V'):
        if sizes.get(key, 0) < (1 if key == 'N' else 2 if key in 'SP' else 3):
            _fail(path, f'size {key} = {sizes.get(key)} is too small', config)
    f = np.asarray(data['frequencies'])
    if np.any(f <= 0.0) or np.any(np.diff(f) < 0.0):
        _fail(path, 'frequencies must be positive and ascending', config)
    tri = np.asarray(data['surface_triangles'])
    if tri.size and (tri.min() < 0 or tri.max() >= sizes['V']):
        _fail(path, f'surface_triangles index outside [0, {sizes["V"]})', config)
    if np.any(np.diff(np.asarray(data['s_grid'])) <= 0.0):
        _fail(path, 's_grid must be strictly ascending', config)
    ph = np.asarray(data['phase_grid'])
    if np.any(np.diff(ph) <= 0.0) or ph[0] < 0.0 or ph[-1] >= 1.0:
        _fail(path, 'phase_grid must be strictly ascending in [0, 1)', config)
    if np.any(np.asarray(data['mesh_stiffness']) <= 0.0):
        _fail(path, 'mesh_stiffness must be positive', config)
    gears = np.concatenate([np.asarray(data['mode_gear']),
                            np.asarray(data['surface_vertex_gear'])])
    if np.any((gears != 0) & (gears != 1)):
        _fail(path, 'mode_gear / surface_vertex_gear must be 0 (pinion) or 1 (wheel)', config)


def _design_load(path, value, config='<yaml>'):
    """Return design_load as a float: > 0 N, or NaN (unknown); raise BasisError otherwise."""
    try:
        load = float(np.asarray(value, dtype=np.float64).reshape(()))
    except (TypeError, ValueError) as exc:
        _fail(path, f'design_load must be one number (N), not {value!r} ({exc})', config)
    if not (math.isnan(load) or (math.isfinite(load) and load > 0.0)):
        _fail(path, f'design_load = {load!r} N: must be > 0 (or NaN: unknown)', config)
    return load


def load_basis(path, gearset=None, preset=None, order=None, config='<yaml>'):
    """
    Load and validate a modal-basis file; return a ModalBasis.

    With gearset, the file's config_hash must equal fe_hash(gearset, preset, order, ...) where
    preset, order and the contact count default to those recorded in the file, modal_damping
    is taken from gearset.damping, and the curve (phase_grid, mesh_stiffness, load_share) is at
    the gear set's rated load (``basis_at_rated_load``: recomputed from the stored compliance,
    with a logged warning, when the file's design_load differs or is missing). A file without
    design_load (written before the field) gives design_load = NaN. config names the YAML in
    error messages.
    """
    path = Path(path)
    if not path.is_file():
        _fail(path, 'file not found', config)
    data = {}
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in list(_SPEC) + ['format_version'] + list(_STRINGS)
                       if k not in npz.files]
            if missing:
                _fail(path, f'missing array(s) {", ".join(missing)}', config)
            for key in list(_SPEC) + ['format_version'] + list(_STRINGS):
                data[key] = npz[key]
            data['design_load'] = npz['design_load'] if 'design_load' in npz.files else np.nan
    except BasisError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zipfile.LargeZipFile,
            RuntimeError, MemoryError, zlib.error, struct.error) as exc:
        _fail(path, f'not a readable modal-basis .npz (corrupt or truncated: {exc})', config)
    try:
        version = int(data['format_version'])
        strings = {k: str(data[k][()]) for k in _STRINGS}
        stats = json.loads(strings['mesh_stats'])
        json.loads(strings['software'])
    except (TypeError, ValueError) as exc:
        _fail(path, f'bad scalar fields ({exc})', config)
    if version != FORMAT_VERSION:
        _fail(path, f'format_version {version}, this gear_twin reads {FORMAT_VERSION}', config)
    _validate(path, data, config)
    design_load = _design_load(path, data['design_load'], config)
    basis = ModalBasis(**{k: data[k] for k in _SPEC}, format_version=version, **strings,
                       design_load=design_load)
    if gearset is not None:
        want = fe_hash(gearset, preset or stats.get('preset'),
                       order or stats.get('order'), None, int(data['s_grid'].size))
        if want != strings['config_hash']:
            _fail(path, f'config hash {strings["config_hash"]} does not match the gear set'
                        f' ({want}: gears, material, centre distance, mesh preset/order or'
                        ' n_modes changed)', config)
        damping = np.full(basis.n_modes, gearset.damping.modal_damping_ratio)
        basis = replace(basis, modal_damping=damping)
        note = '' if not math.isnan(design_load) else (
            '; the numbers are right, rebuilding records design_load and ends this warning: '
            + REBUILD.format(config=config, path=path) + ' --force')
        basis = basis_at_rated_load(gearset, basis, source=str(path), note=note)
    return basis
