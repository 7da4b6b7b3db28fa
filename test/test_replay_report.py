"""
What gear_twin_replay says about its input and its results.

Messages read vs expected, partial input, the real cause of an unreadable file, a malformed
metadata.yaml, the life cap and the resonance table.

Expected counts are checked against rosbags (an independent reader of the intact bag); the
resonance table against the twin's own warnings and the closed form of the mesh harmonic.
"""

import math

from gear_twin import bag
from gear_twin.bag import replay, replay_report
from gear_twin.cli import replay as replay_cli
from gear_twin.model.params import load_gearset
from gear_twin.model.resonance import mesh_mode_frequency
from gear_twin.model.resources import default_gearset_path
from gear_twin.twin.windows import LIFE_CLAMP
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import get_typestore, Stores
from test_replay import drive_samples, encode

STORE = get_typestore(Stores.ROS2_JAZZY)
T0 = 1_765_000_000_000_000_000


@pytest.fixture(scope='module')
def gearset():
    return load_gearset(default_gearset_path())


def record(directory, samples, extra=0):
    """Record samples plus ``extra`` messages on a topic that is not an input."""
    rec = bag.BagRecorder(directory, background=False, chunk_bytes=4096)
    rec.add_topic('/rig/torque', 'geometry_msgs/msg/WrenchStamped')
    rec.add_topic('/rig/speed', 'geometry_msgs/msg/TwistStamped')
    rec.add_topic('/rig/mesh_force', 'geometry_msgs/msg/WrenchStamped')
    for i, (topic, stamp, value, log) in enumerate(samples):
        rec.write(topic, encode(topic, stamp, value), log)
        if i < extra:
            rec.write('/rig/mesh_force', encode('/rig/torque', stamp, 1.0), log + 1)
    rec.close()
    return directory


def rosbags_count(directory, topics):
    with AnyReader([directory], default_typestore=STORE) as r:
        return sum(1 for c, _, _ in r.messages() if c.topic in topics)


def test_complete_bag_says_what_is_counted(tmp_path, gearset, capsys):
    samples = drive_samples(0.2)
    directory = record(tmp_path / 'ok', samples, extra=150)
    inputs = rosbags_count(directory, {'/rig/torque', '/rig/speed'})
    s = replay.replay_bag(directory, gearset)
    assert s.input_messages == inputs == len(samples)
    assert s.input_expected == inputs and s.expected_source == 'metadata.yaml'
    assert s.bag_messages == inputs + 150 and not s.partial
    text = s.text()
    assert (f'read {inputs} input messages (/rig/torque '
            f'{s.input_counts["/rig/torque"]}, /rig/speed {s.input_counts["/rig/speed"]}) of '
            f'{inputs} listed in its metadata.yaml; 150 messages on other topics not read'
            in text), text
    assert 'summary says' not in text and 'WARNING' not in text
    # one rule for life remaining: the window column's cap (no damage in 0.2 s)
    assert s.life_remaining_pinion == LIFE_CLAMP
    assert '>= 1e+15 s (capped' in text
    assert replay_cli.main(['gear_twin_replay', str(directory), '--no-progress']) == 0


