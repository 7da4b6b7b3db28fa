"""
Resonance map: mesh-frequency harmonics against the mesh mode and the FE body modes.

The mesh excitation (stiffness variation, transmission error) has harmonics h f_z with
f_z = z1 omega1 / (2 pi). A harmonic within a relative band (default +-10 %) of a natural
frequency raises a warning; a Campbell table lists the harmonic frequencies over a speed range
and the speeds at which each harmonic crosses each mode. Frequencies in Hz, speeds in rad/s.
"""

from dataclasses import dataclass
import math

from gear_twin.model.geometry import pair_geometry
import numpy as np


@dataclass(frozen=True)
class Mode:
    """A natural frequency the mesh can excite."""

    name: str
    frequency: float      # Hz

    def __post_init__(self):
        if not (math.isfinite(self.frequency) and self.frequency > 0.0):
            raise ValueError(f'Mode {self.name!r}: frequency {self.frequency!r} Hz must be > 0')


def mesh_mode_frequency(gearset, mean_stiffness=None):
    """
    Return the undamped mesh-mode frequency sqrt(c / m_e) / (2 pi) (Hz) of the two-mass model.

    mean_stiffness: mean mesh stiffness (N/m); by default the ISO c_gamma_alpha b of
    iso6336.mesh_stiffness_per_width (the dynamics' own value when mesh_stiffness exists).
    """
    geom = pair_geometry(gearset)
    if mean_stiffness is None:
        from gear_twin.model.iso6336 import mesh_stiffness_per_width
        b = min(gearset.pinion.face_width, gearset.wheel.face_width)
        mean_stiffness = mesh_stiffness_per_width(gearset)[1] * b
    return math.sqrt(mean_stiffness / geom.equivalent_mass) / (2.0 * math.pi)


def modes_of(gearset, model=None, basis=None, n_body=None):
    """
    Collect the modes to watch: the mesh mode and the FE body modes of the basis.

    The mesh mode comes from the dynamics model's mean stiffness when given (attribute
    stiffness.mean of MeshModel), else from the ISO mesh stiffness. Body modes: the first
    n_body basis frequencies (all by default), named by gear.
    """
    k = None
    if model is not None:
        curve = getattr(model, 'stiffness', None) or getattr(model, 'stiffness_curve', None)
        k = getattr(curve, 'mean', None)
    modes = [Mode('mesh mode', mesh_mode_frequency(gearset, k))]
    if basis is not None:
        freqs = np.asarray(basis.frequencies, dtype=float)
        gear = np.asarray(getattr(basis, 'mode_gear', np.zeros(freqs.size)), dtype=int)
        n = freqs.size if n_body is None else min(int(n_body), freqs.size)
        for i in range(n):
            who = 'pinion' if gear[i] == 0 else 'wheel'
            modes.append(Mode(f'{who} body mode {i + 1}', float(freqs[i])))
    return tuple(modes)


def mesh_frequency(teeth, speed):
    """Return the mesh frequency z1 |omega1| / (2 pi) (Hz) for pinion speed speed (rad/s)."""
    return teeth * np.abs(np.asarray(speed, dtype=float)) / (2.0 * math.pi)


@dataclass(frozen=True)
class CampbellTable:
    """Harmonic frequencies over a speed range and their crossings with the modes."""

    speeds: np.ndarray                 # (S,) pinion speed (rad/s)
    harmonics: np.ndarray              # (H,) harmonic orders 1..H
    harmonic_frequencies: np.ndarray   # (S, H) Hz
    mode_names: tuple                  # (M,)
    mode_frequencies: np.ndarray       # (M,) Hz
    crossing_speeds: np.ndarray        # (M, H) rad/s at which harmonic h hits mode m

    def in_range(self):
        """Return (mode name, harmonic, speed rad/s) of crossings inside the speed range."""
        lo, hi = float(self.speeds.min()), float(self.speeds.max())
        out = []
        for m, name in enumerate(self.mode_names):
            for j, h in enumerate(self.harmonics):
                w = float(self.crossing_speeds[m, j])
                if lo <= w <= hi:
                    out.append((name, int(h), w))
        return sorted(out, key=lambda r: r[2])


def campbell(modes, teeth, speeds, harmonics=4):
    """Build the Campbell table of harmonics 1..harmonics of the mesh frequency."""
    speeds = np.asarray(speeds, dtype=float)
    h = np.arange(1, int(harmonics) + 1)
    f_z = mesh_frequency(teeth, speeds)
    mf = np.array([m.frequency for m in modes])
    cross = 2.0 * math.pi * mf[:, None] / (h[None, :] * teeth)
    return CampbellTable(speeds=speeds, harmonics=h, harmonic_frequencies=f_z[:, None] * h,
                         mode_names=tuple(m.name for m in modes), mode_frequencies=mf,
                         crossing_speeds=cross)


class ResonanceChecker:
    """
    Live check of the mesh harmonics against the modes at the current speed.

    check(speed) returns the warnings active at that speed; new_warnings(speed) returns only
    those that were not active at the previous call (for logs and /diagnostics events).
    """

    def __init__(self, modes, teeth, harmonics=4, band=0.10):
        """Watch modes for harmonics 1..harmonics of z1 = teeth within +-band (relative)."""
        if not (0.0 < band < 1.0):
            raise ValueError(f'ResonanceChecker: band = {band!r} must be in (0, 1)')
        if int(harmonics) < 1:
            raise ValueError(f'ResonanceChecker: harmonics = {harmonics!r} must be >= 1')
        self.modes = tuple(modes)
        self.teeth = int(teeth)
        self.harmonics = int(harmonics)
        self.band = float(band)
        self._freq = np.array([m.frequency for m in self.modes])
        self._active = frozenset()
        self._cache = (None, None, None, {})     # (speed, band, harmonics) -> hits

    def reset(self):
        """Forget which warnings are active."""
        self._active = frozenset()

    def _hits(self, speed):
        # The node calls this for every block at an often constant speed: reuse the last
        # result while speed, band and harmonics are unchanged (texts depend on nothing else).
        key = (speed, self.band, self.harmonics)
        if key == self._cache[:3]:
            return self._cache[3]
        out = self._compute_hits(speed)
        self._cache = key + (out,)
        return out

    def _compute_hits(self, speed):
        f_z = float(mesh_frequency(self.teeth, speed))
        if not math.isfinite(f_z) or f_z <= 0.0 or self._freq.size == 0:
            return {}
        h = np.arange(1, self.harmonics + 1)
        rel = h[:, None] * f_z / self._freq[None, :] - 1.0           # (H, M)
        out = {}
        for i, m in zip(*np.nonzero(np.abs(rel) <= self.band)):
            hh = int(h[i])
            out[(int(m), hh)] = (
                f'resonance: {hh} x mesh frequency = {hh * f_z:.1f} Hz is '
                f'{round(100.0 * rel[i, m], 1) + 0.0:+.1f} % from {self.modes[m].name} '
                f'({self._freq[m]:.1f} Hz) at {abs(speed) * 30.0 / math.pi:.0f} rpm')
        return out

    def check(self, speed):
        """Return the warnings (tuple of str) active at pinion speed speed (rad/s)."""
        hits = self._hits(speed)
        self._active = frozenset(hits)
        return tuple(hits[k] for k in sorted(hits))

    def new_warnings(self, speed):
        """Return only the warnings that became active since the previous call."""
        before = self._active
        hits = self._hits(speed)
        self._active = frozenset(hits)
        return tuple(hits[k] for k in sorted(hits) if k not in before)

    @property
    def active(self):
        """Return the keys (mode index, harmonic) of the warnings active at the last call."""
        return self._active
