"""What a replay reports: the summary (`ReplaySummary.text`), the resonance table and its file."""

from dataclasses import dataclass, field
import math
from pathlib import Path
from typing import Dict, Optional, Tuple

from gear_twin.bag.inputs import TopicChoice
from gear_twin.model.settling import SETTLING_TOLERANCE
import numpy as np


@dataclass(frozen=True)
class ReplaySummary:
    """Outcome of replay_bag: inputs, rejections, output files and the peak loads (SI)."""

    bag: str
    topics: TopicChoice
    input_messages: int
    accepted: Dict[str, int]
    rejected: Dict[str, int]
    read_report: str
    read_complete: bool
    twin_seconds: float
    wall_seconds: float
    internal_rate: float
    output_rate: float
    windows: int
    core: str
    peak_force_dynamic: float
    peak_force_static: float
    peak_dynamic_factor: float
    max_root_stress_pinion: float
    max_root_stress_wheel: float
    max_contact_stress: float
    damage_pinion: float
    damage_wheel: float
    life_remaining_pinion: float
    life_remaining_wheel: float
    warnings: Tuple[str, ...]
    lost_estimated: Dict[str, int] = field(default_factory=dict)   # samples missing (holes)
    hole_windows: int = 0               # windows interpolated across a hole (flag 32)
    settling_seconds: float = 0.0       # start transient left out of the peaks (s, per start)
    settling_windows: int = 0           # windows flagged settling, not in the peaks
    core_cpu_seconds: float = 0.0       # CPU time inside the twin core (its thread)
    cpu_seconds: float = 0.0            # CPU time of the whole twin phase, all threads
    out_dir: Optional[str] = None
    out_messages: int = 0
    out_bytes: int = 0
    rerun_path: Optional[str] = None
    errors: Tuple[str, ...] = field(default_factory=tuple)
    input_counts: Dict[str, int] = field(default_factory=dict)  # input messages read per topic
    input_expected: Optional[int] = None    # input messages the bag lists (None: no count)
    expected_source: str = ''               # 'metadata.yaml', 'MCAP summary' or why none
    bag_messages: Optional[int] = None      # all messages the bag lists, every topic
    read_problems: Tuple[str, ...] = ()     # what the reader met (damaged files, metadata)
    resonance_table: Tuple['ResonanceRow', ...] = ()
    warnings_file: Optional[str] = None

    @property
    def partial(self):
        """Return True when the input was not read whole (exit code PARTIAL_EXIT of the CLI)."""
        return (not self.read_complete
                or (self.input_expected is not None
                    and self.input_messages < self.input_expected))

    @property
    def real_time_factor(self):
        """Twin seconds per wall second."""
        return self.twin_seconds / self.wall_seconds if self.wall_seconds > 0 else math.inf

    def text(self):
        """Return the multi-line summary the CLI prints."""
        t = self.topics
        lines = [f'bag            {self.bag}: {self._read_text()}']
        if self.partial:
            lines.append(f'WARNING        partial input: {self._partial_text()}; the results '
                         f'cover only what was read (exit code {PARTIAL_EXIT})')
        lines += [f'warning        {p}' for p in self.read_problems]
        lines += [
            f'inputs         torque {t.torque or t.joint_states}, speed '
            f'{t.speed or t.joint_states}; accepted torque {self.accepted.get("torque", 0)}, '
            f'speed {self.accepted.get("speed", 0)}',
        ]
        rej = {k: v for k, v in self.rejected.items() if v}
        lines.append('rejected       ' + (', '.join(f'{k} {v}' for k, v in rej.items())
                                          if rej else 'none'))
        lost = {k: v for k, v in self.lost_estimated.items() if v}
        lines.append('lost (stamps)  ' + (', '.join(f'{k} {v}' for k, v in lost.items())
                                          + f'; {self.hole_windows} window(s) flagged'
                                          ' hole_interpolated' if lost else 'none'))
        lines.append('skipped topics ' + (', '.join(f'{k} ({v})' for k, v in t.skipped.items())
                                          if t.skipped else 'none'))
        lines += [
            f'twin           {self.twin_seconds:.3f} s at {self.internal_rate:g} Hz in '
            f'{self.wall_seconds:.2f} s wall (x{self.real_time_factor:.1f} real time), '
            f'{self.windows} windows at {self.output_rate:g} Hz, core {self.core}',
            f'cpu            twin core {self.core_cpu_seconds:.2f} s, replay total '
            f'{self.cpu_seconds:.2f} s (all threads)',
            'start          in static equilibrium of the first sample; peaks below leave out',
            f'               {self.settling_windows} settling window(s) ('
            f'{self.settling_seconds * 1e3:.1f} ms per start: transient < '
            f'{SETTLING_TOLERANCE:g} of its initial size after it)',
            f'peak force     dynamic {self.peak_force_dynamic:.6g} N, static '
            f'{self.peak_force_static:.6g} N, K_v max {self.peak_dynamic_factor:.4f}',
            f'max stress     root pinion {self.max_root_stress_pinion / 1e6:.4g} MPa, root '
            f'wheel {self.max_root_stress_wheel / 1e6:.4g} MPa, contact '
            f'{self.max_contact_stress / 1e6:.4g} MPa',
            f'damage         pinion {self.damage_pinion:.4g}, wheel {self.damage_wheel:.4g}; '
            f'life remaining pinion {_life_text(self.life_remaining_pinion)}, wheel '
            f'{_life_text(self.life_remaining_wheel)}',
        ]
        lines += self._warnings_text()
        if self.out_dir:
            lines.append(f'output bag     {self.out_dir}: {self.out_messages} messages, '
                         f'{self.out_bytes / 1e6:.2f} MB')
        if self.rerun_path:
            lines.append(f'rerun          {self.rerun_path}')
        for e in self.errors:
            lines.append(f'error          {e}')
        return '\n'.join(lines)

    def _read_text(self):
        counts = ', '.join(f'{topic} {n}' for topic, n in self.input_counts.items())
        text = f'read {self.input_messages} input messages' + (f' ({counts})' if counts else '')
        if self.input_expected is not None:
            text += f' of {self.input_expected} listed in its {self.expected_source}'
            if self.bag_messages is not None and self.bag_messages > self.input_expected:
                text += (f'; {self.bag_messages - self.input_expected} messages on other '
                         'topics not read')
        else:
            text += f' (no message count to compare with: {self.expected_source})'
        return text

    def _partial_text(self):
        parts = []
        if self.input_expected:
            parts.append(f'{100.0 * self.input_messages / self.input_expected:.1f} % of the '
                         f'input messages the {self.expected_source} lists were read '
                         f'({self.input_messages} of {self.input_expected})')
        if not self.read_complete:
            parts.append(self.read_report)
        return '; '.join(parts) or 'the bag could not be read whole'

    def _warnings_text(self):
        other = [w for w in self.warnings if not w.startswith('resonance:')]
        lines = []
        if self.resonance_table:
            rows = self.resonance_table
            lines.append(f'resonance      {len(rows)} mesh harmonic / mode crossing(s), by speed'
                         + (f'; all in {self.warnings_file}' if self.warnings_file else ''))
            lines += ['  ' + line for line in resonance_table_text(rows[:RESONANCE_ROWS])]
            if len(rows) > RESONANCE_ROWS:
                lines.append(f'  ... {len(rows) - RESONANCE_ROWS} more'
                             + (f' in {self.warnings_file}' if self.warnings_file
                                else ' (give --out to write the full list)'))
        if other:
            lines.append(f'warnings       {len(other)}: ' + '; '.join(other[:5])
                         + (f'; ... {len(other) - 5} more' if len(other) > 5 else ''))
        return lines


