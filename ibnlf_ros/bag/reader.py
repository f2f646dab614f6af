"""Reading recorded runs back: bag checks, recovery of truncated files, fast CDR decoding.

The bags are opened with ``rosbags`` (AnyReader); raw messages of the high-rate shapes
(Vector3Stamped, Float64MultiArray, and the labelled ~/controller_state JointState, decoded
in ``ibnlf_ros.state_layout``) are decoded straight from their CDR bytes, which is what
makes a 10-minute 1 kHz bag quick to analyse. Everything else is deserialised by rosbags.
"""

from __future__ import annotations

import json
import struct
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from .writer import LOSSES_KEY, recover_mcap

__all__ = ['BagInputError', 'open_run', 'find_mcap', 'RunBag', 'bag_counts', 'bag_losses',
           'IndexedMcap', 'check_summary',
           'decode_vector3_stamped',
           'decode_float64_multi_array', 'decode_vector3_stamped_batch',
           'decode_commands_batch', 'MCAP_MAGIC']

MCAP_MAGIC = b'\x89MCAP0\r\n'


class BagInputError(ValueError):
    """The path is missing, not a bag, or lacks what the analysis needs."""


def decode_vector3_stamped(buf: bytes) -> tuple[int, float, float, float]:
    """(stamp_ns, x, y, z) from the CDR bytes of a geometry_msgs/msg/Vector3Stamped."""
    sec, nsec, n = struct.unpack_from('<iII', buf, 4)
    off = (12 + n + 7) & ~7
    x, y, z = struct.unpack_from('<3d', buf, 4 + off)
    return sec * 1_000_000_000 + nsec, x, y, z


def decode_float64_multi_array(buf: bytes) -> tuple[list[str], np.ndarray]:
    """(dimension labels, data) from the CDR bytes of a std_msgs/msg/Float64MultiArray."""
    (ndim,) = struct.unpack_from('<I', buf, 4)
    off = 4
    labels = []
    for _ in range(ndim):
        (n,) = struct.unpack_from('<I', buf, 4 + off)
        labels.append(buf[4 + off + 4:4 + off + 4 + n - 1].decode())
        off = (off + 4 + n + 3) & ~3
        off += 8                                     # size, stride
    off += 4                                         # data_offset
    (count,) = struct.unpack_from('<I', buf, 4 + off)
    off = (off + 4 + 7) & ~7
    return labels, np.frombuffer(buf, '<f8', count, 4 + off)


def _groups(raws: list[bytes]):
    """Messages grouped by length, each group as an (n, L) uint8 array and its indices."""
    by_len: dict[int, list[int]] = {}
    for i, r in enumerate(raws):
        by_len.setdefault(len(r), []).append(i)
    for length, idx in by_len.items():
        buf = b''.join(raws[i] for i in idx)
        yield np.array(idx), np.frombuffer(buf, np.uint8).reshape(len(idx), length)


