"""
FE model updating: fit uncertain blank geometry to measured natural frequencies.

An impact test gives a handful of natural frequencies and no shapes; the FE model's blank
(face width, bore, web, hub, rim: ``fe.sensitivity.PARAMETERS``) is what nobody wrote down.
``calibrate`` finds the blank whose FE frequencies match the measured ones.

Pairing (MAC-free: only frequencies are measured)
    Every FE mode is classified by gear, family (axial / torsion / in-plane), nodal diameters
    and order within that class, pair members a / b (``fe.sensitivity.classify_modes``). A
    measured frequency given with a label (``1631.48=wheel/axial/1ND/1a``) pairs with the FE
    mode of that label. Without a label the rule is: the unlabelled measured frequencies, in
    ascending order, are the lowest modes of the gear pair (both gears, bores fixed, as an
    impact test on the assembly and the paper's list): at the start geometry they take the
    labels of the FE modes of the same rank (skipping the labels given explicitly). From then
    on every measured frequency follows its label, not its rank, through the iteration; at the
    solution the report says whether the paired FE modes are still the lowest ones in the same
    order (``order_consistent``) and names any FE mode that fell between them.

Fit
    Residuals r_k = (f_k(p) - f_meas,k) / (sigma f_meas,k), sigma the stated relative frequency
    uncertainty of the measurement (default 0.5 %). Bounded least squares
    (scipy.optimize.least_squares, 'trf', parameters scaled by their start values) with the
    analytic Jacobian df_k/dp_j from the eigenvalue sensitivities on the morphed mesh. The mesh
    of the start geometry is morphed (fixed topology: the residuals are smooth in p); after
    convergence the fitted geometry is meshed afresh and the fit repeated from there
    (``remesh_passes``), so the final frequencies are those of a proper mesh of the fitted
    blank. Each solve is cached by the FE hash of the evaluated geometry, the base mesh's hash
    and the parameter list (``cache_dir``: one .npz per solve, arrays and JSON text only).

Uncertainty and identifiability
    Covariance C = (J^T J)^-1 of the sigma-scaled Jacobian at the solution (pseudo-inverse by
    SVD); std_j = sqrt(C_jj); correlations C_ij / (std_i std_j). Singular values of the
    Jacobian scaled by the parameter values (relative frequency change per relative parameter
    change, over sigma). A parameter is *not identifiable* from these data if its standard
    deviation exceeds ``IDENTIFIABLE_STD`` (10 %) of its value, or if it takes part (component
    > 0.3) in a right singular vector whose singular value is below 1e-6 of the largest.
"""

from dataclasses import dataclass, field
import hashlib
import json
import math
from pathlib import Path
import re
import time

from gear_twin.fe import sensitivity as sens
from gear_twin.fe.basis import fe_hash
from gear_twin.model.params import ConfigError, load_gearset
import numpy as np

IDENTIFIABLE_STD = 0.10     # relative std above which a parameter counts as not determined
DEFAULT_SIGMA = 0.005       # relative frequency uncertainty of a measurement (-)
LABEL_RE = re.compile(r'^(pinion|wheel)/(axial|torsion|in-plane)/(\d+)ND/(\d+)([ab]?)$')
CACHE_VERSION = 1


class CalibrationError(ValueError):
    """Bad calibration input, or a pairing that cannot be followed."""


@dataclass(frozen=True)
class Measured:
    """One measured natural frequency (Hz), optionally with the FE mode label it pairs with."""

    frequency: float
    label: str = ''

    def __post_init__(self):
        if not (math.isfinite(self.frequency) and 1.0 <= self.frequency <= 1e6):
            raise CalibrationError(f'--measured: {self.frequency!r} Hz: allowed range'
                                   ' [1, 1e6] Hz')
        if self.label and not LABEL_RE.match(self.label):
            raise CalibrationError(f'--measured: label {self.label!r}: expected'
                                   ' gear/family/<n>ND/<order>[a|b], e.g. wheel/axial/1ND/1a'
                                   ' (family axial, torsion or in-plane)')


