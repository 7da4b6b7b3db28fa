"""
TwinNode: the ROS 2 node of gear_twin, a thin layer over :class:`gear_twin.twin.twin.Twin`.

Inputs (relative names, sensor-data QoS by default): ``torque`` (geometry_msgs/WrenchStamped,
``wrench.torque.z``, N m) and ``speed`` (geometry_msgs/TwistStamped, ``twist.angular.z``, rad/s),
or, with ``input_mode: joint_state``, ``joint_states`` (sensor_msgs/JointState: ``effort`` and
``velocity`` of ``joint_name``). Samples are validated and resampled onto the twin's internal grid
by :mod:`gear_twin.twin.inputs`; the twin is advanced in whole output windows as soon as both
inputs cover them, and every window is published at once, stamped with the header-stamp time base.

Outputs per window (``output_rate`` Hz): ``mesh_force`` (geometry_msgs/WrenchStamped, dynamic mesh
force at the window end in ``wrench.force.x``) and ``window`` (std_msgs/Float64MultiArray: a
labelled quantity x statistic matrix, see :data:`QUANTITIES`, :data:`STATS`, preceded by
``data_offset`` = 4 header elements: stamp sec, stamp nanosec, window length (s), flags, see
:data:`FLAGS`). ``resonance`` (diagnostic_msgs/DiagnosticArray, on change) carries the resonance
warnings; ``/diagnostics`` the node's health at ``diagnostics_period``.

Messages are decoded from and encoded to CDR bytes directly (raw subscriptions, raw publishing):
no Python message object per sample on the hot path, and the same bytes go to the bag recorder.
"""

import json
import math
import os
from pathlib import Path
import re
import struct
import threading
import time

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from gear_twin.bag.messages import (ArrayEncoder, decode_joint_state, decode_stamped_z,
                                    encode_diagnostic_array, WrenchEncoder)
from gear_twin.model.params import config_hash, ConfigError, load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.model.settling import restart_dynamics, settling_steps, SETTLING_TOLERANCE
from gear_twin.twin.factory import make_core
from gear_twin.twin.inputs import InputConfig, InputSync, limits_from_gearset, REJECT_REASONS
from gear_twin.twin.kernels import cache_dir, cache_state, TYPICAL_COLD_S, warm_up as warm_up_core
from gear_twin.twin.windows import (FLAGS, HEADER, LIFE_CLAMP, QUANTITIES,  # noqa: F401 (API)
                                    STATS, window_values)
from geometry_msgs.msg import TwistStamped, WrenchStamped
import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy._rclpy_pybind11 import RCLError
from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.exceptions import (InvalidHandle, InvalidParameterTypeException,
                              InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger

_NUMBER = re.compile(r'[-+]?\d+(\.\d*)?(e[-+]?\d+)?')
_MAX_BATCH = 10000     # messages ingested per callback before the twin advances
_STALE_TORQUE, _STALE_SPEED = FLAGS['torque_stale'], FLAGS['speed_stale']
_LOW_LOAD, _CONTACT_LOSS = FLAGS['low_load'], FLAGS['contact_loss']
_SKIPPED_BEFORE = FLAGS['skipped_before']
_HOLE, _SETTLING = FLAGS['hole_interpolated'], FLAGS['settling']
#: Input queue (subscription depth / input period) below which /diagnostics warns (s).
MIN_INPUT_QUEUE_S = 0.1


class StartupError(RuntimeError):
    """Invalid configuration at startup: the message names the parameter or file and the fix."""


# ---------------------------------------------------------------------------------------------
def _qos(name, depth):
    """Return the QoSProfile for a profile name: sensor_data, reliable or system_default."""
    if name == 'sensor_data':
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                          reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE)
    if name == 'reliable':
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.SYSTEM_DEFAULT,
                      durability=DurabilityPolicy.SYSTEM_DEFAULT)


QOS_NAMES = ('sensor_data', 'reliable', 'system_default')


def _core_name(core):
    return type(core).__module__ + '.' + type(core).__name__


# ---------------------------------------------------------------------------------------------
# Parameters: (name, default, description, range, read_only)

def _fr(lo, hi):
    return [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]


def _ir(lo, hi):
    return [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]


PARAMETERS = (
    ('gearset_config', '', 'gear-set YAML file (empty: the built-in paper gear set)', None,
     True),
    ('basis_file', '', 'modal basis .npz from gear_twin_precompute (empty: no FE basis,'
     ' ISO 6336 nominal stress)', None, True),
    ('input_mode', 'stamped', 'stamped: torque (WrenchStamped) + speed (TwistStamped);'
     ' joint_state: joint_states (JointState effort + velocity of joint_name)', None, True),
    ('joint_name', 'input_shaft', 'joint whose effort (N m) and velocity (rad/s) are the'
     ' input-shaft torque and speed in joint_state mode', None, True),
    ('input_qos', 'sensor_data', 'QoS of the inputs: sensor_data (best effort), reliable,'
     ' system_default', None, True),
    ('input_qos_depth', 1000, 'history depth of the input subscriptions (messages; keep it'
     ' >= 0.1 s of input: 1000 holds 1 s at 1 kHz, 0.1 s at 10 kHz)', _ir(1, 100000), True),
    ('output_qos_depth', 100, 'history depth of the (reliable) output publishers',
     _ir(1, 100000), True),
    ('input_frame_id', '', 'required header.frame_id of the inputs (empty: any)', None, False),
    ('output_frame_id', 'gear_mesh', 'header.frame_id of mesh_force (x along the line of'
     ' action)', None, True),
    ('interpolation', 'linear', 'resampling onto the internal grid: linear or hold', None,
     True),
    ('stale_timeout', 0.5, 'wall time (s) without accepted samples before an input is stale',
     _fr(0.001, 3600.0), False),
    ('max_future', 1.0, 'reject stamps more than this (s) ahead of the node clock (0: off)',
     _fr(0.0, 1e6), False),
    ('backward_jump', 1.0, 'stamps older than the newest by at least this (s) count as a'
     ' clock jump (stamp_backwards), less as out of order', _fr(0.0, 1e6), False),
    ('max_lag', 1.0, 'newest input minus twin time (s) beyond which the twin skips ahead',
     _fr(0.001, 3600.0), False),
    ('max_samples', 100000, 'bounded input buffer per stream (samples)', _ir(16, 100000000),
     True),
    ('hole_periods', 1.5, 'a stamp interval longer than this many learned input periods is a'
     ' hole: its missing samples are counted (lost_estimated) and the windows across it'
     ' flagged hole_interpolated', _fr(1.01, 1e6), False),
    ('output_rate', 1000.0, 'output windows per second (Hz); must divide the internal rate'
     ' into whole grid steps within 1 %', _fr(0.1, 100000.0), False),
    ('compute_block', 0.0, 'advance the twin in blocks of at least this much input (s, whole'
     ' output windows; 0: every window as soon as both inputs cover it, lowest latency)',
     _fr(0.0, 1.0), False),
    ('warning_band', 0.10, 'resonance warning band: relative distance of a mesh harmonic'
     ' from a natural frequency that raises a warning (-)', _fr(0.001, 0.5), False),
    ('diagnostics_period', 1.0, 'period of /diagnostics (s)', _fr(0.05, 60.0), True),
    ('record', False, 'record inputs and outputs to an MCAP bag (live on/off)', None, False),
    ('record_dir', 'gear_twin_bag', 'bag directory (a suffix _N is added if it exists);'
     ' used when recording starts', None, False),
    ('record_split_seconds', 0.0, 'start a new bag file after this many seconds (0: never)',
     _fr(0.0, 1e7), True),
    ('rerun_path', '', 'write a rerun .rrd recording to this file (empty: off)', None, True),
    ('rerun_address', '', 'also stream to a rerun viewer at host:port or'
     ' rerun+http://host:port/proxy (empty: off; no viewer there: error in /diagnostics, the'
     ' file goes on)', None, True),
    ('rerun_mesh_hz', 25.0, 'rate of 3D mesh/von Mises updates in the rerun recording (Hz;'
     ' 0: none)', _fr(0.0, 1000.0), True),
    ('rerun_series_hz', 0.0, 'row rate of the rerun time series, keeping the min'
     ' and max of each window (Hz; 0: every internal sample)', _fr(0.0, 1e6), True),
)


