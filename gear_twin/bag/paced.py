"""
Paced replay (``gear_twin_replay --paced``): a bag's inputs published at their recorded timing.

The selected inputs are published on their topics at their recorded timing
(``--rate-factor``, ``--loop``, ``--start-offset``) so that a live node can be driven from a bag.
Header stamps are rewritten onto the wall clock (``stamp' = t_start + (stamp - stamp_0) / F``,
continuing across loops) so the node sees a consistent, current time base.
"""

from dataclasses import dataclass
import time
from typing import Tuple

from gear_twin import bag
from gear_twin.bag.inputs import _subset, ReplayError
import numpy as np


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
