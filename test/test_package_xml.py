"""package.xml is well-formed format 3 and declares what the code imports."""

from pathlib import Path
import xml.etree.ElementTree as ET

ROOT = Path(__file__).resolve().parents[1]


def test_package_xml_format_and_deps():
    root = ET.parse(ROOT / 'package.xml').getroot()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == 'gear_twin'
    assert root.find('export/build_type').text == 'ament_python'
    deps = {e.text for e in root.iter('exec_depend')}
    for needed in ('rclpy', 'geometry_msgs', 'sensor_msgs', 'diagnostic_msgs', 'std_srvs'):
        assert needed in deps