def parse_measured(text):
    """Parse 'f1,f2,...' (Hz), each optionally 'f=label'; return a list of Measured."""
    out = []
    for item in str(text).split(','):
        item = item.strip()
        if not item:
            continue
        f, _, label = item.partition('=')
        try:
            value = float(f)
        except ValueError:
            raise CalibrationError(f'--measured: {f!r} is not a frequency in Hz; give e.g.'
                                   ' --measured 1631.48,1650.80') from None
        out.append(Measured(value, label.strip()))
    if not out:
        raise CalibrationError('--measured: no frequency given; e.g. --measured 1631.48,1650.8')
    return out


def parse_free(text, gears):
    """
    Parse '--free' names into Parameters.

    'gear.name' frees one gear's parameter; a bare 'name' frees it on every gear in gears
    (those with paired modes), one parameter per gear.
    """
    out = []
    for item in str(text).split(','):
        item = item.strip()
        if not item:
            continue
        gear, _, name = item.rpartition('.')
        names = [gear] if gear else list(gears)
        if name not in sens.PARAMETERS:
            raise CalibrationError(f'--free: {item!r}: allowed names'
                                   f' {", ".join(sens.PARAMETERS)} (optionally gear.name)')
        for g in names:
            if g not in ('pinion', 'wheel'):
                raise CalibrationError(f'--free: {item!r}: the gear must be pinion or wheel')
            p = sens.Parameter(g, name)
            if p not in out:
                out.append(p)
    if not out:
        raise CalibrationError('--free: no parameter given; e.g. --free face_width,bore_radius')
    return out


def parse_bounds(text):
    """Parse 'gear.name=lo:hi,...' (m) into {label: (lo, hi)}."""
    out = {}
    for item in str(text or '').split(','):
        item = item.strip()
        if not item:
            continue
        key, _, rng = item.partition('=')
        lo, _, hi = rng.partition(':')
        try:
            out[key.strip()] = (float(lo), float(hi))
        except ValueError:
            raise CalibrationError(f'--bounds: {item!r}: expected gear.name=lo:hi in m, e.g.'
                                   ' wheel.face_width=0.010:0.030') from None
    return out


def default_bounds(gear, name):
    """
    Plausible bounds (m) of one blank parameter of a gear, inside what ``Gear`` accepts.

    face_width: 3..15 modules (b/m of spur gears); bore_radius: 0.3 of the start .. the 1.5
    module rim limit; web thickness: 0.15 b .. b; web offset: +-(b - t)/2; hub radius: bore +
    1 module .. rim - 1 module; rim radius: hub + 1 module .. r_f - s_R,min; hub width: t ..
    2 b.
    """
    m, b = gear.module, gear.face_width
    r_f = gear.root_radius
    w = gear.web
    if name == 'face_width':
        lo, hi = 3.0 * m, 15.0 * m
        if w is not None:
            lo = max(lo, w.thickness + 2.0 * abs(w.offset))
        return lo, hi
    if name == 'bore_radius':
        hi = (r_f - 1.5 * m) * (1 - 1e-6) if w is None else w.hub_radius - m
        return 0.3 * gear.bore_radius, hi
    if name == 'web_thickness':
        return 0.15 * b, b - 2.0 * abs(w.offset)
    if name == 'web_offset':
        lim = 0.5 * (b - w.thickness)
        return -lim, lim
    if name == 'hub_radius':
        return gear.bore_radius + m, w.rim_radius - m
    if name == 'rim_radius':
        return w.hub_radius + m, r_f - gear.rim_thickness_min * (1 + 1e-6)
    if name == 'hub_width':
        return w.thickness + 2.0 * abs(w.offset), 2.0 * b
    raise CalibrationError(f'no bounds for {name}')


