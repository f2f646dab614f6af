"""rosbag2 directories with one MCAP file: writing (indexed, crash-safe) and recovering.

Layout (docs/bags.md): ``DIR/metadata.yaml`` and ``DIR/<name>_0.mcap``, MCAP profile
``ros2``, ``ros2msg`` schemas with full definitions, ``cdr`` messages, QoS profiles and type
hashes in the channel metadata, as rosbag2's own MCAP plugin writes them.

The MCAP is laid out like rosbag2's default (``ros2 bag record -s mcap``, libmcap), see
``test/data/reference-bags``: uncompressed chunks holding the schema, channel and message
records, a message index per channel after each chunk, a ``rosbag2`` metadata record at the
start and another (the final metadata) before the data end, then a summary with the schemas,
channels, statistics, chunk indexes and metadata indexes, and summary offsets. Each message
record carries the publisher's sequence number (rmw's ``publication_sequence_number``) in its
``sequence`` field and the publisher's send time in ``publish_time``. Everything is written
through mcap's public ``mcap.writer.Writer`` (its documented options only).

Crash safety: ``flush()`` closes the open chunk (``Writer.flush()``: the chunk, its message
indexes, then the stream flushed) and hands it to the kernel. The recorder
calls it at least every ``flush_interval`` seconds of wall time, so a SIGKILL loses at most
that much; ``recover_mcap`` rebuilds a finished, indexed file from a truncated one (no
footer) with ``mcap``'s stream reader. ``metadata.yaml`` is written at the start and rewritten
on close with the counts of what is in the file. A full disk (ENOSPC, EFBIG) stops the
writing: the MCAP is cut back to the end of the last complete chunk, and metadata.yaml says
exactly what that holds.
"""

from __future__ import annotations

import errno
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from mcap.writer import CompressionType, IndexType, Writer

__all__ = ['BagWriter', 'BagError', 'DiskFullError', 'LogClock', 'TopicInfo', 'qos_yaml',
           'recover_mcap', 'write_metadata', 'rosbag2_metadata', 'LOSSES_KEY',
           'CHUNK_SIZE', 'FLUSH_INTERVAL']

NS_MAX = 9223372036854775807
LOSSES_KEY = 'ibnlf_ros.lost_messages'    # custom_data key: JSON {topic: lost messages}
CHUNK_SIZE = 768 * 1024                   # rosbag2's default MCAP chunk size
FLUSH_INTERVAL = 0.05                     # the recorder closes a chunk at least this often [s]
# what libmcap writes for rosbag2: no attachment index group (there are no attachments)
INDEXES = IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA


class BagError(RuntimeError):
    """The bag cannot be written where asked (the message says why)."""


class DiskFullError(BagError):
    """The disk (or the file-size limit) is full: the recording stopped, what was written stays."""


class LogClock:
    """Log times for a recording [ns]: the wall clock, but never going backwards.

    While the wall clock reads earlier than the last log time (it was stepped back, by NTP
    or by hand), log times advance with the monotonic clock from the last one instead; they
    rejoin the wall clock once it has caught up. A forward step is followed as it is. So the
    log times of a recording are non-decreasing, as rosbags and libmcap expect, and stay on
    the wall clock's epoch.
    """

    def __init__(self, wall=time.time_ns, mono=time.monotonic_ns) -> None:
        self._wall, self._mono = wall, mono
        self.last = -1
        self._last_mono = 0

    def __call__(self) -> int:
        wall, mono = self._wall(), self._mono()
        if wall < self.last:
            wall = self.last + max(mono - self._last_mono, 0)
        self.last, self._last_mono = wall, mono
        return wall


def _duration(sec: int, nsec: int) -> dict:
    return {'sec': int(sec), 'nsec': int(nsec)}


