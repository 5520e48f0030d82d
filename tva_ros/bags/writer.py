"""Writing rosbag2 MCAP bags (see tva_ros.bags)."""
from __future__ import annotations

import functools
import io
import os
import struct
import time
import warnings
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from rosbags.interfaces import Connection, ConnectionExtRosbag2, MessageDefinition, MessageDefinitionFormat, Qos
from rosbags.rosbag2 import (
    CompressionFormat,
    CompressionMode,
    StoragePlugin,
    Writer,
    WriterError,
)
from rosbags.rosbag2.metadata import dump_qos_v9

from tva_ros.bags.common import (
    FLUSH_PERIOD_S,
    BagError,
    _dump_yaml,
    _fsync_path,
    _register_msgdef,
    qos_profiles,
    typestore,
)

# --------------------------------------------------------------------------- writing

#: The claim file of a bag being written (see ``BagWriter._claim_dir``).
CLAIM_FILE = '.tva_recording'


class BagClaimError(BagError):
    """Another writer has claimed the bag directory (two recorders on one new directory)."""


class BagExistsError(BagError):
    """The bag directory exists already and is not empty (a bag is never written over another)."""


@dataclass
class _Topic:
    name: str
    msgtype: str
    qos: list[Qos]
    msgdef: str
    type_hash: str


@dataclass
class _Split:
    writer: Writer
    path: Path
    connections: dict[str, Any] = field(default_factory=dict)
    count: int = 0
    start_ns: int | None = None
    end_ns: int = 0
    approx_bytes: int = 0
    topic_counts: dict[str, int] = field(default_factory=dict)


#: The offered_qos_profiles YAML of a QoS list (``repr`` of the list): the same text for every
#: connection of one QoS kind (three kinds in tva_ros).
_QOS_TEXT: dict[str, str] = {}


def _rosbags_internals(writer: Any) -> bool:
    """True if rosbags' ``Writer`` is the one ``_add_connection`` and ``_close_writer`` copy (rosbags
    0.11: version 9, an MCAP storage with chunk compression, the connection lists and counters as
    read here); otherwise ``BagWriter`` calls its public methods."""
    storage = getattr(writer, 'storage', None)
    return (getattr(writer, 'version', None) == 9 and isinstance(getattr(writer, 'connections', None), list)
            and isinstance(getattr(writer, 'counts', None), dict)
            and isinstance(getattr(writer, 'added_types', None), set)
            and isinstance(getattr(writer, 'custom_data', None), dict)
            and getattr(writer, 'compression_mode', None) == CompressionMode.STORAGE
            and type(storage).__name__ == 'McapWriter' and isinstance(getattr(storage, 'path', None), Path)
            and callable(getattr(storage, 'add_msgtype', None)) and callable(getattr(storage, 'add_connection', None))
            and callable(getattr(storage, 'close', None)))


def _add_connection(writer: Any, info: _Topic) -> Any:
    """rosbags' ``Writer.add_connection`` (0.11, version 9, given msgdef and hash), the same records,
    with the QoS YAML dumped once per QoS list (rosbags dumps it with a new YAML instance for every
    connection: 22 per results bag, 0.08 s)."""
    key = repr(info.qos)
    dumped = _QOS_TEXT.get(key)
    if dumped is None:
        dumped = _QOS_TEXT[key] = _dump_yaml(dump_qos_v9(list(info.qos))).strip()
    fmt = MessageDefinitionFormat.IDL if info.msgdef.startswith('=' * 80 + '\nIDL: ') else MessageDefinitionFormat.MSG
    connection = Connection(id=len(writer.connections) + 1, topic=info.name, msgtype=info.msgtype,
                            msgdef=MessageDefinition(fmt, info.msgdef), digest=info.type_hash, msgcount=0,
                            ext=ConnectionExtRosbag2(serialization_format='cdr', offered_qos_profiles=list(info.qos)),
                            owner=writer)
    if any(c.topic == connection.topic and c.msgtype == connection.msgtype and c.ext == connection.ext
           for c in writer.connections):
        raise WriterError(f'Connection can only be added once: {connection!r}.')
    if info.msgtype not in writer.added_types:
        writer.storage.add_msgtype(connection)
        writer.added_types.add(info.msgtype)
    writer.storage.add_connection(connection, dumped)
    writer.connections.append(connection)
    writer.counts[connection.id] = 0
    return connection