@dataclass
class SolveCache:
    """Solves by key in a directory: one .npz (arrays + JSON text, no pickle) per solve."""

    directory: object = None
    hits: int = 0
    solves: int = 0
    memory: dict = field(default_factory=dict)

    def _path(self, key):
        return None if self.directory is None else Path(self.directory) / f'solve_{key}.npz'

    def get(self, key):
        if key in self.memory:
            self.hits += 1
            return self.memory[key]
        path = self._path(key)
        if path is None or not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as d:
                out = {'omega2': d['omega2'], 'd_frequency': d['d_frequency'],
                       'frequencies': d['frequencies'],
                       'classes': json.loads(str(d['classes'])),
                       'residual_equation': float(d['residual_equation'])}
        except (OSError, ValueError, KeyError):
            return None          # unreadable cache entry: solve again (and overwrite it)
        self.memory[key] = out
        self.hits += 1
        return out

    def put(self, key, value):
        self.memory[key] = value
        path = self._path(key)
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix('.tmp.npz')
        np.savez(tmp, omega2=value['omega2'], d_frequency=value['d_frequency'],
                 frequencies=value['frequencies'], classes=json.dumps(value['classes']),
                 residual_equation=value['residual_equation'])
        tmp.replace(path)


@dataclass
class _Model:
    """Morphed-mesh evaluation of the measured gears at parameter values."""

    base: object                 # GearSet the meshes were made for
    meshes: dict                 # gear -> GearMesh
    params: list
    n_modes: int
    preset: str
    order: int
    cache: SolveCache
    solver: str = 'scipy'
    progress: object = None

    def evaluate(self, gearset, derivatives=True):
        """Return {gear: solve dict} at gearset (cached)."""
        out = {}
        for g, mesh in self.meshes.items():
            own = [p for p in self.params if p.gear == g]
            key = hashlib.sha256(json.dumps({
                'v': CACHE_VERSION, 'fe': fe_hash(gearset, repr(self.preset), self.order,
                                                  self.n_modes),
                'base': fe_hash(self.base, repr(self.preset), self.order, self.n_modes),
                'gear': g, 'params': [p.label for p in own], 'd': bool(derivatives),
                'solver': self.solver}).encode()).hexdigest()[:20]
            hit = self.cache.get(key)
            if hit is None:
                t0 = time.perf_counter()
                r = sens.solve_morphed(mesh, self.base, gearset, own, self.n_modes, gears=(g,),
                                       solver=self.solver, derivatives=derivatives)
                hit = {'omega2': r.omega2, 'frequencies': r.frequencies,
                       'd_frequency': r.d_frequency, 'classes': r.classes,
                       'residual_equation': r.residual_equation}
                self.cache.put(key, hit)
                self.cache.solves += 1
                if self.progress:
                    self.progress('solve', time.perf_counter() - t0)
            full = np.zeros((len(hit['frequencies']), len(self.params)))
            cols = [j for j, p in enumerate(self.params) if p.gear == g]
            if cols:
                full[:, cols] = hit['d_frequency']
            out[g] = dict(hit, d_frequency_all=full)
        return out


def _find(solves, label):
    g = label.split('/', 1)[0]
    for i, c in enumerate(solves[g]['classes']):
        if c['label'] == label:
            return g, i
    found = ', '.join(c['label'] for c in solves[g]['classes'])
    raise CalibrationError(f'pairing: the FE mode {label} is not among the computed modes of'
                           f' the {g} ({found}); give more modes (--modes) or label the'
                           ' measured frequency explicitly')


def _mesh_gears(gearset, gears, preset, order):
    """Mesh each gear alone (bores fixed, the gears do not couple); preset: name or MeshSize."""
    from gear_twin.fe.mesh import mesh_single_gear
    if isinstance(preset, str):
        return {g: mesh_single_gear(gearset, g, preset, order=order) for g in gears}
    return {g: mesh_single_gear(gearset, g, sizes=preset, order=order) for g in gears}