def qos_yaml(profiles: list[dict]) -> str:
    """rosbag2's ``offered_qos_profiles`` string for a list of QoS dicts."""
    out = []
    for p in profiles:
        out.append({
            'history': int(p.get('history', 3)), 'depth': int(p.get('depth', 0)),
            'reliability': int(p.get('reliability', 1)),
            'durability': int(p.get('durability', 2)),
            'deadline': _duration(*p.get('deadline', (9223372036, 854775807))),
            'lifespan': _duration(*p.get('lifespan', (9223372036, 854775807))),
            'liveliness': int(p.get('liveliness', 1)),
            'liveliness_lease_duration': _duration(*p.get('liveliness_lease_duration',
                                                          (9223372036, 854775807))),
            'avoid_ros_namespace_conventions': False,
        })
    return yaml.safe_dump(out, sort_keys=False, default_flow_style=False).rstrip('\n')


@dataclass
class TopicInfo:
    name: str
    type: str
    msgdef: str
    qos: str = ''
    type_hash: str = ''
    channel_id: int = -1
    count: int = 0
    flushed: int = 0          # messages of this topic in complete chunks on disk


@dataclass
class BagWriter:
    """Write a rosbag2 directory. Use ``open()``, ``add_topic()``, ``write()``, ``flush()``,
    ``close()``. ``losses`` ({topic: lost messages}) goes into metadata.yaml's custom_data."""
    path: Path
    flush_interval: float = FLUSH_INTERVAL
    chunk_size: int = CHUNK_SIZE
    ros_distro: str = 'jazzy'
    topics: dict = field(default_factory=dict)
    losses: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self._file = None
        self._writer = None
        self._schemas: dict[str, int] = {}
        self._good_offset = 0
        self._written_losses: dict = {}
        self.start_ns: int | None = None
        self.end_ns = 0
        self.count = 0
        self.closed = False
        self.failed: BagError | None = None
        self.complete = False        # the MCAP has its summary and footer

    @property
    def mcap_path(self) -> Path:
        return self.path / f'{self.path.name}_0.mcap'

    @property
    def flushed_count(self) -> int:
        return sum(t.flushed for t in self.topics.values())

    def open(self) -> BagWriter:
        """Create the directory; refuse an existing path or an unwritable parent."""
        if self.path.exists():
            raise BagError(f'output path {self.path} already exists; expected a new directory '
                           '(rosbag2 never overwrites a bag)')
        parent = self.path.parent if str(self.path.parent) else Path('.')
        if not parent.is_dir():
            raise BagError(f'cannot record to {self.path}: parent directory {parent} does not '
                           'exist')
        if not os.access(parent, os.W_OK | os.X_OK):
            raise BagError(f'cannot record to {self.path}: parent directory {parent} is not '
                           'writable')
        try:
            self.path.mkdir()
        except OSError as exc:
            raise BagError(f'cannot record to {self.path}: cannot create the directory '
                           f'({exc.strerror})') from None
        try:
            self._file = open(self.mcap_path, 'wb')
            self._writer = Writer(
                self._file, chunk_size=self.chunk_size, compression=CompressionType.NONE,
                index_types=INDEXES, repeat_channels=True, repeat_schemas=True,
                use_chunking=True, use_statistics=True, use_summary_offsets=True,
                enable_crcs=True, enable_data_crcs=False)
            self._writer.start(profile='ros2', library='ibnlf_ros record (mcap-python)')
            # rosbag2 opens with the metadata as it stands (no messages yet), like libmcap
            self._writer.add_metadata('rosbag2', {
                'serialized_metadata': rosbag2_metadata(self, initial=True)})
            self._flush_file()
            write_metadata(self, final=False)
        except OSError as exc:
            raise self._os_error(exc) from None
        return self

    def _os_error(self, exc: OSError) -> BagError:
        if exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
            return DiskFullError(f'disk full while writing {self.mcap_path} ({exc.strerror}); '
                                 f'recording stopped with {self.flushed_count} messages kept')
        return BagError(f'cannot write {self.mcap_path}: {exc}')

    def _failure(self, exc: OSError) -> BagError:
        """Stop writing after an OSError: cut the file back to the last complete chunk."""
        err = self._os_error(exc)
        self.failed = err
        # Not ``self._file.truncate``: a buffered file flushes its buffer first, that flush
        # fails again (the disk is still full) and the cut never happens, so a chunk that
        # mcap wrote since the last flush stayed in the file, uncounted. Cut the descriptor,
        # then close the raw file so the buffered bytes past the cut are never written.
        try:
            os.ftruncate(self._file.fileno(), self._good_offset)
        except (OSError, ValueError):
            pass
        try:
            self._file.raw.close()
        except (OSError, ValueError, AttributeError):
            pass
        return err

    def add_topic(self, info: TopicInfo) -> TopicInfo:
        if self.failed is not None:
            raise self.failed
        try:
            sid = self._schemas.get(info.type)
            if sid is None:
                sid = self._writer.register_schema(name=info.type, encoding='ros2msg',
                                                   data=info.msgdef.encode())
                self._schemas[info.type] = sid
            meta = {'offered_qos_profiles': info.qos, 'topic_type_hash': info.type_hash}
            info.channel_id = self._writer.register_channel(
                topic=info.name, message_encoding='cdr', schema_id=sid, metadata=meta)
        except OSError as exc:
            raise self._failure(exc) from None
        self.topics[info.name] = info
        return info

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int = 0,
              sequence: int = 0) -> None:
        """Append one serialized (CDR) message as received: no round trip.

        ``publish_time_ns`` is the publisher's send time (0: use the log time) and
        ``sequence`` its publication sequence number (kept modulo 2**32)."""
        if self.failed is not None:
            raise self.failed
        info = self.topics[topic]
        try:
            self._writer.add_message(info.channel_id, log_time_ns, data,
                                     publish_time_ns or log_time_ns, sequence & 0xFFFFFFFF)
        except OSError as exc:
            raise self._failure(exc) from None
        info.count += 1
        self.count += 1
        start = self.start_ns              # comparisons, not min/max: this runs per message
        if start is None or log_time_ns < start:
            self.start_ns = log_time_ns
        if log_time_ns > self.end_ns:
            self.end_ns = log_time_ns

    def _flush_file(self) -> None:
        self._writer.flush()                 # closes the open chunk, writes its indexes
        self._file.flush()                   # to the kernel: survives a SIGKILL
        self._good_offset = self._file.tell()
        for t in self.topics.values():
            t.flushed = t.count

    def flush(self) -> None:
        """Close the open chunk and hand everything to the kernel (not fsync)."""
        if self._file is None or self.closed or self.failed is not None:
            return
        try:
            if self.losses != self._written_losses:
                # a metadata record between chunks: losses survive a SIGKILL too
                self._writer.flush()
                self._writer.add_metadata(LOSSES_KEY, {
                    k: str(v) for k, v in sorted(self.losses.items())})
                self._written_losses = dict(self.losses)
            self._flush_file()
        except OSError as exc:
            raise self._failure(exc) from None

    def close(self) -> None:
        """Finish the MCAP (final metadata, summary and footer) and rewrite metadata.yaml.

        After a failure (disk full) the MCAP stays cut at its last complete chunk, and
        metadata.yaml counts what that holds."""
        if self.closed or self._writer is None:
            return
        if self.failed is None:
            try:
                self.flush()
                self._writer.add_metadata('rosbag2', {
                    'serialized_metadata': rosbag2_metadata(self)})
                self._writer.finish()
                self._file.flush()
                self.complete = True
            except OSError as exc:
                self._failure(exc)
        self.closed = True
        if not self.complete:
            for t in self.topics.values():
                t.count = t.flushed
            self.count = self.flushed_count
        try:
            self._file.close()               # after a failure: already closed, a no-op
        except (OSError, ValueError):
            pass
        try:
            write_metadata(self)
        except OSError:
            pass


