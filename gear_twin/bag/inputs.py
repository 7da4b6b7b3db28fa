"""
The inputs of a replay: which bag topics are torque and speed, their bulk decoding, validation.

Samples are decoded in bulk (numpy over whole chunks) and validated with the node's rules
(:mod:`gear_twin.twin.inputs`: non-finite, duplicate / out-of-order / backwards stamps, reverse
speed, limits from the rating; counted by reason); see :mod:`gear_twin.bag.replay`.
"""

from dataclasses import dataclass
from typing import Dict, Optional

from gear_twin import bag
from gear_twin.twin.inputs import REJECT_REASONS
import numpy as np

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