def pair_modes(gearset, measured, preset='coarse', order=2, n_modes=None, cache=None,
               solver='scipy', progress=None):
    """
    Pair measured frequencies with FE modes at gearset (the rule in the module docstring).

    Returns (labels per measured, table rows of the start geometry's lowest modes).
    """
    n = int(n_modes or len(measured) + 6)
    cache = cache or SolveCache()
    model = _Model(gearset, _mesh_gears(gearset, ('pinion', 'wheel'), preset, order), [], n,
                   preset, order, cache, solver, progress)
    solves = model.evaluate(gearset, derivatives=False)
    modes = sorted(((f, c['label']) for g in solves for f, c in
                    zip(solves[g]['frequencies'], solves[g]['classes'])))
    given = {m.label for m in measured if m.label}
    free_labels = [lab for _, lab in modes if lab not in given]
    order_idx = sorted((i for i, m in enumerate(measured) if not m.label),
                       key=lambda i: measured[i].frequency)
    labels = [m.label for m in measured]
    for rank, i in enumerate(order_idx):
        labels[i] = free_labels[rank]
    for lab in labels:
        _find(solves, lab)
    return labels, modes


@dataclass(frozen=True)
class CalibrationResult:
    """The fitted blank, its uncertainty and the residuals."""

    gearset: object                  # fitted GearSet
    start: object                    # start GearSet
    params: list                     # Parameters
    values: np.ndarray               # fitted values (m)
    start_values: np.ndarray
    std: np.ndarray                  # standard deviations (m), inf if undetermined
    correlation: np.ndarray          # (P, P)
    singular_values: np.ndarray      # of the scaled Jacobian (dimensionless)
    identifiable: list               # bool per parameter
    at_bound: list                   # '' | 'lower' | 'upper' per parameter
    bounds: list                     # (lo, hi) per parameter
    measured: list                   # Measured
    labels: list                     # FE mode label per measured
    fe_frequencies: np.ndarray       # Hz, fresh mesh of the fitted blank (preset)
    start_frequencies: np.ndarray    # Hz, start geometry
    residual_pct: np.ndarray         # 100 (f_fe - f_meas) / f_meas
    order_consistent: bool
    intruders: list                  # FE modes (label, Hz) between the paired ones, unpaired
    sigma: float
    preset: str
    order: int
    fe_solves: int
    cache_hits: int
    seconds: float
    passes: list                     # per pass: values, cost, nfev
    confirm: dict = None             # {'preset', 'frequencies', 'residual_pct', 'labels'}

    @property
    def max_residual_pct(self):
        """Largest |residual| (%) of the fitted model (preset of the fit)."""
        return float(np.max(np.abs(self.residual_pct)))


def _uncertainty(jac, values):
    """Covariance-based std, correlation, singular values and null directions (see module)."""
    u, s, vt = np.linalg.svd(jac, full_matrices=True)
    p = jac.shape[1]
    sv = np.zeros(p)
    sv[:len(s)] = s
    tiny = sv < 1e-6 * max(sv.max(), 1e-300)
    inv = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, sv) ** 2)
    cov = (vt.T * inv) @ vt
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    null = np.zeros(p, dtype=bool)
    for i in np.nonzero(tiny)[0]:
        null |= np.abs(vt[i]) > 0.3
    std = np.where(null, np.inf, std)
    with np.errstate(invalid='ignore', divide='ignore'):
        corr = cov / np.outer(std, std)
    corr[~np.isfinite(corr)] = np.nan
    np.fill_diagonal(corr, 1.0)
    scaled = np.linalg.svd(jac * values[None, :], compute_uv=False)
    sv_scaled = np.zeros(p)
    sv_scaled[:len(scaled)] = scaled
    return std, corr, sv_scaled, null