def _close_writer(writer: Any) -> None:
    """rosbags' ``Writer.close`` (0.11) of an MCAP file with chunk compression: the same file, the
    bag metadata dumped once, for the file's metadata record (rosbags dumps it twice, the second
    time for a metadata.yaml that ``BagWriter`` replaces with its own)."""
    storage = writer.storage
    duration = max(0, writer.max_timestamp - writer.min_timestamp)
    start = writer.min_timestamp
    count = sum(writer.counts.values())
    name = storage.path.name
    info = {
        'version': writer.version,
        'storage_identifier': 'mcap',
        'relative_file_paths': [name],
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': [
            {
                'topic_metadata': {
                    'name': x.topic,
                    'type': x.msgtype,
                    'serialization_format': x.ext.serialization_format,
                    'offered_qos_profiles': dump_qos_v9(x.ext.offered_qos_profiles),
                    'type_description_hash': x.digest,
                },
                'message_count': writer.counts[x.id],
            }
            for x in writer.connections
            if isinstance(x.ext, ConnectionExtRosbag2)
        ],
        'compression_format': '',
        'compression_mode': '',
        'files': [{'path': name, 'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': duration}, 'message_count': count}],
        'custom_data': writer.custom_data or None,
        'ros_distro': 'rosbags',
    }
    storage.close(writer.version, _dump_yaml(info).strip())
    writer.storage = None


@dataclass
class RowRecords:
    """The records of ``S`` cycles laid out as a results bag has them: per cycle ``j`` one message of
    each of ``topics`` (``data[k]``: the (S, n_k) uint8 CDR bytes of topic k, one row per cycle), then
    ``extras.get(j, [])`` ((topic, CDR bytes) of the messages only some cycles have), all stamped
    ``log_ns[j]`` (log and publish time). ``BagWriter.write_rows`` writes them without a Python
    object per fixed-size message; ``records()`` is the same as the plain list ``write_many`` takes."""
    log_ns: Any                                  # (S,) int ns
    topics: list[str]
    data: list[Any]                              # (S, n_k) uint8 each
    extras: dict[int, list[tuple[str, bytes]]] = field(default_factory=dict)

    def records(self) -> list[tuple[str, int, bytes]]:
        """(topic, log ns, CDR bytes) of every message, in order."""
        out: list[tuple[str, int, bytes]] = []
        for j, t in enumerate(np.asarray(self.log_ns).tolist()):
            out += [(topic, t, d[j].tobytes()) for topic, d in zip(self.topics, self.data)]
            out += [(topic, t, raw) for topic, raw in self.extras.get(j, ())]
        return out


def _chunk_api(storage: Any) -> bool:
    """True if rosbags' MCAP storage has the internals ``BagWriter.flush`` relies on.

    rosbags (0.9 - 0.11, ``rosbag2/storage_mcap.py``) ``McapWriter`` keeps the chunk being
    filled in ``storage.chunk`` (``PendingChunk``: ``bio`` a BytesIO of records, ``msgs``
    the message index per channel, ``message_start_time`` / ``message_end_time``), writes
    it with ``storage.close_chunk()`` (compress, Chunk + MessageIndex records, ChunkIndex
    kept for the summary; it does this itself above 1 MiB) to ``storage.bio``, the open
    file (a buffered writer).  There is no public flush; if any of this changes, BagWriter
    falls back to closing the split file (public API only) every flush period.
    """
    chunk = getattr(storage, 'chunk', None)
    return (
        callable(getattr(storage, 'close_chunk', None))
        and callable(getattr(getattr(storage, 'bio', None), 'flush', None))
        and isinstance(getattr(chunk, 'bio', None), io.BytesIO)
        and isinstance(getattr(chunk, 'msgs', None), Mapping)
        and hasattr(chunk, 'message_start_time')
        and hasattr(chunk, 'message_end_time')
    )


#: An MCAP Message record's head: opcode, record length, channel id, sequence, log time, publish time.
_MESSAGE_HEAD = struct.Struct('<BQHIQQ').pack
_MESSAGE_HEAD_DTYPE = np.dtype([('op', 'u1'), ('length', '<u8'), ('channel', '<u2'), ('sequence', '<u4'),
                                ('log', '<u8'), ('publish', '<u8')])      # packed: 31 bytes, as _MESSAGE_HEAD
#: The zstd level of the MCAP chunks. Measured on a 5000-cycle results bag (210 MB of records,
#: mostly float64 pressures): level 3 (zstd's and rosbags' default) 0.50 s of CPU and 108.2 MB,
#: level 1 0.31 s and 108.0 MB, level -1 0.20 s and 113.8 MB, lz4 0.15 s and 132 MB; decompression
#: 0.27 / 0.25 / 0.15 / 0.12 s. Level 1: the size of level 3 for 60 % of its time.
CHUNK_ZSTD_LEVEL = 1
#: rosbags closes the pending chunk once it holds more than this (``McapWriter.write``).
CHUNK_BYTES = 2 ** 20
_U64 = struct.Struct('<Q').pack
_CHUNK_HEAD = struct.Struct('<QQQI').pack          # Chunk: start, end, uncompressed size, crc
_INDEX_HEAD = struct.Struct('<BQHI').pack          # MessageIndex record: opcode, length, channel, bytes
_CHUNK_INDEX_HEAD = struct.Struct('<QQQQI').pack   # ChunkIndex: start, end, chunk offset, chunk length, map bytes


