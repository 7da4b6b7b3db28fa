"""The node's ROS parameters: declarations with ranges, validation, live changes, QoS profiles."""

import math
import os
from pathlib import Path

from gear_twin.model.params import ConfigError, load_gearset
from gear_twin.model.resources import default_gearset_path
from gear_twin.ros.diagnostics import _first_line
from gear_twin.twin.inputs import InputConfig
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)


class StartupError(RuntimeError):
    """Invalid configuration at startup: the message names the parameter or file and the fix."""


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


def _number(name, value, rng):
    """Return value as float if it is a number within the range rng, else raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(value):
        raise ValueError(f'{name} = {value!r}: must be a number')
    if rng and not rng[0].from_value <= value <= rng[0].to_value:
        raise ValueError(f'{name} = {value!r}: allowed range [{rng[0].from_value:g},'
                         f' {rng[0].to_value:g}]')
    return float(value)


class ParametersMixin:
    """Declare, check and apply the node's parameters (a mixin of TwinNode)."""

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

    def _apply_warning_band(self, band):
        checker = getattr(self._core, 'resonance', None)
        if checker is not None and hasattr(checker, 'band'):
            checker.band = float(band)