def calibrate(gearset, measured, params, bounds=None, preset='coarse', order=2, n_modes=None,
              sigma=DEFAULT_SIGMA, cache_dir=None, remesh_passes=1, solver='scipy',
              progress=None, ftol=1e-8, max_nfev=40, labels=None, jacobian='analytic'):
    """
    Fit the Parameters params of gearset to the measured frequencies; return CalibrationResult.

    bounds: {label: (lo, hi)} overriding ``default_bounds``; sigma: relative frequency
    uncertainty of the measurement (-); remesh_passes: fresh meshes of the fitted geometry to
    refit from (0: stay on the morphed start mesh); progress(kind, seconds) is called after
    every FE solve. labels: the pairing (default ``pair_modes`` at the start geometry).
    jacobian: 'analytic' (the eigenvalue sensitivities) or 'fd' (least_squares' own forward
    differences of re-solved frequencies, step 1e-5 relative: the peer of bench/calibrate.py).
    """
    if jacobian not in ('analytic', 'fd'):
        raise CalibrationError(f'jacobian = {jacobian!r}: allowed analytic, fd')
    from scipy.optimize import least_squares

    t0 = time.perf_counter()
    if not (0.0 < sigma < 0.5):
        raise CalibrationError(f'sigma = {sigma!r}: the relative frequency uncertainty must be'
                               ' in (0, 0.5)')
    cache = SolveCache(cache_dir)
    n = int(n_modes or len(measured) + 6)
    if labels is None:
        labels, _ = pair_modes(gearset, measured, preset, order, n, cache, solver, progress)
    gears = sorted({lab.split('/', 1)[0] for lab in labels})
    x0 = np.array([sens.gear_value(getattr(gearset, p.gear), p.name) for p in params])
    lims = []
    for p, v in zip(params, x0):
        lo, hi = (bounds or {}).get(p.label) or default_bounds(getattr(gearset, p.gear), p.name)
        if not lo < hi:
            raise CalibrationError(f'--bounds {p.label}={lo:g}:{hi:g}: lo must be < hi (m)')
        if not lo <= v <= hi:
            raise CalibrationError(f'{p.label} = {v:g} m (the start value) is outside its'
                                   f' bounds [{lo:g}, {hi:g}] m: widen --bounds')
        lims.append((lo, hi))
    f_meas = np.array([m.frequency for m in measured])
    passes = []
    base = gearset
    x = x0.copy()
    start_freq = None
    for npass in range(remesh_passes + 1):
        model = _Model(base, _mesh_gears(base, gears, preset, order), params, n, preset, order,
                       cache, solver, progress)

        def at(xv, model=model):
            try:
                gs = sens.with_values(gearset, params, xv)
            except ConfigError as exc:
                raise CalibrationError(f'a trial blank is invalid ({exc}); narrow --bounds')
            try:
                solves = model.evaluate(gs, derivatives=jacobian == 'analytic')
            except ValueError as exc:
                raise CalibrationError(str(exc)) from None
            f = np.zeros(len(measured))
            jac = np.zeros((len(measured), len(params)))
            for k, lab in enumerate(labels):
                g, i = _find(solves, lab)
                f[k] = solves[g]['frequencies'][i]
                jac[k] = solves[g]['d_frequency_all'][i]
            return f, jac, solves

        def fun(xv):
            f, _, _ = at(xv)
            return (f - f_meas) / (sigma * f_meas)

        def jac(xv):
            _, j, _ = at(xv)
            return j / (sigma * f_meas)[:, None]

        if start_freq is None:
            start_freq = at(x)[0]
        analytic = jacobian == 'analytic'
        sol = least_squares(fun, x, jac=jac if analytic else '2-point',
                            diff_step=None if analytic else 1e-5,
                            bounds=(np.array([b[0] for b in lims]),
                                    np.array([b[1] for b in lims])),
                            x_scale=np.abs(x0), method='trf', ftol=ftol, xtol=1e-8,
                            gtol=1e-10, max_nfev=max_nfev)
        passes.append({'values': sol.x.tolist(), 'cost': float(sol.cost), 'nfev': int(sol.nfev),
                       'status': int(sol.status), 'base': 'start mesh' if npass == 0 else
                       f'fresh mesh of pass {npass}'})
        moved = np.max(np.abs(sol.x - x) / np.abs(x0))
        x = sol.x
        if npass < remesh_passes:
            base = sens.with_values(gearset, params, x)
            if npass > 0 and moved < 1e-4:
                break
    fitted = sens.with_values(gearset, params, x)
    final = _Model(fitted, _mesh_gears(fitted, ('pinion', 'wheel'), preset, order), params, n,
                   preset, order, cache, solver, progress)
    solves = final.evaluate(fitted)
    f_fit = np.zeros(len(measured))
    jac_fit = np.zeros((len(measured), len(params)))
    for k, lab in enumerate(labels):
        g, i = _find(solves, lab)
        f_fit[k] = solves[g]['frequencies'][i]
        jac_fit[k] = solves[g]['d_frequency_all'][i]
    std, corr, sv, null = _uncertainty(jac_fit / (sigma * f_meas)[:, None], x)
    ident = [bool(not null[j] and std[j] <= IDENTIFIABLE_STD * abs(x[j]))
             for j in range(len(params))]
    at_bound = ['lower' if abs(v - lo) <= 1e-6 * abs(v) else 'upper'
                if abs(v - hi) <= 1e-6 * abs(v) else '' for v, (lo, hi) in zip(x, lims)]
    # order check: are the paired FE modes the lowest ones, in the measured order?
    modes = sorted(((f, c['label']) for g in solves for f, c in
                    zip(solves[g]['frequencies'], solves[g]['classes'])))
    paired = set(labels)
    top = max(f_fit)
    intruders = [(lab, float(f)) for f, lab in modes if lab not in paired and f <= top]
    rank_meas = np.argsort(np.argsort(f_meas))
    rank_fe = np.argsort(np.argsort(f_fit))
    consistent = not intruders and bool(np.all(rank_meas == rank_fe))
    return CalibrationResult(
        gearset=fitted, start=gearset, params=list(params), values=x, start_values=x0,
        std=std, correlation=corr, singular_values=sv, identifiable=ident, at_bound=at_bound,
        bounds=lims, measured=list(measured), labels=list(labels), fe_frequencies=f_fit,
        start_frequencies=np.asarray(start_freq), residual_pct=100.0 * (f_fit / f_meas - 1.0),
        order_consistent=consistent, intruders=intruders, sigma=sigma, preset=preset,
        order=order, fe_solves=cache.solves, cache_hits=cache.hits,
        seconds=time.perf_counter() - t0, passes=passes)


