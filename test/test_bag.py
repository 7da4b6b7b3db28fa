"""
Tests of gear_twin.bag: rosbag2 MCAP written here, read back by independent readers.

References: ``rosbags`` (AnyReader, rosbag2 Reader/Writer, its own Jazzy type store and RIHS01
hashing), ``mcap`` (seeking reader over the summary) with ``mcap_ros2`` (decoder built from the
stored schema text), rclpy's serialization, and mcap's own record encoder.
"""

import errno
import os
from pathlib import Path
import shutil
import subprocess

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from gear_twin import bag
from gear_twin.bag import writer
from geometry_msgs.msg import TwistStamped, WrenchStamped
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import Message
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rclpy.qos import qos_profile_sensor_data, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader as Rosbag2Reader
from rosbags.typesys import get_typestore, Stores
from std_msgs.msg import Float64MultiArray
import yaml

T0 = 1_765_000_000_000_000_000
STORE = get_typestore(Stores.ROS2_JAZZY)


def wrench(i, frame='input_shaft'):
    m = WrenchStamped()
    m.header.stamp = Time(sec=1_765_000_000 + i // 1000, nanosec=(i % 1000) * 1_000_000)
    m.header.frame_id = frame
    m.wrench.torque.z = 80.0 + 0.25 * i
    m.wrench.force.x = -1.5 * i
    return m


def twist(i):
    m = TwistStamped()
    m.header.stamp = Time(sec=1_765_000_000 + i // 1000, nanosec=(i % 1000) * 1_000_000 + 7)
    m.twist.angular.z = 83.0 + 0.01 * i
    return m


def make_messages(n):
    """(topic, type, cdr, t) of a mixed recording, stamps 1 ms apart with jitter."""
    rng = np.random.default_rng(1)
    out = []
    for i in range(n):
        t = T0 + i * 1_000_000 + int(rng.integers(0, 300_000))
        out.append(('/torque', 'geometry_msgs/msg/WrenchStamped', serialize_message(wrench(i)), t))
        out.append(('/speed', 'geometry_msgs/msg/TwistStamped', serialize_message(twist(i)),
                    t + 1000))
        if i % 10 == 0:
            arr = Float64MultiArray(data=list(rng.normal(size=5)))
            out.append(('/window', 'std_msgs/msg/Float64MultiArray', serialize_message(arr),
                        t + 2000))
        if i % 100 == 0:
            d = DiagnosticArray(status=[DiagnosticStatus(level=DiagnosticStatus.WARN,
                                                         name='gear_twin', message=f'w{i}')])
            out.append(('/resonance', 'diagnostic_msgs/msg/DiagnosticArray',
                        serialize_message(d), t + 3000))
    return out


RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
QOS = {'/torque': qos_profile_sensor_data, '/speed': qos_profile_sensor_data,
       '/window': RELIABLE, '/resonance': RELIABLE}


def record(directory, messages, **kwargs):
    rec = bag.BagRecorder(directory, **kwargs)
    for topic, typ in {m[0]: m[1] for m in messages}.items():
        assert rec.add_topic(topic, typ, QOS[topic])
    for topic, _, data, t in messages:
        assert rec.write(topic, data, t)
    rec.close()
    assert rec.error is None and rec.dropped == 0
    return rec


def test_message_definition_is_rosbag2s_concatenation():
    d = bag.message_definition('geometry_msgs/msg/WrenchStamped')
    assert d.encoding == 'ros2msg'
    # rosbag2 LocalMessageDefinitionSource: root text first, then sorted dependencies depth first
    heads = [line for line in d.text.splitlines() if line.startswith('MSG: ')]
    assert heads == ['MSG: geometry_msgs/Wrench', 'MSG: geometry_msgs/Vector3',
                     'MSG: std_msgs/Header', 'MSG: builtin_interfaces/Time']
    assert d.text.count('\n' + '=' * 80 + '\nMSG: ') == 4
    assert d.text.startswith('# A wrench with reference coordinate frame and timestamp')
    # the hash equals rosbags' independent RIHS01 computation
    assert d.type_hash == STORE.hash_rihs01('geometry_msgs/msg/WrenchStamped')
    assert d.type_hash.startswith('RIHS01_') and len(d.type_hash) == 7 + 64
    # every section parses (rosbags' .msg parser) to the fields of rosbags' own Jazzy store
    from rosbags.typesys import get_types_from_msg
    sections = d.text.split('\n' + '=' * 80 + '\n')
    root = get_types_from_msg(sections[0], 'geometry_msgs/msg/WrenchStamped')
    fields = [f[0] for f in root['geometry_msgs/msg/WrenchStamped'][1]]
    assert fields == [f[0] for f in STORE.fielddefs['geometry_msgs/msg/WrenchStamped'][1]]
    for sec in sections[1:]:
        name, text = sec.split('\n', 1)
        pkg, typ = name[len('MSG: '):].split('/')
        parsed = get_types_from_msg(text, f'{pkg}/msg/{typ}')
        assert [f[0] for f in parsed[f'{pkg}/msg/{typ}'][1]] == \
            [f[0] for f in STORE.fielddefs[f'{pkg}/msg/{typ}'][1]]


def test_round_trip_read_back_by_rosbags_and_mcap(tmp_path):
    msgs = make_messages(600)
    record(tmp_path / 'run', msgs, flush_period=0.05, chunk_bytes=16 << 10)
    # 1. rosbags AnyReader (rosbag2 directory, metadata.yaml + MCAP storage plugin)
    got = []
    with AnyReader([tmp_path / 'run'], default_typestore=STORE) as reader:
        assert reader.message_count == len(msgs)
        conns = {c.topic: c for c in reader.connections}
        assert conns['/torque'].msgtype == 'geometry_msgs/msg/WrenchStamped'
        qos = conns['/torque'].ext.offered_qos_profiles[0]
        assert qos.reliability == QosReliability.BEST_EFFORT and qos.depth == 5
        assert conns['/window'].ext.offered_qos_profiles[0].reliability == \
            QosReliability.RELIABLE
        assert conns['/window'].ext.offered_qos_profiles[0].durability == \
            QosDurability.VOLATILE
        for conn, t, raw in reader.messages():
            got.append((conn.topic, conn.msgtype, bytes(raw), t))
            if conn.topic == '/torque' and len(got) < 50:
                m = reader.deserialize(raw, conn.msgtype)
                i = m.header.stamp.nanosec // 1_000_000
                assert m.wrench.torque.z == 80.0 + 0.25 * i
    assert sorted(got, key=lambda m: m[3]) == sorted(msgs, key=lambda m: m[3])
    # 2. mcap's seeking reader (summary, chunk indexes) + mcap_ros2 decoding from the schema
    path = tmp_path / 'run' / 'run_0.mcap'
    decoded = {}
    with open(path, 'rb') as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == 'ros2'
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(msgs)
        assert len(summary.chunk_indexes) > 5               # many chunks: flushed often
        assert all(ci.compression == 'zstd' for ci in summary.chunk_indexes)
        for ch in summary.channels.values():
            assert ch.message_encoding == 'cdr'
            assert yaml.safe_load(ch.metadata['offered_qos_profiles'])[0]['history'] == \
                'keep_last'
            assert ch.metadata['topic_type_hash'] == STORE.hash_rihs01(
                summary.schemas[ch.schema_id].name)
        assert all(s.encoding == 'ros2msg' for s in summary.schemas.values())
        for schema, channel, message, obj in reader.iter_decoded_messages(log_time_order=True):
            decoded.setdefault(channel.topic, []).append((message.log_time, obj))
    # mcap's linear reader with CRC validation walks every record of the file
    from mcap.records import Footer, Statistics
    from mcap.stream_reader import StreamReader
    with open(path, 'rb') as fh:
        records = list(StreamReader(fh, validate_crcs=True).records)
    assert isinstance(records[-1], Footer)
    assert [r for r in records if isinstance(r, Statistics)][0].message_count == len(msgs)
    assert sum(isinstance(r, Message) for r in records) == len(msgs)
    ref = [m for m in msgs if m[0] == '/torque']
    assert [t for t, _ in decoded['/torque']] == [m[3] for m in ref]
    for (t, obj), m in zip(decoded['/torque'], ref):
        orig = deserialize_message(m[2], WrenchStamped)
        assert obj.wrench.torque.z == orig.wrench.torque.z
        assert obj.header.stamp.nanosec == orig.header.stamp.nanosec
        assert obj.header.frame_id == 'input_shaft'
    assert [o.status[0].message for _, o in decoded['/resonance']] == \
        [f'w{i}' for i in range(0, 600, 100)]
    # 3. this module's own recovering reader agrees
    rep = bag.ReadReport()
    mine = list(bag.read_messages(tmp_path / 'run', rep))
    assert rep.complete and rep.expected == len(msgs)
    assert sorted(mine, key=lambda m: m[3]) == sorted(msgs, key=lambda m: m[3])


def test_metadata_yaml_is_rosbag2_v9_and_consistent(tmp_path):
    msgs = make_messages(300)
    record(tmp_path / 'b', msgs)
    meta = yaml.safe_load((tmp_path / 'b' / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['ros_distro'] == 'jazzy' and info['custom_data'] == {}
    assert info['compression_format'] == '' and info['compression_mode'] == ''
    times = [m[3] for m in msgs]
    assert info['message_count'] == len(msgs)
    assert info['starting_time']['nanoseconds_since_epoch'] == min(times)
    assert info['duration']['nanoseconds'] == max(times) - min(times)
    assert info['relative_file_paths'] == ['b_0.mcap']
    assert info['files'] == [{'path': 'b_0.mcap',
                              'starting_time': {'nanoseconds_since_epoch': min(times)},
                              'duration': {'nanoseconds': max(times) - min(times)},
                              'message_count': len(msgs)}]
    counts = {}
    for m in msgs:
        counts[m[0]] = counts.get(m[0], 0) + 1
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert {k: v['message_count'] for k, v in topics.items()} == counts
    tm = topics['/torque']['topic_metadata']
    assert tm['type'] == 'geometry_msgs/msg/WrenchStamped'
    assert tm['serialization_format'] == 'cdr'
    assert tm['type_description_hash'] == STORE.hash_rihs01(tm['type'])
    assert tm['offered_qos_profiles'][0]['reliability'] == 'best_effort'
    assert tm['offered_qos_profiles'][0]['deadline'] == {'sec': 0, 'nsec': 0}
    # rosbags' rosbag2 Reader validates the metadata against its own model
    with Rosbag2Reader(tmp_path / 'b') as reader:
        assert reader.message_count == len(msgs)
        assert reader.duration == max(times) - min(times) + 1
        assert {c.topic: c.msgcount for c in reader.connections} == counts


@pytest.mark.parametrize('split', [{'split_bytes': 40_000}, {'split_seconds': 0.25}])
def test_split_files_named_like_rosbag2(tmp_path, split):
    msgs = make_messages(1000)
    record(tmp_path / 'rig', msgs, chunk_bytes=8 << 10, **split)
    info = bag.read_metadata(tmp_path / 'rig')
    names = info['relative_file_paths']
    assert len(names) >= 3
    assert names == [f'rig_{i}.mcap' for i in range(len(names))]
    assert sum(f['message_count'] for f in info['files']) == len(msgs)
    for f in info['files']:
        with open(tmp_path / 'rig' / f['path'], 'rb') as fh:
            stats = make_reader(fh).get_summary().statistics
        assert stats.message_count == f['message_count']
        assert stats.message_start_time == f['starting_time']['nanoseconds_since_epoch']
        if 'split_seconds' in split:
            assert f['duration']['nanoseconds'] < 0.25e9
        else:
            assert (tmp_path / 'rig' / f['path']).stat().st_size < 40_000 + 16_000
    with AnyReader([tmp_path / 'rig'], default_typestore=STORE) as reader:
        got = sorted((c.topic, bytes(r), t) for c, t, r in reader.messages())
    assert got == sorted((m[0], m[2], m[3]) for m in msgs)


def test_write_blocks_is_byte_identical_to_mcap_encoder(tmp_path):
    payloads = [bytes(np.random.default_rng(i).integers(0, 255, 10 + i % 7, dtype=np.uint8))
                for i in range(40)]
    t = T0 + np.arange(40) * 1000
    block = bag.MessageBlock.from_payloads('/x', '', t, payloads)
    records, offsets = writer._pack_messages(np.full(40, 3, np.uint16), t, block.buf,
                                             block.start, block.size)
    ref = RecordBuilder()
    for ti, p in zip(t, payloads):
        Message(channel_id=3, log_time=int(ti), data=p, publish_time=int(ti),
                sequence=0).write(ref)
    assert records.tobytes() == ref.end()
    # the bulk and the per-message writer give the same bag content
    msgs = make_messages(200)
    record(tmp_path / 'a', msgs)
    rec = bag.BagRecorder(tmp_path / 'b', background=False)
    blocks = []
    for topic in ('/torque', '/speed', '/window', '/resonance'):
        sel = [m for m in msgs if m[0] == topic]
        rec.add_topic(topic, sel[0][1], QOS[topic])
        blocks.append(bag.MessageBlock.from_payloads(topic, '', [m[3] for m in sel],
                                                     [m[2] for m in sel]))
    assert rec.write_blocks(blocks) == len(msgs)
    rec.close()
    a = list(bag.read_messages(tmp_path / 'a'))
    b = list(bag.read_messages(tmp_path / 'b'))
    assert sorted(a, key=lambda m: (m[3], m[0])) == sorted(b, key=lambda m: (m[3], m[0]))


def test_cdr_field_access_matches_rclpy():
    frames = ['', 'a', 'ab', 'abc', 'abcd', 'input_shaft', 'x' * 9]
    datas = [serialize_message(wrench(i, frame=f)) for i, f in enumerate(frames)]
    block = bag.MessageBlock.from_payloads('/t', '', np.arange(len(datas)), datas)
    stamp, body = bag.cdr_header(block)
    torque_z = bag.cdr_float64(block, body + 40)
    force_x = bag.cdr_float64(block, body)
    for i, d in enumerate(datas):
        m = deserialize_message(d, WrenchStamped)
        assert stamp[i] == m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        assert torque_z[i] == m.wrench.torque.z and force_x[i] == m.wrench.force.x
    assert bag.cdr_little_endian(block).all()


def _flushed_batches(directory, batches=12, per_batch=50):
    """Write batches, each closed as one chunk; return (file, [(file size, messages)])."""
    rec = bag.BagRecorder(directory, background=False, chunk_bytes=1 << 30)
    rec.add_topic('/torque', WrenchStamped, qos_profile_sensor_data)
    path = Path(directory) / f'{Path(directory).name}_0.mcap'
    marks = []
    i = 0
    for _ in range(batches):
        for _ in range(per_batch):
            rec.write('/torque', serialize_message(wrench(i)), T0 + i * 1_000_000)
            i += 1
        rec.flush()
        marks.append((path.stat().st_size, i))
    rec.close()
    return path, marks


def test_truncated_and_corrupt_files_recover_every_complete_chunk(tmp_path):
    path, marks = _flushed_batches(tmp_path / 'cut')
    full = path.read_bytes()
    cases = [(marks[3][0] + 5, marks[3][1]),      # inside the 5th chunk: 4 chunks kept
             (marks[7][0] - 1, marks[7][1]),      # only the 8th chunk's message index cut
             (marks[-1][0] + 3, marks[-1][1]),    # summary and footer missing
             (len(full) - 10, marks[-1][1])]      # footer magic cut
    for cut_at, expected in cases:
        damaged = tmp_path / f'cut_{cut_at}.mcap'
        damaged.write_bytes(full[:cut_at])
        rep = bag.ReadReport()
        got = list(bag.read_messages(damaged, rep))
        assert len(got) == expected
        assert [t for *_, t in got] == [T0 + i * 1_000_000 for i in range(expected)]
        assert not rep.complete and rep.incomplete_files == [str(damaged)]
        assert rep.expected is None
        assert 0 < rep.bytes_used <= cut_at
        assert 'recovered' in rep.describe()
    # a flipped byte inside the 5th chunk's compressed data: only that chunk is lost
    bad = bytearray(full)
    bad[marks[3][0] + 70] ^= 0xFF          # past the 53-byte chunk header: zstd data
    damaged = tmp_path / 'flip.mcap'
    damaged.write_bytes(bytes(bad))
    rep = bag.ReadReport()
    stamps = [t for *_, t in bag.read_messages(damaged, rep)]
    lost = set(range(marks[3][1], marks[4][1]))
    assert stamps == [T0 + i * 1_000_000 for i in range(marks[-1][1]) if i not in lost]
    assert rep.skipped_chunks == 1
    # the bulk reader recovers the same
    rep2 = bag.ReadReport()
    n = sum(len(b.t_ns) for b in bag.iter_blocks(damaged, rep2))
    assert n == len(stamps) and rep2.skipped_chunks == 1


def test_reindex_rebuilds_metadata_of_a_killed_recording(tmp_path):
    path, marks = _flushed_batches(tmp_path / 'killed')
    (tmp_path / 'killed' / 'metadata.yaml').unlink()
    full = path.read_bytes()
    path.write_bytes(full[:marks[5][0] + 100])
    rep = bag.reindex(tmp_path / 'killed')
    assert rep.messages == marks[5][1] and rep.problems          # the cut was reported
    with open(path, 'rb') as fh:                     # repaired: a summary again
        assert make_reader(fh).get_summary().statistics.message_count == marks[5][1]
    with Rosbag2Reader(tmp_path / 'killed') as reader:   # rosbags accepts file and metadata
        assert reader.message_count == marks[5][1]
        stamps = [t for _, t, _ in reader.messages()]
    assert stamps == [T0 + i * 1_000_000 for i in range(marks[5][1])]
    info = bag.read_metadata(tmp_path / 'killed')
    tm = info['topics_with_message_count'][0]
    assert tm['message_count'] == marks[5][1]
    assert tm['topic_metadata']['offered_qos_profiles'][0]['reliability'] == 'best_effort'
    assert tm['topic_metadata']['type_description_hash'] == STORE.hash_rihs01(
        'geometry_msgs/msg/WrenchStamped')


def test_rosbags_sqlite3_bag_is_read(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    msgs = make_messages(50)
    with Writer(tmp_path / 'sq', version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conns = {}
        for topic, typ, data, t in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=STORE)
            w.write(conns[topic], t, data)
    got = list(bag.read_messages(tmp_path / 'sq'))
    assert sorted(got, key=lambda m: (m[3], m[0])) == sorted(msgs, key=lambda m: (m[3], m[0]))
    topics = bag.bag_topics(tmp_path / 'sq')
    assert topics['/torque'].count == 50 and topics['/window'].count == 5


def test_unwritable_path_sets_error_and_never_raises(tmp_path):
    blocker = tmp_path / 'file'
    blocker.write_text('not a directory')
    rec = bag.BagRecorder(blocker / 'bag', retry_period=0.05)
    assert rec.error and 'cannot write' in rec.error
    assert rec.add_topic('/torque', WrenchStamped, qos_profile_sensor_data) is True
    for i in range(100):
        rec.write('/torque', serialize_message(wrench(i)), T0 + i)
    rec.flush(wait=True)
    assert rec.dropped == 100 and not rec.recording
    assert rec.write('/nope', b'x', 0) is False
    rec.close()
    assert rec.error
    # an existing bag is never overwritten
    record(tmp_path / 'old', make_messages(5))
    rec = bag.BagRecorder(tmp_path / 'old')
    assert 'already holds a bag' in rec.error
    rec.close()
    assert len(list(bag.read_messages(tmp_path / 'old'))) == len(make_messages(5))


def test_full_disk_reported_recovered_and_data_kept(tmp_path, monkeypatch):
    """ENOSPC simulated under the file writer; the real tmpfs case is the next test."""
    budget = {'bytes': 30_000}
    real = writer._McapFile._write

    def limited(self, data):
        if budget['bytes'] < len(data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path))
        budget['bytes'] -= len(data)
        real(self, data)

    monkeypatch.setattr(writer._McapFile, '_write', limited)
    rec = bag.BagRecorder(tmp_path / 'full', background=False, chunk_bytes=4096,
                          retry_period=0.01)
    rec.add_topic('/torque', WrenchStamped, qos_profile_sensor_data)
    ok = [rec.write('/torque', serialize_message(wrench(i)), T0 + i * 1000) for i in range(2000)]
    assert rec.error and 'No space left on device' in rec.error
    assert rec.dropped > 0 and not all(ok)
    kept = list(bag.read_messages(tmp_path / 'full'))
    assert 0 < len(kept) < 2000
    # space is freed: after the retry period a new split file takes the messages again
    budget['bytes'] = 10 ** 9
    import time
    time.sleep(0.02)
    for i in range(2000, 2100):
        rec.write('/torque', serialize_message(wrench(i)), T0 + i * 1000)
    assert rec.error is None and rec.recording
    rec.close()
    after = [t for *_, t in bag.read_messages(tmp_path / 'full')]
    assert after[-100:] == [T0 + i * 1000 for i in range(2000, 2100)]
    assert len(bag.read_metadata(tmp_path / 'full')['relative_file_paths']) == 2


def test_full_tmpfs(tmp_path):
    """A real 256 kB tmpfs (needs root): recording fails cleanly, the caller keeps going."""
    mnt = tmp_path / 'mnt'
    mnt.mkdir()
    if shutil.which('mount') is None or subprocess.run(
            ['mount', '-t', 'tmpfs', '-o', 'size=256k', 'tmpfs', str(mnt)],
            capture_output=True).returncode != 0:
        pytest.skip('cannot mount a tmpfs here (needs root)')
    try:
        rec = bag.BagRecorder(mnt / 'bag', flush_period=0.02, retry_period=60.0)
        rec.add_topic('/torque', WrenchStamped, qos_profile_sensor_data)
        data = [serialize_message(wrench(i)) for i in range(200)]
        rng = np.random.default_rng(0)
        for i in range(20000):       # ~2 MB of incompressible payload into 256 kB
            blob = data[i % 200][:24] + rng.bytes(80)
            assert isinstance(rec.write('/torque', blob, T0 + i * 1000), bool)
            if i % 2000 == 0:
                rec.flush(wait=True)
        rec.close()
        assert rec.error and 'No space left on device' in rec.error
        rep = bag.ReadReport()
        n = sum(1 for _ in bag.read_messages(mnt / 'bag', rep))
        assert 0 < n < 20000 and rec.dropped > 0
    finally:
        subprocess.run(['umount', str(mnt)], capture_output=True)