def _info(bag: BagWriter, initial: bool = False, final: bool = True) -> dict:
    """rosbag2's BagMetadata as a dict (the keys of Jazzy's metadata.yaml, version 8).

    The losses go into ``custom_data`` only in the final metadata: before that, a killed
    recording must not claim it lost nothing (its MCAP says what is known)."""
    if initial or bag.start_ns is None:
        start, dur = (NS_MAX if initial else 0), 0
    else:
        start, dur = bag.start_ns, max(bag.end_ns - bag.start_ns, 0)
    count = 0 if initial else bag.count
    topics = [{'topic_metadata': {'name': t.name, 'type': t.type, 'serialization_format': 'cdr',
                                  'offered_qos_profiles': t.qos,
                                  'type_description_hash': t.type_hash},
               'message_count': 0 if initial else t.count} for t in bag.topics.values()]
    custom = None
    if not initial and final:
        custom = {LOSSES_KEY: json.dumps({k: int(v) for k, v in sorted(bag.losses.items())})}
    return {
        'version': 8, 'storage_identifier': 'mcap',
        'duration': {'nanoseconds': dur},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': topics,
        'compression_format': '', 'compression_mode': '',
        'relative_file_paths': [bag.mcap_path.name],
        'files': [{'path': bag.mcap_path.name,
                   'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': dur}, 'message_count': count}],
        'custom_data': custom, 'ros_distro': bag.ros_distro}


