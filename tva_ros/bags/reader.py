"""Reading bags: MCAP or sqlite3, a directory or a lone file, truncated MCAP streamed (see tva_ros.bags)."""
from __future__ import annotations

import struct
import warnings
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from rosbags.rosbag2 import Reader
from ruamel.yaml import YAML

from tva_ros.bags.common import _STREAM_WARNING, BagError, _register_msgdef, typestore


# --------------------------------------------------------------------------- reading

#: (topic, log time ns, publish time ns or None, msgtype, CDR bytes (or a read-only view of
#: them)): a message of ``BagReader.stamped_messages``.
Stamped = tuple[str, int, int | None, str, bytes | memoryview]


def _publish_time(log_ns: int, publish_ns: int) -> int | None:
    """A record's publish time, None where the bag has none: 0 (not recorded) or equal to the
    log time (rosbags and other writers that stamp both with the receive time)."""
    return None if publish_ns in (0, log_ns) else publish_ns


def _has_publish_times(path: Path, probe: int = 100) -> bool:
    """True if one of the first ``probe`` messages of an MCAP file has a publish time of its own.

    A writer records publish times for all messages or for none (rosbag2 and ``BagWriter``
    with publish times: every one, though one may equal its log time to the ns; rosbags: none),
    so the first messages tell (read from the start of the file: its first chunk or so).
    """
    for kind, rec in _stream_mcap(path):
        if kind == 'message':
            if _publish_time(rec.log_time, rec.publish_time) is not None:
                return True
            probe -= 1
            if probe <= 0:
                break
    return False


_ARRAY_TYPE = 'std_msgs/msg/Float64MultiArray'
_CDR_LE = b'\x00\x01\x00\x00'        # CDR encapsulation: little endian (the float64 data as numpy reads it)
_RECORD_HEAD = struct.Struct('<BQ')      # MCAP record: opcode, content length
_MESSAGE_HEAD = struct.Struct('<HIQQ')   # Message record: channel id, sequence, log time, publish time


def _mcap_stamped(path: Path, topics: set[str]) -> Iterator[tuple[str, int, int, memoryview]]:
    """(topic, log time, publish time, data) of the messages of ``topics`` in an intact MCAP file
    (``data`` a view of its chunk's bytes).

    The summary, chunk index and chunks are read with the mcap library; the message records of
    a chunk are parsed here (MCAP spec: opcode 0x05, channel id, sequence, log time, publish
    time, data), the other topics' records skipped unparsed: the library's own iteration makes a
    record object of every message of every topic, 3 to 4 times slower on a recording of all
    the tva topics. The order is rosbags': each chunk's messages sorted by log time (stable),
    the chunks merged by (log time, chunk offset); a chunk is read when the merge reaches it.
    """
    import heapq

    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.stream_reader import get_chunk_data_stream

    with path.open('rb') as bio:
        reader = make_reader(bio)
        summary = reader.get_summary()
        if summary is None:
            raise BagError(f'{path}: MCAP file without a summary')
        channels = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in topics}
        if not channels:
            return
        if not summary.chunk_indexes:        # messages outside chunks (another writer): the library reads them
            for _, channel, rec in reader.iter_messages(topics=sorted(set(channels.values())), log_time_order=True):
                yield channel.topic, rec.log_time, rec.publish_time, bytes(rec.data)
            return

        def chunk_messages(index) -> Iterator[tuple]:
            yield index.message_start_time, index.chunk_start_offset, -1, 0, '', b''   # starts the merge, no read
            bio.seek(index.chunk_start_offset + _RECORD_HEAD.size)
            stream, size = get_chunk_data_stream(Chunk.read(ReadDataStream(bio)), validate_crc=True)
            data = stream.read(size)
            view = memoryview(data)              # the payloads are views of the chunk, not copies
            found, pos = [], 0
            while pos < size:
                opcode, length = _RECORD_HEAD.unpack_from(data, pos)
                pos += _RECORD_HEAD.size
                if opcode == 0x05:
                    cid, _, log_ns, publish_ns = _MESSAGE_HEAD.unpack_from(data, pos)
                    if cid in channels:
                        found.append((log_ns, index.chunk_start_offset, len(found), publish_ns, channels[cid],
                                      view[pos + _MESSAGE_HEAD.size:pos + length]))
                pos += length
            found.sort(key=lambda m: m[0])
            yield from found

        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        for log_ns, _, i, publish_ns, topic, payload in heapq.merge(*map(chunk_messages, chunks)):
            if i >= 0:
                yield topic, log_ns, publish_ns, payload


