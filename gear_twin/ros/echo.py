"""
``gear_twin_echo <topic>``: print the messages of a topic, like ``ros2 topic echo``.

The message type is discovered from the ROS graph (waiting up to ``--timeout`` s for a
publisher), the subscription QoS adapts to the publishers' (reliable and transient local only if
every publisher offers it, as ``ros2 topic echo`` does), and each message is printed as YAML-like
text followed by ``---``. ``--field a.b`` prints one field, ``--once``/``--count N`` stop early,
``--csv`` prints one line per message with the flattened numeric fields.
"""

import importlib
import json
import math
import time


def message_class(type_name):
    """Return the Python class of a ROS type name like ``geometry_msgs/msg/WrenchStamped``."""
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3:
        raise ValueError(f'not a message type name: {type_name!r}')
    module = importlib.import_module(f'{parts[0]}.{parts[1]}')
    return getattr(module, parts[2])


def _is_msg(value):
    return hasattr(value, 'get_fields_and_field_types')


def to_lines(msg, indent=0):
    """Return the YAML-like lines of a message (nested messages indented, arrays inline)."""
    pad = '  ' * indent
    lines = []
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if _is_msg(value):
            lines.append(f'{pad}{name}:')
            lines.extend(to_lines(value, indent + 1))
        elif isinstance(value, (list, tuple)) and value and _is_msg(value[0]):
            lines.append(f'{pad}{name}:')
            for item in value:
                # YAML block sequence: '- ' then the item's fields aligned after the dash.
                sub = to_lines(item, indent + 1) or [f'{pad}  {{}}']
                sub[0] = f'{pad}- ' + sub[0].lstrip()
                lines.extend(sub)
        else:
            lines.append(f'{pad}{name}: {_scalar(value)}')
    return lines


def _scalar(value):
    if isinstance(value, (bytes, bytearray)):     # rclpy gives 'byte' fields as bytes
        return str(value[0]) if len(value) == 1 else _scalar(list(value))
    if isinstance(value, str):
        return _yaml_string(value)
    if isinstance(value, float):
        return _yaml_float(value)
    if hasattr(value, 'tolist'):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_scalar(v) for v in value) + ']'
    return str(value)


_PLAIN_WORDS = frozenset(('true', 'false', 'yes', 'no', 'on', 'off', 'null', 'y', 'n', '~'))


def _yaml_string(value):
    """Return value as a YAML scalar: plain when that reads back as this string, else quoted."""
    plain = (value and value.strip() == value and value.lower() not in _PLAIN_WORDS
             and not any(c in value for c in ':#{}[],&*!|>\'"%@`\\')
             and value[0] not in '-?' and value.isprintable() and not _numeric(value))
    return value if plain else json.dumps(value)


def _numeric(text):
    try:
        float(text)
    except ValueError:
        return text.startswith('0x') or text.startswith('0o')
    return True


def _yaml_float(value):
    """Return the float as YAML 1.1 reads it back exactly (1.0e-300, .inf, .nan)."""
    if math.isnan(value):
        return '.nan'
    if math.isinf(value):
        return '.inf' if value > 0 else '-.inf'
    text = repr(value)
    mant, e, exp = text.partition('e')
    if e and '.' not in mant:
        text = f'{mant}.0e{exp}'
    return text


def flatten(msg, prefix=''):
    """Return [(dotted name, number)] of every numeric leaf (arrays by index)."""
    out = []
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        key = prefix + name
        if _is_msg(value):
            out.extend(flatten(value, key + '.'))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out.append((key, value))
        elif hasattr(value, '__len__') and not isinstance(value, (str, bytes)):
            for i, v in enumerate(value):
                if _is_msg(v):
                    out.extend(flatten(v, f'{key}[{i}].'))
                elif isinstance(v, (int, float)):
                    out.append((f'{key}[{i}]', v))
    return out


def get_field(msg, path):
    """Return the value of a dotted field path (``wrench.force.x``; ``data[3]`` indexes)."""
    value = msg
    for part in path.split('.'):
        index = None
        if part.endswith(']') and '[' in part:
            part, index = part[:-1].split('[')
        value = getattr(value, part)
        if index is not None:
            value = value[int(index)]
    return value


def discover(node, topic, timeout):
    """Return (type name, [publisher QoS profiles]) of a topic, waiting up to timeout s."""
    import rclpy
    end = time.monotonic() + timeout
    while True:
        types = dict(node.get_topic_names_and_types())
        if topic in types:
            infos = node.get_publishers_info_by_topic(topic)
            return types[topic][0], [i.qos_profile for i in infos]
        if time.monotonic() > end:
            return None, []
        rclpy.spin_once(node, timeout_sec=0.1)


def adapted_qos(profiles):
    """Return a subscription QoS compatible with all offered profiles (ros2 topic echo rule)."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    qos = QoSProfile(depth=100)
    if profiles and all(p.reliability == ReliabilityPolicy.RELIABLE for p in profiles):
        qos.reliability = ReliabilityPolicy.RELIABLE
    else:
        qos.reliability = ReliabilityPolicy.BEST_EFFORT
    if profiles and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles):
        qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    else:
        qos.durability = DurabilityPolicy.VOLATILE
    return qos
