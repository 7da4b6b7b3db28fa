"""
gear_twin_replay: run the twin over a recorded bag, offline and as fast as possible, or paced.

Offline (default). The torque and speed samples of a bag (MCAP file or rosbag2 directory, MCAP or
sqlite3) are decoded in bulk (numpy over whole chunks), validated with the node's rules
(:mod:`gear_twin.twin.inputs`: non-finite, duplicate / out-of-order / backwards stamps, reverse
speed, limits from the rating; counted by reason), resampled onto the twin's internal grid exactly
as :class:`gear_twin.twin.inputs.InputSync` does (same origin, same formula, bit-identical values)
and fed to the twin in large blocks. Outputs are the node's: ``mesh_force`` (WrenchStamped) and
``window`` (Float64MultiArray, instant/peak/min/mean per window, see :mod:`gear_twin.ros.node`),
``resonance`` (DiagnosticArray, on change), encoded byte-identically to the node, at
``output_rate`` windows per second (default 100 Hz for replay; the node's default is 1 kHz: the
peak column keeps every extreme either way). The output bag holds the selected inputs (their
recorded bytes and receive times) and the outputs, each logged at the receive time of the input
that completed its window (when the live node would have published it). Differences from a live
node: no wall-clock checks (stale inputs, future stamps, bursts, lag skipping) and no time-base
restart: samples after a backwards clock jump are counted as ``stamp_backwards``.

Paced (``--paced``). The selected inputs are published on their topics at their recorded timing
(``--rate-factor``, ``--loop``, ``--start-offset``) so that a live node can be driven from a bag.
Header stamps are rewritten onto the wall clock (``stamp' = t_start + (stamp - stamp_0) / F``,
continuing across loops) so the node sees a consistent, current time base.
"""

from dataclasses import dataclass, field
import math
from pathlib import Path
import sys
import time
from typing import Dict, Optional, Tuple

from gear_twin import bag
from gear_twin.model.settling import restart_dynamics, settling_steps, SETTLING_TOLERANCE
from gear_twin.twin.inputs import limits_from_gearset, REJECT_REASONS
import numpy as np

DEFAULT_OUTPUT_RATE = 100.0     # Hz, output windows per second of the replay
DEFAULT_BLOCK_SECONDS = 2.0     # twin time advanced per core call (s)
TORQUE_TYPES = ('geometry_msgs/msg/WrenchStamped', 'std_msgs/msg/Float64')
SPEED_TYPES = ('geometry_msgs/msg/TwistStamped', 'std_msgs/msg/Float64')
JOINT_STATE_TYPE = 'sensor_msgs/msg/JointState'
_Z_OFFSET = 40                  # wrench.torque.z / twist.angular.z: 6th float64 after the header
_INT64_MIN = np.iinfo(np.int64).min


class ReplayError(RuntimeError):
    """The bag cannot be replayed (no inputs found, unreadable, bad option): a clear message."""


@dataclass(frozen=True)
class TopicChoice:
    """Which bag topics are the inputs, and what is skipped."""

    torque: Optional[str]
    speed: Optional[str]
    joint_states: Optional[str]
    types: Dict[str, str]
    skipped: Dict[str, str]     # topic -> type of every topic not used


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


# --------------------------------------------------------------------------------------------
# topic selection and bulk decoding
# --------------------------------------------------------------------------------------------

def _leaf(topic):
    return topic.rstrip('/').rsplit('/', 1)[-1]


def choose_topics(types, torque_topic=None, speed_topic=None, joint_state_topic=None):
    """
    Pick the input topics from {topic: type}.

    Explicit names win. Otherwise torque is the WrenchStamped topic named ``.../torque`` (or the
    only WrenchStamped topic that is not the node's ``mesh_force`` output), speed the
    TwistStamped topic named ``.../speed`` (or the only one); without both, a JointState topic
    (``.../joint_states`` preferred). std_msgs/Float64 inputs must be named explicitly.
    """
    def pick(explicit, wanted_types, leaf, exclude=()):
        if explicit:
            if explicit not in types:
                raise ReplayError(f'topic {explicit} is not in the bag (topics: '
                                  f'{", ".join(sorted(types)) or "none"})')
            return explicit
        cands = [t for t, ty in types.items() if ty == wanted_types[0] and _leaf(t) not in exclude]
        named = [t for t in cands if _leaf(t) == leaf]
        if len(named) == 1:
            return named[0]
        return cands[0] if len(cands) == 1 else None

    torque = pick(torque_topic, TORQUE_TYPES, 'torque', exclude=('mesh_force',))
    speed = pick(speed_topic, SPEED_TYPES, 'speed')
    joint = None
    if joint_state_topic or torque is None or speed is None:
        joint = pick(joint_state_topic, (JOINT_STATE_TYPE,), 'joint_states')
        if joint is not None and not (torque_topic or speed_topic):
            torque = speed = None
    for name, allowed in ((torque, TORQUE_TYPES), (speed, SPEED_TYPES)):
        if name is not None and types[name] not in allowed:
            raise ReplayError(f'topic {name} has type {types[name]}; expected one of '
                              f'{", ".join(allowed)}')
    if joint is not None and types[joint] != JOINT_STATE_TYPE:
        raise ReplayError(f'topic {joint} has type {types[joint]}; expected {JOINT_STATE_TYPE}')
    if joint is None and (torque is None or speed is None):
        raise ReplayError('no torque/speed inputs found: need a WrenchStamped .../torque and a '
                          'TwistStamped .../speed topic or a JointState topic (name them with '
                          '--torque-topic/--speed-topic/--joint-state-topic); bag topics: '
                          + (', '.join(f'{t} ({ty})' for t, ty in sorted(types.items()))
                             or 'none'))
    used = {torque, speed, joint} - {None}
    skipped = {t: ty for t, ty in types.items() if t not in used}
    return TopicChoice(torque, speed, joint, dict(types), skipped)