def _close_chunk(storage: Any, compress: Any) -> None:
    """rosbags' ``McapWriter.close_chunk`` (rosbags 0.9 - 0.11), the same records byte for byte,
    with the message index packed by numpy (rosbags writes two 8-byte fields per message with a
    Python call each: 80 000 messages per 5000 results-bag cycles) and the compressor given
    (zstd at ``CHUNK_ZSTD_LEVEL``). Installed over the storage's own by ``BagWriter`` (every
    chunk of ``write``, ``write_many`` and close goes through it)."""
    chunk = storage.chunk
    raw = chunk.bio.getbuffer()
    size = raw.nbytes
    compressed = compress(raw)
    del raw                                          # the BytesIO may be resized again
    name = storage.compression.encode()
    bio = storage.bio
    chunk_start = bio.tell()
    body = 28 + 4 + len(name) + 8 + len(compressed)
    bio.write(b'\x06' + _U64(body) + _CHUNK_HEAD(chunk.message_start_time, chunk.message_end_time, size, 0)
              + len(name).to_bytes(4, 'little') + name + _U64(len(compressed)))
    bio.write(compressed)
    chunk_end = bio.tell()
    offsets = []
    for cid, msgs in chunk.msgs.items():
        offsets.append((cid, bio.tell()))
        entries = np.array(msgs, dtype='<u8').tobytes()
        bio.write(_INDEX_HEAD(0x07, 6 + len(entries), cid, len(entries)))
        bio.write(entries)
    rec = io.BytesIO()
    rec.write(_CHUNK_INDEX_HEAD(chunk.message_start_time, chunk.message_end_time, chunk_start,
                                chunk_end - chunk_start, len(offsets) * 10))
    rec.write(b''.join(cid.to_bytes(2, 'little') + _U64(offset) for cid, offset in offsets))
    rec.write(_U64(bio.tell() - chunk_end) + len(name).to_bytes(4, 'little') + name
              + _U64(len(compressed)) + _U64(size))
    storage.chunks.append(rec)
    storage.chunk = type(chunk)(2 ** 63 - 1, 0, io.BytesIO(), defaultdict(list))


def _install_close_chunk(storage: Any, level: int = CHUNK_ZSTD_LEVEL) -> None:
    """``storage.close_chunk`` (called by rosbags' own ``write`` and ``close`` too) replaced by
    ``_close_chunk`` with rosbags' zstd compressor (``storage.compressor``, ``zstd.compress``) at
    ``level``; rosbags' chunk internals as ``_chunk_api`` checks."""
    if (getattr(storage, 'compression', None) != 'zstd' or not isinstance(getattr(storage, 'chunks', None), list)
            or not callable(getattr(storage, 'compressor', None))):
        return
    storage.close_chunk = functools.partial(_close_chunk, storage, functools.partial(storage.compressor, level=level))


def _append_record(storage: Any, writer: Any, chunk: Any, cid: int, log_ns: int, publish_ns: int,
                   data: bytes | memoryview) -> None:
    """One MCAP message record appended to rosbags' pending chunk with the counters
    ``McapWriter.write`` and ``Writer.write`` keep, laid out as they do (``_fast_record_api``):
    ``write_many``'s records and ``write``'s with a publish time of their own."""
    chunk.msgs[cid].append((log_ns, chunk.bio.tell()))
    chunk.message_start_time = min(log_ns, chunk.message_start_time)
    chunk.message_end_time = max(log_ns, chunk.message_end_time)
    chunk.bio.write(_MESSAGE_HEAD(0x05, 22 + len(data), cid, 0, log_ns, publish_ns))
    chunk.bio.write(data)
    storage.channel_stats[cid] += 1
    writer.counts[cid] += 1


def _fast_record_api(writer: Any) -> bool:
    """True if message records can be appended to rosbags' pending chunk directly (``write_many``,
    ``write`` with a publish time): the chunk internals of ``_chunk_api`` plus the counters
    ``McapWriter.write`` and ``Writer.write`` keep, and no per-message compression."""
    storage = getattr(writer, 'storage', None)
    return (storage is not None and _chunk_api(storage)
            and isinstance(getattr(storage, 'channel_stats', None), Mapping)
            and isinstance(getattr(writer, 'counts', None), Mapping)
            and hasattr(storage, 'message_start_time') and hasattr(writer, 'min_timestamp')
            and 'MESSAGE' not in str(getattr(writer, 'compression_mode', '')))


class _Pieces:
    """A list of pieces (bytes or 1-D byte memoryviews) written out in byte ranges that need not
    fall on their ends."""

    def __init__(self, pieces: list) -> None:
        self.pieces = pieces
        self.index = 0          # the next piece
        self.offset = 0         # bytes of it written already

    def write(self, bio: Any, n: int) -> None:
        """The next ``n`` bytes into ``bio`` (one ``writelines``)."""
        out = []
        while n > 0:
            piece = self.pieces[self.index]
            size = len(piece) - self.offset
            if size <= n:
                out.append(memoryview(piece)[self.offset:] if self.offset else piece)
                self.index += 1
                self.offset = 0
                n -= size
            else:
                out.append(memoryview(piece)[self.offset:self.offset + n])
                self.offset += n
                n = 0
        bio.writelines(out)


