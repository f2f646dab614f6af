"""What BagWriter writes, checked by independent readers (mcap's indexed reader, rosbags) and
against the bags of the real rosbag2 (test/data/reference-bags): layout, metadata, log-time
order across a backwards clock step, recovery, the loss count and a full disk."""

import json
import os
import struct
import subprocess
import sys

import pytest
import yaml
from mcap.reader import SeekingReader, make_reader
from mcap.records import Message, SummaryOffset
from mcap.stream_reader import StreamReader
from repo import REFERENCE_BAGS, ROOT
from rosbags.highlevel import AnyReader

from ibnlf_ros.bag.losses import LossTracker
from ibnlf_ros.bag.msgdefs import msgdef
from ibnlf_ros.bag.reader import bag_counts, bag_losses
from ibnlf_ros.bag.writer import LOSSES_KEY, BagWriter, LogClock, TopicInfo, recover_mcap

REF = REFERENCE_BAGS
REF_DIR = REF / 'rosbag2-jazzy'
REF_MCAP = REF_DIR / 'bag_with_topics_and_service_events.mcap'
CMD = 'std_msgs/msg/Float64MultiArray'


def payload(i: int) -> bytes:
    """A Float64MultiArray with no dimension and one value, in CDR."""
    return b'\x00\x01\x00\x00' + struct.pack('<III', 0, 0, 1) + struct.pack('<d', float(i))


def value(data: bytes) -> float:
    return struct.unpack_from('<d', data, len(data) - 8)[0]