def confirm(result, preset='medium', order=None, n_modes=None, solver='scipy', progress=None,
            cache_dir=None):
    """Mesh the fitted blank with another preset, pair by label; return result with confirm."""
    from dataclasses import replace
    order = result.order if order is None else order
    n = int(n_modes or len(result.measured) + 6)
    gears = sorted({lab.split('/', 1)[0] for lab in result.labels})
    cache = SolveCache(cache_dir)
    model = _Model(result.gearset, _mesh_gears(result.gearset, gears, preset, order), [], n,
                   preset, order, cache, solver, progress)
    solves = model.evaluate(result.gearset, derivatives=False)
    f = np.array([solves[g]['frequencies'][i] for g, i in
                  (_find(solves, lab) for lab in result.labels)])
    f_meas = np.array([m.frequency for m in result.measured])
    conf = {'preset': preset, 'order': order, 'frequencies': f.tolist(),
            'residual_pct': (100.0 * (f / f_meas - 1.0)).tolist(), 'fe_solves': cache.solves}
    return replace(result, confirm=conf, fe_solves=result.fe_solves + cache.solves)


def report_lines(result, start_modes=None):
    """Plain-text tables: pairing and residuals, parameters with uncertainty, identifiability."""
    out = [f'pairing rule: {"explicit labels / " if any(m.label for m in result.measured) else ""}'
           'unlabelled measured frequencies, ascending, are the lowest FE modes of the pair at'
           ' the start geometry; each then follows its mode label (gear/family/ND/order).']
    conf = result.confirm
    head = (f'{"measured Hz":>12} {"FE mode":<24} {"start Hz":>9} {"fit Hz":>9} {"res %":>7}'
            + (f' {conf["preset"] + " Hz":>10} {"res %":>7}' if conf else ''))
    out.append(head)
    for k, m in enumerate(result.measured):
        row = (f'{m.frequency:12.2f} {result.labels[k]:<24} {result.start_frequencies[k]:9.1f}'
               f' {result.fe_frequencies[k]:9.1f} {result.residual_pct[k]:+7.2f}')
        if conf:
            row += f' {conf["frequencies"][k]:10.1f} {conf["residual_pct"][k]:+7.2f}'
        out.append(row)
    out.append(f'order check: {"consistent" if result.order_consistent else "NOT consistent"}'
               + ('' if not result.intruders else ' (unpaired FE modes among the measured: '
                  + ', '.join(f'{lab} {f:.1f} Hz' for lab, f in result.intruders) + ')'))
    out.append(f'{"parameter":<22} {"start mm":>9} {"fit mm":>9} {"std mm":>8} {"bounds mm":>17}'
               '  note')
    for j, p in enumerate(result.params):
        lo, hi = result.bounds[j]
        std = result.std[j]
        note = [] if result.identifiable[j] else ['NOT identifiable from these data']
        if result.at_bound[j]:
            note.append(f'at its {result.at_bound[j]} bound')
        out.append(f'{p.label:<22} {1e3 * result.start_values[j]:9.3f} '
                   f'{1e3 * result.values[j]:9.3f} '
                   + (f'{1e3 * std:8.3f}' if np.isfinite(std) else f'{"inf":>8}')
                   + f' {1e3 * lo:8.3f}..{1e3 * hi:<8.3f}  ' + '; '.join(note))
    out.append('singular values of the scaled Jacobian (rel. frequency / rel. parameter / sigma):'
               ' ' + ', '.join(f'{s:.3g}' for s in result.singular_values))
    if len(result.params) > 1:
        out.append('parameter correlations:')
        for j, p in enumerate(result.params):
            out.append(f'  {p.label:<22} ' + ' '.join(
                f'{c:+.2f}' if np.isfinite(c) else '  nan' for c in result.correlation[j]))
    out.append(f'sigma (measurement) = {100 * result.sigma:g} % of each frequency; FE solves'
               f' {result.fe_solves} (cache hits {result.cache_hits}), {result.seconds:.1f} s,'
               f' preset {result.preset}, order {result.order}')
    return out


