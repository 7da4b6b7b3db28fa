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

This module wires the node (start-up, kernels, publishers, subscriptions, services, timers); the
node's other seams are mixins in their own modules: :mod:`gear_twin.ros.parameters` (declared
parameters, validation, live changes), :mod:`gear_twin.ros.hot_path` (input callbacks to
published windows), :mod:`gear_twin.ros.recording` (bag recorder and rerun logger) and
:mod:`gear_twin.ros.diagnostics` (statistics, status, /diagnostics, services). The command
line is :mod:`gear_twin.cli.node`.
"""

import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from gear_twin.bag.messages import ArrayEncoder, WrenchEncoder
from gear_twin.model.params import config_hash, ConfigError
from gear_twin.model.settling import settling_steps
from gear_twin.ros.diagnostics import _core_name, DiagnosticsMixin
from gear_twin.ros.hot_path import HotPathMixin
from gear_twin.ros.parameters import _qos, ParametersMixin, StartupError
from gear_twin.ros.recording import RecordingMixin
from gear_twin.twin.factory import make_core
from gear_twin.twin.inputs import InputSync, limits_from_gearset
from gear_twin.twin.kernels import cache_dir, cache_state, TYPICAL_COLD_S, warm_up as warm_up_core
from geometry_msgs.msg import TwistStamped, WrenchStamped
import numpy as np
from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger


class TwinNode(HotPathMixin, ParametersMixin, RecordingMixin, DiagnosticsMixin, Node):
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

    # --- outputs ------------------------------------------------------------------------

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
