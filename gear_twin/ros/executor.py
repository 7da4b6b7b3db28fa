"""
TwinExecutor: the executor gear_twin_node runs its twins on.

It polls every TwinNode's input subscriptions on a fixed tick (all queued input at once) instead
of dispatching one rclpy callback per message, blocks on a wait set of those subscriptions when
no input arrives, and runs everything else (timers, services, parameter services, other nodes)
through rclpy's normal executor path at least every ``general_period`` seconds.
"""

from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from functools import partial
import math
import time

from rclpy import _rclpy_pybind11 as _rclpy
from rclpy.exceptions import InvalidHandle
from rclpy.executors import SingleThreadedExecutor

_MAX_BATCH = 10000     # messages taken per subscription and tick


class TwinExecutor(SingleThreadedExecutor):
    """
    SingleThreadedExecutor that polls the TwinNodes' inputs on a fixed tick.

    rclpy's executor rebuilds its wait set from every entity of every node and dispatches one
    callback per message in Python: about 0.2 ms of CPU per input message, more than the twin
    itself, and even a wait set of only the input subscriptions costs ~35 us per wake-up, two
    wake-ups per millisecond at 1 kHz torque + speed. This executor sleeps ``tick`` seconds and
    then lets every TwinNode take all its queued input at once (:meth:`TwinNode.poll`, ~0.6 us
    per empty take), so the cost per tick is shared by every message and every twin that
    arrived in it; inputs wait at most one tick (0.5 ms) longer than with a callback. After
    ``idle_after`` s without input it blocks on a wait set of the input subscriptions instead,
    so an idle twin costs nothing. Everything else (timers, services, parameter services,
    other nodes' subscriptions) runs through the normal executor at least every
    ``general_period`` s, so services and timers are late by at most that. Use it like
    SingleThreadedExecutor (spin, spin_once, add_node). With ``threads`` > 1 the twins are
    polled in that many groups on as many threads: the Python parts still take turns on the GIL,
    the compiled kernels (resampling, dynamics) run side by side.
    """

    def __init__(self, *, context=None, general_period=0.05, tick=0.0005, idle_after=0.05,
                 threads=1):
        """Create the executor (periods in s, threads polling the twins; see the class doc)."""
        super().__init__(context=context)
        for name, v in (('general_period', general_period), ('tick', tick),
                        ('idle_after', idle_after)):
            if not (isinstance(v, (int, float)) and 0.0 < v <= 10.0):
                raise ValueError(f'TwinExecutor: {name} = {v!r} s: allowed (0, 10]')
        if not (isinstance(threads, int) and 1 <= threads <= 64):
            raise ValueError(f'TwinExecutor: threads = {threads!r}: allowed 1 .. 64')
        self.threads = threads
        self._pool = None
        self._groups = ()
        self.general_period = float(general_period)
        self.tick = float(tick)
        self.idle_after = float(idle_after)
        self._next_general = 0.0
        self._next_tick = 0.0
        self._last_input = -math.inf
        self._fast_key = None
        self._twins = ()
        self._fast_subs = ()
        self._wait_set = None

    def _inputs(self):
        nodes = self.get_nodes()
        key = tuple(id(n) for n in nodes)
        if key != self._fast_key:
            twins = []
            subs = []
            for node in nodes:
                mine = tuple(getattr(node, 'input_subscriptions', ()))
                if callable(getattr(node, 'poll', None)):
                    twins.append(node.poll)
                elif mine:
                    twins.append(partial(_poll_callbacks, mine))
                subs.extend(mine)
            twins = tuple(twins)
            k = min(self.threads, len(twins))
            self._groups = tuple(twins[i::k] for i in range(k)) if k > 1 else ()
            self._fast_key, self._twins, self._fast_subs = key, twins, tuple(subs)
            self._wait_set = None
        return self._twins

    def _spin_once_impl(self, timeout_sec=None, wait_condition=lambda: False):
        now = time.monotonic()
        twins = self._inputs() if not self._is_shutdown else ()
        if not twins or now >= self._next_general:
            self._next_general = now + self.general_period
            super()._spin_once_impl(0.0 if twins else timeout_sec, wait_condition)
            return
        if wait_condition():
            return
        limit = getattr(timeout_sec, 'timeout', timeout_sec)
        deadline = self._next_general
        if limit is not None and limit >= 0.0:
            deadline = min(deadline, now + limit)
        try:
            if now - self._last_input > self.idle_after:
                if not self._fast_wait(max(deadline - now, 0.0)):
                    return
            else:
                wake = min(self._next_tick, deadline)
                if wake > now:
                    time.sleep(wake - now)
            start = time.monotonic()
            self._next_tick = start + self.tick
            if self._groups:
                got = self._poll_threads()
            else:
                got = _poll_all(twins)
        except InvalidHandle:                 # a node was destroyed under us: rebuild
            self._fast_key = None
            return
        if got:
            self._last_input = start

    def _poll_threads(self):
        """Poll the twin groups on self.threads threads (compiled kernels release the GIL)."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix='twin_poll')
        futures = [self._pool.submit(_poll_all, g) for g in self._groups[1:]]
        got = _poll_all(self._groups[0])
        for f in futures:
            got += f.result()
        return got

    def shutdown(self, timeout_sec=None):
        """Shut the executor down (and its polling threads)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        return super().shutdown(timeout_sec)

    def _fast_wait(self, wait):
        """Block until an input subscription has data or wait s pass; return True if ready."""
        subs = self._fast_subs
        if not subs:
            time.sleep(wait)
            return False
        with ExitStack() as stack:
            for sub in subs:
                stack.enter_context(sub.handle)
            stack.enter_context(self._context.handle)
            ws = self._wait_set
            if ws is None:
                ws = self._wait_set = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0,
                                                     self._context.handle)
            ws.clear_entities()
            for sub in subs:
                ws.add_subscription(sub.handle)
            ws.wait(int(wait * 1e9))
            return bool(ws.get_ready_entities('subscription'))


def _poll_all(polls):
    """Call every poll function; return the number of messages they took."""
    got = 0
    for poll in polls:
        got += poll()
    return got


def _poll_callbacks(subs):
    """Take every queued message of subs and hand each to its subscription's callback."""
    got = 0
    for sub in subs:
        handle = sub.handle
        for _ in range(_MAX_BATCH):
            with handle:
                taken = handle.take_message(sub.msg_type, sub.raw)
            if taken is None:
                break
            sub.callback(taken[0])
            got += 1
    return got