def rosbag2_metadata(bag: BagWriter, initial: bool = False) -> str:
    """The ``serialized_metadata`` of the ``rosbag2`` MCAP metadata record."""
    return yaml.safe_dump(_info(bag, initial), sort_keys=False).rstrip('\n')


def write_metadata(bag: BagWriter, final: bool = True) -> None:
    """metadata.yaml with the keys of rosbag2 (Jazzy) itself: see reference-bags/.

    Written to a temporary file and renamed over; the temporary file never stays behind,
    even when the disk is full."""
    text = yaml.safe_dump({'rosbag2_bagfile_information': _info(bag, final=final)},
                          sort_keys=False)
    tmp = bag.path / 'metadata.yaml.tmp'
    try:
        tmp.write_text(text)
        os.replace(tmp, bag.path / 'metadata.yaml')
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
        # no room for a second copy: overwrite in place (the old one is no longer true)
        with open(bag.path / 'metadata.yaml', 'r+' if (bag.path / 'metadata.yaml').exists()
                  else 'w') as f:
            f.write(text)
            f.truncate()


def recover_mcap(src: Path, dst: Path) -> dict:
    """Rebuild a finished, indexed MCAP from a truncated one. Returns what was recovered:
    messages, channels, whether the input was torn, the first and last log times, and the
    per-topic counts."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas, channels, count, torn = {}, {}, 0, False
    first = last = None
    per_topic: dict[str, int] = {}
    with open(src, 'rb') as fin, open(dst, 'wb') as fout:
        w = Writer(fout, chunk_size=CHUNK_SIZE, compression=CompressionType.NONE,
                   index_types=INDEXES)
        w.start(profile='ros2', library='ibnlf_ros recover (mcap-python)')
        smap, cmap = {}, {}
        try:
            for rec in StreamReader(fin, skip_magic=False, record_size_limit=None).records:
                if isinstance(rec, Schema):
                    if rec.id not in smap:
                        schemas[rec.id] = rec
                        smap[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in cmap:
                        channels[rec.id] = rec
                        cmap[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                          smap.get(rec.schema_id, 0),
                                                          dict(rec.metadata))
                        per_topic.setdefault(rec.topic, 0)
                elif isinstance(rec, Message) and rec.channel_id in cmap:
                    w.add_message(cmap[rec.channel_id], rec.log_time, rec.data,
                                  rec.publish_time, rec.sequence)
                    count += 1
                    per_topic[channels[rec.channel_id].topic] += 1
                    first = rec.log_time if first is None else min(first, rec.log_time)
                    last = rec.log_time if last is None else max(last, rec.log_time)
                elif isinstance(rec, Metadata):
                    w.flush()
                    w.add_metadata(rec.name, dict(rec.metadata))
        except Exception:           # noqa: BLE001 - the torn tail of a killed writer
            torn = True
        w.finish()
    return {'messages': count, 'channels': len(channels), 'truncated': torn,
            'first_ns': first, 'last_ns': last, 'topics': per_topic}