@dataclass
class Samples:
    """Decoded samples of one input stream, in arrival (receive-time) order."""

    stamp: np.ndarray       # header stamp (int64 ns; receive time for types without header)
    value: np.ndarray       # SI value
    log: np.ndarray         # receive time (int64 ns)
    malformed: int = 0


def _decode_block(block, kind, joint_name):
    """Return (stamp, value, ok) arrays for a block of torque/speed/joint messages."""
    n = len(block.t_ns)
    if kind == 'float64':
        le = bag.cdr_little_endian(block) & (block.size >= 12)
        value = np.full(n, np.nan)
        if le.any():
            sub = _subset(block, le)
            value[le] = bag.cdr_float64(sub, 0)
        return block.t_ns.copy(), value, le
    if kind == 'stamped':
        ok = bag.cdr_little_endian(block) & (block.size >= 16)
        stamp = np.zeros(n, np.int64)
        value = np.full(n, np.nan)
        if ok.any():
            sub = _subset(block, ok)
            st, body = bag.cdr_header(sub)
            fits = body + _Z_OFFSET + 8 + 4 <= sub.size
            idx = np.flatnonzero(ok)
            ok[idx[~fits]] = False
            if fits.any():
                sub2 = _subset(sub, fits)
                stamp[idx[fits]] = st[fits]
                value[idx[fits]] = bag.cdr_float64(sub2, body[fits] + _Z_OFFSET)
        return stamp, value, ok
    raise ValueError(kind)


def _subset(block, mask):
    return bag.MessageBlock(block.topic, block.type_name, block.t_ns[mask], block.buf,
                            block.start[mask], block.size[mask])