class TwinNode(Node):
    """Digital twin of a spur-gear stage: torque and speed in, mesh force and stress out."""

    def __init__(self, node_name='gear_twin', *, drain=True, background_start=False,
                 **kwargs):
        """
        Create the twin node; kwargs go to rclpy.node.Node (context, namespace, cli_args...).

        drain: in each input callback also take every message already queued behind it, then
        advance once (batching for rclpy's wait-set executors). Pass False under the
        experimental EventsExecutor, which dispatches one callback per message itself and
        loses track of messages taken behind its back.
        background_start: load (or compile) the twin kernels on a thread, so the node answers
        get_status and publishes /diagnostics (state ``starting``) while it does; inputs are
        buffered meanwhile (gear_twin_node does this). False: in the constructor.
        """
        kwargs.setdefault('automatically_declare_parameters_from_overrides', False)
        self._drain_queue = bool(drain)
        self._background_start = bool(background_start)
        self._state = 'starting'
        self._ready = False
        self.start_error = None
        self._compile_s = None
        super().__init__(node_name, **kwargs)
        try:
            self._setup()
        except BaseException:
            self._shutdown_outputs()
            self.destroy_node()
            raise

    # --- setup --------------------------------------------------------------------------
    def _warm_up(self):
        """
        Advance the core once on a short rated block, then reset it; the node is then ready.

        The compiled kernels (numba, cached on disk) load or compile here, before any input
        is computed, instead of stalling the first input callback (tens of seconds on a cold
        cache). Raises StartupError if the core fails.
        """
        rating = self._gearset.rating
        try:
            seconds = warm_up_core(self._core, rating.torque, rating.speed,
                                   slow_path=bool(self._p['rerun_path'] or
                                                  self._p['rerun_address']))
        except (ValueError, RuntimeError) as exc:
            raise StartupError(f'the twin core failed its start-up run: {exc}') from None
        self._compile_s = seconds
        self._state = 'ready'
        self._ready = True
        verb = 'compiled' if self._cold else 'loaded from the cache'
        self.get_logger().info(f'ready: twin kernels {verb} in {seconds:.2f} s')

    def _warm_up_thread(self):
        try:
            self._warm_up()
        except StartupError as exc:
            self.start_error = str(exc)
            self._state = 'failed'
            self.get_logger().error(f'start-up failed: {exc}')
        except Exception as exc:   # noqa: B902 -- reported, the node stays up and says so
            self.start_error = f'the twin kernels failed to load: {type(exc).__name__}: {exc}'
            self._state = 'failed'
            self.get_logger().error(self.start_error)
        try:
            self._publish_diagnostics(reset_stats=False)
        except Exception:   # noqa: B902 -- the node may be shutting down
            pass

    def _say_start(self):
        """Say at once where the kernels come from (before the core loads its first one)."""
        cached, total = cache_state()
        self._cold = total > 0 and cached < total
        self._kernels_cached = (cached, total)
        self._start_t0 = time.perf_counter()
        if self._cold:
            self.get_logger().warning(
                f'starting: compiling the twin kernels ({total - cached} of {total} not in the'
                f' numba cache {cache_dir()}); this usually takes ~{TYPICAL_COLD_S:.0f} s on a'
                ' 2-core machine, outputs start when it is done. Compile once after install:'
                ' gear_twin_node --compile-only')
        else:
            self.get_logger().info('starting: loading the twin kernels from the numba cache')

    def _start_kernels(self):
        """Publish the starting state, then load the kernels (on a thread if asked)."""
        self._publish_diagnostics(reset_stats=False)
        if self._background_start:
            threading.Thread(target=self._warm_up_thread, name='gear_twin_kernels',
                             daemon=True).start()
        else:
            self._warm_up()
            self._publish_diagnostics(reset_stats=False)

    def _setup(self):
        self._recorder = None
        self._viewer = None
        self._record_error = None
        self._record_path = ''
        self._viewer_error = None
        self._dropped_closed = 0
        self._declare()
        p = self._p
        self._gearset, self._gearset_file = self._load_gearset(p['gearset_config'])
        self._basis = self._load_basis(p['basis_file'])
        self._hash = config_hash(self._gearset)
        self._say_start()
        try:
            self._core = make_core(self._gearset, self._basis, p['warning_band'])
        except ImportError as exc:
            raise StartupError(f'cannot build the twin core ({exc}): gear_twin.twin.twin and'
                               ' gear_twin.model.dynamics are missing or broken') from None
        except (ConfigError, ValueError) as exc:
            raise StartupError(f'cannot build the twin: {exc}') from None
        self._fast = callable(getattr(self._core, 'advance_windows', None))
        self._rate = float(self._gearset.model.internal_rate)
        try:
            self._window = self._window_steps(p['output_rate'])
        except ValueError as exc:
            raise StartupError(f'parameter {exc}') from None
        for name in ('input_mode', 'interpolation', 'input_qos'):
            self._check_choice(name)
        self._sync = InputSync(self._input_config(), *limits_from_gearset(self._gearset),
                               start_s=time.monotonic())
        self._rated_static = self._gearset.rating.torque / self._rated_base_radius()
        self._stats_reset()
        self._array = ArrayEncoder()
        self._wrench = WrenchEncoder(p['output_frame_id'])
        self._out_buf = np.zeros(self._array.length)
        self._frame_bytes = p['input_frame_id'].encode()
        self._joint_bytes = p['joint_name'].encode()
        self._use_sim_time = bool(self.get_parameter('use_sim_time').value)
        self._min_block = self._block_steps(p['compute_block'])
        self._max_steps = max(self._window, self._min_block, int(0.05 * self._rate))
        self._last_warnings = ()
        self._last_keys = ()
        self._last_resonance_ns = 0
        self._last_active_keys = ()
        self._last_text_check_ns = 0
        self._skipped_pending = False
        self._publish_errors = 0
        self._settle_steps = settling_steps(self._core)
        self._settle_end = -1           # grid step up to which windows are flagged settling
        self._restarts = 0
        self._transport_lost = {}

        out_qos = _qos('reliable', p['output_qos_depth'])
        self._out_qos = out_qos
        self._pub_force = self.create_publisher(WrenchStamped, 'mesh_force', out_qos)
        self._pub_window = self.create_publisher(Float64MultiArray, 'window', out_qos)
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._latched_qos = latched
        self._pub_resonance = self.create_publisher(DiagnosticArray, 'resonance', latched)
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)

        in_qos = _qos(p['input_qos'], p['input_qos_depth'])
        self._in_qos = in_qos
        if p['input_mode'] == 'stamped':
            self._subs = [
                self._subscribe(WrenchStamped, 'torque', self._on_torque, in_qos),
                self._subscribe(TwistStamped, 'speed', self._on_speed, in_qos)]
            self._inputs = (('torque', 'geometry_msgs/msg/WrenchStamped'),
                            ('speed', 'geometry_msgs/msg/TwistStamped'))
        else:
            self._subs = [self._subscribe(JointState, 'joint_states', self._on_joint_state,
                                          in_qos)]
            self._inputs = (('joint_states', 'sensor_msgs/msg/JointState'),)
        self.input_subscriptions = tuple(self._subs)
        if p['input_mode'] == 'stamped':
            self._poll_plan = (
                (self._subs[0], self._sync.torque, 'torque', WrenchStamped, self._ingest_stamped),
                (self._subs[1], self._sync.speed, 'speed', TwistStamped, self._ingest_stamped))
        else:
            self._poll_plan = ((self._subs[0], None, 'joint_states', JointState,
                                self._ingest_joint_state),)
        self._topic_names = {n: self.resolve_topic_name(n) for n in
                             ('mesh_force', 'window', 'resonance', 'torque', 'speed',
                              'joint_states')}

        self.create_service(Trigger, 'reset', self._srv_reset)
        self.create_service(Trigger, 'clear_counters', self._srv_clear)
        self.create_service(Trigger, 'get_status', self._srv_status)
        self.create_service(SetBool, 'set_recording', self._srv_record)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._diag_timer = self.create_timer(p['diagnostics_period'], self._publish_diagnostics)
        self._house_timer = self.create_timer(0.1, self._housekeeping)
        self._apply_warning_band(p['warning_band'])
        if p['record']:
            self._start_recording()     # an error is logged (ERROR) and in /diagnostics
        if p['rerun_path'] or p['rerun_address']:
            self._start_viewer(p['rerun_path'], p['rerun_address'], p['rerun_mesh_hz'],
                               p['rerun_series_hz'])
        self.get_logger().info(
            f'twin {self._gearset.name} ({self._hash}) at {self._rate:g} Hz internal,'
            f' {self._rate / self._window:g} Hz output, core {_core_name(self._core)}, basis'
            f' {self._basis_file or "none"}, inputs {p["input_mode"]} ({p["input_qos"]},'
            f' depth {p["input_qos_depth"]})')
        self._start_kernels()

    def _subscribe(self, msg_type, topic, callback, qos):
        """
        Raw input subscription that also counts the RMW's message-lost events.

        Where the middleware does not report lost messages (UnsupportedEventTypeError) the
        subscription is made without, and /diagnostics says ``transport_lost`` is unavailable.
        """
        self._transport_lost[topic] = 0

        def lost(info, topic=topic):
            self._transport_lost[topic] += int(getattr(info, 'total_count_change', 0) or 0)
        try:
            return self.create_subscription(
                msg_type, topic, callback, qos, raw=True,
                event_callbacks=SubscriptionEventCallbacks(message_lost=lost))
        except UnsupportedEventTypeError:
            self._transport_lost[topic] = None
            return self.create_subscription(msg_type, topic, callback, qos, raw=True)

    def _declare(self):
        self._p = {}
        self._read_only = set()
        for name, default, text, rng, ro in PARAMETERS:
            d = ParameterDescriptor(description=text, read_only=ro)
            if rng is not None:
                if isinstance(default, float):
                    d.floating_point_range = rng
                else:
                    d.integer_range = rng
            if isinstance(default, float):
                d.dynamic_typing = True   # accept `-p output_rate:=500` (an integer) as well
            kind = 'a number' if isinstance(default, float) else type(default).__name__
            expected = (f'expected {kind}'
                        + (f' in [{rng[0].from_value:g}, {rng[0].to_value:g}]' if rng else '')
                        + f' ({text})')
            try:
                value = self.declare_parameter(name, default, d).value
                if isinstance(default, float):
                    value = _number(name, value, rng)
            except (InvalidParameterValueException, InvalidParameterTypeException,
                    ParameterUninitializedException, ValueError) as exc:
                raise StartupError(f'parameter {name}: {_first_line(exc)}; {expected}') from None
            self._p[name] = value
            if ro:
                self._read_only.add(name)

    def _check_choice(self, name):
        choices = {'input_mode': ('stamped', 'joint_state'), 'interpolation': ('linear', 'hold'),
                   'input_qos': QOS_NAMES}[name]
        if self._p[name] not in choices:
            raise StartupError(f'parameter {name} = {self._p[name]!r}: allowed'
                               f' {", ".join(choices)}')

    def _load_gearset(self, path):
        file = Path(path) if path else default_gearset_path()
        try:
            return load_gearset(file), str(file)
        except ConfigError as exc:
            raise StartupError(f'parameter gearset_config: {exc}; fix the file or point'
                               ' gearset_config at a valid gear-set YAML') from None

    def _load_basis(self, path):
        self._basis_file = path
        if not path:
            return None
        try:
            from gear_twin.fe.basis import BasisError, load_basis
        except ImportError as exc:
            raise StartupError(f'parameter basis_file = {path}: cannot import gear_twin.fe.basis'
                               f' ({exc})') from None
        fix = (f'rebuild it: gear_twin_precompute --config {self._gearset_file} --out {path}')
        if not os.path.isfile(path):
            raise StartupError(f'parameter basis_file = {path}: no such file; {fix}')
        try:
            return load_basis(path, self._gearset, config=self._gearset_file)
        except BasisError as exc:
            text = str(exc)
            raise StartupError(text if 'gear_twin_precompute' in text
                               else f'{text}; {fix}') from None
        except Exception as exc:   # noqa: B902 -- any failure of an untrusted file
            raise StartupError(f'parameter basis_file = {path}: unreadable ({exc}); {fix}') \
                from None

    def _rated_base_radius(self):
        from gear_twin.model.geometry import pair_geometry
        return pair_geometry(self._gearset).pinion.base_radius

    def _input_config(self):
        p = self._p
        return InputConfig(
            rate=self._rate, interpolation=p['interpolation'], stale_timeout=p['stale_timeout'],
            max_future=p['max_future'], backward_jump=p['backward_jump'],
            max_gap=max(p['stale_timeout'], 1e-3), max_samples=p['max_samples'],
            frame_id=p['input_frame_id'], hole_periods=p['hole_periods'])

    def _window_steps(self, output_rate):
        steps = self._rate / float(output_rate)
        n = max(1, int(round(steps)))
        if abs(n - steps) > 0.01 * steps:
            lo, hi = max(1, int(math.floor(steps))), int(math.ceil(steps))
            raise ValueError(
                f'output_rate = {output_rate:g} Hz does not divide the internal rate'
                f' {self._rate:g} Hz into whole steps within 1 %; nearest'
                f' {self._rate / hi:g} or {self._rate / lo:g} Hz')
        return n

    def _block_steps(self, seconds):
        m = self._window
        return max(m, int(math.ceil(seconds * self._rate / m - 1e-9)) * m)

    def _stats_reset(self):
        now = time.monotonic()
        self._stat_t0 = now
        self._stat_compute = 0.0
        self._stat_core = 0.0
        self._stat_steps = 0
        self._stat_accepted = [0, 0]
        self._stat_rejected = 0
        self._stat_lost = [0, 0, 0]
        self._stat_gaps = 0
        self._windows_out = 0
        self._core_errors = 0
        self._core_error = ''
        self._lag_warnings = 0

    # --- inputs -------------------------------------------------------------------------
    def _clock_ns(self):
        return self.get_clock().now().nanoseconds if self._use_sim_time else time.time_ns()

    def _on_torque(self, data):
        self._drain(data, self._subs[0], self._sync.torque, 'torque', WrenchStamped)

    def _on_speed(self, data):
        self._drain(data, self._subs[1], self._sync.speed, 'speed', TwistStamped)

    def _on_joint_state(self, data):
        self._drain(data, self._subs[0], None, 'joint_states', JointState)

    def _drain(self, data, sub, stream, topic, msg_type):
        """Ingest this message and every one already queued behind it, then advance once."""
        t0 = time.perf_counter()
        now = time.monotonic()
        clock = self._clock_ns()
        ingest = self._ingest_joint_state if stream is None else self._ingest_stamped
        self._ingest_one(data, stream, topic, msg_type, ingest, now, clock)
        if self._drain_queue:
            self._ingest_queued(sub, stream, topic, msg_type, ingest, now, clock)
        self._process(now)
        self._stat_compute += time.perf_counter() - t0

    def poll(self):
        """
        Take every input message queued on the subscriptions, then advance and publish once.

        What :class:`TwinExecutor` calls every tick instead of one callback per message (the
        callbacks, for other executors, do the same through ``_drain``). Return the number of
        messages taken.
        """
        t0 = time.perf_counter()
        now = time.monotonic()
        clock = self._clock_ns()
        got = 0
        for sub, stream, topic, msg_type, ingest in self._poll_plan:
            got += self._ingest_queued(sub, stream, topic, msg_type, ingest, now, clock)
        if got:
            self._process(now)
            self._stat_compute += time.perf_counter() - t0
        return got

    def _ingest_queued(self, sub, stream, topic, msg_type, ingest, now, clock):
        """Take and ingest up to _MAX_BATCH queued messages of sub; return how many."""
        handle = sub.handle
        got = 0
        with handle:
            for _ in range(_MAX_BATCH):
                taken = handle.take_message(msg_type, True)
                if taken is None:
                    break
                self._ingest_one(taken[0], stream, topic, msg_type, ingest, now, clock)
                got += 1
        return got

    def _ingest_one(self, data, stream, topic, msg_type, ingest, now, clock):
        if self._recorder is not None:
            self._record(topic, data)
        ingest(data, stream, msg_type, now, clock)

    def drain(self):
        """
        Take and process every input still queued, flushing the last partial block.

        For shutdown (gear_twin_node calls it after SIGTERM/SIGINT, before destroy_node): input
        that DDS delivered but no callback took yet is still recorded and computed. Outputs
        are published while the context is valid. Return the number of messages taken.
        """
        if not self._ready:
            pending = sum(len(st) for st in self._sync.streams)
            self.get_logger().warning(
                f'stopped while {self._state}: {pending} buffered input sample(s) not computed')
            return 0
        try:
            got = self.poll()
            now = time.monotonic()
            for _ in range(100000):     # _process advances at most max_steps per call
                before = self._sync.n_done
                self._process(now, flush=True)
                if self._sync.n_done == before:
                    break
        except (InvalidHandle, RCLError) as exc:
            self.get_logger().warning(f'drain at shutdown stopped: {_first_line(exc)}')
            return 0
        return got

    def _ingest_stamped(self, data, stream, msg_type, now, clock):
        try:
            d = decode_stamped_z(data)
            if d is None:
                m = deserialize_message(data, msg_type)
                v = m.wrench.torque.z if msg_type is WrenchStamped else m.twist.angular.z
                d = (m.header.stamp.sec * 1000000000 + m.header.stamp.nanosec,
                     m.header.frame_id.encode(), v)
        except (struct.error, IndexError, ValueError, TypeError, RuntimeError):
            # RuntimeError: rclpy's RMWError for bytes its deserializer refuses
            stream.reject('malformed')
            return
        frame = None
        if self._frame_bytes:
            frame = self._p['input_frame_id'] if d[1] == self._frame_bytes else d[1].decode(
                errors='replace')
        stream.push(d[0], d[2], now, frame, clock)

    def _ingest_joint_state(self, data, stream, msg_type, now, clock):
        sync = self._sync
        try:
            d = decode_joint_state(data, self._joint_bytes)    # direct CDR: 2.7 us vs 15 us
            if d is None:
                d = self._joint_state_slow(data)
        except Exception:   # noqa: B902 -- undecodable bytes from the wire
            sync.torque.reject('malformed')
            sync.speed.reject('malformed')
            return
        stamp, frame, effort, velocity = d
        if self._frame_bytes:
            frame = self._p['input_frame_id'] if frame == self._frame_bytes else \
                frame.decode(errors='replace')
        else:
            frame = None
        if effort is not None:
            sync.torque.push(stamp, effort, now, frame, clock)
        else:
            sync.torque.reject('missing_field')
        if velocity is not None:
            sync.speed.push(stamp, velocity, now, frame, clock)
        else:
            sync.speed.reject('missing_field')

    def _joint_state_slow(self, data):
        """Decode a JointState rclpy's way (payloads decode_joint_state does not read)."""
        m = deserialize_message(data, JointState)
        stamp = m.header.stamp.sec * 1000000000 + m.header.stamp.nanosec
        try:
            i = list(m.name).index(self._p['joint_name'])
        except ValueError:
            i = None
        effort = float(m.effort[i]) if i is not None and i < len(m.effort) else None
        velocity = float(m.velocity[i]) if i is not None and i < len(m.velocity) else None
        return stamp, m.header.frame_id.encode(), effort, velocity

    # --- the twin -----------------------------------------------------------------------
    def _process(self, now, flush=False):
        """
        Advance the twin over every whole window both inputs cover and publish them.

        Waits for compute_block worth of input unless flush (the 10 Hz housekeeping timer
        flushes what is left when the input pauses).
        """
        if not self._ready:
            return          # kernels still loading: inputs stay buffered (bounded, counted)
        sync = self._sync
        m = self._window
        avail = sync.available(now)
        if avail < m or (avail < self._min_block and not flush):
            return
        lag = sync.lag() if avail > 2 * m else 0.0     # only worth a skip when behind
        if lag > self._p['max_lag'] and avail > 2 * m:
            skip = ((avail - m) // m) * m
            sync.skip(skip)
            self._skipped_pending = True
            self._lag_warnings += 1
            self.get_logger().warning(
                f'twin {lag:.3f} s behind the newest input (max_lag {self._p["max_lag"]:g} s):'
                f' skipped {skip / self._rate:.3f} s of input', throttle_duration_sec=1.0)
            avail = sync.available(now)
        budget = self._max_steps
        while avail >= m and budget >= m:
            if sync.restart_pending:
                self._restart(sync)
            n = min(avail, budget) // m * m
            self._advance(sync.take(n, now), n // m)
            budget -= n
            avail = sync.available(now)

    def _restart(self, sync):
        """Start the dynamics in the equilibrium of the input at the next grid step."""
        values = sync.values_at(sync.n_done)
        sync.restarted()
        if values is None:
            return
        try:
            restart_dynamics(self._core, *values)
        except (ValueError, RuntimeError) as exc:
            self._core_errors += 1
            self._core_error = f'equilibrium start failed: {exc}'
            return
        self._restarts += 1
        self._settle_end = sync.n_done + self._settle_steps
        stamp = sync.stamp_of(sync.n_done) * 1e-9
        text = (f'in the static equilibrium of torque {values[0]:.6g} N m, speed'
                f' {values[1]:.6g} rad/s at stamp {stamp:.3f} s (windows flagged settling for'
                f' {self._settle_steps / self._rate * 1e3:.1f} ms)')
        if self._restarts == 1:
            self.get_logger().info(f'running: first inputs, twin started {text}')
        else:
            self.get_logger().info(f'restarted {text}', throttle_duration_sec=1.0)

    def _advance(self, res, n_windows):
        self._stat_steps += len(res.torque)
        m = self._window
        block = None
        try:
            t0 = time.perf_counter()
            if self._fast and self._viewer is None:
                win = self._core.advance_windows(res.torque, res.speed, m)
                vals, low, loss, new_warnings = (win.values, win.low_load, win.contact_loss,
                                                 win.warnings)
                self._stat_core += time.perf_counter() - t0
            else:
                block = self._core.advance(res.torque, res.speed)
                self._stat_core += time.perf_counter() - t0
                vals = window_values(block, n_windows)
                low_load = getattr(block, 'low_load', None)
                if low_load is None:
                    low_load = np.abs(np.asarray(block.force_static)) < 0.01 * self._rated_static
                low = np.asarray(low_load).reshape(n_windows, m).any(axis=1)
                loss = (np.asarray(block.contact).reshape(n_windows, m) != 1).any(axis=1)
                new_warnings = getattr(block, 'warnings', ())
            ok = math.isfinite(vals.sum()) or bool(np.isfinite(vals).all())
            problem = 'non-finite values'
        except Exception as exc:   # noqa: B902 -- a core failure must not stop the node
            ok, problem = False, f'{type(exc).__name__}: {exc}'
        if not ok:
            self._core_errors += 1
            self._core_error = problem
            self.get_logger().error(f'twin core failed ({problem}): state reset, window(s)'
                                    ' not published', throttle_duration_sec=1.0)
            self._core.reset()
            return
        flags = 0
        if res.stale_torque:
            flags |= _STALE_TORQUE
        if res.stale_speed:
            flags |= _STALE_SPEED
        buf = self._out_buf
        buf[2] = m / self._rate
        pub_force = self._pub_force.handle.publish_raw
        pub_window = self._pub_window.handle.publish_raw
        wrench, array = self._wrench.encode, self._array.encode
        sync = self._sync
        recording = self._recorder is not None
        holes = res.holes
        settle_end = self._settle_end
        for w in range(n_windows):
            stamp = sync.stamp_of(res.n0 + (w + 1) * m)
            f = flags
            if low[w]:
                f |= _LOW_LOAD
            if loss[w]:
                f |= _CONTACT_LOSS
            if res.n0 + w * m < settle_end:
                f |= _SETTLING
            if holes:
                start = sync.stamp_of(res.n0 + w * m)
                if any(a < stamp and b > start for a, b in holes):
                    f |= _HOLE
            if self._skipped_pending:
                f |= _SKIPPED_BEFORE
                self._skipped_pending = False
            sec, nsec = divmod(stamp, 1000000000)
            buf[0] = sec
            buf[1] = nsec
            buf[3] = f
            row = vals[w]
            buf[4:] = row.reshape(-1)
            b_force = wrench(stamp, float(row[0, 0]))
            b_window = array(buf)
            try:
                with self._pub_force.handle, self._pub_window.handle:
                    pub_force(b_force)
                    pub_window(b_window)
            except (InvalidHandle, RCLError):     # shut down under us: still record it
                self._publish_errors += 1
            if recording:
                self._record('mesh_force', b_force)
                self._record('window', b_window)
        self._windows_out += n_windows
        if self._viewer is not None and block is not None:
            try:
                self._viewer.log_block(block, stamp_end_ns=int(stamp))
            except Exception as exc:   # noqa: B902 -- the viewer must never stop the twin
                self._viewer_error = f'rerun logging failed: {exc}'
                self._viewer = None
        keys = getattr(self._core, 'active_keys', None)
        if keys is not None and keys == self._last_active_keys and not new_warnings and (
                not keys or res.stamp_end - self._last_text_check_ns < 1e9):
            return      # same conditions, texts looked at less than 1 s ago: nothing to do
        self._last_active_keys = keys
        self._last_text_check_ns = res.stamp_end
        warnings = tuple(getattr(self._core, 'active_warnings', None) or new_warnings or ())
        if warnings != self._last_warnings:
            # The texts carry live numbers (rpm, %): republish a changed text at most once a
            # second, a new or cleared condition at once. A condition is the core's key (mode
            # and harmonic, contact loss, damage): the texts without their numbers cannot tell
            # harmonic 1 from harmonic 2 of the same mode, which hid that change for up to 1 s
            # (for ever when the inputs stopped).
            if keys is None:
                keys = tuple(_NUMBER.sub('#', w) for w in warnings)
            if keys != self._last_keys or res.stamp_end - self._last_resonance_ns >= 1e9:
                self._publish_resonance(warnings, res.stamp_end, keys != self._last_keys)
                self._last_keys = keys

    def _publish_resonance(self, warnings, stamp_ns, changed=True):
        self._last_warnings = warnings
        self._last_resonance_ns = stamp_ns
        name = self.get_fully_qualified_name() + ': resonance'
        hw = self._gearset.name
        if warnings:
            statuses = [(DiagnosticStatus.WARN[0], name, str(w), hw, ()) for w in warnings]
            for w in warnings:
                if changed:
                    self.get_logger().warning(str(w))
                if changed and self._viewer is not None:
                    try:
                        self._viewer.log_warning(stamp_ns * 1e-9, str(w))
                    except Exception:   # noqa: B902
                        pass
        else:
            statuses = [(DiagnosticStatus.OK[0], name, 'no resonance warning', hw, ())]
        # encoded here, padding zeroed: the topic and the bag get byte-deterministic CDR
        data = encode_diagnostic_array(stamp_ns, statuses)
        self._pub_resonance.publish(data)
        if self._recorder is not None:
            self._record('resonance', data)

    def _apply_warning_band(self, band):
        checker = getattr(self._core, 'resonance', None)
        if checker is not None and hasattr(checker, 'band'):
            checker.band = float(band)

    def _housekeeping(self):
        t0 = time.perf_counter()
        now = time.monotonic()
        if self._sync.maybe_resync(now):
            self.get_logger().warning('input stamps jumped backwards on every stream: time'
                                      ' base restarted (twin state kept)')
        last = max((st.last_receive or 0.0) for st in self._sync.streams)
        self._process(now, flush=now - last >= self._p['compute_block'])
        self._stat_compute += time.perf_counter() - t0

    # --- recording and viewing ----------------------------------------------------------
    def _start_recording(self):
        """Start the bag recorder; return None or the error text."""
        if self._recorder is not None:
            return None
        try:
            from gear_twin.bag import BagRecorder
        except Exception as exc:   # noqa: B902 -- report any import failure in diagnostics
            self._record_error = f'gear_twin.bag unavailable ({exc})'
            return self._record_error
        base = self._p['record_dir'] or 'gear_twin_bag'
        path, k = Path(base), 1
        while path.exists():
            k += 1
            path = Path(f'{base}_{k}')
        split = self._p['record_split_seconds'] or None
        try:
            rec = BagRecorder(str(path), split_seconds=split)
            for name, type_name in self._inputs:
                rec.add_topic(self._topic_names[name], type_name, self._in_qos)
            for name, type_name in (('mesh_force', 'geometry_msgs/msg/WrenchStamped'),
                                    ('window', 'std_msgs/msg/Float64MultiArray')):
                rec.add_topic(self._topic_names[name], type_name, self._out_qos)
            rec.add_topic(self._topic_names['resonance'], 'diagnostic_msgs/msg/DiagnosticArray',
                          self._latched_qos)
        except Exception as exc:   # noqa: B902
            self._record_error = f'cannot start recording to {path}: {exc}'
            self.get_logger().error(self._record_error)
            return self._record_error
        if rec.error or not rec.recording:
            # the recorder never raises: an unwritable directory is its error (no file open)
            self._record_error = f'cannot start recording to {path}: {rec.error}'
            self.get_logger().error(self._record_error)
            try:
                rec.close()
            except Exception:   # noqa: B902
                pass
            return self._record_error
        self._recorder = rec
        self._record_path = str(path)
        self._record_error = None
        self.get_logger().info(f'recording to {path}')
        return None

    def _record(self, name, data):
        try:
            self._recorder.write(self._topic_names[name], data, time.time_ns())
        except Exception as exc:   # noqa: B902 -- recording must never stop the twin
            self._record_error = f'recording failed: {exc}'
            self._stop_recording()

    def _stop_recording(self):
        rec, self._recorder = self._recorder, None
        if rec is not None:
            self._dropped_closed = int(getattr(rec, 'dropped', 0) or 0)
            try:
                rec.close()
            except Exception as exc:   # noqa: B902
                self._record_error = f'closing the bag failed: {exc}'

    def _start_viewer(self, path, address='', mesh_hz=25.0, series_hz=0.0):
        try:
            from gear_twin.viz.viewer import RerunLogger
            self._viewer = RerunLogger(basis=self._basis, path=path or None,
                                       address=address or None, max_mesh_hz=mesh_hz,
                                       gearset=self._gearset, max_series_hz=series_hz or None)
        except Exception as exc:   # noqa: B902 -- report in diagnostics, keep running
            self._viewer_error = f'rerun viewer unavailable ({exc})'
            self.get_logger().error(self._viewer_error)
            return
        if self._viewer.error:
            self.get_logger().error(f'rerun: {self._viewer.error}')

    def _viewer_status(self):
        """Return the viewer's error text for /diagnostics (ours, else the logger's own)."""
        if self._viewer_error:
            return self._viewer_error
        v = self._viewer
        return getattr(v, 'error', None) if v is not None else None

    def _shutdown_outputs(self):
        if getattr(self, '_recorder', None) is not None:
            self._stop_recording()
        if getattr(self, '_viewer', None) is not None:
            try:
                self._viewer.close()
            except Exception:   # noqa: B902
                pass
            self._viewer = None

    def destroy_node(self):
        """Close the bag and the rerun recording, then destroy the node."""
        self.input_subscriptions = ()
        self._shutdown_outputs()
        return super().destroy_node()

    # --- parameters ---------------------------------------------------------------------
    def _on_set_parameters(self, params):
        new = {}
        for prm in params:
            if prm.name not in self._p:
                continue
            if prm.name in self._read_only:
                return SetParametersResult(successful=False,
                                           reason=f'{prm.name} is read-only: restart the node')
            value = prm.value
            if isinstance(self._p[prm.name], float):
                rng = next(r for n, _, _, r, _ in PARAMETERS if n == prm.name)
                try:
                    value = _number(prm.name, value, rng)
                except ValueError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
            if type(value) is not type(self._p[prm.name]):
                return SetParametersResult(
                    successful=False, reason=f'{prm.name} must be {type(self._p[prm.name])}')
            new[prm.name] = value
        if 'output_rate' in new:
            try:
                self._window_steps(new['output_rate'])
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        if new.get('record') is True and self._recorder is None:
            if 'record_dir' in new:
                self._p['record_dir'] = new['record_dir']
            err = self._start_recording()
            if err:
                return SetParametersResult(successful=False, reason=err)
        self._p.update(new)
        if 'output_rate' in new:
            self._window = self._window_steps(new['output_rate'])
        if set(new) & {'output_rate', 'compute_block'}:
            self._min_block = self._block_steps(self._p['compute_block'])
            self._max_steps = max(self._window, self._min_block, int(0.05 * self._rate))
        if new.get('record') is False:
            self._stop_recording()
        if 'warning_band' in new:
            self._apply_warning_band(new['warning_band'])
        if set(new) & {'stale_timeout', 'max_future', 'backward_jump', 'input_frame_id',
                       'hole_periods'}:
            cfg = self._input_config()
            self._frame_bytes = cfg.frame_id.encode()
            self._sync.config = cfg
            for s in self._sync.streams:
                s.config = cfg
        return SetParametersResult(successful=True)

    # --- services -----------------------------------------------------------------------
    def _srv_reset(self, request, response):
        if self._ready:
            self._core.reset()      # (while loading, the kernel thread resets it when done)
        self._sync.reset(time.monotonic())
        self._last_warnings = ()
        self._last_keys = ()
        self._last_active_keys = ()
        response.success = True
        response.message = 'twin state, fatigue damage and input time base reset'
        self.get_logger().info(response.message)
        return response

    def _srv_clear(self, request, response):
        for s in self._sync.streams:
            s.counts = dict.fromkeys(REJECT_REASONS, 0)
            s.events = dict.fromkeys(s.events, 0)
        self._sync.events = dict.fromkeys(self._sync.events, 0)
        self._sync.skipped_steps = 0
        self._sync.gap_steps = 0
        for s in self._sync.streams:
            s.lost_estimated = 0
            s.holes = 0
        self._transport_lost = {k: (None if v is None else 0)
                                for k, v in self._transport_lost.items()}
        self._restarts = 0
        self._stats_reset()
        response.success = True
        response.message = 'rejection and event counters cleared'
        return response

    def _srv_status(self, request, response):
        response.success = True
        response.message = json.dumps(self.status(), sort_keys=True)
        return response

    def _srv_record(self, request, response):
        from rclpy.parameter import Parameter
        res = self.set_parameters([Parameter('record', Parameter.Type.BOOL, request.data)])[0]
        response.success = res.successful
        response.message = (('recording to ' + self._record_path) if request.data else
                            'recording stopped') if res.successful else res.reason
        return response

    # --- diagnostics --------------------------------------------------------------------
    def status(self):
        """Return a plain dict of the node's state (also the get_status service's JSON)."""
        sync = self._sync
        now = time.monotonic()
        stale = sync.stale(now)
        span = max(now - self._stat_t0, 1e-9)
        return {
            'state': self._state,
            'compile_s': self._compile_s,
            'start_error': self.start_error or '',
            'kernels_cached': '{}/{}'.format(*self._kernels_cached),
            'lost_estimated': {s.name: s.lost_estimated for s in sync.streams},
            'holes': {s.name: s.holes for s in sync.streams},
            'transport_lost': dict(self._transport_lost),
            'input_period_s': {s.name: (s.period_ns * 1e-9 if s.period_ns else None)
                               for s in sync.streams},
            'input_queue_s': self._input_queue_s(),
            'restarts': self._restarts,
            'settling_s': self._settle_steps / self._rate,
            'settling_tolerance': SETTLING_TOLERANCE,
            'gap_skipped_s': sync.gap_steps / self._rate,
            'twin_time_s': sync.n_done / self._rate,
            'stamp_ns': sync.stamp_of(sync.n_done),
            'lag_s': sync.lag(),
            'stale': {'torque': stale[0], 'speed': stale[1]},
            'accepted': {'torque': sync.torque.accepted, 'speed': sync.speed.accepted},
            'rejected': {s.name: {r: c for r, c in s.counts.items() if c}
                         for s in sync.streams},
            'events': dict(sync.torque.events, **{'speed_' + k: v for k, v in
                                                  sync.speed.events.items()},
                           **sync.events),
            'skipped_s': sync.skipped_steps / self._rate,
            'windows_published': self._windows_out,
            'publish_errors': self._publish_errors,
            'compute_s_per_s': self._stat_compute / span,
            'core_s_per_s': self._stat_core / span,
            'real_time_factor': self._stat_steps / self._rate / span,
            'internal_rate_hz': self._rate,
            'output_rate_hz': self._rate / self._window,
            'core': _core_name(self._core),
            'basis_file': self._basis_file,
            'config_hash': self._hash,
            'gearset': self._gearset.name,
            'recording': self._record_path if self._recorder is not None else '',
            'record_error': self._record_error or '',
            'viewer_error': self._viewer_status() or '',
            'record_dropped': int(getattr(self._recorder, 'dropped', 0) or 0)
            if self._recorder is not None else self._dropped_closed,
        }

    def _input_queue_s(self):
        """Seconds of input the subscription queue holds at the learned period (None: unknown)."""
        periods = [s.period_ns for s in self._sync.streams if s.period_ns]
        if not periods:
            return None
        return self._p['input_qos_depth'] * min(periods) * 1e-9

    def _depth_for(self, seconds):
        periods = [s.period_ns for s in self._sync.streams if s.period_ns]
        return int(math.ceil(seconds / (min(periods) * 1e-9)))

    def _publish_diagnostics(self, reset_stats=True):
        sync = self._sync
        now = time.monotonic()
        span = max(now - self._stat_t0, 1e-9)
        stale = sync.stale(now)
        acc = [sync.torque.accepted, sync.speed.accepted]
        rates = [(a - b) / span for a, b in zip(acc, self._stat_accepted)]
        rejected = sync.rejected()
        n_rej = sum(rejected.values())
        lag = sync.lag()
        rtf = self._stat_steps / self._rate / span
        name = self.get_fully_qualified_name()
        hw = self._gearset.name

        level, msgs = DiagnosticStatus.OK, []
        if stale[0] or stale[1]:
            level = DiagnosticStatus.WARN
            msgs.append('stale: ' + ', '.join(n for n, s in zip(('torque', 'speed'), stale)
                                              if s) + ' (outputs flagged)')
        if n_rej > self._stat_rejected:
            level = DiagnosticStatus.WARN
            msgs.append(f'{n_rej - self._stat_rejected} input(s) rejected')
        lost = [st.lost_estimated for st in sync.streams]
        transport = [v for v in self._transport_lost.values() if v is not None]
        n_transport = sum(transport)
        new_lost = [a - b for a, b in zip(lost + [n_transport], self._stat_lost)]
        if any(new_lost):
            level = DiagnosticStatus.WARN
            msgs.append(f'input samples lost: torque {new_lost[0]}, speed {new_lost[1]} (holes'
                        ' in the stamps: windows flagged hole_interpolated)'
                        + (f', {new_lost[2]} reported lost by the middleware'
                           if new_lost[2] else ''))
        n_gaps = sum(st.events['gap'] for st in sync.streams)
        if n_gaps > self._stat_gaps:
            level = DiagnosticStatus.WARN
            msgs.append(f'{n_gaps - self._stat_gaps} input gap(s) longer than'
                        f' {sync.config.max_gap:g} s: twin restarted in equilibrium after it')
        queue_s = self._input_queue_s()
        if queue_s is not None and queue_s < MIN_INPUT_QUEUE_S:
            level = DiagnosticStatus.WARN
            msgs.append(f'input queue holds only {queue_s * 1e3:.0f} ms at the input rate: raise'
                        f' input_qos_depth to >= {self._depth_for(MIN_INPUT_QUEUE_S)}')
        inputs = DiagnosticStatus(level=level, name=f'{name}: inputs', hardware_id=hw,
                                  message='; '.join(msgs) or 'ok')
        kv = [('torque_rate_hz', rates[0]), ('speed_rate_hz', rates[1]),
              ('torque_stale', stale[0]), ('speed_stale', stale[1]),
              ('torque_accepted', acc[0]), ('speed_accepted', acc[1])]
        kv += [(f'rejected_{r}', c) for r, c in rejected.items()]
        kv += [('event_' + k, sync.torque.events[k] + sync.speed.events[k])
               for k in sync.torque.events]
        kv += [('event_time_reset', sync.events['time_reset']),
               ('event_gap_restart', sync.events['gap_restart']),
               ('lost_estimated_torque', lost[0]), ('lost_estimated_speed', lost[1]),
               ('holes_torque', sync.torque.holes), ('holes_speed', sync.speed.holes),
               ('transport_lost', n_transport if transport else 'unavailable'),
               ('torque_period_s', (sync.torque.period_ns or 0.0) * 1e-9),
               ('speed_period_s', (sync.speed.period_ns or 0.0) * 1e-9),
               ('input_qos_depth', self._p['input_qos_depth']),
               ('input_queue_s', queue_s if queue_s is not None else 'unknown')]
        inputs.values = [KeyValue(key=k, value=_fmt(v)) for k, v in kv]

        level, msgs = DiagnosticStatus.OK, []
        if lag > 0.5 * self._p['max_lag']:
            level = DiagnosticStatus.WARN
            msgs.append(f'lag {lag:.3f} s')
        if self._lag_warnings:
            level = DiagnosticStatus.WARN
            msgs.append(f'skipped {sync.skipped_steps / self._rate:.3f} s of input in'
                        f' {sync.events["skip"]} skip(s)')
        if self._core_errors:
            level = DiagnosticStatus.ERROR
            msgs.append(f'{self._core_errors} failed core block(s), last: {self._core_error}')
        if self._state == 'starting':
            level = max(level, DiagnosticStatus.WARN)
            so_far = time.perf_counter() - self._start_t0
            msgs.insert(0, ('starting: compiling the twin kernels' if self._cold else
                            'starting: loading the twin kernels') + f' ({so_far:.0f} s so far'
                        + (f', usually ~{TYPICAL_COLD_S:.0f} s' if self._cold else '')
                        + '); inputs are buffered, no outputs yet')
        elif self._state == 'failed':
            level = DiagnosticStatus.ERROR
            msgs.insert(0, f'start-up failed: {self.start_error}')
        twin = DiagnosticStatus(level=level, name=f'{name}: twin', hardware_id=hw,
                                message='; '.join(msgs) or 'ok')
        twin.values = [KeyValue(key=k, value=_fmt(v)) for k, v in (
            ('state', self._state),
            ('compile_s', self._compile_s if self._compile_s is not None else ''),
            ('kernels_cached', '{}/{}'.format(*self._kernels_cached)),
            ('restarts', self._restarts), ('settling_s', self._settle_steps / self._rate),
            ('gap_skipped_s', sync.gap_steps / self._rate),
            ('lag_s', lag), ('real_time_factor', rtf),
            ('compute_s_per_s', self._stat_compute / span),
            ('core_s_per_s', self._stat_core / span),
            ('twin_time_s', sync.n_done / self._rate),
            ('windows_published', self._windows_out),
            ('skips', sync.events['skip']), ('skipped_s', sync.skipped_steps / self._rate),
            ('internal_rate_hz', self._rate), ('output_rate_hz', self._rate / self._window),
            ('core', _core_name(self._core)), ('basis_file', self._basis_file or 'none'),
            ('gearset_config', self._gearset_file), ('config_hash', self._hash))]

        if self._recorder is not None:
            # The recorder's error returns to None after a successful retry (new split file).
            rec_err = self._recorder.error
            self._record_error = f'bag: {rec_err}' if rec_err else None
        viewer_err = self._viewer_status()
        err = self._record_error or viewer_err
        rec = DiagnosticStatus(
            level=DiagnosticStatus.ERROR if err else DiagnosticStatus.OK,
            name=f'{name}: recording', hardware_id=hw,
            message=err or ('recording' if self._recorder is not None else 'not recording'))
        rec.values = [KeyValue(key='record', value=_fmt(self._recorder is not None)),
                      KeyValue(key='bag', value=self._record_path
                               if self._recorder is not None else ''),
                      KeyValue(key='bag_dropped', value=_fmt(
                          int(getattr(self._recorder, 'dropped', 0) or 0)
                          if self._recorder is not None else self._dropped_closed)),
                      KeyValue(key='bag_error', value=self._record_error or ''),
                      KeyValue(key='rerun_path', value=self._p['rerun_path']),
                      KeyValue(key='rerun_address', value=self._p['rerun_address']),
                      KeyValue(key='rerun_error', value=viewer_err or '')]
        msg = DiagnosticArray(status=[inputs, twin, rec])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(msg)
        if not reset_stats:
            return
        self._stat_t0 = now
        self._stat_compute = 0.0
        self._stat_core = 0.0
        self._stat_steps = 0
        self._stat_accepted = acc
        self._stat_rejected = n_rej
        self._stat_lost = lost + [n_transport]
        self._stat_gaps = n_gaps


# ---------------------------------------------------------------------------------------------
# Executor with a fast path for the input subscriptions

def _number(name, value, rng):
    """Return value as float if it is a number within the range rng, else raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(value):
        raise ValueError(f'{name} = {value!r}: must be a number')
    if rng and not rng[0].from_value <= value <= rng[0].to_value:
        raise ValueError(f'{name} = {value!r}: allowed range [{rng[0].from_value:g},'
                         f' {rng[0].to_value:g}]')
    return float(value)


def _fmt(v):
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return f'{v:.6g}'
    return str(v)


def _time_msg(stamp_ns):
    sec, nsec = divmod(int(stamp_ns), 1000000000)
    return TimeMsg(sec=sec, nanosec=nsec)


def _first_line(exc):
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