def test_truncated_bag_is_a_visible_partial_input(tmp_path, gearset, capsys):
    samples = drive_samples(1.0)
    directory = record(tmp_path / 'half', samples)
    listed = rosbags_count(directory, {'/rig/torque', '/rig/speed'})     # intact: rosbags
    f = directory / 'half_0.mcap'
    f.write_bytes(f.read_bytes()[:f.stat().st_size // 2])
    s = replay.replay_bag(directory, gearset)
    assert s.partial and s.input_expected == listed
    assert 0.3 * listed < s.input_messages < 0.7 * listed
    assert s.input_messages == sum(s.input_counts.values())
    pct = 100.0 * s.input_messages / listed
    code = replay_cli.main(['gear_twin_replay', str(directory), '--no-progress'])
    out = capsys.readouterr().out
    assert code == replay_report.PARTIAL_EXIT == 3
    line = next(x for x in out.splitlines() if x.startswith('WARNING'))
    assert f'{pct:.1f} % of the input messages the metadata.yaml lists were read' in line
    assert f'({s.input_messages} of {listed})' in line


@pytest.mark.parametrize('content', [b'', bag.MAGIC, bytes(np.random.default_rng(5).integers(
    0, 256, 4000, dtype=np.uint8))], ids=['empty', 'magic_only', 'random'])
def test_unreadable_file_names_the_cause(tmp_path, capsys, content):
    f = tmp_path / 'x.mcap'
    f.write_bytes(content)
    assert replay_cli.main(['gear_twin_replay', str(f), '--no-progress']) == 1
    err = capsys.readouterr().err
    assert 'bag topics: none' not in err
    if content == bag.MAGIC:
        assert 'no MCAP summary or footer' in err or 'ends at byte 8' in err, err
    else:
        assert 'not an MCAP file (bad magic)' in err, err


def test_malformed_metadata_is_named_and_the_mcap_replayed(tmp_path, gearset, capsys):
    samples = drive_samples(0.2)
    directory = record(tmp_path / 'meta', samples)
    (directory / 'metadata.yaml').write_text('rosbag2_bagfile_information:\n'
                                             '  version: 9\n  files: [\n')
    code = replay_cli.main(['gear_twin_replay', str(directory), '--no-progress'])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    out = captured.out
    assert 'AttributeError' not in out + captured.err and 'unicode string' not in out
    assert f'warning        {directory / "metadata.yaml"} line 4' in out, out
    assert f'read {len(samples)} input messages' in out and 'MCAP summary' in out
    (directory / 'metadata.yaml').write_text('a plain string\n')
    s = replay.replay_bag(directory, gearset)
    assert s.input_messages == len(samples)
    assert any('no rosbag2_bagfile_information' in p for p in s.read_problems)


def test_resonance_warnings_are_a_sorted_table_and_a_file(tmp_path, gearset):
    # constant speed at the 3rd mesh harmonic of the mesh mode, then at the 2nd: two rows. The
    # subject is the report: the square wave's mesh mode is ISO's c_gamma_alpha b in closed form.
    gearset = gearset.with_model(stiffness_model='square_wave')
    f_mesh_mode = mesh_mode_frequency(gearset)
    z1 = gearset.pinion.teeth
    rows = []
    for h, t_from in ((3, 0.0), (2, 0.3)):
        omega = 2.0 * math.pi * f_mesh_mode / (h * z1) * 1.01       # 1 % above: detuning +1 %
        for i in range(300):
            stamp = T0 + int((t_from + i * 1e-3) * 1e9)
            rows.append(('/rig/torque', stamp, 60.0, stamp + 100_000))
            rows.append(('/rig/speed', stamp + 1, omega, stamp + 100_001))
    directory = record(tmp_path / 'res', rows)
    # core blocks of 50 ms: the twin's own warnings (checked at each block's mean speed) see
    # both speeds too (with the default 2 s blocks the whole 0.6 s is one block)
    s = replay.replay_bag(directory, gearset, out_dir=tmp_path / 'out', output_rate=100.0,
                          block_seconds=0.05)
    table = s.resonance_table
    assert [r.harmonic for r in table] == [3, 2]            # sorted by speed band
    for r, h in zip(table, (3, 2)):
        rpm = 60.0 * f_mesh_mode / (h * z1) * 1.01
        assert r.rpm_min == pytest.approx(rpm, rel=1e-9)
        # the window of the speed step (its mean between the two speeds) is still in the
        # 3rd harmonic's +-10 % band: the band reaches up to it, never beyond the band
        top = rpm if h == 2 else rpm / 1.01 * 1.10
        assert rpm <= r.rpm_max <= top * (1 + 1e-9)
        assert r.detuning == pytest.approx(0.01, abs=1e-6)
        assert r.mode_hz == pytest.approx(f_mesh_mode, rel=1e-9)
        assert 0.25 <= r.dwell_s <= 0.31
    # the twin's own warnings name the same harmonics and mode
    res = [w for w in s.warnings if w.startswith('resonance:')]
    assert {int(w.split()[1]) for w in res} == {3, 2}
    text = s.text()
    assert max(len(line.replace(str(tmp_path), '')) for line in text.splitlines()) < 130
    assert 'speed band (rpm)' in text and 'dwell (s)' in text
    assert s.warnings_file and s.warnings_file in text
    csv = (tmp_path / 'out' / 'resonance_warnings.csv').read_text().splitlines()
    assert csv[0] == 'rpm_min,rpm_max,harmonic,mode,mode_hz,detuning,dwell_s'
    assert [int(x.split(',')[2]) for x in csv[1:3]] == [3, 2]
    assert all(f'# {w}' in csv for w in s.warnings)
    # the output bag's /resonance messages are byte-deterministic (rosbags re-serialises them
    # to the same bytes: every padding byte zero)
    typ = 'diagnostic_msgs/msg/DiagnosticArray'
    res = [d for _, _, d, _ in bag.read_messages(tmp_path / 'out', topics={'/rig/resonance'})]
    assert len(res) >= 2
    assert all(bytes(STORE.serialize_cdr(STORE.deserialize_cdr(d, typ), typ)) == d for d in res)