class BagWriter:
    """Write a rosbag2 (Jazzy, MCAP, zstd) bag directory, split by size and/or duration.

    ``rosbags.rosbag2.Writer`` writes one file per bag directory, named after the
    directory; each split is written by its own Writer and its file is moved into
    ``out_dir`` as ``<name>_<i>.mcap`` (rosbag2's split naming) while open, and one
    ``metadata.yaml`` listing every file (``relative_file_paths`` and ``files``)
    is rewritten after each split closes.

    ``flush_period_s`` (wall seconds, None or 0 = only when rosbags' 1 MiB chunk is full)
    bounds how long a record stays in memory: see ``flush`` / ``flush_due``.
    ``flush_mode`` is 'chunk' (close the pending chunk through rosbags' McapWriter) or,
    if rosbags' internals are not the expected ones, 'split' (close the file and start
    the next split every flush period).  ``fsync``: each flush and close also waits until
    the data is on the disk.  ``failed`` holds the reason once a write failed.
    """

    def __init__(
        self,
        out_dir: Path | str,
        *,
        max_bag_size_bytes: int | None = None,
        max_bag_duration_s: float | None = None,
        flush_period_s: float | None = FLUSH_PERIOD_S,
        fsync: bool = False,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.fsync = fsync
        if self.out_dir.exists() and (not self.out_dir.is_dir() or any(self.out_dir.iterdir())):
            raise BagExistsError(f'{self.out_dir}: exists already and is not an empty directory')
        if max_bag_size_bytes is not None and max_bag_size_bytes <= 0:
            raise BagError(f'{self.out_dir}: max_bag_size_bytes must be > 0')
        if max_bag_duration_s is not None and max_bag_duration_s <= 0:
            raise BagError(f'{self.out_dir}: max_bag_duration_s must be > 0')
        if flush_period_s is not None and not flush_period_s >= 0:
            raise BagError(f'{self.out_dir}: flush_period_s must be >= 0 (0 or None: no timed flush)')
        self.flush_period_s = flush_period_s or None
        self.flush_mode = 'chunk'
        self._publish_warned = False               # warned once: publish times cannot be written
        self.failed: str | None = None
        self._pending_since: float | None = None   # monotonic time of the oldest unflushed record
        self.max_bag_size_bytes = max_bag_size_bytes
        self.max_duration_ns = (
            None if max_bag_duration_s is None else int(max_bag_duration_s * 1e9)
        )
        self.message_counts: dict[str, int] = {}
        self.paths: list[Path] = []
        self._topics: dict[str, _Topic] = {}
        self._files: list[dict[str, Any]] = []
        self._start_ns: int | None = None
        self._end_ns = 0
        self._closed = False
        self._typestore = typestore()
        self._claim: Path | None = None
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BagError(f'{self.out_dir}: cannot create bag: {exc}') from exc
        self._claim_dir()
        try:
            self._split: _Split | None = self._open_split()
        except (OSError, WriterError) as exc:
            raise BagError(f'{self.out_dir}: cannot create bag: {exc}') from exc

    # -- public API
    def add_topic(
        self,
        topic: str,
        msgtype: str,
        qos: str | Iterable[Qos] = 'reliable',
        *,
        msgdef: str | None = None,
        type_hash: str | None = None,
    ) -> None:
        """Register a topic; ``qos`` is 'sensor'|'reliable'|'latched' or offered_qos_profiles YAML.

        ``msgdef`` (ros2msg text) is only needed for types unknown to the Jazzy typestore.
        """
        self._check_open()
        if topic in self._topics:
            known = self._topics[topic].msgtype
            if known != msgtype:
                raise BagError(f'{self.out_dir}: topic {topic} already added as {known}, not {msgtype}')
            return
        if msgdef:
            _register_msgdef(self._typestore, msgtype, msgdef)
        if msgtype not in self._typestore.fielddefs:
            raise BagError(
                f'{self.out_dir}: unknown message type {msgtype!r} for {topic} '
                "(expected 'pkg/msg/Type' known to ROS 2 Jazzy, or pass msgdef)"
            )
        if not msgdef:
            msgdef = self._typestore.generate_msgdef(msgtype, ros_version=2)[0]
        info = _Topic(
            topic, msgtype, qos_profiles(qos), msgdef,
            type_hash or self._typestore.hash_rihs01(msgtype),
        )
        self._topics[topic] = info
        self.message_counts[topic] = 0
        if self.failed:
            return
        assert self._split is not None
        self._connect(self._split, info)
        if self._pending_since is None:  # the channel record waits in the pending chunk too
            self._pending_since = time.monotonic()

    def write(self, topic: str, timestamp_ns: int, rawdata: bytes | memoryview,
              publish_time_ns: int | None = None) -> None:
        """Write one message's serialized CDR bytes as received, stamped ``timestamp_ns``.

        ``timestamp_ns`` is the log time (when the message was received, MCAP ``log_time``);
        ``publish_time_ns`` the time it was published (the DDS source timestamp, MCAP
        ``publish_time``, as rosbag2 records it; default: the log time). Analysis pairs the
        inputs in publication order (``tva_ros.bags.order``).
        """
        self._check_open()
        if topic not in self._topics:
            raise BagError(
                f'{self.out_dir}: topic {topic} was not added (added: {sorted(self._topics)})'
            )
        self._check_failed()
        split = self._split
        assert split is not None
        try:
            if split.count and self._split_due(split, timestamp_ns):
                self._close_split()
                split = self._split = self._open_split()
            if publish_time_ns is None or publish_time_ns == timestamp_ns:
                split.writer.write(split.connections[topic], timestamp_ns, rawdata)
            else:
                self._write_published(split, topic, timestamp_ns, int(publish_time_ns), rawdata)
        except Exception as exc:
            raise self._fail('write', exc) from exc
        split.count += 1
        split.topic_counts[topic] += 1
        split.approx_bytes += len(rawdata) + 31  # MCAP message record overhead
        split.start_ns = timestamp_ns if split.start_ns is None else min(split.start_ns, timestamp_ns)
        split.end_ns = max(split.end_ns, timestamp_ns)
        self.message_counts[topic] += 1
        if self._pending_since is None:
            self._pending_since = time.monotonic()
        if self.flush_mode == 'chunk' and not split.writer.storage.chunk.msgs:
            # rosbags closed the full (1 MiB) chunk itself: hand it to the OS now
            try:
                self._flush_file(split)
            except Exception as exc:
                raise self._fail('flush', exc) from exc
            self._pending_since = None
        elif self.flush_period_s is not None and time.monotonic() - self._pending_since >= self.flush_period_s:
            self.flush()

    def _write_published(self, split: _Split, topic: str, log_ns: int, publish_ns: int,
                         rawdata: bytes | memoryview) -> None:
        """One message record with its own publish time: rosbags' ``McapWriter.write`` (which
        writes the log time twice) done here, the same record layout (see ``write_many``).

        Without rosbags' chunk internals (``flush_mode`` 'split') the publish time cannot be
        written: the message is written by rosbags with publish time = log time, once warned.
        """
        writer = split.writer
        storage = writer.storage
        if self.flush_mode != 'chunk' or not _fast_record_api(writer):
            if not self._publish_warned:
                self._publish_warned = True
                warnings.warn(f'{self.out_dir}: rosbags {type(storage).__name__} internals are not the expected '
                              'ones: publish times are not recorded (publish time = log time)', stacklevel=4)
            writer.write(split.connections[topic], log_ns, rawdata)
            return
        chunk = storage.chunk
        _append_record(storage, writer, chunk, split.connections[topic].id, log_ns, publish_ns, rawdata)
        storage.message_start_time = min(log_ns, storage.message_start_time)
        storage.message_end_time = max(log_ns, storage.message_end_time)
        writer.min_timestamp = min(log_ns, writer.min_timestamp)
        writer.max_timestamp = max(log_ns, writer.max_timestamp)
        if chunk.bio.tell() > 2 ** 20:
            storage.close_chunk()

    def write_many(self, records: Iterable[tuple[str, int, bytes] | tuple[str, int, bytes, int | None]]) -> None:
        """``write`` for many (topic, timestamp_ns, CDR bytes[, publish_time_ns]) records: the same
        bag, faster (a record without a publish time, or with None, is published at its log time).

        rosbags' MCAP writer spends some 40 us of Python per message; a results bag has 14 per
        cycle. Without size or duration splitting and with rosbags' chunk internals as
        expected (``_chunk_api``), the message records are appended to the pending chunk here
        with one struct per record, exactly as ``McapWriter.write`` lays them out (tested: the
        same file bytes); otherwise this is a loop over ``write``.
        """
        split = self._split
        fast = (split is not None and not self.failed and self.max_bag_size_bytes is None
                and self.max_duration_ns is None and _fast_record_api(split.writer))
        if not fast:
            for record in records:
                self.write(*record)
            return
        self._check_open()
        records = list(records)
        if not records:
            return
        unknown = {r[0] for r in records} - set(self._topics)
        if unknown:
            raise BagError(f'{self.out_dir}: topic {sorted(unknown)[0]} was not added (added: {sorted(self._topics)})')
        ids = {topic: conn.id for topic, conn in split.connections.items()}
        cids = [ids[r[0]] for r in records]
        log_ns = [r[1] for r in records]
        head = _MESSAGE_HEAD
        parts: list = []
        sizes: list[int] = []
        for record, cid, t_ns in zip(records, cids, log_ns):
            data = record[2]
            pub_ns = record[3] if len(record) > 3 and record[3] is not None else t_ns
            parts.append(head(0x05, 22 + len(data), cid, 0, t_ns, pub_ns))
            parts.append(data)
            sizes.append(31 + len(data))
        try:
            self._append_records(split, parts, cids, log_ns, sizes)
        except Exception as exc:
            raise self._fail('write', exc) from exc
        self._count(split, [r[0] for r in records], log_ns, sum(sizes))

    def write_rows(self, rows: RowRecords) -> None:
        """``write_many(rows.records())``, the same bag (tested: the same file bytes), with the
        message records of the fixed-size topics made by numpy for all the cycles at once (their
        heads one structured array, the rows one matrix): a results bag has 14 such messages per
        cycle and a few others (``extras``)."""
        split = self._split
        if not (split is not None and not self.failed and self.max_bag_size_bytes is None
                and self.max_duration_ns is None and _fast_record_api(split.writer)):
            self.write_many(rows.records())
            return
        self._check_open()
        log = np.asarray(rows.log_ns, dtype=np.int64)
        s = log.shape[0]
        if s == 0:
            return
        named = set(rows.topics) | {topic for extra in rows.extras.values() for topic, _ in extra}
        unknown = named - set(self._topics)
        if unknown:
            raise BagError(f'{self.out_dir}: topic {sorted(unknown)[0]} was not added (added: {sorted(self._topics)})')
        if any(not 0 <= j < s for j in rows.extras):
            raise BagError(f'{self.out_dir}: extras of cycles {sorted(j for j in rows.extras if not 0 <= j < s)[:3]} '
                           f'outside the {s} rows')
        ids = {topic: conn.id for topic, conn in split.connections.items()}
        columns = []
        row_sizes = []
        for topic, data in zip(rows.topics, rows.data):
            data = np.asarray(data, dtype=np.uint8)
            if data.ndim != 2 or data.shape[0] != s:
                raise BagError(f'{self.out_dir}: {topic}: rows of shape {data.shape}, expected ({s}, n)')
            heads = np.zeros(s, dtype=_MESSAGE_HEAD_DTYPE)
            heads['op'] = 0x05
            heads['length'] = 22 + data.shape[1]
            heads['channel'] = ids[topic]
            heads['log'] = heads['publish'] = log
            columns += [heads.view(np.uint8).reshape(s, _MESSAGE_HEAD_DTYPE.itemsize), data]
            row_sizes.append(31 + data.shape[1])
        matrix = np.concatenate(columns, axis=1) if columns else np.zeros((s, 0), np.uint8)
        flat = memoryview(matrix.reshape(-1))
        width = matrix.shape[1]
        row_cids = [ids[t] for t in rows.topics]
        times = log.tolist()
        pieces: list = []
        cids: list[int] = []
        log_ns: list[int] = []
        sizes: list[int] = []
        topics: list[str] = []
        done = 0                                    # rows in ``pieces`` so far
        for j in sorted(set(rows.extras) | {s - 1}):
            if j >= done:                           # the rows up to cycle j, then its extras
                pieces.append(flat[done * width:(j + 1) * width])
                for i in range(done, j + 1):
                    cids += row_cids
                    log_ns += [times[i]] * len(row_cids)
                    sizes += row_sizes
                    topics += rows.topics
                done = j + 1
            for topic, raw in rows.extras.get(j, ()):
                pieces += [_MESSAGE_HEAD(0x05, 22 + len(raw), ids[topic], 0, times[j], times[j]), raw]
                cids.append(ids[topic])
                log_ns.append(times[j])
                sizes.append(31 + len(raw))
                topics.append(topic)
        try:
            self._append_records(split, pieces, cids, log_ns, sizes)
        except Exception as exc:
            raise self._fail('write', exc) from exc
        self._count(split, topics, log_ns, sum(sizes))

    def _count(self, split: _Split, topics: list[str], log_ns: list[int], nbytes: int) -> None:
        """The counters ``write`` keeps (rosbags' and this writer's), after records were appended."""
        writer = split.writer
        storage = writer.storage
        ids = {topic: conn.id for topic, conn in split.connections.items()}
        for topic, n in Counter(topics).items():
            split.topic_counts[topic] += n
            self.message_counts[topic] += n
            storage.channel_stats[ids[topic]] += n
            writer.counts[ids[topic]] += n
        split.approx_bytes += nbytes
        lo, hi = min(log_ns), max(log_ns)
        storage.message_start_time = min(lo, storage.message_start_time)
        storage.message_end_time = max(hi, storage.message_end_time)
        writer.min_timestamp = min(lo, writer.min_timestamp)
        writer.max_timestamp = max(hi, writer.max_timestamp)
        split.count += len(topics)
        split.start_ns = lo if split.start_ns is None else min(split.start_ns, lo)
        split.end_ns = max(split.end_ns, hi)
        if self._pending_since is None:
            self._pending_since = time.monotonic()
        if self.flush_period_s is not None and time.monotonic() - self._pending_since >= self.flush_period_s:
            self.flush()

    def _append_records(self, split: _Split, pieces: list, cids: list[int], log_ns: list[int],
                        sizes: list[int]) -> None:
        """Complete MCAP message records into rosbags' pending chunk: ``pieces`` (bytes-like) hold
        them back to back (channel id, log time and size per record), closing the chunk after the
        record that takes it past ``CHUNK_BYTES`` as ``McapWriter.write`` does (the same chunks,
        the same bytes), a piece split there if need be."""
        storage = split.writer.storage
        chunk = storage.chunk
        pos = chunk.bio.tell()
        first = 0                                   # the chunk's first record
        cursor = _Pieces(pieces)
        last = len(cids) - 1
        for i, cid in enumerate(cids):
            chunk.msgs[cid].append((log_ns[i], pos))
            pos += sizes[i]
            if pos > CHUNK_BYTES or i == last:
                cursor.write(chunk.bio, sum(sizes[first:i + 1]))
                times = log_ns[first:i + 1]
                chunk.message_start_time = min(min(times), chunk.message_start_time)
                chunk.message_end_time = max(max(times), chunk.message_end_time)
                if pos > CHUNK_BYTES:
                    storage.close_chunk()
                    self._flush_file(split)
                    chunk = storage.chunk
                    pos, first = 0, i + 1

    def flush(self) -> bool:
        """Write what is pending to the file and flush it to the OS (no fsync).

        Closes rosbags' pending MCAP chunk early (smaller chunk, same format), so a kill -9
        right after loses nothing written so far.  Returns False if nothing was pending.
        Raises BagError if the write fails (the writer is then failed).
        """
        self._check_open()
        self._check_failed()
        split = self._split
        if split is None or self._pending_since is None:
            return False
        try:
            if self.flush_mode == 'chunk':
                storage = split.writer.storage
                chunk = storage.chunk
                if chunk.bio.tell():
                    if not chunk.msgs:  # only schema/channel records: no time range
                        chunk.message_start_time = chunk.message_end_time = 0
                    storage.close_chunk()
                self._flush_file(split)
            else:  # fallback: a complete file per flush period (public API only)
                self._close_split()
                self._split = self._open_split()
        except Exception as exc:
            raise self._fail('flush', exc) from exc
        self._pending_since = None
        return True

    def flush_due(self) -> bool:
        """``flush()`` if the oldest pending record is ``flush_period_s`` old; call it periodically."""
        if (
            self._closed or self.failed or self._pending_since is None
            or self.flush_period_s is None
            or time.monotonic() - self._pending_since < self.flush_period_s
        ):
            return False
        return self.flush()

    def close(self) -> None:
        """Finish the current file (summary, index) and metadata.yaml; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self._close()
        finally:
            self._release_claim()

    def _close(self) -> None:
        split, self._split = self._split, None
        if self.failed:
            # the file is closed already (as it was at the failure); list the complete splits
            if split is not None:
                split.writer.metapath.unlink(missing_ok=True)
            try:
                self._write_metadata()
            except OSError as exc:
                raise BagError(f'{self.out_dir}: cannot write metadata.yaml: {exc}') from exc
        elif split is not None:
            self._split = split
            try:
                self._close_split()
            except Exception as exc:
                raise BagError(f'{self.out_dir}: closing the bag failed: {exc}') from exc
            finally:
                self._split = None

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals
    def _claim_dir(self) -> None:
        """Make this writer the only one of ``out_dir``: an O_EXCL claim file, atomic on POSIX.

        Two recorders started at once on one new directory both pass the emptiness check above;
        only one can create the claim file, the other gets BagClaimError (and writes nothing).
        The file is removed when the bag is closed (the directory is not empty then).
        """
        claim = self.out_dir / CLAIM_FILE
        try:
            fd = os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            raise BagClaimError(f'{self.out_dir}: another recorder is writing this bag already '
                                f'({claim} exists): give a new directory') from None
        except OSError as exc:
            raise BagError(f'{self.out_dir}: cannot create bag: {exc}') from exc
        with os.fdopen(fd, 'w') as fh:
            fh.write(f'{os.getpid()}\n')
        self._claim = claim
        others = [p.name for p in self.out_dir.iterdir() if p.name != CLAIM_FILE]
        if others:         # created between the emptiness check and the claim
            claim.unlink()
            self._claim = None
            raise BagClaimError(f'{self.out_dir}: another recorder is writing this bag already '
                                f'({", ".join(sorted(others)[:3])}): give a new directory')

    def _release_claim(self) -> None:
        if self._claim is not None:
            with suppress(OSError):
                self._claim.unlink()
            self._claim = None

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f'{self.out_dir}: bag writer is closed')

    def _check_failed(self) -> None:
        if self.failed:
            raise BagError(f'{self.out_dir}: not writing, the bag failed earlier: {self.failed}')

    def _flush_file(self, split: _Split) -> None:
        bio = split.writer.storage.bio
        bio.flush()
        if self.fsync:
            os.fsync(bio.fileno())

    def _fail(self, what: str, exc: Exception) -> BagError:
        """Enter the failed state after a write error; return the BagError to raise.

        The open file is closed without summary (complete chunks stay readable by
        ``open_bag``/``recover_bag``); its messages are left out of metadata.yaml.
        """
        self.failed = f'{what} failed: {type(exc).__name__}: {exc}'
        split = self._split
        if split is not None:
            storage = split.writer.storage
            split.writer.storage = None  # rosbags must not write a summary into it later
            if storage is not None:
                with suppress(Exception):
                    storage.bio.close()
            for topic, n in split.topic_counts.items():
                self.message_counts[topic] -= n
            split.topic_counts = dict.fromkeys(split.topic_counts, 0)
        self._pending_since = None
        return BagError(f'{self.out_dir}: {self.failed}')

    def _split_due(self, split: _Split, timestamp_ns: int) -> bool:
        if self.max_duration_ns is not None and split.start_ns is not None:
            if timestamp_ns - split.start_ns >= self.max_duration_ns:
                return True
        if self.max_bag_size_bytes is not None:
            return self._split_size(split) >= self.max_bag_size_bytes
        return False

    @staticmethod
    def _split_size(split: _Split) -> int:
        """Bytes on disk plus the pending (not yet compressed) chunk."""
        storage = split.writer.storage
        try:
            return int(storage.bio.tell() + storage.chunk.bio.tell())  # type: ignore[union-attr]
        except AttributeError:  # rosbags internals changed: fall back to an estimate
            return split.approx_bytes

    def _open_split(self) -> _Split:
        stem = f'{self.out_dir.name}_{len(self.paths)}'
        staging = self.out_dir / stem
        writer = Writer(staging, version=Writer.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        writer.open()
        assert writer.storage is not None
        # rosbags names the file after its directory: move it (open) into the bag dir.
        target = self.out_dir / f'{stem}.mcap'
        writer.storage.path.rename(target)
        writer.storage.path = target
        staging.rmdir()
        writer.metapath = self.out_dir / f'.{stem}.metadata.yaml'  # per-file scratch copy
        if _chunk_api(writer.storage):
            _install_close_chunk(writer.storage, CHUNK_ZSTD_LEVEL)
        if self.flush_mode == 'chunk' and not _chunk_api(writer.storage):
            self.flush_mode = 'split'
            warnings.warn(
                f'{self.out_dir}: rosbags {type(writer.storage).__name__} has no usable pending '
                'chunk: bounding the loss on a crash by closing a split file every '
                f'flush period ({self.flush_period_s} s) instead', stacklevel=3,
            )
        split = _Split(writer, target)
        self.paths.append(target)
        for info in self._topics.values():
            self._connect(split, info)
        return split

    @staticmethod
    def _connect(split: _Split, info: _Topic) -> None:
        split.topic_counts[info.name] = 0
        if _rosbags_internals(split.writer):
            split.connections[info.name] = _add_connection(split.writer, info)
            return
        split.connections[info.name] = split.writer.add_connection(
            info.name, info.msgtype, msgdef=info.msgdef, rihs01=info.type_hash,
            offered_qos_profiles=info.qos,
        )

    def _close_split(self) -> None:
        split = self._split
        assert split is not None
        try:
            if _rosbags_internals(split.writer):
                _close_writer(split.writer)
            else:
                split.writer.close()
            if self.fsync:                      # on the disk before the metadata lists it
                _fsync_path(split.path)
        finally:
            split.writer.metapath.unlink(missing_ok=True)
            start = split.start_ns or 0
            self._files.append({
                'path': split.path.name,
                'starting_time': {'nanoseconds_since_epoch': start},
                'duration': {'nanoseconds': split.end_ns - start if split.count else 0},
                'message_count': split.count,
            })
            split.topic_counts = dict.fromkeys(split.topic_counts, 0)  # counted in self._files now
            if split.count:
                self._start_ns = start if self._start_ns is None else min(self._start_ns, start)
                self._end_ns = max(self._end_ns, split.end_ns)
            self._write_metadata()

    def _write_metadata(self) -> None:
        start = self._start_ns or 0
        info = {
            'version': Writer.VERSION_LATEST,
            'storage_identifier': 'mcap',
            'relative_file_paths': [f['path'] for f in self._files],
            'duration': {'nanoseconds': self._end_ns - start if self._start_ns is not None else 0},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': sum(self.message_counts.values()),
            'topics_with_message_count': [
                {
                    'topic_metadata': {
                        'name': t.name,
                        'type': t.msgtype,
                        'serialization_format': 'cdr',
                        'offered_qos_profiles': dump_qos_v9(t.qos),
                        'type_description_hash': t.type_hash,
                    },
                    'message_count': self.message_counts[t.name],
                }
                for t in self._topics.values()
            ],
            'compression_format': '',
            'compression_mode': '',
            'files': self._files,
            'custom_data': None,
            'ros_distro': 'jazzy',
        }
        meta = self.out_dir / 'metadata.yaml'
        tmp = meta.with_suffix('.yaml.tmp')
        tmp.write_text(_dump_yaml({'rosbag2_bagfile_information': info}), 'utf8')
        if self.fsync:
            _fsync_path(tmp)
        tmp.replace(meta)
        if self.fsync:                          # the rename
            _fsync_path(self.out_dir)


