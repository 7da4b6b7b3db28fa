"""gear_twin_echo's formatting: the printed text is YAML that reads back as the message."""

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from gear_twin.ros.echo import flatten, get_field, to_lines
from geometry_msgs.msg import WrenchStamped
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
import yaml


def test_nested_lists_of_messages_read_back_as_the_message():
    m = DiagnosticArray()
    m.header.stamp.sec, m.header.stamp.nanosec = 12, 345
    m.header.frame_id = 'gear mesh '          # trailing blank: must stay quoted
    m.status = [DiagnosticStatus(level=DiagnosticStatus.WARN, name='/t: resonance',
                                 message='1 x mesh frequency', hardware_id='paper',
                                 values=[KeyValue(key='k', value='v'),
                                         KeyValue(key='k2', value='')]),
                DiagnosticStatus(level=DiagnosticStatus.OK, name='b')]
    got = yaml.safe_load('\n'.join(to_lines(m)))
    assert got == {
        'header': {'stamp': {'sec': 12, 'nanosec': 345}, 'frame_id': 'gear mesh '},
        'status': [
            {'level': 1, 'name': '/t: resonance', 'message': '1 x mesh frequency',
             'hardware_id': 'paper', 'values': [{'key': 'k', 'value': 'v'},
                                                {'key': 'k2', 'value': ''}]},
            {'level': 0, 'name': 'b', 'message': '', 'hardware_id': '', 'values': []}]}


def test_arrays_inline_and_numeric_leaves():
    m = Float64MultiArray(data=[1.5, -2.0, 1e-300])
    m.layout.dim = [MultiArrayDimension(label='quantity', size=3, stride=3)]
    m.layout.data_offset = 4
    got = yaml.safe_load('\n'.join(to_lines(m)))
    assert got['data'] == [1.5, -2.0, 1e-300]          # repr of floats round-trips exactly
    assert got['layout'] == {'dim': [{'label': 'quantity', 'size': 3, 'stride': 3}],
                             'data_offset': 4}
    w = WrenchStamped()
    w.wrench.force.x = 1671.4
    leaves = dict(flatten(w))
    assert leaves['wrench.force.x'] == 1671.4 and leaves['header.stamp.sec'] == 0
    assert len([k for k in leaves if k.startswith('wrench.')]) == 6
    assert get_field(m, 'data[1]') == -2.0
    assert get_field(m, 'layout.dim[0].label') == 'quantity'


def test_awkward_strings_and_floats_read_back_exactly():
    texts = ['', ' lead', 'a: b', '#x', 'true', 'no', '1e5', '-x', '"q"', "it's", 'plain text',
             'back\\slash', '0x1f', 'tab\there']
    floats = [0.1, -2.5e-300, 1e300, 5e-324, float('inf'), -float('inf'), 1.0, -0.0]
    for t in texts:
        m = KeyValue(key=t, value='v')
        assert yaml.safe_load('\n'.join(to_lines(m))) == {'key': t, 'value': 'v'}, t
    m = Float64MultiArray(data=floats)
    assert yaml.safe_load('\n'.join(to_lines(m)))['data'] == floats
    m = Float64MultiArray(data=[float('nan')])
    v = yaml.safe_load('\n'.join(to_lines(m)))['data'][0]
    assert v != v