#: Exit code of gear_twin_replay when the bag was replayed but not all of its input was read
#: (truncated or damaged files, fewer messages than metadata.yaml / the MCAP summary list).
PARTIAL_EXIT = 3
#: Rows of the resonance table printed in the summary (the file has all).
RESONANCE_ROWS = 12


def _life_text(seconds):
    """Life remaining with the window column's rule: at or above LIFE_CLAMP it is capped."""
    from gear_twin.twin.windows import LIFE_CLAMP
    if not seconds < LIFE_CLAMP:
        return f'>= {LIFE_CLAMP:.0e} s (capped)'
    return f'{seconds:.4g} s'


@dataclass(frozen=True)
class ResonanceRow:
    """One mesh harmonic near one mode over a speed band of the replay."""

    rpm_min: float
    rpm_max: float
    harmonic: int
    mode: str
    mode_hz: float
    detuning: float         # closest relative distance h f_z / f_mode - 1 in the band
    dwell_s: float          # twin time spent in the band (whole windows)


def resonance_rows(speed_mean, window_s, checker):
    """
    Return the sorted ResonanceRows of windows with mean speed speed_mean (rad/s, (W,)).

    The checker's rule (|h z1 n / f_mode - 1| <= band, harmonics 1..H), per window; rows sorted
    by speed band, then harmonic.
    """
    speed = np.abs(np.asarray(speed_mean, np.float64))
    if checker is None or speed.size == 0:
        return ()
    f_z = checker.teeth * speed / (2.0 * math.pi)
    rpm = speed * 30.0 / math.pi
    rows = []
    for mode in checker.modes:
        for h in range(1, checker.harmonics + 1):
            rel = h * f_z / mode.frequency - 1.0
            hit = np.abs(rel) <= checker.band
            if not hit.any():
                continue
            k = np.flatnonzero(hit)
            closest = k[np.argmin(np.abs(rel[k]))]
            rows.append(ResonanceRow(float(rpm[k].min()), float(rpm[k].max()), h, mode.name,
                                     float(mode.frequency), float(rel[closest]),
                                     float(len(k) * window_s)))
    return tuple(sorted(rows, key=lambda r: (r.rpm_min, r.harmonic, r.mode_hz)))


def resonance_table_text(rows):
    """Return the lines of a table of ResonanceRows."""
    out = [f'{"speed band (rpm)":>18} {"harmonic":>8}  {"mode":<28} {"Hz":>8} '
           f'{"detuning":>9} {"dwell (s)":>10}']
    for r in rows:
        out.append(f'{r.rpm_min:8.0f} - {r.rpm_max:<7.0f} {r.harmonic:>8}  {r.mode:<28.28} '
                   f'{r.mode_hz:8.1f} {100.0 * r.detuning:+8.1f}% {r.dwell_s:10.3f}')
    return out


def write_warnings_file(path, rows, warnings):
    """Write the whole resonance table (CSV) and every distinct warning text below it."""
    lines = ['rpm_min,rpm_max,harmonic,mode,mode_hz,detuning,dwell_s']
    lines += [f'{r.rpm_min:.3f},{r.rpm_max:.3f},{r.harmonic},"{r.mode}",{r.mode_hz:.6g},'
              f'{r.detuning:.6g},{r.dwell_s:.6g}' for r in rows]
    lines += ['', '# every distinct warning, in the order it first appeared']
    lines += [f'# {w}' for w in warnings]
    Path(path).write_text('\n'.join(lines) + '\n', encoding='utf-8')
