"""Message definitions, type hashes and QoS profiles, as rosbag2 stores them."""

from dataclasses import dataclass
import functools
import json
import os
from pathlib import Path
import re
import sys

from gear_twin.bag.format import DELIMITER
import yaml


_PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
               'int32', 'uint32', 'int64', 'uint64', 'string'}
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_TYPE_NAME = re.compile(r'^([a-zA-Z0-9_]+)/(?:msg/)?([a-zA-Z0-9_]+)$')


@dataclass(frozen=True)
class MessageDefinition:
    """Schema of one message type as rosbag2 stores it."""

    type_name: str          # 'pkg/msg/Name'
    encoding: str           # 'ros2msg' (or 'unknown' when no definition was found)
    text: str               # full concatenated definition
    type_hash: str          # 'RIHS01_...' or '' when unknown


def normalize_type_name(type_name):
    """Return 'pkg/msg/Name' for 'pkg/msg/Name', 'pkg/Name' or a generated message class."""
    if not isinstance(type_name, str):
        module = type_name.__module__.split('.')
        return f'{module[0]}/msg/{type_name.__name__}'
    match = _TYPE_NAME.match(type_name)
    if not match:
        raise ValueError(f'message type {type_name!r}: expected "package/msg/Name"')
    return f'{match.group(1)}/msg/{match.group(2)}'


def _share_dirs():
    """Candidate install prefixes' share directories, most specific first."""
    dirs = []
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / 'share')
    dirs += [Path(sys.prefix) / 'share', Path(sys.base_prefix) / 'share']
    return [d for d in dict.fromkeys(dirs) if d.is_dir()]


@functools.lru_cache(maxsize=None)
def _interface_file(package, name, ext):
    """Text of share/<package>/msg/<name>.<ext>, or None."""
    for share in _share_dirs():
        path = share / package / 'msg' / f'{name}.{ext}'
        if path.is_file():
            return path.read_text(encoding='utf-8')
    return None


def _msg_dependencies(text, package):
    """Non-primitive field types of a .msg text, sorted (rosbag2 keeps them in a std::set)."""
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        name = match.group(1)
        if name in _PRIMITIVES:
            continue
        deps.add(name if '/' in name else f'{package}/{name}')
    return sorted(deps)


@functools.lru_cache(maxsize=None)
def message_definition(type_name):
    r"""
    Return the MessageDefinition rosbag2 Jazzy would store for a message type.

    The text is the root type's .msg file followed, depth first, by each not yet seen
    dependency as ``\n`` + 80 ``=`` + ``\nMSG: pkg/Name\n`` + its .msg text, with the
    dependencies of each type in sorted order (rosbag2_cpp LocalMessageDefinitionSource). The
    type hash comes from the installed type description (.json). Where the .msg files are not
    installed, the ``rosbags`` Jazzy type store provides definition and hash.
    """
    type_name = normalize_type_name(type_name)
    seen = set()

    def load(name):
        pkg, msg = _TYPE_NAME.match(name).groups()
        return pkg, _interface_file(pkg, msg, 'msg')

    def append(name, depth):
        if depth <= 0:
            raise RecursionError(f'definition of {type_name} nests too deep')
        pkg, text = load(name)
        if text is None:
            raise LookupError(name)
        out = text
        for dep in _msg_dependencies(text, pkg):
            if dep not in seen:
                seen.add(dep)
                out += '\n' + DELIMITER + f'MSG: {dep}\n' + append(dep, depth - 1)
        return out

    type_hash = _installed_type_hash(type_name)
    try:
        text = append(type_name, 50)
        if not type_hash:
            type_hash = _rosbags_type_hash(type_name)
        return MessageDefinition(type_name, 'ros2msg', text, type_hash)
    except LookupError:
        pass
    try:
        from rosbags.typesys import get_typestore, Stores
        store = get_typestore(Stores.ROS2_JAZZY)
        text, _ = store.generate_msgdef(type_name, ros_version=2)
        return MessageDefinition(type_name, 'ros2msg', text,
                                 type_hash or store.hash_rihs01(type_name))
    except Exception:  # noqa: B902 - unknown to every source: rosbag2 stores 'unknown'
        return MessageDefinition(type_name, 'unknown', '', type_hash)


def _installed_type_hash(type_name):
    pkg, name = _TYPE_NAME.match(type_name).groups()
    text = _interface_file(pkg, name, 'json')
    if not text:
        return ''
    try:
        for entry in json.loads(text).get('type_hashes', []):
            if entry.get('type_name') == type_name:
                return str(entry.get('hash_string', ''))
    except (ValueError, AttributeError):
        pass
    return ''


def _rosbags_type_hash(type_name):
    try:
        from rosbags.typesys import get_typestore, Stores
        return get_typestore(Stores.ROS2_JAZZY).hash_rihs01(type_name)
    except Exception:  # noqa: B902 - optional source
        return ''


def _duration_dict(value):
    """{sec, nsec} from an rclpy Duration, a number of nanoseconds or such a dict."""
    if isinstance(value, dict):
        return {'sec': int(value['sec']), 'nsec': int(value['nsec'])}
    ns = int(getattr(value, 'nanoseconds', value))
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def _policy_name(value):
    name = getattr(value, 'name', value)
    return str(name).lower()


def qos_dict(qos):
    """
    Return one offered QoS profile in the metadata version 9 form rosbag2 Jazzy writes.

    ``qos`` is an rclpy ``QoSProfile`` (duck-typed, rclpy is not imported here) or a dict
    already in this form. Policies are lower-case names ('keep_last', 'best_effort',
    'volatile', 'automatic'), durations are {sec, nsec}.
    """
    if isinstance(qos, dict):
        out = dict(qos)
        for key in ('deadline', 'lifespan', 'liveliness_lease_duration'):
            out[key] = _duration_dict(out.get(key, 0))
        return out
    return {
        'history': _policy_name(qos.history),
        'depth': int(qos.depth),
        'reliability': _policy_name(qos.reliability),
        'durability': _policy_name(qos.durability),
        'deadline': _duration_dict(qos.deadline),
        'lifespan': _duration_dict(qos.lifespan),
        'liveliness': _policy_name(qos.liveliness),
        'liveliness_lease_duration': _duration_dict(qos.liveliness_lease_duration),
        'avoid_ros_namespace_conventions': bool(qos.avoid_ros_namespace_conventions),
    }


def _qos_yaml(profiles):
    """Channel metadata string: the YAML sequence rosbag2's serialize_rclcpp_qos_vector dumps."""
    return yaml.safe_dump(list(profiles), default_flow_style=False, sort_keys=False)