def decode_vector3_stamped_batch(raws: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised ``decode_vector3_stamped``: (stamps_ns (n,), xyz (n, 3)).

    In CDR the three float64 of the vector are the last 24 bytes whatever the frame_id,
    and the stamp sits at bytes 4..12.
    """
    n = len(raws)
    t = np.empty(n, dtype=np.int64)
    v = np.empty((n, 3))
    for idx, a in _groups(raws):
        sec = a[:, 4:8].copy().view('<i4')[:, 0].astype(np.int64)
        nsec = a[:, 8:12].copy().view('<u4')[:, 0].astype(np.int64)
        t[idx] = sec * 1_000_000_000 + nsec
        v[idx] = a[:, -24:].copy().view('<f8')
    return t, v


def decode_commands_batch(raws: list[bytes]) -> tuple[np.ndarray, np.ndarray, list]:
    """Commands with one ``stamp=<ns>`` dimension and n efforts (one per joint; the same n
    throughout), vectorised: (stamps_ns (m,), efforts (m, n), the raws of any other shape)."""
    ts, vs, other = [], [], []
    for idx, a in _groups(raws):
        ndim = a[:, 4:8].copy().view('<u4')[:, 0]
        slen = a[:, 8:12].copy().view('<u4')[:, 0]
        ok = (ndim == 1) & (a[:, 12:18] == np.frombuffer(b'stamp=', np.uint8)).all(axis=1)
        for n in np.unique(slen[ok]).tolist():
            rows = ok & (slen == n)
            sub_a = a[rows]
            digits = sub_a[:, 18:12 + n - 1].astype(np.int64) - 48
            end = (12 + n + 3) & ~3                        # label padded, then size, stride
            count = sub_a[:, end + 12:end + 16].copy().view('<u4')[:, 0]
            k = int(count[0]) if count.size else 0
            good = (digits >= 0).all(axis=1) & (digits <= 9).all(axis=1) & (count == k) & \
                (k > 0) & (not vs or vs[0].shape[1] == k)
            if digits.shape[1] == 0 or not good.all():
                other += [raws[i] for i in idx[rows]]
                continue
            ts.append(digits @ (10 ** np.arange(digits.shape[1] - 1, -1, -1, dtype=np.int64)))
            vs.append(sub_a[:, -8 * k:].copy().view('<f8'))
        other += [raws[i] for i in idx[~ok]]
    if not ts:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 0)), other
    return np.concatenate(ts), np.concatenate(vs), other


def _is_mcap(path: Path) -> bool:
    try:
        with open(path, 'rb') as f:
            return f.read(8) == MCAP_MAGIC
    except OSError:
        return False


def _has_footer(path: Path) -> bool:
    with open(path, 'rb') as f:
        f.seek(0, 2)
        if f.tell() < 16:
            return False
        f.seek(-8, 2)
        return f.read(8) == MCAP_MAGIC


@dataclass
class RunBag:
    """A bag ready for rosbags: the path to open and what recovery had to do."""
    source: Path
    open_path: Path
    recovered: dict | None = None
    _tmp: object = field(default=None, repr=False)
    mcap: Path | None = None
    metadata: dict | None = None


def _metadata(p: Path) -> dict | None:
    """The rosbag2_bagfile_information of a bag directory, None if it has no metadata.yaml."""
    f = p / 'metadata.yaml'
    if not f.is_file():
        return None
    try:
        meta = yaml.safe_load(f.read_text())
        info = meta['rosbag2_bagfile_information']
        if not isinstance(info, dict):
            raise TypeError(f'rosbag2_bagfile_information is a {type(info).__name__}')
    except (yaml.YAMLError, KeyError, TypeError, UnicodeDecodeError, OSError) as exc:
        raise BagInputError(f'{f} is not rosbag2 metadata ({type(exc).__name__}: '
                            f'{str(exc).splitlines()[0][:120] if str(exc) else ""}); expected '
                            'a rosbag2_bagfile_information mapping') from None
    return info


def _listed_file(p: Path, info: dict) -> Path:
    rel = info.get('relative_file_paths') or [f.get('path') for f in info.get('files') or []
                                             if isinstance(f, dict) and f.get('path')]
    if not rel:
        raise BagInputError(f'{p}/metadata.yaml lists no files (relative_file_paths is empty); '
                            'expected one .mcap file')
    if len(rel) > 1:
        raise BagInputError(f'{p}/metadata.yaml lists {len(rel)} files {rel}; expected one '
                            '.mcap file (split bags are not supported)')
    storage = info.get('storage_identifier', 'mcap')
    if storage not in ('mcap', '', None):
        raise BagInputError(f'{p}: storage {storage!r}; expected an MCAP bag (mcap)')
    f = p / str(rel[0])
    if not f.exists():
        raise BagInputError(f'{p}: {rel[0]}, listed in metadata.yaml, is missing; expected '
                            f'the file at {f}')
    return f


def find_mcap(path: str | Path) -> tuple[Path, dict | None]:
    """The MCAP file of a bag path (a rosbag2 directory or an .mcap) and its metadata."""
    p = Path(path)
    if not p.exists():
        raise BagInputError(f'{p}: no such file or directory; expected a rosbag2 directory '
                            'or an .mcap file')
    info = None
    if p.is_dir():
        info = _metadata(p)
        if info is not None:
            mcap = _listed_file(p, info)
        else:
            files = sorted(p.glob('*.mcap'))
            if not files:
                raise BagInputError(f'{p}: not a bag: no metadata.yaml and no .mcap file in it')
            if len(files) > 1:
                raise BagInputError(f'{p}: not a bag: {len(files)} .mcap files and no '
                                    'metadata.yaml; expected one')
            mcap = files[0]
    else:
        mcap = p
    if mcap.is_dir() or not _is_mcap(mcap):
        raise BagInputError(f'{mcap}: not MCAP: the file does not start with the MCAP magic')
    return mcap, info


def check_summary(mcap: Path) -> None:
    """Refuse a finished MCAP whose footer or summary fails its CRC (flipped bytes there).
    The chunks carry CRCs of their own, which the readers check as they go."""
    size = mcap.stat().st_size
    with open(mcap, 'rb') as f:
        f.seek(size - 8 - 29)
        footer = f.read(29)
        op, length, start, offsets, crc = struct.unpack('<BQQQI', footer)
        if op != 0x02 or length != 20 or start > size or offsets > size:
            raise BagInputError(f'{mcap}: corrupted MCAP: its footer is not valid (opcode '
                                f'{op}, length {length}; expected 2 and 20)')
        if crc == 0 or start == 0:
            return
        f.seek(start)
        got = zlib.crc32(f.read(size - 8 - 4 - start))
    if got != crc:
        raise BagInputError(f'{mcap}: corrupted MCAP: its summary fails its CRC (stored '
                            f'{crc:#010x}, computed {got:#010x})')


def open_run(path: str | Path) -> RunBag:
    """Check a bag path and recover a truncated MCAP; BagInputError with a clear message.

    A directory without metadata.yaml is read from its one .mcap file."""
    p = Path(path)
    mcap, info = find_mcap(p)
    if _has_footer(mcap):
        check_summary(mcap)
        target = p if (p.is_dir() and info is not None) else mcap
        return RunBag(p, target, mcap=mcap, metadata=info)
    tmp = tempfile.TemporaryDirectory(prefix='ibnlf-recover-')
    out = Path(tmp.name) / 'recovered.mcap'
    rec = recover_mcap(mcap, out)
    if rec['messages'] == 0:
        tmp.cleanup()
        raise BagInputError(f'{mcap}: truncated MCAP with no complete message to recover')
    return RunBag(p, out, rec, tmp, mcap=mcap, metadata=info)


def _scan(mcap: Path):
    """(channels {id: Channel}, per-channel message counts, metadata records) of an MCAP.

    A finished file is read from its summary (index); a truncated one is scanned up to its
    last complete record."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    with open(mcap, 'rb') as f:
        if _has_footer(mcap):
            try:
                r = make_reader(f)
                s = r.get_summary()
                if s is not None and s.statistics is not None:
                    metas = list(r.iter_metadata())
                    return dict(s.channels), dict(s.statistics.channel_message_counts), metas
            except (McapError, ValueError, KeyError, struct.error, EOFError) as exc:
                raise BagInputError(f'{mcap}: corrupted MCAP summary ({type(exc).__name__}: '
                                    f'{str(exc)[:120]})') from None
            f.seek(0)
        channels, counts, metas = {}, {}, []
        try:
            for rec in StreamReader(f, skip_magic=False, record_size_limit=None).records:
                if isinstance(rec, Message):
                    counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    metas.append(rec)
        except Exception:               # noqa: BLE001 - the torn tail of a killed writer
            pass
    return channels, counts, metas


def bag_counts(path: str | Path) -> dict[str, int]:
    """Messages per topic that the bag's MCAP actually holds (what a reader gets): from the
    summary statistics of a finished file, or by counting the complete records of a
    truncated one. Topics with a channel but no message count 0."""
    mcap, _ = find_mcap(path)
    channels, counts, _ = _scan(mcap)
    out: dict[str, int] = {}
    for cid, ch in channels.items():
        out[ch.topic] = out.get(ch.topic, 0) + int(counts.get(cid, 0))
    return out


def _losses_from(custom) -> dict[str, int] | None:
    if isinstance(custom, dict) and LOSSES_KEY in custom:
        try:
            d = json.loads(custom[LOSSES_KEY])
            return {str(k): int(v) for k, v in d.items()}
        except (TypeError, ValueError, AttributeError):
            return None
    return None


def bag_losses(path: str | Path) -> dict[str, int]:
    """Messages the recorder detected as lost, per topic (publication sequence gaps).

    Read from metadata.yaml's ``custom_data`` (key ``ibnlf_ros.lost_messages``, a JSON map),
    else from the final ``rosbag2`` metadata record in the MCAP, else from the last
    ``ibnlf_ros.lost_messages`` metadata record the recorder wrote at a chunk boundary
    (a killed recording). Topics without loss are omitted; {} when nothing was lost or the
    bag was written by another recorder. What is lost after the last chunk of a killed
    recording is not in here: ``analyze`` reports that recovery separately."""
    mcap, info = find_mcap(path)
    if info is not None:
        got = _losses_from(info.get('custom_data'))
        if got is not None:
            return {k: v for k, v in got.items() if v}
    _, _, metas = _scan(mcap)
    for m in reversed(metas):
        if m.name == 'rosbag2':
            try:
                got = _losses_from(yaml.safe_load(m.metadata.get('serialized_metadata', ''))
                                   .get('custom_data'))
            except (yaml.YAMLError, AttributeError):
                got = None
            if got is not None:
                return {k: v for k, v in got.items() if v}
        elif m.name == LOSSES_KEY:
            return {k: int(v) for k, v in m.metadata.items() if int(v)}
    return {}


def _str(buf, pos):
    (n,) = struct.unpack_from('<I', buf, pos)
    return bytes(buf[pos + 4:pos + 4 + n]).decode(), pos + 4 + n


class IndexedMcap:
    """A finished, chunked MCAP read through its summary, chunk by chunk, in log-time order.

    Holds only the chunk index (as arrays: 32 bytes a chunk) and the chunks being merged,
    so memory does not grow with the length of the bag, unlike a reader that keeps an
    object per chunk. Chunks whose time ranges overlap (a foreign writer, a raw clock step)
    are merged; within a chunk, messages are sorted by log time, ties in file order. Chunk
    CRCs are checked. ``open`` returns None for a file without chunk index (unchunked):
    read it with rosbags instead."""

    def __init__(self, path: Path, channels: dict, counts: dict, chunks: np.ndarray,
                 compression: list) -> None:
        self.path = path
        self.channels = channels          # id -> (topic, message type, ros2msg text)
        self.counts = counts              # id -> messages (statistics)
        self.chunks = chunks              # (n, 4) int64: start, end, offset, length
        self.compression = compression    # [(chunk, compression)] of compressed chunks
        self._store = None

    @classmethod
    def open(cls, path: str | Path) -> IndexedMcap | None:
        path = Path(path)
        size = path.stat().st_size
        from array import array
        schemas, channels, counts, comp = {}, {}, {}, []
        rows = array('q')               # 32 bytes a chunk: no object per chunk
        with open(path, 'rb') as f:
            f.seek(size - 8 - 29)
            _, _, start, offsets, _ = struct.unpack('<BQQQI', f.read(29))
            if start == 0:
                return None
            end = offsets if offsets else size - 8 - 29
            f.seek(start)
            pos = start
            try:
                while pos < end:        # record by record: no copy of the whole summary
                    op, n = struct.unpack('<BQ', f.read(9))
                    if n > end - pos:
                        raise ValueError(f'a record of {n} bytes at byte {pos}')
                    buf = f.read(n) if op in (0x03, 0x04, 0x0B, 0x08) else None
                    if buf is None:
                        f.seek(n, 1)
                    elif op == 0x03:
                        (sid,) = struct.unpack_from('<H', buf, 0)
                        name, p = _str(buf, 2)
                        _, p = _str(buf, p)
                        (dn,) = struct.unpack_from('<I', buf, p)
                        schemas[sid] = (name, bytes(buf[p + 4:p + 4 + dn]).decode())
                    elif op == 0x04:
                        cid, sid = struct.unpack_from('<HH', buf, 0)
                        topic, p = _str(buf, 4)
                        channels[cid] = (topic, sid)
                    elif op == 0x0B:
                        (nbytes,) = struct.unpack_from('<I', buf, 42)
                        for k in range(nbytes // 10):
                            cid, c = struct.unpack_from('<HQ', buf, 46 + 10 * k)
                            counts[cid] = c
                    elif op == 0x08:
                        t0, t1, off, length, mlen = struct.unpack_from('<QQQQI', buf, 0)
                        compression, p = _str(buf, 36 + mlen + 8)
                        rows.extend((t0, t1, off, length))
                        if compression:
                            comp.append((len(rows) // 4 - 1, compression))
                    pos += 9 + n
            except (struct.error, UnicodeDecodeError, IndexError, ValueError) as exc:
                raise BagInputError(f'{path}: corrupted MCAP summary ({exc})') from None
        if not rows:
            return None
        chans = {cid: (topic, schemas.get(sid, ('', ''))[0], schemas.get(sid, ('', ''))[1])
                 for cid, (topic, sid) in channels.items()}
        return cls(path, chans, counts, np.frombuffer(rows, dtype=np.int64).reshape(-1, 4),
                   comp)

    def _chunk(self, f, i: int) -> list:
        from rosbags.rosbag2.storage_mcap import decompress
        t0, t1, off, length = (int(v) for v in self.chunks[i])
        f.seek(off)
        rec = f.read(length)
        op, _, _, _, usize, crc = struct.unpack_from('<BQQQQI', rec, 0)
        if op != 0x06:
            raise BagInputError(f'{self.path}: corrupted MCAP: no chunk at byte {off} where '
                                'the index has one')
        compression, p = _str(rec, 37)
        (clen,) = struct.unpack_from('<Q', rec, p)
        try:
            data = decompress(rec[p + 8:p + 8 + clen], compression, usize, crc)
        except Exception as exc:           # noqa: BLE001 - the reader's own error types
            raise BagInputError(f'{self.path}: corrupted MCAP: the chunk at byte {off} '
                                f'fails its check ({exc})') from None
        out = []
        pos, end = 0, len(data)
        unpack = struct.unpack_from
        last, ordered = -1, True
        while pos < end:
            op, n = unpack('<BQ', data, pos)
            if op == 0x05:
                cid, _, log = unpack('<HIQ', data, pos + 9)
                out.append((log, cid, data[pos + 31:pos + 9 + n]))
                if log < last:
                    ordered = False
                last = log
            pos += 9 + n
        if not ordered:
            out.sort(key=lambda m: m[0])
        return out

    def messages(self):
        """(channel id, log time, CDR bytes) of every message, in log-time order."""
        import heapq
        order = np.lexsort((self.chunks[:, 2], self.chunks[:, 0]))
        with open(self.path, 'rb') as f:
            i = 0
            while i < order.size:
                # a group of chunks whose time ranges overlap, merged; usually one chunk
                j, end = i + 1, int(self.chunks[order[i], 1])
                while j < order.size and int(self.chunks[order[j], 0]) < end:
                    end = max(end, int(self.chunks[order[j], 1]))
                    j += 1
                if j == i + 1:
                    for log, cid, data in self._chunk(f, int(order[i])):
                        yield cid, log, data
                else:
                    parts = [self._chunk(f, int(k)) for k in order[i:j]]
                    for log, cid, data in heapq.merge(*parts, key=lambda m: m[0]):
                        yield cid, log, data
                i = j

    def deserialize(self, raw: bytes, typename: str):
        if self._store is None:
            from rosbags.typesys import Stores, get_typestore
            self._store = get_typestore(Stores.ROS2_JAZZY)
        return self._store.deserialize_cdr(raw, typename)