@dataclass
class _StreamChannel:
    topic: str
    msgtype: str
    msgdef: str
    schema_encoding: str
    metadata: dict[str, str]


def _stream_mcap(path: Path) -> Iterator[tuple[str, Any]]:
    """Yield ('schema'|'channel'|'message', record) for every complete record of an MCAP file.

    Stops silently at the first incomplete or corrupt record (the file's cut-off point).
    """
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    with path.open('rb') as bio:
        records = StreamReader(bio, emit_chunks=True, record_size_limit=2**31).records
        while True:
            try:
                record = next(records)
                inner = [record]
                if isinstance(record, Chunk):
                    if record.compression == '' and len(record.data) != record.uncompressed_size:
                        return
                    inner = breakup_chunk(record)
            except StopIteration:
                return
            except Exception:  # noqa: BLE001 - end of the usable data
                return
            for rec in inner:
                if isinstance(rec, Schema):
                    yield 'schema', rec
                elif isinstance(rec, Channel):
                    yield 'channel', rec
                elif isinstance(rec, Message):
                    yield 'message', rec


class _NoRecords(BagError):
    """An MCAP file cut off before its first complete channel (e.g. the split open at a kill)."""


def _check_mcap_magic(path: Path) -> None:
    with path.open('rb') as bio:
        magic = bio.read(8)
    if len(magic) < 8 and b'\x89MCAP0\r\n'.startswith(magic):
        raise _NoRecords(f'{path}: truncated MCAP, {len(magic)} bytes, no complete record')
    if magic != b'\x89MCAP0\r\n':
        raise BagError(f'{path}: not an MCAP file (bad magic {magic!r})')


class _StreamPart:
    """One MCAP file read sequentially (no summary needed)."""

    def __init__(self, path: Path) -> None:
        _check_mcap_magic(path)
        self.path = path
        self.channels: dict[int, _StreamChannel] = {}
        self.counts: dict[str, int] = {}
        schemas: dict[int, Any] = {}
        for kind, rec in _stream_mcap(path):
            if kind == 'schema':
                schemas[rec.id] = rec
            elif kind == 'channel':
                schema = schemas.get(rec.schema_id)
                self.channels[rec.id] = _StreamChannel(
                    rec.topic,
                    schema.name if schema else '',
                    schema.data.decode() if schema else '',
                    schema.encoding if schema else '',
                    dict(rec.metadata),
                )
                self.counts.setdefault(rec.topic, 0)
            elif rec.channel_id in self.channels:
                self.counts[self.channels[rec.channel_id].topic] += 1

    def topics(self) -> dict[str, str]:
        return {c.topic: c.msgtype for c in self.channels.values()}

    def msgdefs(self) -> dict[str, str]:
        return {c.msgtype: c.msgdef for c in self.channels.values() if c.schema_encoding == 'ros2msg'}

    def messages(self, topics: set[str]) -> Iterator[tuple[str, int, str, bytes]]:
        for topic, log_ns, _, msgtype, data in self.stamped(topics):
            yield topic, log_ns, msgtype, data

    def stamped(self, topics: set[str]) -> Iterator[Stamped]:
        for kind, rec in _stream_mcap(self.path):
            if kind == 'message' and (ch := self.channels.get(rec.channel_id)) and ch.topic in topics:
                yield ch.topic, rec.log_time, _publish_time(rec.log_time, rec.publish_time), ch.msgtype, bytes(rec.data)

    def close(self) -> None:
        pass