def bag_with(tmp_path, log_times, name='b', flush_every=50, topics=('/a', '/b')):
    bag = BagWriter(tmp_path / name).open()
    for t in topics:
        bag.add_topic(TopicInfo(t, CMD, msgdef(CMD)))
    for i, lt in enumerate(log_times):
        bag.write(topics[i % len(topics)], payload(i), lt, lt - 1000, i // len(topics) + 1)
        if (i + 1) % flush_every == 0:
            bag.flush()
    return bag


def kinds(path):
    with open(path, 'rb') as f:
        out = []
        for r in StreamReader(f, emit_chunks=True).records:
            k = type(r).__name__
            if k == 'Metadata':
                k = f'Metadata:{r.name}'
            if not out or out[-1] != k:
                out.append(k)
    return out


# -- layout like rosbag2's ----------------------------------------------------------------------

def test_the_layout_is_rosbag2s(tmp_path):
    bag = bag_with(tmp_path, range(1000, 3000, 10))
    bag.close()
    ours, ref = kinds(bag.mcap_path), kinds(REF_MCAP)

    def groups(path):
        with open(path, 'rb') as f:
            return [r.group_opcode for r in StreamReader(f).records
                    if isinstance(r, SummaryOffset)]
    assert groups(bag.mcap_path) == groups(REF_MCAP)
    # chunks with their message indexes, then rosbag2's final metadata and the summary
    assert ref[:3] == ours[:3] == ['Header', 'Metadata:rosbag2', 'Chunk']
    tail = ['Metadata:rosbag2', 'DataEnd', 'Schema', 'Channel', 'Statistics', 'ChunkIndex',
            'MetadataIndex', 'SummaryOffset', 'Footer']
    assert ref[-len(tail):] == tail
    assert [k for k in ours if k not in ('Chunk', 'MessageIndex', f'Metadata:{LOSSES_KEY}')
            ][-len(tail):] == tail
    with open(bag.mcap_path, 'rb') as f, open(REF_MCAP, 'rb') as g:
        ra, rb = make_reader(f), make_reader(g)
        a, b = ra.get_summary(), rb.get_summary()
        assert ra.get_header().profile == rb.get_header().profile == 'ros2'
        assert len(a.chunk_indexes) == 4 and all(c.compression == '' for c in a.chunk_indexes)
        for c in a.channels.values():
            assert set(c.metadata) == set(next(iter(b.channels.values())).metadata)
            assert c.message_encoding == 'cdr'
        assert {s.encoding for s in a.schemas.values()} == {'ros2msg'}
        assert a.statistics.message_count == 200
        metas = {m.name for m in ra.iter_metadata()}
        assert metas == {'rosbag2'}
    # the rosbag2 record holds the metadata with the keys of rosbag2's own
    final = [m for m in make_reader(open(bag.mcap_path, 'rb')).iter_metadata()][-1]
    ref_final = [m for m in make_reader(open(REF_MCAP, 'rb')).iter_metadata()][-1]
    ours_m = yaml.safe_load(final.metadata['serialized_metadata'])
    ref_m = yaml.safe_load(ref_final.metadata['serialized_metadata'])
    assert list(ours_m) == list(ref_m)
    assert ours_m['message_count'] == 200
    meta = yaml.safe_load((bag.path / 'metadata.yaml').read_text())
    ref_meta = yaml.safe_load((REF_DIR / 'metadata.yaml').read_text())
    assert list(meta['rosbag2_bagfile_information']) == \
        list(ref_meta['rosbag2_bagfile_information'])


def test_metadata_yaml_counts_match_the_summary(tmp_path):
    bag = bag_with(tmp_path, range(10_000, 10_000 + 3 * 777))
    bag.losses['/a'] = 4
    bag.close()
    info = yaml.safe_load((bag.path / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in info['topics_with_message_count']}
    assert counts == bag_counts(bag.path) == {'/a': 1166, '/b': 1165}
    assert info['message_count'] == 2331 == info['files'][0]['message_count']
    assert json.loads(info['custom_data'][LOSSES_KEY]) == {'/a': 4}
    assert bag_losses(bag.path) == {'/a': 4}
    with AnyReader([bag.path]) as r:
        assert {c.topic: c.msgcount for c in r.connections} == counts


# -- order ----------------------------------------------------------------------------------------

def _readers_agree(path, n, chunks=2):
    """The mcap reader through the index (log-time order, reverse) and rosbags."""
    mcap = next(path.glob('*.mcap')) if path.is_dir() else path
    with open(mcap, 'rb') as f:
        r = make_reader(f)
        assert isinstance(r, SeekingReader)
        summary = r.get_summary()
        assert summary is not None and len(summary.chunk_indexes) >= chunks   # an index
        fwd = [m.log_time for _, _, m in r.iter_messages(log_time_order=True)]
        rev = [m.log_time for _, _, m in r.iter_messages(log_time_order=True, reverse=True)]
    assert len(fwd) == n and fwd == sorted(fwd) and rev == fwd[::-1]
    with AnyReader([path]) as ar:
        ros = [t for _, t, _ in ar.messages()]
    assert ros == fwd
    return fwd


def test_indexed_reading_is_in_log_time_order_even_when_the_file_is_not(tmp_path):
    """Chunks written out of log-time order (a foreign writer, or the wall clock without
    LogClock): file order differs from log-time order, and only an index can sort it."""
    times = [5_000 + i for i in range(100)] + [1_000 + i for i in range(100)] + \
        [9_000 + i for i in range(100)]
    bag = bag_with(tmp_path, times, flush_every=100)
    bag.close()
    with open(bag.mcap_path, 'rb') as f:
        file_order = [r.log_time for r in StreamReader(f).records if isinstance(r, Message)]
    assert file_order == times != sorted(times)
    assert _readers_agree(bag.mcap_path, 300) == sorted(times)
    assert _readers_agree(bag.path, 300) == sorted(times)


def test_log_clock_never_goes_backwards_and_rejoins_the_wall_clock():
    wall = iter([100, 200, 300, 50, 60, 70, 400, 500])       # stepped back by 250 at the 4th
    mono = iter([10, 20, 30, 40, 50, 60, 70, 80])
    clock = LogClock(wall=lambda: next(wall), mono=lambda: next(mono))
    got = [clock() for _ in range(8)]
    assert got == [100, 200, 300, 310, 320, 330, 400, 500]


def test_a_recording_across_a_backwards_clock_step_reads_everywhere(tmp_path):
    """LogClock on a wall clock stepped back 5 s in the middle: log times stay ordered, every
    reader reads every message, and the analysis reads it too (test_analysis_bags)."""
    state = {'wall': 1_797_000_000_000_000_000, 'mono': 0}

    def wall():
        state['wall'] += 1_000_000
        if state['mono'] == 500 * 1_000_000:
            state['wall'] -= 5_000_000_000
        return state['wall']

    def mono():
        state['mono'] += 1_000_000
        return state['mono']

    clock = LogClock(wall=wall, mono=mono)
    times = [clock() for _ in range(1000)]
    assert all(b > a for a, b in zip(times, times[1:]))
    bag = bag_with(tmp_path, times, flush_every=70)
    bag.close()
    fwd = _readers_agree(bag.path, 1000)
    assert fwd == times


# -- recovery -------------------------------------------------------------------------------------

def test_recovery_rebuilds_an_indexed_file_from_a_truncated_one(tmp_path):
    bag = bag_with(tmp_path, range(1000, 1000 + 2000), flush_every=100)
    bag.flush()                          # never closed: no summary, no footer
    size = bag.mcap_path.stat().st_size
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(bag.mcap_path.read_bytes()[:size - 2000])
    assert bag_counts(cut) == {'/a': 950, '/b': 950}            # complete chunks only
    info = recover_mcap(cut, tmp_path / 'rec.mcap')
    assert info['truncated'] and info['messages'] == 1900
    assert info['topics'] == {'/a': 950, '/b': 950}
    fwd = _readers_agree(tmp_path / 'rec.mcap', 1900, chunks=1)
    assert fwd == list(range(1000, 2900))
    with open(tmp_path / 'rec.mcap', 'rb') as f:
        seqs = [m.sequence for _, c, m in make_reader(f).iter_messages() if c.topic == '/a']
    assert seqs == list(range(1, 951))                 # publication sequence numbers kept


def test_losses_survive_a_kill_in_the_mcap(tmp_path):
    bag = bag_with(tmp_path, range(1000, 1300), flush_every=100)
    bag.losses['/b'] = 12
    bag.flush()                          # killed here: metadata.yaml is the initial one
    assert bag_losses(bag.path) == {'/b': 12}


# -- the loss count -------------------------------------------------------------------------------

def feed(tracker, seqs):
    return [tracker.feed(s) for s in seqs]


def test_one_publisher_gaps_are_counted_exactly():
    t = LossTracker(1)
    assert feed(t, [5, 6, 7, 10, 11, 20]) == [0, 0, 0, 2, 0, 8]   # starts late: not a loss
    assert t.lost == 10 and t.received == 6


def test_two_publishers_interleaved_with_gaps():
    t = LossTracker(2)
    fast = list(range(1, 1001))
    del fast[500:530]                                       # 30 lost of the fast one
    slow = list(range(1, 11))
    del slow[4]                                             # 1 lost of the slow one
    seqs, j = [], 0
    for i, s in enumerate(fast):
        seqs.append(s)
        if i % 100 == 50 and j < len(slow):
            seqs.append(slow[j])
            j += 1
    feed(t, seqs)
    assert t.lost == 31


def test_a_restarted_or_new_publisher_is_not_a_loss():
    t = LossTracker(1)
    feed(t, [1, 2, 3, 4])
    assert feed(t, [1, 2, 3]) == [0, 0, 0] and t.lost == 0       # restarted: below all
    t.publishers = 2
    assert feed(t, [100, 4, 101]) == [0, 0, 0] and t.lost == 0   # a second one appeared
    assert feed(t, [5, 7]) == [0, 1] and t.lost == 1


def test_a_publisher_seen_before_the_graph_refresh_is_not_a_false_loss():
    """/diagnostics from the controller and the plant, the plant's first message before the
    recorder refreshed its publisher count (1): the tracker asks the graph again."""
    graph = [1]
    t = LossTracker(1, count=lambda: graph[0])
    assert feed(t, range(1, 8)) == [0] * 7                      # the controller 1..7
    graph[0] = 2                                                # the plant appeared
    assert feed(t, [1, 8, 2, 9, 10, 3]) == [0] * 6 and t.lost == 0
    assert sorted(t.tracks) == [3, 10]
    # a plant that started long before: its first number is above the controller's
    t = LossTracker(1, count=lambda: graph[0])
    graph[0] = 1
    feed(t, range(1, 8))
    graph[0] = 2
    assert feed(t, [50, 8, 51]) == [0, 0, 0] and t.lost == 0
    # a real gap is still one
    assert feed(t, [10]) == [1] and t.lost == 1
    # without asking, the old behaviour: a false loss (why the recorder passes ``count``)
    t = LossTracker(1)
    feed(t, range(1, 8))
    feed(t, [1, 8])
    assert t.lost == 6


def test_an_rmw_without_sequence_numbers_counts_nothing():
    t = LossTracker(1)
    assert feed(t, [0, 0, 0]) == [0, 0, 0] and t.unsupported and t.lost == 0


# -- a full disk ----------------------------------------------------------------------------------

FULL = r'''
import resource, signal, struct, sys
from pathlib import Path
from ibnlf_ros.bag.writer import BagWriter, DiskFullError, TopicInfo
from ibnlf_ros.bag.msgdefs import msgdef
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
bag = BagWriter(Path(sys.argv[1]), chunk_size=int(sys.argv[2])).open()
every = int(sys.argv[3])
bag.add_topic(TopicInfo('/a', 'std_msgs/msg/Float64MultiArray',
                        msgdef('std_msgs/msg/Float64MultiArray')))
data = b'\x00\x01\x00\x00' + struct.pack('<III', 0, 0, 64) + bytes(512)
try:
    for i in range(100_000):
        bag.write('/a', data, 1000 + i)
        if i % every == 0:
            bag.flush()
except DiskFullError as exc:
    print(exc)
bag.close()
'''


# (768 KiB, 37): every chunk is closed by a flush. (4 KiB, 101): mcap closes chunks of its own
# between flushes, and the buffered file hands them to the kernel; the failure must cut those
# off too (a buffered truncate flushed first, failed again and cut nothing: 336 in the file,
# 304 counted).
@pytest.mark.parametrize('chunk,every', [(768 * 1024, 37), (4096, 101)])
def test_a_full_disk_leaves_true_counts_and_no_temporary_file(tmp_path, chunk, every):
    root = ROOT
    r = subprocess.run([sys.executable, '-c', FULL, str(tmp_path / 'full'), str(chunk),
                        str(every)], cwd=root,
                       capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(root)))
    assert r.returncode == 0, r.stderr
    assert 'disk full' in r.stdout and 'messages kept' in r.stdout
    assert sorted(p.name for p in (tmp_path / 'full').iterdir()) == ['full_0.mcap',
                                                                    'metadata.yaml']
    info = yaml.safe_load((tmp_path / 'full' / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']
    kept = bag_counts(tmp_path / 'full')['/a']
    assert info['message_count'] == kept == info['topics_with_message_count'][0]['message_count']
    assert 200 < kept and f'{kept} messages kept' in r.stdout
    rec = recover_mcap(tmp_path / 'full' / 'full_0.mcap', tmp_path / 'rec.mcap')
    assert rec['messages'] == kept


# -- the analysis' own indexed reader against rosbags -------------------------------------------

def _same_as_rosbags(path, rosbags=True):
    from ibnlf_ros.bag.reader import IndexedMcap
    m = IndexedMcap.open(path)
    assert m is not None
    ours = [(m.channels[cid][0], t, bytes(d)) for cid, t, d in m.messages()]
    with open(path, 'rb') as f:
        ref = [(c.topic, x.log_time, bytes(x.data))
               for _, c, x in make_reader(f).iter_messages(log_time_order=True)]
    assert [x[1] for x in ours] == [x[1] for x in ref] and sorted(ours) == sorted(ref)
    if not rosbags:
        return ours
    with AnyReader([path]) as r:
        ref = [(c.topic, t, bytes(d)) for c, t, d in r.messages()]
        assert {c.topic: c.msgcount for c in r.connections} == \
            {m.channels[cid][0]: n for cid, n in m.counts.items()} | \
            {c.topic: 0 for c in r.connections if c.msgcount == 0}
    assert [x[1] for x in ours] == sorted(x[1] for x in ours)
    assert sorted(ours) == sorted(ref) and [x[1] for x in ours] == [x[1] for x in ref]
    return ours


def test_indexed_reader_reads_what_rosbags_reads(tmp_path):
    _same_as_rosbags(REF_MCAP, rosbags=False)                # rosbag2's own files
    _same_as_rosbags(REF / 'rosbag2-jazzy-bare' / 'only_topics.mcap')
    times = [5_000 + i for i in range(100)] + [1_000 + 3 * i for i in range(300)] + \
        [1_500 + i for i in range(100)]                      # overlapping chunks
    bag = bag_with(tmp_path, times, flush_every=100)
    bag.close()
    got = _same_as_rosbags(bag.mcap_path)
    assert len(got) == 500


def test_indexed_reader_refuses_a_chunk_that_fails_its_crc(tmp_path):
    from ibnlf_ros.bag.reader import BagInputError, IndexedMcap
    bag = bag_with(tmp_path, range(1000, 1400), flush_every=100)
    bag.close()
    m = IndexedMcap.open(bag.mcap_path)
    data = bytearray(bag.mcap_path.read_bytes())
    off = int(m.chunks[2, 2]) + 200
    data[off] ^= 0xFF
    bag.mcap_path.write_bytes(bytes(data))
    with pytest.raises(BagInputError, match='fails its check'):
        list(IndexedMcap.open(bag.mcap_path).messages())


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_what_readers_read_is_what_was_written_with_a_chunk_closed_at_every_flush(
        tmp_path, seed):
    """BagWriter (mcap's public Writer) as a user sees it, through independent readers:
    topics added mid-recording, log times out of order, payloads of any length and flushes
    anywhere. Every message comes back with its topic, log and publish time, sequence and
    bytes (mcap in file and log-time order, rosbags); every flush closes a chunk, each chunk
    followed by its message indexes; and after each flush the file on disk, never closed,
    holds exactly the messages flushed (what a SIGKILL would leave)."""
    import random

    from ibnlf_ros.bag.writer import qos_yaml
    rng = random.Random(seed)
    bag = BagWriter(tmp_path / 'b').open()
    types = [CMD, 'geometry_msgs/msg/Vector3Stamped']
    names = []
    sent, ends, pending = [], [], 0
    for i in range(2000):
        if i in (0, 300, 900):
            name = f'/t{i}'
            bag.add_topic(TopicInfo(name, types[i == 900], msgdef(types[i == 900]),
                                    qos=qos_yaml([{'depth': i + 1}])))
            names.append(name)
        topic, log = rng.choice(names), rng.randrange(10 ** 6, 2 * 10 ** 6)
        data, publish, seq = rng.randbytes(rng.randrange(80)), rng.choice([0, log - 7]), i + 1
        bag.write(topic, data, log, publish, seq)
        sent.append((topic, log, publish or log, seq, data))
        pending += 1
        if rng.random() < 0.02:
            if rng.random() < 0.3:
                bag.losses[topic] = bag.losses.get(topic, 0) + 1
            bag.flush()
            ends.append(len(sent))
            pending = 0
            if len(ends) % 5 == 1:             # the file as a kill would leave it
                cut = tmp_path / f'cut{len(ends)}.mcap'
                cut.write_bytes(bag.mcap_path.read_bytes())
                want = {n: sum(1 for m in sent if m[0] == n) for n in names}
                assert bag_counts(cut) == want == {n: t.flushed for n, t in bag.topics.items()}
                assert bag_losses(cut) == bag.losses
    bag.close()
    if pending:
        ends.append(len(sent))
    assert bag.complete and bag.count == len(sent)
    with open(bag.mcap_path, 'rb') as f:
        r = make_reader(f)
        got = [(c.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
               for _, c, m in r.iter_messages(log_time_order=False)]
        by_time = [(c.topic, m.log_time) for _, c, m in r.iter_messages(log_time_order=True)]
        summary = r.get_summary()
    assert got == sent                                          # file order: as written
    assert [t for _, t in by_time] == sorted(m[1] for m in sent)
    assert sorted(by_time) == sorted((m[0], m[1]) for m in sent)
    assert [(c.topic, c.message_encoding, s.name, s.encoding, c.metadata)
            for c, s in ((c, summary.schemas[c.schema_id]) for c in summary.channels.values())
            ] == [(n, 'cdr', t.type, 'ros2msg', {'offered_qos_profiles': t.qos,
                                                 'topic_type_hash': t.type_hash})
                  for n, t in bag.topics.items()]
    assert len(summary.schemas) == 2 and summary.statistics.message_count == len(sent)
    assert len(summary.chunk_indexes) == len(ends)
    with AnyReader([bag.path]) as ar:
        ros = sorted((c.topic, t, bytes(d)) for c, t, d in ar.messages())
    assert ros == sorted((m[0], m[1], m[4]) for m in sent)
    # file layout: each flush closed a chunk, followed by the message indexes that count it
    with open(bag.mcap_path, 'rb') as f:
        records = list(StreamReader(f, emit_chunks=True).records)
    kinds_ = [type(x).__name__ for x in records]
    chunk_ends, total = [], 0
    for k, x in enumerate(records):
        if kinds_[k] == 'Chunk':
            assert x.compression == '' and kinds_[k + 1] == 'MessageIndex'
            chunk_ends.append(total)
        elif kinds_[k] == 'MessageIndex':
            total += len(x.records)
            chunk_ends[-1] = total
    assert chunk_ends == ends
    assert kinds_.count('Schema') == 2 and kinds_.count('Channel') == 3   # once, in chunks