def _preset_name(preset):
    return preset if isinstance(preset, str) else 'custom'


# ---------------------------------------------------------------------------------------------
# Calibrated YAML

def _yaml_paths(gear_key, p):
    path = sens.PARAMETERS[p.name][0].split('.')
    return [gear_key] + path


def write_calibrated_yaml(source, out, result, command=''):
    """
    Write source YAML with the fitted values (m) in place, each with a comment on its origin.

    The rest of the file (comments, order) is kept. Keys absent in the source are inserted
    under their parent. The written file is read back and checked against the fitted values.
    """
    lines = Path(source).read_text().splitlines()
    preset = _preset_name(result.preset)
    meas = ', '.join(f'{m.frequency:g}' for m in result.measured)
    conf = result.confirm
    for j, p in enumerate(result.params):
        path = _yaml_paths(p.gear, p)
        std = result.std[j]
        unc = f'+- {std * 1e3:.3f} mm (1 sigma)' if np.isfinite(std) else 'NOT identifiable'
        note = (f'CALIBRATED by gear_twin_calibrate to the measured {meas} Hz (sigma'
                f' {100 * result.sigma:g} %), {preset} tet{4 if result.order == 1 else 10}'
                f' mesh: {unc}; max residual {result.max_residual_pct:.2f} %'
                + (f' ({conf["preset"]}: {max(abs(r) for r in conf["residual_pct"]):.2f} %)'
                   if conf else '')
                + (f'; AT ITS {result.at_bound[j].upper()} BOUND' if result.at_bound[j]
                   else '') + f'; start {result.start_values[j]:.6g}')
        lines = _set_yaml_value(lines, path, f'{result.values[j]:.6g}', note, source)
    by = f': {command}' if command else ''
    head = ['# Calibrated gear set written by gear_twin_calibrate' + by,
            f'# from {source}; fitted: ' + ', '.join(p.label for p in result.params)]
    Path(out).write_text('\n'.join(head + lines) + '\n')
    back = load_gearset(out)
    for p, v in zip(result.params, result.values):
        got = sens.gear_value(getattr(back, p.gear), p.name)
        if not math.isclose(got, v, rel_tol=1e-5):
            raise CalibrationError(f'{out}: {p.label} reads back as {got!r}, expected {v!r}')
    return out