class _RosbagsPart:
    """A bag directory, .mcap or .db3 file read by rosbags (needs an intact file)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.reader = Reader(path)
        self.reader.open()

    def topics(self) -> dict[str, str]:
        return {c.topic: c.msgtype for c in self.reader.connections}

    def msgdefs(self) -> dict[str, str]:
        return {c.msgtype: c.msgdef.data for c in self.reader.connections if c.msgdef.data}

    @property
    def counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for c in self.reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        return counts

    def messages(self, topics: set[str]) -> Iterator[tuple[str, int, str, bytes]]:
        conns = [c for c in self.reader.connections if c.topic in topics]
        if not conns:
            return
        counts = dict.fromkeys((c.id for c in conns), 0)
        for conn, timestamp, rawdata in self.reader.messages(conns):
            counts[conn.id] += 1
            yield conn.topic, timestamp, conn.msgtype, bytes(rawdata)
        # rosbags MCAP chunks carry no CRC: a count mismatch is the sign of damage.
        for conn in conns:
            if counts[conn.id] != conn.msgcount:
                raise BagError(
                    f'{self.path}: corrupt bag data: {conn.topic} should have '
                    f'{conn.msgcount} messages, {counts[conn.id]} could be read'
                )

    def stamped(self, topics: set[str]) -> Iterator[Stamped]:
        """``messages`` with each one's publish time: MCAP files are read through the mcap library
        (``_mcap_stamped``: rosbags does not return publish times; a third faster than rosbags'
        own reading, the payloads views of the chunk), in rosbags' log-time order, the publish
        times None if the files have none (MCAP written with publish time = log time); sqlite3
        files by rosbags, with None."""
        files = self._mcap_files()
        if not files:
            for topic, log_ns, msgtype, data in self.messages(topics):
                yield topic, log_ns, None, msgtype, data
            return
        published = any(_has_publish_times(f) for f in files)     # else: None for every message, as read
        types = {c.topic: c.msgtype for c in self.reader.connections}
        wanted = [t for t in topics if t in types]
        if not wanted:
            return
        counts = dict.fromkeys(wanted, 0)
        for file in files:
            for topic, log_ns, publish_ns, data in _mcap_stamped(file, set(wanted)):
                counts[topic] += 1
                yield topic, log_ns, _publish_time(log_ns, publish_ns) if published else None, types[topic], data
        expected = self.counts
        for topic in wanted:          # as in ``messages``: a count mismatch is the sign of damage
            if counts[topic] != expected.get(topic, 0):
                raise BagError(f'{self.path}: corrupt bag data: {topic} should have {expected.get(topic, 0)} '
                               f'messages, {counts[topic]} could be read')

    def _mcap_files(self) -> list[Path] | None:
        """The MCAP files rosbags reads here, in its order; None for sqlite3 (or unknown internals)."""
        from rosbags.rosbag2.storage_mcap import McapReader
        storage = self.reader.storage
        storages = getattr(storage, 'storages', [storage])
        if not storages or not all(isinstance(st, McapReader) and isinstance(getattr(st, 'path', None), Path)
                                   for st in storages):
            return None
        return [st.path for st in storages]

    def close(self) -> None:
        if self.reader.is_open:
            self.reader.close()


_Part = _RosbagsPart | _StreamPart


class BagReader:
    """Read messages (raw CDR) from a bag; see ``open_bag``.

    ``truncated`` is True when at least one MCAP file had to be streamed because its
    summary/index or the bag's metadata.yaml was missing (a recording cut short).
    """

    def __init__(self, path: Path, parts: list[_Part], *, truncated: bool = False) -> None:
        self.path = path
        self._parts = parts
        self.truncated = truncated or any(isinstance(p, _StreamPart) for p in parts)
        self.topics: dict[str, str] = {}
        self.message_counts: dict[str, int] = {}
        self.typestore = typestore()
        self._arrays: dict[int, tuple] = {}          # see ``deserialize``: by message length
        for part in parts:
            for topic, msgtype in part.topics().items():
                self.topics.setdefault(topic, msgtype)
            for topic, n in part.counts.items():
                self.message_counts[topic] = self.message_counts.get(topic, 0) + n
            for msgtype, msgdef in part.msgdefs().items():
                _register_msgdef(self.typestore, msgtype, msgdef)

    def require(self, expected: Mapping[str, str | None] | Iterable[str]) -> None:
        """Raise BagError unless every topic is present (with the given msgtype, if not None)."""
        if not isinstance(expected, Mapping):
            expected = dict.fromkeys(expected)
        missing = [t for t in expected if t not in self.topics]
        if missing:
            raise BagError(
                f'{self.path}: topic(s) {missing} not in bag; topics present: '
                + (', '.join(f'{t} [{m}]' for t, m in sorted(self.topics.items())) or 'none')
            )
        for topic, msgtype in expected.items():
            if msgtype is not None and self.topics[topic] != msgtype:
                raise BagError(
                    f'{self.path}: topic {topic} has type {self.topics[topic]}, expected {msgtype}'
                )

    def messages(
        self,
        topics: Iterable[str] | None = None,
        remap: Mapping[str, str] | None = None,
        *,
        types: Mapping[str, str] | None = None,
    ) -> Iterator[tuple[str, int, str, bytes]]:
        """Iterate (topic_after_remap, timestamp_ns, msgtype, rawdata), split files in order.

        ``topics`` are names in the bag (a remapped name is accepted too); ``types``
        maps topics to required msgtypes.  Missing topics or wrong types raise
        BagError before iteration starts.
        """
        remap = dict(remap or {})
        return self._iterate(self._wanted(topics, remap, types), remap, stamped=False)

    def stamped_messages(
        self,
        topics: Iterable[str] | None = None,
        remap: Mapping[str, str] | None = None,
        *,
        types: Mapping[str, str] | None = None,
    ) -> Iterator[Stamped]:
        """``messages`` with each message's publish time: (topic_after_remap, log_time_ns,
        publish_time_ns, msgtype, rawdata), in the same (log-time) order.

        The publish time is the publisher's source timestamp (MCAP ``publish_time``, recorded by
        ``tva_recorder`` and rosbag2), None where the bag has none (sqlite3; 0 or equal to the
        log time). ``tva_ros.bags.order.PublicationOrder`` turns this into publication order.
        """
        return self._iterate(self._wanted(topics, remap, types), dict(remap or {}), stamped=True)

    def _wanted(self, topics: Iterable[str] | None, remap: Mapping[str, str] | None,
                types: Mapping[str, str] | None) -> set[str]:
        """The bag's names of ``topics``, checked (``require``) before iteration starts."""
        inverse = {new: old for old, new in (remap or {}).items()}
        if topics is None:
            wanted = set(self.topics)
        else:
            wanted = {t if t in self.topics else inverse.get(t, t) for t in topics}
        expected: dict[str, str | None] = dict.fromkeys(wanted)
        for topic, msgtype in (types or {}).items():
            expected[topic if topic in self.topics else inverse.get(topic, topic)] = msgtype
        self.require(expected)
        return wanted

    def _iterate(self, wanted: set[str], remap: dict[str, str], stamped: bool) -> Iterator:
        for part in self._parts:
            try:
                if stamped:
                    for topic, log_ns, publish_ns, msgtype, rawdata in part.stamped(wanted):
                        yield remap.get(topic, topic), log_ns, publish_ns, msgtype, rawdata
                    continue
                for topic, timestamp, msgtype, rawdata in part.messages(wanted):
                    yield remap.get(topic, topic), timestamp, msgtype, rawdata
            except BagError:
                raise
            except Exception as exc:
                raise BagError(
                    f'{part.path}: corrupt bag data while reading messages '
                    f'({type(exc).__name__}: {exc})'
                ) from exc

    def deserialize(self, rawdata: bytes | memoryview, msgtype: str) -> Any:
        """Decode CDR bytes into a rosbags message object (ROS 2 Jazzy typestore).

        A ``std_msgs/msg/Float64MultiArray`` whose bytes before its data are those of the last one
        of its length that rosbags decoded here (the same layout: every pressure message of a
        recording) is that message with this one's data, a read-only float64 view of ``rawdata``
        as rosbags gives it (4 times faster; the layout object is shared: do not modify it)."""
        if msgtype == _ARRAY_TYPE:
            last = self._arrays.get(len(rawdata))
            if last is not None and rawdata[:last[0]] == last[1]:
                return type(last[2])(layout=last[2].layout,
                                     data=np.frombuffer(rawdata, dtype='<f8', count=last[3], offset=last[0]))
        if msgtype not in self.typestore.fielddefs:
            raise BagError(f'{self.path}: no definition for message type {msgtype!r}')
        try:
            msg = self.typestore.deserialize_cdr(rawdata, msgtype)
        except Exception as exc:
            raise BagError(f'{self.path}: cannot decode a {msgtype} message: {exc}') from exc
        if msgtype == _ARRAY_TYPE and rawdata[:4] == _CDR_LE and isinstance(msg.data, np.ndarray):
            n = msg.data.size
            head = len(rawdata) - 8 * n
            if len(self._arrays) >= 64:                  # bounded: a few topics' layouts
                self._arrays.clear()
            self._arrays[len(rawdata)] = (head, bytes(rawdata[:head]), msg, n)
        return msg

    def close(self) -> None:
        for part in self._parts:
            part.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _open_part(path: Path) -> _Part:
    """Open a bag dir or file with rosbags; stream a damaged .mcap; BagError otherwise."""
    try:
        return _RosbagsPart(path)
    except Exception as exc:  # noqa: BLE001 - turned into a BagError or a streamed read
        if path.suffix == '.mcap':
            _check_mcap_magic(path)
            part = _StreamPart(path)
            if not part.channels:
                raise _NoRecords(
                    f'{path}: truncated or corrupt MCAP with no complete channel records '
                    f'({type(exc).__name__}: {exc})'
                ) from exc
            warnings.warn(f'{path}: {_STREAM_WARNING} ({exc})', stacklevel=3)
            return part
        raise BagError(
            f'{path}: cannot read bag, truncated or corrupt ({type(exc).__name__}: {exc})'
        ) from exc