def _decode_joint_states(block, joint_name):
    """JointState: (stamp, effort, velocity, ok_effort, ok_velocity) per message (rclpy)."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    n = len(block.t_ns)
    stamp = np.zeros(n, np.int64)
    effort = np.full(n, np.nan)
    velocity = np.full(n, np.nan)
    ok_e = np.zeros(n, bool)
    ok_v = np.zeros(n, bool)
    malformed = 0
    for i in range(n):
        try:
            m = deserialize_message(block.payload(i), JointState)
        except Exception:  # noqa: B902 - undecodable bytes: counted as malformed
            malformed += 1
            continue
        stamp[i] = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        try:
            j = list(m.name).index(joint_name)
        except ValueError:
            continue
        if j < len(m.effort):
            effort[i], ok_e[i] = m.effort[j], True
        if j < len(m.velocity):
            velocity[i], ok_v[i] = m.velocity[j], True
    return stamp, effort, velocity, ok_e, ok_v, malformed


def _kind(type_name):
    return 'float64' if type_name == 'std_msgs/msg/Float64' else 'stamped'


def decode_inputs(bag_path, choice, joint_name='input_shaft', report=None, progress=None,
                  topic_counts=None):
    """
    Read and decode the input streams of a bag in bulk.

    Returns (torque Samples, speed Samples, {reason: count} of decode rejections, input
    message count). Messages that cannot be decoded count as ``malformed``; JointState
    messages without the joint or its field as ``missing_field`` (as the node does).
    ``topic_counts``: a dict filled with the messages read per input topic.
    """
    parts = {'torque': [], 'speed': []}
    counts = {'malformed': 0, 'missing_field': 0}
    wanted = {choice.torque, choice.speed, choice.joint_states} - {None}
    n_msgs = 0
    for block in bag.iter_blocks(bag_path, report, topics=wanted):
        n_msgs += len(block.t_ns)
        if topic_counts is not None:
            topic_counts[block.topic] = topic_counts.get(block.topic, 0) + len(block.t_ns)
        if progress is not None:
            progress.update(len(block.t_ns))
        if block.topic == choice.joint_states:
            stamp, eff, vel, ok_e, ok_v, bad = _decode_joint_states(block, joint_name)
            counts['malformed'] += 2 * bad
            counts['missing_field'] += int((~ok_e).sum() + (~ok_v).sum()) - 2 * bad
            parts['torque'].append((stamp[ok_e], eff[ok_e], block.t_ns[ok_e]))
            parts['speed'].append((stamp[ok_v], vel[ok_v], block.t_ns[ok_v]))
            continue
        for name, topic in (('torque', choice.torque), ('speed', choice.speed)):
            if block.topic != topic:
                continue
            stamp, value, ok = _decode_block(block, _kind(choice.types[topic]), joint_name)
            counts['malformed'] += int((~ok).sum())
            parts[name].append((stamp[ok], value[ok], block.t_ns[ok]))
    out = []
    for name in ('torque', 'speed'):
        if parts[name]:
            stamp = np.concatenate([p[0] for p in parts[name]])
            value = np.concatenate([p[1] for p in parts[name]])
            log = np.concatenate([p[2] for p in parts[name]])
        else:
            stamp = np.zeros(0, np.int64)
            value = np.zeros(0)
            log = np.zeros(0, np.int64)
        order = np.argsort(log, kind='stable')
        out.append(Samples(stamp[order], value[order], log[order]))
    return out[0], out[1], counts, n_msgs


def validate(samples, limits, backward_jump=1.0):
    """
    Apply the node's sample rules (inputs.StampedStream.push) to a whole stream at once.

    Returns (accepted mask, {reason: count}). A sample is accepted when its value is finite
    and within the limits and its stamp is newer than every accepted stamp before it; the
    rejection reason follows push()'s order (non_finite, stamp_*, reverse sign, limit).
    Wall-clock rules (stamp_future, stale, burst, overflow) do not apply offline.
    """
    stamp, value = samples.stamp, samples.value
    counts = dict.fromkeys(REJECT_REASONS, 0)
    if len(stamp) == 0:
        return np.zeros(0, bool), counts
    finite = np.isfinite(value)
    with np.errstate(invalid='ignore'):
        negative_bad = (value < 0.0) & (not limits.allow_negative)
        over = np.abs(value) > limits.abs_max
    value_ok = finite & ~negative_bad & ~over
    running = np.maximum.accumulate(np.where(value_ok, stamp, _INT64_MIN))
    prev = np.empty_like(running)
    prev[0] = _INT64_MIN
    prev[1:] = running[:-1]
    stamp_bad = stamp <= prev
    accepted = value_ok & ~stamp_bad
    counts['non_finite'] = int((~finite).sum())
    sb = finite & stamp_bad
    gap = prev[sb].astype(np.float64) - stamp[sb].astype(np.float64)
    counts['stamp_duplicate'] = int((gap == 0).sum())
    counts['stamp_out_of_order'] = int(((gap > 0) & (gap < backward_jump * 1e9)).sum())
    counts['stamp_backwards'] = int((gap >= backward_jump * 1e9).sum())
    rest = finite & ~stamp_bad
    counts[limits.negative_reason] += int((rest & negative_bad).sum())
    counts[limits.abs_max_reason] += int((rest & ~negative_bad & over).sum())
    return accepted, counts


# --------------------------------------------------------------------------------------------
# output encoding (byte-identical to the node's encoders, vectorised)
# --------------------------------------------------------------------------------------------

class _Outputs:
    """Vectorised encoders of the node's output messages, built from the node's templates."""

    def __init__(self, frame_id):
        from gear_twin.bag.messages import ArrayEncoder, WrenchEncoder
        wrench = WrenchEncoder(frame_id)
        self.force_template = np.frombuffer(wrench.encode(0, 0.0), np.uint8)
        body = bag.cdr_header(bag.MessageBlock.from_array('', '', [0],
                                                          self.force_template[None, :]))[1]
        self.force_x = 4 + int(body[0])
        array = ArrayEncoder()
        self.length = array.length
        self.window_template = np.frombuffer(array.encode(np.zeros(array.length)), np.uint8)
        self.values_at = len(self.window_template) - 8 * array.length

    def force(self, stamps, fx):
        rows = np.tile(self.force_template, (len(stamps), 1))
        sec, nsec = np.divmod(stamps, 1_000_000_000)
        rows[:, 4:8] = sec.astype('<i4').view(np.uint8).reshape(-1, 4)
        rows[:, 8:12] = nsec.astype('<u4').view(np.uint8).reshape(-1, 4)
        rows[:, self.force_x:self.force_x + 8] = np.asarray(fx, '<f8').view(np.uint8).reshape(
            -1, 8)
        return rows

    def window(self, values):
        rows = np.tile(self.window_template, (len(values), 1))
        rows[:, self.values_at:] = np.ascontiguousarray(values, '<f8').view(np.uint8)
        return rows


def _resonance_cdr(warnings, stamp_ns, name, hardware_id):
    from gear_twin.bag.messages import encode_diagnostic_array
    if warnings:
        statuses = [(1, name, str(w), hardware_id, ()) for w in warnings]     # WARN
    else:
        statuses = [(0, name, 'no resonance warning', hardware_id, ())]       # OK
    return encode_diagnostic_array(stamp_ns, statuses)


# --------------------------------------------------------------------------------------------
# the offline replay
# --------------------------------------------------------------------------------------------

def stamp_holes(stamps, hole_periods=1.5):
    """
    Return (samples missing, (K, 2) hole spans in ns) of one stream's accepted stamps.

    The offline form of the node's rule (gear_twin.twin.inputs): the nominal period is the lower
    quartile of the stamp intervals (here of the whole recording); an interval beyond
    hole_periods periods is a hole of round(interval / period) - 1 samples.
    """
    st = np.asarray(stamps, np.int64)
    if st.size < 3:
        return 0, np.zeros((0, 2), np.int64)
    d = np.diff(st)
    period = float(np.sort(d)[(d.size - 1) // 4])
    if period <= 0:
        return 0, np.zeros((0, 2), np.int64)
    big = np.flatnonzero(d > hole_periods * period)
    lost = int(np.maximum(np.round(d[big] / period) - 1, 1).sum()) if big.size else 0
    return lost, np.stack([st[big], st[big + 1]], axis=1)


def window_steps(rate, output_rate):
    """Grid steps per output window (the node's rule: whole steps within 1 %)."""
    steps = rate / float(output_rate)
    n = max(1, int(round(steps)))
    if abs(n - steps) > 0.01 * steps:
        raise ReplayError(f'output rate {output_rate:g} Hz does not divide the internal rate '
                          f'{rate:g} Hz into whole steps within 1 %')
    return n


def _grid(t_stamps, s_stamps, rate):
    """Origin (ns), integer step (ns) or None, and the number of grid steps both cover."""
    step = 1e9 / rate
    step_ns = int(round(step)) if abs(step - round(step)) < 1e-9 else None
    first = max(int(t_stamps[0]), int(s_stamps[0]))
    if step_ns is not None:
        first = -(-first // step_ns) * step_ns
    dt = min(int(t_stamps[-1]), int(s_stamps[-1])) - first
    if dt < 0:
        return first, step_ns, 0
    n = dt // step_ns if step_ns is not None else int(math.floor(dt * rate * 1e-9 + 1e-9))
    return first, step_ns, int(n)


def _stamp_of(origin, step_ns, rate, n):
    n = np.asarray(n, np.int64)
    if step_ns is not None:
        return origin + n * step_ns
    return origin + np.round(n * (1e9 / rate)).astype(np.int64)


def _core_label(core):
    name = getattr(core, 'name', None)
    return name if isinstance(name, str) else type(core).__module__ + '.' + type(core).__name__


def replay_bag(bag_path, gearset, basis=None, out_dir=None, rerun_path=None, torque_topic=None,
               speed_topic=None, joint_state_topic=None, joint_name='input_shaft',
               output_rate=DEFAULT_OUTPUT_RATE, interpolation='linear', allow_reverse=False,
               backward_jump=1.0, namespace=None, output_frame_id='gear_mesh',
               block_seconds=DEFAULT_BLOCK_SECONDS, compression='zstd', progress=False,
               rerun_series_hz=1000.0, core=None, observer=None):
    """
    Replay a bag through the twin as fast as possible; return a ReplaySummary.

    bag_path: MCAP file or rosbag2 directory. gearset: a GearSet (params.load_gearset).
    basis: ModalBasis or None. out_dir: output bag directory (inputs + outputs), or None.
    rerun_path: .rrd file or None. Topics are chosen by choose_topics. output_rate: output
    windows per second (Hz). namespace: of the output topics (default: the torque topic's).
    core: a ready twin core (default: gear_twin.twin.factory.make_core(gearset, basis)).
    observer: optional object told what the summary does not hold (gear_twin.bag.fleet uses it):
    ``observer.accepted(torque_stamps, speed_stamps)`` once with the accepted stamps (int64 ns)
    and ``observer.block(block)`` with every computed TwinBlock, in order.
    Raises ReplayError when there is nothing to replay.
    """
    wall0 = time.perf_counter()
    errors = []
    bag_path = Path(bag_path)
    if out_dir is not None and Path(out_dir).is_dir() and any(Path(out_dir).iterdir()):
        raise ReplayError(f'output directory {out_dir} is not empty: choose a new --out')
    read_problems = []
    if bag_path.is_dir():
        bag.read_metadata(bag_path, read_problems)      # a malformed one: named, files read
    try:
        infos = bag.bag_topics(bag_path)
    except (OSError, ValueError) as exc:
        raise ReplayError(f'cannot read {bag_path}: {exc}') from None
    if not infos:
        from gear_twin.bag.info import bag_info
        why = '; '.join(bag_info(bag_path).problems) or 'it holds no topic'
        raise ReplayError(f'cannot replay {bag_path}: {why}')
    types = {t: i.type_name for t, i in infos.items()}
    choice = choose_topics(types, torque_topic, speed_topic, joint_state_topic)
    from gear_twin.bag.info import expected_counts
    listed, source = expected_counts(bag_path)
    input_topics = [t for t in (choice.torque, choice.speed, choice.joint_states) if t]
    input_counts = dict.fromkeys(input_topics, 0)
    total_in = sum(infos[t].count for t in (choice.torque, choice.speed, choice.joint_states)
                   if t is not None)
    bar = _bar(progress, total_in, 'decode')
    report = bag.ReadReport()
    torque, speed, decode_counts, n_msgs = decode_inputs(bag_path, choice, joint_name, report,
                                                         bar, input_counts)
    if bar is not None:
        bar.close()
    t_limits, s_limits = limits_from_gearset(gearset, allow_reverse=allow_reverse)
    t_ok, t_counts = validate(torque, t_limits, backward_jump)
    s_ok, s_counts = validate(speed, s_limits, backward_jump)
    rejected = {r: t_counts[r] + s_counts[r] for r in REJECT_REASONS}
    for reason, c in decode_counts.items():
        rejected[reason] += c
    ts, tv, tl = torque.stamp[t_ok], torque.value[t_ok], torque.log[t_ok]
    ss, sv, sl = speed.stamp[s_ok], speed.value[s_ok], speed.log[s_ok]
    if len(ts) == 0 or len(ss) == 0:
        raise ReplayError(f'{bag_path}: no accepted {"torque" if len(ts) == 0 else "speed"} '
                          f'sample ({report.describe()}; rejected: '
                          f'{ {k: v for k, v in rejected.items() if v} })')
    if observer is not None:
        observer.accepted(ts, ss)

    if core is None:
        from gear_twin.twin.factory import make_core
        core = make_core(gearset, basis)
    rate = float(core.rate)
    win = window_steps(rate, output_rate)
    origin, step_ns, n_grid = _grid(ts, ss, rate)
    n_use = n_grid // win * win
    per_block = win * max(1, int(round(block_seconds * rate / win)))
    t_rel = (ts - origin) * 1e-9
    s_rel = (ss - origin) * 1e-9
    grid = (origin, step_ns, rate, win)
    settle_windows = -(-settling_steps(core) // win)
    stage = _OutputStage(gearset, basis, grid, n_use // win, rerun_path, rerun_series_hz,
                         errors, resonance=getattr(core, 'resonance', None))
    lost = {}
    spans = []
    for name, st in (('torque', ts), ('speed', ss)):
        n_lost, sp = stamp_holes(st)
        lost[name] = n_lost
        spans.append(sp)
    stage.set_holes(np.concatenate(spans))
    if out_dir is not None and n_use:
        stage.open_bag(Path(out_dir), bag_path, choice, infos, namespace, output_frame_id,
                       compression, core, _publish_times(ts, tl, ss, sl, n_use // win, grid))
    worker = stage.start()
    bar = _bar(progress, len(ts) + len(ss), 'twin')
    done_inputs = 0

    def resample(n0, n):
        k = np.arange(n0 + 1, n0 + n + 1, dtype=np.float64) / rate
        if interpolation == 'linear':
            return np.interp(k, t_rel, tv), np.interp(k, s_rel, sv)
        return (tv[np.maximum(np.searchsorted(t_rel, k + 1e-12, 'right') - 1, 0)],
                sv[np.maximum(np.searchsorted(s_rel, k + 1e-12, 'right') - 1, 0)])

    def restart(n0):
        """Start the dynamics in the equilibrium of the input at grid step n0 (settling)."""
        x = n0 / rate
        if interpolation == 'linear':
            tq0, sp0 = float(np.interp(x, t_rel, tv)), float(np.interp(x, s_rel, sv))
        else:
            tq0 = float(tv[max(int(np.searchsorted(t_rel, x + 1e-12, 'right')) - 1, 0)])
            sp0 = float(sv[max(int(np.searchsorted(s_rel, x + 1e-12, 'right')) - 1, 0)])
        if restart_dynamics(core, tq0, sp0) and settle_windows:
            stage.settling.append((n0 // win, n0 // win + settle_windows))

    if n_use:
        restart(0)
    core_cpu = 0.0
    cpu0 = time.process_time()
    starts = range(0, n_use, per_block)
    grids = _prefetch((resample, (n0, min(per_block, n_use - n0))) for n0 in starts)
    try:
        for n0, (torque_grid, speed_grid) in zip(starts, grids):
            if stage.failure is not None:
                break
            n = min(per_block, n_use - n0)
            try:
                c0 = time.thread_time()
                block = core.advance(torque_grid, speed_grid)
                core_cpu += time.thread_time() - c0
                ok = all(np.isfinite(np.asarray(getattr(block, q), np.float64)).all()
                         for q in ('force_dynamic', 'dynamic_factor', 'root_stress_pinion',
                                   'root_stress_wheel', 'contact_stress'))
                problem = 'non-finite values'
            except Exception as exc:  # noqa: B902 - the node's rule: reset, skip the windows
                block, ok, problem = None, False, f'{type(exc).__name__}: {exc}'
            if not ok:
                errors.append(f'twin core failed at {n0 / rate:.3f} s ({problem}): state '
                              f'reset, {n // win} window(s) not written')
                core.reset()
                restart(n0 + n)
                block = None
            elif observer is not None:
                observer.block(block)
            stage.put(n0 // win, n // win, block)
            if bar is not None:
                end_ns = int(_stamp_of(origin, step_ns, rate, n0 + n))
                covered = int(np.searchsorted(ts, end_ns, 'right')
                              + np.searchsorted(ss, end_ns, 'right'))
                bar.update(covered - done_inputs)
                done_inputs = covered
    finally:
        stage.put(None, None, None)
        worker.join()
        if bar is not None:
            if stage.failure is None:
                bar.update(bar.total - done_inputs)     # the tail after the last window
            bar.close()
    if stage.failure is not None:
        raise stage.failure
    out_messages, out_bytes = stage.written, stage.out_bytes
    last = stage.last

    def scalar(name, default):
        return float(getattr(last, name, default)) if last is not None else default

    peaks = stage.peaks
    from gear_twin.twin.windows import LIFE_CLAMP, QUANTITIES, STATS
    shape = (len(stage.values), len(QUANTITIES), len(STATS))
    speed_mean = stage.values[:, 4:].reshape(shape)[
        :, [q for q, _ in QUANTITIES].index('speed'), list(STATS).index('mean')]
    table = resonance_rows(speed_mean[stage.valid], win / rate, getattr(core, 'resonance', None))
    warnings_file = None
    if out_dir is not None and (table or stage.warnings_seen) and Path(out_dir).is_dir():
        try:
            warnings_file = str(Path(out_dir) / 'resonance_warnings.csv')
            write_warnings_file(warnings_file, table, stage.warnings_seen)
        except OSError as exc:
            errors.append(f'cannot write {warnings_file}: {exc.strerror or exc}')
            warnings_file = None
    return ReplaySummary(
        bag=str(bag_path), topics=choice, input_messages=n_msgs,
        accepted={'torque': int(t_ok.sum()), 'speed': int(s_ok.sum())}, rejected=rejected,
        read_report=report.describe(), read_complete=report.complete,
        twin_seconds=n_use / rate, wall_seconds=time.perf_counter() - wall0,
        core_cpu_seconds=core_cpu, cpu_seconds=time.process_time() - cpu0,
        internal_rate=rate, output_rate=rate / win, windows=stage.windows_done,
        core=_core_label(core), settling_seconds=settle_windows * win / rate,
        lost_estimated=lost, hole_windows=stage.hole_count,
        settling_windows=stage.settling_count,
        peak_force_dynamic=peaks['force_dynamic'], peak_force_static=peaks['force_static'],
        peak_dynamic_factor=peaks['dynamic_factor'],
        max_root_stress_pinion=peaks['root_stress_pinion'],
        max_root_stress_wheel=peaks['root_stress_wheel'],
        max_contact_stress=peaks['contact_stress'],
        damage_pinion=scalar('damage_pinion', 0.0), damage_wheel=scalar('damage_wheel', 0.0),
        life_remaining_pinion=min(scalar('life_remaining_pinion', math.inf), LIFE_CLAMP),
        life_remaining_wheel=min(scalar('life_remaining_wheel', math.inf), LIFE_CLAMP),
        warnings=tuple(stage.warnings_seen), out_dir=None if out_dir is None else str(out_dir),
        out_messages=out_messages, out_bytes=out_bytes,
        rerun_path=str(rerun_path) if stage.rerun_ok else None, errors=tuple(errors),
        input_counts=input_counts,
        input_expected=(None if listed is None
                        else sum(listed.get(t, 0) for t in input_topics)),
        expected_source=source, bag_messages=None if listed is None else sum(listed.values()),
        read_problems=tuple(read_problems),
        resonance_table=table, warnings_file=warnings_file)


def _prefetch(calls, depth=2):
    """Evaluate (function, args) items in a thread, ``depth`` ahead of the consumer."""
    import queue
    import threading
    q = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def run():
        try:
            for fn, args in calls:
                if stop.is_set():
                    return
                q.put((True, fn(*args)))
        except BaseException as exc:  # noqa: B902 - re-raised in the consumer
            q.put((False, exc))
        q.put((True, done))

    threading.Thread(target=run, name='gear_twin_replay_resample', daemon=True).start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is done:
                return
            yield item
    finally:
        stop.set()
        while not q.empty():
            q.get_nowait()


class _OutputStage:
    """
    Window statistics, rerun logging and the output bag, in a thread beside the twin.

    The twin's kernels release the GIL, so this work (numpy reductions, zstd, file I/O)
    overlaps with the next core block on a second core. Input blocks of the source bag are
    re-read lazily and written together with the outputs published before their last
    receive time, so the output bag's chunks follow the recording's time.
    """

    def __init__(self, gearset, basis, grid, n_windows, rerun_path, rerun_series_hz, errors,
                 resonance=None):
        import queue
        from gear_twin.model.geometry import pair_geometry
        from gear_twin.twin.windows import FLAGS, LIFE_CLAMP, QUANTITIES, STATS, window_values
        self._flags = FLAGS
        self._clamp = LIFE_CLAMP
        self._window_values = window_values
        self.gearset = gearset
        self.grid = grid
        self.values = np.zeros((n_windows, 4 + len(QUANTITIES) * len(STATS)))
        self.valid = np.zeros(n_windows, bool)
        self.rated_static = gearset.rating.torque / pair_geometry(gearset).pinion.base_radius
        self.errors = errors
        self.queue = queue.Queue(maxsize=3)
        self.failure = None
        self.peaks = dict.fromkeys(('force_dynamic', 'force_static', 'dynamic_factor',
                                    'root_stress_pinion', 'root_stress_wheel',
                                    'contact_stress'), 0.0)
        self.last = None
        self.settling = []          # (first, end) window index of each settling stretch
        self.settling_count = 0
        self.hole_count = 0
        self._hole_start = self._hole_end = np.zeros(0, np.int64)
        self.warnings_seen = []
        self._last_warnings = ()
        self.resonance = []
        self.windows_done = 0
        self.written = 0
        self.out_bytes = 0
        self.rec = None
        self.viewer = None
        self.rerun_ok = False
        if rerun_path:
            try:
                from gear_twin.viz.viewer import RerunLogger
                # The twin's own resonance checker names the crossings the viewer marks at
                # their peaks; a replay's file is compacted at close (few large chunks).
                self.viewer = RerunLogger(basis=basis, path=rerun_path, gearset=gearset,
                                          max_series_hz=rerun_series_hz, resonance=resonance,
                                          compact=True)
                self.rerun_ok = True
            except Exception as exc:  # noqa: B902 - report and carry on without it
                errors.append(f'rerun recording unavailable: {exc}')

    def set_holes(self, spans):
        """Hole spans (K, 2) of stamps (ns): windows overlapping one get hole_interpolated."""
        spans = np.asarray(spans, np.int64).reshape(-1, 2)
        order = np.argsort(spans[:, 0], kind='stable')
        self._hole_start = spans[order, 0]
        self._hole_end = np.maximum.accumulate(spans[order, 1]) if len(spans) else spans[:, 1]

    def open_bag(self, out_dir, bag_path, choice, infos, namespace, frame_id, compression,
                 core, log_times):
        from gear_twin.model.params import config_hash
        self.names = _output_names(choice, namespace)
        rec = bag.BagRecorder(out_dir, compression=compression, background=False,
                              compression_level=1, chunk_bytes=4 << 20, chunk_crc=False,
                              custom_data={'source_bag': str(bag_path),
                                           'producer': 'gear_twin_replay',
                                           'config_hash': config_hash(self.gearset),
                                           'core': _core_label(core)})
        if rec.error:
            self.errors.append(f'output bag: {rec.error}')
            rec.close()
            return
        self.inputs = [t for t in (choice.torque, choice.speed, choice.joint_states) if t]
        for t in self.inputs:
            rec.add_topic(t, choice.types[t], infos[t].qos or [_qos('best_effort', 100)])
        rec.add_topic(self.names['mesh_force'], 'geometry_msgs/msg/WrenchStamped',
                      _qos('reliable', 100))
        rec.add_topic(self.names['window'], 'std_msgs/msg/Float64MultiArray',
                      _qos('reliable', 100))
        rec.add_topic(self.names['resonance'], 'diagnostic_msgs/msg/DiagnosticArray',
                      _qos('reliable', 1, 'transient_local'))
        self.rec = rec
        self.out_dir = out_dir
        self.encoder = _Outputs(frame_id)
        self.log_times = log_times
        self.source = iter(bag.iter_blocks(bag_path, topics=set(self.inputs)))
        self.pending = next(self.source, None)
        self.next_out = 0
        self.res_written = 0

    def start(self):
        import threading
        thread = threading.Thread(target=self._run, name='gear_twin_replay_out', daemon=True)
        thread.start()
        return thread

    def put(self, w0, nw, block):
        while True:
            if self.failure is not None and w0 is not None:
                return
            try:
                self.queue.put((w0, nw, block), timeout=0.5)
                return
            except Exception:  # noqa: B902 - queue.Full: check for a failed worker, retry
                continue

    def _run(self):
        try:
            while True:
                w0, nw, block = self.queue.get()
                if w0 is None:
                    break
                if block is not None:
                    self._process(w0, nw, block)
                self.windows_done = w0 + nw
                if self.rec is not None:
                    self._write_until(self.log_times[w0 + nw - 1])
            if self.rec is not None:
                self._write_until(None)
                self.rec.close()
                if self.rec.error:
                    self.errors.append(f'output bag: {self.rec.error}')
                self.out_bytes = sum(p.stat().st_size for p in self.out_dir.glob('*.mcap'))
        except BaseException as exc:  # noqa: B902 - handed to the main thread
            self.failure = exc
            while True:       # drain so the producer never blocks
                try:
                    if self.queue.get(timeout=0.1)[0] is None:
                        break
                except Exception:  # noqa: B902 - queue.Empty
                    continue
        finally:
            if self.viewer is not None:
                try:
                    self.viewer.close()
                    if self.viewer.error:             # e.g. the compaction failed
                        self.errors.append(f'rerun recording: {self.viewer.error}')
                except Exception as exc:  # noqa: B902
                    self.errors.append(f'closing the rerun recording failed: {exc}')

    def _process(self, w0, nw, block):
        origin, step_ns, rate, win = self.grid
        vals = self._window_values(block, nw)
        stamps = _stamp_of(origin, step_ns, rate, np.arange(w0 + 1, w0 + nw + 1) * win)
        fs = np.abs(np.asarray(block.force_static)).reshape(nw, win).min(axis=1)
        contact = np.asarray(block.contact).reshape(nw, win)
        flags = (np.where(fs < 0.01 * self.rated_static, self._flags['low_load'], 0)
                 + np.where((contact != 1).any(axis=1), self._flags['contact_loss'], 0))
        w_idx = np.arange(w0, w0 + nw)
        settling = np.zeros(nw, bool)
        for lo, hi in list(self.settling):
            settling |= (w_idx >= lo) & (w_idx < hi)
        flags = flags + np.where(settling, self._flags['settling'], 0)
        self.settling_count += int(settling.sum())
        if self._hole_start.size:
            starts = _stamp_of(origin, step_ns, rate, np.arange(w0, w0 + nw) * win)
            i = np.searchsorted(self._hole_start, stamps, 'left') - 1
            hole = (i >= 0) & (self._hole_end[np.maximum(i, 0)] > starts)
            flags = flags + np.where(hole, self._flags['hole_interpolated'], 0)
            self.hole_count += int(hole.sum())
        rows = self.values[w0:w0 + nw]
        rows[:, 0], rows[:, 1] = np.divmod(stamps, 1_000_000_000)
        rows[:, 2] = win / rate
        rows[:, 3] = flags
        rows[:, 4:] = vals.reshape(nw, -1)
        self.valid[w0:w0 + nw] = True
        keep = np.repeat(~settling, win)      # the settling windows stay out of the peaks
        for q in self.peaks:
            arr = np.asarray(getattr(block, q), np.float64)
            if arr.size == keep.size and not keep.all():
                arr = arr[keep]
            if arr.size:
                self.peaks[q] = max(self.peaks[q], float(np.max(np.abs(arr))))
        self.last = block
        if self.viewer is not None:
            try:
                self.viewer.log_block(block, stamp_end_ns=int(stamps[-1]))
            except Exception as exc:  # noqa: B902
                self.errors.append(f'rerun logging failed: {exc}')
                self.viewer = None
                self.rerun_ok = False
        warnings = tuple(str(w) for w in (getattr(block, 'warnings', ()) or ()))
        if warnings != self._last_warnings:
            self.resonance.append((w0 + nw - 1, int(stamps[-1]), warnings))
            self._last_warnings = warnings
            self.warnings_seen += [w for w in warnings if w not in self.warnings_seen]

    def _outputs(self, upto):
        """Blocks of the computed outputs with window index < upto not yet written."""
        lo, hi = self.next_out, upto
        self.next_out = max(lo, hi)
        blocks = []
        if hi > lo:
            sel = np.arange(lo, hi)[self.valid[lo:hi]]
            if len(sel):
                t = self.log_times[sel]
                enc = self.encoder
                stamps = self.values[sel, 0].astype(np.int64) * 1_000_000_000 + self.values[
                    sel, 1].astype(np.int64)
                blocks += [bag.MessageBlock.from_array(self.names['mesh_force'], '', t,
                                                       enc.force(stamps, self.values[sel, 4])),
                           bag.MessageBlock.from_array(self.names['window'], '', t,
                                                       enc.window(self.values[sel]))]
        res = [r for r in self.resonance[self.res_written:] if r[0] < hi]
        if res:
            self.res_written += len(res)
            name = f'{self.names["resonance"]}: resonance'
            blocks.append(bag.MessageBlock.from_payloads(
                self.names['resonance'], '', [self.log_times[w] for w, _, _ in res],
                [_resonance_cdr(ws, st, name, self.gearset.name) for _, st, ws in res]))
        return blocks

    def _write_until(self, t_log):
        """Write source input blocks ending before t_log (None: all) with the outputs."""
        while self.pending is not None and (t_log is None or self.pending.t_ns.max() <= t_log):
            t_max = int(self.pending.t_ns.max())
            upto = int(np.searchsorted(self.log_times[:self.windows_done], t_max, 'right'))
            self.written += self.rec.write_blocks([self.pending] + self._outputs(upto),
                                                  sort=False)
            self.pending = next(self.source, None)
        if t_log is None:
            self.written += self.rec.write_blocks(self._outputs(self.windows_done), sort=False)


def _publish_times(ts, tl, ss, sl, n_windows, grid):
    """Receive time of the input that completed each window (when the node would publish)."""
    origin, step_ns, rate, win = grid
    ends = _stamp_of(origin, step_ns, rate, np.arange(1, n_windows + 1) * win)
    # the node publishes a window once the newest stamp of each stream has reached its end
    it = np.minimum(np.searchsorted(ts, ends, 'left'), len(ts) - 1)
    i_s = np.minimum(np.searchsorted(ss, ends, 'left'), len(ss) - 1)
    return np.maximum(np.maximum.accumulate(tl)[it], np.maximum.accumulate(sl)[i_s])


def _output_names(choice, namespace):
    if namespace is None:
        ref = choice.torque or choice.joint_states or '/torque'
        namespace = ref.rstrip('/').rsplit('/', 1)[0]
    namespace = '/' + namespace.strip('/') if namespace.strip('/') else ''
    return {n: f'{namespace}/{n}' for n in ('mesh_force', 'window', 'resonance')}


def _qos(reliability, depth, durability='volatile'):
    zero = {'sec': 0, 'nsec': 0}
    return {'history': 'keep_last', 'depth': depth, 'reliability': reliability,
            'durability': durability, 'deadline': zero, 'lifespan': zero,
            'liveliness': 'automatic', 'liveliness_lease_duration': zero,
            'avoid_ros_namespace_conventions': False}


def _bar(progress, total, desc):
    if not progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc=desc, unit='msg', unit_scale=True, dynamic_ncols=True,
                file=sys.stderr)


# --------------------------------------------------------------------------------------------
# paced publishing
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PacedSummary:
    """Outcome of paced_replay."""

    published: int
    loops: int
    wall_seconds: float
    max_late_s: float               # largest lateness of a publish behind its schedule
    topics: Tuple[str, ...]


def paced_replay(bag_path, node, topics, rate_factor=1.0, loops=1, start_offset=0.0,
                 restamp=True, stop=None, qos_depth=100):
    """
    Publish recorded messages of ``topics`` on ``node`` at their recorded timing.

    rate_factor: playback speed (2.0: twice as fast). loops: passes over the bag (None:
    until ``stop`` is set, a threading.Event). start_offset: seconds of the recording to skip.
    restamp: rewrite header stamps onto the wall clock (messages whose type has a header).
    Publishers are reliable (compatible with best-effort and reliable subscribers).
    """
    if not rate_factor > 0:
        raise ReplayError(f'rate factor {rate_factor!r}: must be > 0')
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    infos = bag.bag_topics(bag_path)
    blocks = {}
    for block in bag.iter_blocks(bag_path, topics=set(topics)):
        blocks.setdefault(block.topic, []).append(block)
    missing = [t for t in topics if t not in blocks]
    if missing:
        raise ReplayError(f'no messages on {", ".join(missing)} in {bag_path}')
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=qos_depth,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    merged = []
    pubs = []
    for i, t in enumerate(topics):
        b = bag.concat_blocks(blocks[t])
        type_name = infos[t].type_name if t in infos else b.type_name
        pubs.append(node.create_publisher(message_class(type_name), t, qos))
        header = _has_header(type_name)
        merged.append((b, np.full(len(b.t_ns), i, np.int32), header))
    t_all = np.concatenate([m[0].t_ns for m in merged])
    which = np.concatenate([m[1] for m in merged])
    index = np.concatenate([np.arange(len(m[0].t_ns)) for m in merged])
    order = np.argsort(t_all, kind='stable')
    t_all, which, index = t_all[order], which[order], index[order]
    t0 = int(t_all[0]) + int(start_offset * 1e9)
    keep = t_all >= t0
    t_all, which, index = t_all[keep], which[keep], index[keep]
    if len(t_all) == 0:
        raise ReplayError(f'start offset {start_offset} s is beyond the end of the recording')
    span = int(t_all[-1] - t0) + (int(np.median(np.diff(t_all))) if len(t_all) > 1 else 0)
    ref = {}        # topic index -> (stamp, receive time) of its first published message
    for i, (b, _, header) in enumerate(merged):
        after = np.flatnonzero(b.t_ns >= t0)
        if header and len(after):
            first = np.arange(len(b.t_ns)) == after[0]
            ref[i] = (int(bag.cdr_header(_subset(b, first))[0][0]), int(b.t_ns[after[0]]))
    published = 0
    late = 0.0
    wall_start = time.monotonic()
    wall_start_ns = time.time_ns()
    loop = 0
    try:
        while loops is None or loop < loops:
            base = wall_start + loop * span / 1e9 / rate_factor
            i = 0
            n = len(t_all)
            while i < n:
                if (stop is not None and stop.is_set()) or not node.context.ok():
                    return PacedSummary(published, loop, time.monotonic() - wall_start, late,
                                        tuple(topics))
                due = base + (t_all[i] - t0) / 1e9 / rate_factor
                now = time.monotonic()
                if due > now:
                    time.sleep(min(due - now, 0.1))
                    continue
                late = max(late, now - due)
                j = i + int(np.searchsorted(t_all[i:], t0 + (now - base) * rate_factor * 1e9,
                                            'right'))
                j = max(j, i + 1)
                for k in range(i, j):
                    b, _, header = merged[which[k]]
                    data = b.payload(index[k])
                    if restamp and header and b.size[index[k]] >= 12 and which[k] in ref:
                        data = _restamp(data, ref[which[k]], t0, wall_start_ns, loop * span,
                                        rate_factor)
                    try:
                        pubs[which[k]].publish(data)
                    except Exception:  # noqa: B902 - the context went down (SIGINT/SIGTERM)
                        if node.context.ok():
                            raise
                        return PacedSummary(published, loop, time.monotonic() - wall_start,
                                            late, tuple(topics))
                    published += 1
                i = j
            loop += 1
    finally:
        if node.context.ok():
            from rclpy.duration import Duration
            for p in pubs:
                try:    # reliable: let the subscribers acknowledge the last messages
                    p.wait_for_all_acked(Duration(seconds=2.0))
                except Exception:  # noqa: B902 - best effort at shutdown
                    pass
                node.destroy_publisher(p)
    return PacedSummary(published, loop, time.monotonic() - wall_start, late, tuple(topics))


def message_class(type_name):
    """Return the generated Python class of 'pkg/msg/Name'."""
    import importlib
    pkg, _, name = bag.normalize_type_name(type_name).split('/')
    try:
        return getattr(importlib.import_module(f'{pkg}.msg'), name)
    except (ImportError, AttributeError):
        raise ReplayError(f'message type {type_name} is not installed') from None


def _has_header(type_name):
    from gear_twin.bag import message_definition
    text = message_definition(type_name).text
    first = next((ln.split()[0] for ln in text.splitlines()
                  if ln.strip() and not ln.lstrip().startswith('#')), '')
    return first in ('std_msgs/Header', 'Header', 'std_msgs/msg/Header')


def _restamp(data, ref, t0, wall_start_ns, shift, rate_factor):
    """Map a header stamp onto the wall clock of the paced publishing (ns arithmetic)."""
    if data[1] != 1:
        return data
    sec, nsec = np.frombuffer(data, '<i4', 1, 4)[0], np.frombuffer(data, '<u4', 1, 8)[0]
    stamp = int(sec) * 1_000_000_000 + int(nsec)
    stamp_ref, log_ref = ref
    new = wall_start_ns + int(((log_ref - t0) + (stamp - stamp_ref) + shift) / rate_factor)
    s, ns = divmod(new, 1_000_000_000)
    out = bytearray(data)
    out[4:12] = np.array([s], '<i4').tobytes() + np.array([ns], '<u4').tobytes()
    return bytes(out)


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------