def _set_yaml_value(lines, path, value, note, source):
    """Set the scalar at path in block-style YAML lines (2-space indents); insert if absent."""
    stack = []
    parent_line = {(): -1}
    for i, line in enumerate(lines):
        s = line.split('#', 1)[0].rstrip()
        if not s.strip() or s.lstrip().startswith('-'):
            continue
        indent = len(s) - len(s.lstrip())
        mt = re.match(r'^\s*([A-Za-z_][\w]*)\s*:(.*)$', s)
        if not mt:
            continue
        while stack and stack[-1][0] >= indent:
            stack.pop()
        stack.append((indent, mt.group(1)))
        keys = tuple(k for _, k in stack)
        parent_line[keys] = i
        if list(keys) == path:
            if not mt.group(2).strip():
                raise CalibrationError(f'{source}: {".".join(path)} is a mapping, not a value')
            lines[i] = f'{" " * indent}{path[-1]}: {value}   # {note}'
            return lines
    parent = tuple(path[:-1])
    if parent not in parent_line or parent_line[parent] < 0:
        raise CalibrationError(f'{source}: no {".".join(parent)} mapping to put'
                               f' {path[-1]} in')
    i = parent_line[parent]
    indent = 2 * len(parent)
    # insert after the parent's last line of the same block
    j = i + 1
    while j < len(lines):
        s = lines[j].split('#', 1)[0].rstrip()
        if s.strip() and len(s) - len(s.lstrip()) < indent:
            break
        j += 1
    while j > i + 1 and not lines[j - 1].strip():
        j -= 1
    lines.insert(j, f'{" " * indent}{path[-1]}: {value}   # {note}')
    return lines


def result_json(result):
    """Return a JSON-able summary of a CalibrationResult."""
    return {
        'params': [p.label for p in result.params], 'values_m': result.values.tolist(),
        'start_m': result.start_values.tolist(),
        'std_m': [float(s) if np.isfinite(s) else None for s in result.std],
        'identifiable': result.identifiable, 'at_bound': result.at_bound,
        'bounds_m': [list(b) for b in result.bounds],
        'singular_values': result.singular_values.tolist(),
        'correlation': [[None if not np.isfinite(c) else float(c) for c in row]
                        for row in result.correlation],
        'measured_hz': [m.frequency for m in result.measured], 'labels': result.labels,
        'fe_hz': result.fe_frequencies.tolist(), 'start_hz': result.start_frequencies.tolist(),
        'residual_pct': result.residual_pct.tolist(),
        'max_residual_pct': result.max_residual_pct,
        'order_consistent': result.order_consistent, 'intruders': result.intruders,
        'sigma': result.sigma, 'preset': _preset_name(result.preset), 'order': result.order,
        'fe_solves': result.fe_solves, 'cache_hits': result.cache_hits,
        'seconds': result.seconds, 'passes': result.passes, 'confirm': result.confirm,
    }


def stored_rows(path):
    """
    Rows (quantity, paper, twin, note) of a stored calibration JSON for the demo's table.

    Empty if the file is missing or unreadable (the demo then shows no calibration rows).
    """
    try:
        d = json.loads(Path(path).read_text())
        fit = ', '.join(f'{lab.split(".", 1)[1]} {1e3 * v:.2f} mm' for lab, v in
                        zip(d['params'], d['values_m']))
        bound = [lab for lab, b in zip(d['params'], d.get('at_bound', [])) if b]
        rows = [('calibrated blank (gear_twin_calibrate)', 'not given', fit,
                 f'{d["preset"]} fit to the four modes, max residual'
                 f' {d["max_residual_pct"]:.2f} %'
                 + (f'; {", ".join(bound)} at its bound' if bound else ''))]
        conf = d.get('confirm') or {}
        for k, (f_m, f_fe) in enumerate(zip(d['measured_hz'], d['fe_hz'])):
            note = f'{100.0 * (f_fe - f_m) / f_m:+.2f} % ({d["labels"][k]})'
            if conf:
                note += f'; {conf["preset"]} {conf["frequencies"][k]:.1f} Hz'
            rows.append((f'mode {k + 1}, calibrated blank (Hz)', f'{f_m:.2f}', f'{f_fe:.1f}',
                         note))
        return rows
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        return []