def open_bag(path: Path | str) -> BagReader:
    """Open a bag directory, or a single .mcap / .db3 file, for reading."""
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such bag file or directory')
    if path.is_dir():
        files = sorted(path.glob('*.mcap'), key=_split_index) or sorted(
            path.glob('*.db3'), key=_split_index
        )
        listed = _listed_files(path)
        if listed is not None and {f.name for f in files} <= listed:
            try:
                return BagReader(path, [_RosbagsPart(path)])
            except Exception as exc:
                if not any(f.suffix == '.mcap' for f in files):
                    raise BagError(
                        f'{path}: cannot read bag, truncated or corrupt '
                        f'({type(exc).__name__}: {exc})'
                    ) from exc
        elif not files:
            raise BagError(f'{path}: not a bag (no metadata.yaml, .mcap or .db3 file)')
        # metadata.yaml missing, unusable or not listing every file (recorder killed while a
        # split was open): read the storage files one by one, streaming damaged MCAPs.
        parts: list[_Part] = []
        for file in files:
            try:
                parts.append(_open_part(file))
            except _NoRecords as exc:
                if len(files) == 1:
                    raise
                warnings.warn(f'{file}: {_STREAM_WARNING}: skipped, nothing complete ({exc})', stacklevel=2)
        if not parts:
            raise BagError(f'{path}: no readable bag file in {[f.name for f in files]}')
        # a bag directory whose metadata.yaml is missing or incomplete was cut short (for example
        # killed between closing a split and writing the metadata), even if every file is whole
        return BagReader(path, parts, truncated=True)
    if path.suffix not in ('.mcap', '.db3'):
        raise BagError(f'{path}: unknown bag format {path.suffix!r} (expected a directory, .mcap or .db3)')
    return BagReader(path, [_open_part(path)])


def _listed_files(bag_dir: Path) -> set[str] | None:
    """Names in metadata.yaml's relative_file_paths, or None if there is no readable list."""
    meta = bag_dir / 'metadata.yaml'
    if not meta.exists():
        return None
    try:
        info = YAML(typ='safe').load(meta.read_text())['rosbag2_bagfile_information']
        return {Path(p).name for p in info['relative_file_paths']}
    except Exception:  # noqa: BLE001 - rosbags reports the details when it opens the dir
        return set()


def _split_index(path: Path) -> tuple[int, str]:
    """Sort ``name_10.mcap`` after ``name_9.mcap``."""
    tail = path.stem.rsplit('_', 1)[-1]
    return (int(tail) if tail.isdigit() else -1, path.name)


