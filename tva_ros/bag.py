"""Bag recording and reading for tva_ros, pure Python over ``rosbags`` (no rclpy).

Bags are rosbag2-compatible directories (metadata.yaml version 9, as in Jazzy)
holding MCAP files with zstd chunk compression, named like rosbag2 names its
splits: ``<dir>/<dir-name>_0.mcap``, ``<dir-name>_1.mcap``, ...  Messages are
stored as the serialized CDR bytes received from DDS, never re-encoded.

Reading accepts a bag directory or a lone ``.mcap`` / ``.db3`` file.  An MCAP
file cut short (recorder killed: no summary, no index, no metadata.yaml) is
streamed record by record instead, and ``BagReader.truncated`` is set;
``recover_bag`` rewrites such a file into a complete bag.

Crash safety: ``BagWriter`` closes the pending MCAP chunk (rosbags keeps it in memory
until it reaches 1 MiB) once its oldest record is ``flush_period_s`` old (wall time,
default 0.5 s), on the next ``write`` or on ``flush_due()`` (called by the recorder's
timer when nothing arrives), and flushes the file object to the OS: the data survives
kill -9 of the process.  With ``fsync=True`` (the recorder's default) every such flush also
waits until the file is on the disk, and closing a split syncs the file, metadata.yaml and
the directory: the data survives a power cut as well.  A write that fails (full disk,
I/O error) puts the writer in a failed state: the file is closed as it is (complete
chunks stay readable), every later ``write`` raises BagError, and ``close`` still
writes metadata.yaml for the splits that were complete.
"""

from __future__ import annotations

import io
import os
import time
import warnings
from contextlib import suppress
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import (
    CompressionFormat,
    CompressionMode,
    Reader,
    StoragePlugin,
    Writer,
    WriterError,
)
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore
from ruamel.yaml import YAML

__all__ = [
    'BagError',
    'BagReader',
    'BagWriter',
    'FLUSH_PERIOD_S',
    'QOS_KINDS',
    'open_bag',
    'qos_profiles',
    'qos_yaml',
    'recover_bag',
]

#: rmw "infinite" duration as rosbag2 Jazzy writes it (sec, nsec).
_INFINITE = QosTime(9223372036, 854775807)


def _qos(reliability: QosReliability, durability: QosDurability, depth: int) -> Qos:
    return Qos(
        QosHistory.KEEP_LAST, depth, reliability, durability,
        _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC, _INFINITE, False,
    )


#: Publisher QoS kinds used in tva_ros, as recorded in offered_qos_profiles.
QOS_KINDS: dict[str, Qos] = {
    # rclpy qos_profile_sensor_data: best effort, volatile, keep last 5.
    'sensor': _qos(QosReliability.BEST_EFFORT, QosDurability.VOLATILE, 5),
    'reliable': _qos(QosReliability.RELIABLE, QosDurability.VOLATILE, 10),
    # Latched alarms/config: late subscribers get the last message.
    'latched': _qos(QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, 1),
}

#: Default longest time (wall seconds) a written message stays in memory before it is on disk.
FLUSH_PERIOD_S = 0.5

_STREAM_WARNING = 'truncated MCAP: read by streaming the complete records only'


class BagError(ValueError):
    """A bag cannot be written or read; the message names the file and the problem."""


def qos_profiles(qos: str | Iterable[Qos]) -> list[Qos]:
    """Return QoS profiles for a kind name, a rosbag2 offered_qos_profiles YAML string or Qos list."""
    if isinstance(qos, str):
        if qos in QOS_KINDS:
            return [QOS_KINDS[qos]]
        try:
            profiles = parse_qos(qos)
        except Exception as exc:
            raise BagError(f'invalid offered_qos_profiles YAML {qos!r}: {exc}') from None
        if not profiles:
            raise BagError(
                f'unknown QoS {qos!r}: expected one of {sorted(QOS_KINDS)} '
                'or an offered_qos_profiles YAML list'
            )
        return profiles
    return list(qos)


def qos_yaml(qos: str | Iterable[Qos]) -> str:
    """Serialize QoS as rosbag2 Jazzy (metadata version 9) offered_qos_profiles YAML."""
    return _dump_yaml(dump_qos_v9(qos_profiles(qos))).strip()


def _dump_yaml(data: object) -> str:
    yaml = YAML(typ='safe')
    yaml.default_flow_style = False
    stream = io.StringIO()
    yaml.dump(data, stream)
    return stream.getvalue()


def _fsync_path(path: Path) -> None:
    """Wait until a file's (or a directory's entries') data is on the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _register_msgdef(store: Typestore, msgtype: str, msgdef: str, fmt: str = 'ros2msg') -> None:
    """Add the types of a bag's message definition to a typestore, if missing."""
    if msgtype in store.fielddefs or not msgdef or fmt != 'ros2msg':
        return
    try:
        store.register(get_types_from_msg(msgdef, msgtype))
    except Exception as exc:  # noqa: BLE001 - unknown type stays undecodable, not fatal
        warnings.warn(f'cannot parse message definition of {msgtype}: {exc}', stacklevel=3)


# --------------------------------------------------------------------------- writing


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
            raise BagError(f'{self.out_dir}: exists already and is not an empty directory')
        if max_bag_size_bytes is not None and max_bag_size_bytes <= 0:
            raise BagError(f'{self.out_dir}: max_bag_size_bytes must be > 0')
        if max_bag_duration_s is not None and max_bag_duration_s <= 0:
            raise BagError(f'{self.out_dir}: max_bag_duration_s must be > 0')
        if flush_period_s is not None and not flush_period_s >= 0:
            raise BagError(f'{self.out_dir}: flush_period_s must be >= 0 (0 or None: no timed flush)')
        self.flush_period_s = flush_period_s or None
        self.flush_mode = 'chunk'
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
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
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

    def write(self, topic: str, timestamp_ns: int, rawdata: bytes | memoryview) -> None:
        """Write one message's serialized CDR bytes as received, stamped ``timestamp_ns``."""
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
            split.writer.write(split.connections[topic], timestamp_ns, rawdata)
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
        split.connections[info.name] = split.writer.add_connection(
            info.name, info.msgtype, msgdef=info.msgdef, rihs01=info.type_hash,
            offered_qos_profiles=info.qos,
        )

    def _close_split(self) -> None:
        split = self._split
        assert split is not None
        try:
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


# --------------------------------------------------------------------------- reading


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
        for kind, rec in _stream_mcap(self.path):
            if kind == 'message' and (ch := self.channels.get(rec.channel_id)) and ch.topic in topics:
                yield ch.topic, rec.log_time, ch.msgtype, bytes(rec.data)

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
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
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
        inverse = {new: old for old, new in remap.items()}
        if topics is None:
            wanted = set(self.topics)
        else:
            wanted = {t if t in self.topics else inverse.get(t, t) for t in topics}
        expected: dict[str, str | None] = dict.fromkeys(wanted)
        for topic, msgtype in (types or {}).items():
            expected[topic if topic in self.topics else inverse.get(topic, topic)] = msgtype
        self.require(expected)
        return self._iterate(wanted, remap)

    def _iterate(self, wanted: set[str], remap: dict[str, str]) -> Iterator[tuple[str, int, str, bytes]]:
        for part in self._parts:
            try:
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
        """Decode CDR bytes into a rosbags message object (ROS 2 Jazzy typestore)."""
        if msgtype not in self.typestore.fielddefs:
            raise BagError(f'{self.path}: no definition for message type {msgtype!r}')
        try:
            return self.typestore.deserialize_cdr(rawdata, msgtype)
        except Exception as exc:
            raise BagError(f'{self.path}: cannot decode a {msgtype} message: {exc}') from exc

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


# --------------------------------------------------------------------------- recovery


def recover_bag(path: Path | str, out_dir: Path | str | None = None) -> Path:
    """Rewrite the complete records of a truncated MCAP file (or bag dir) into a new bag.

    Schemas, message definitions and offered_qos_profiles come from the file's own
    records.  Returns the new bag directory (default ``<stem>_recovered`` beside it).
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such bag file or directory')
    files = sorted(path.glob('*.mcap'), key=_split_index) if path.is_dir() else [path]
    if not files:
        raise BagError(f'{path}: no .mcap file to recover')
    if out_dir is None:
        out_dir = path.with_name(f'{path.stem}_recovered')
    usable = []
    for file in files:
        try:
            _check_mcap_magic(file)
            usable.append(file)
        except _NoRecords:
            if len(files) == 1:
                raise
            # the split that was open at the crash, nothing flushed yet
    out_dir = Path(out_dir)
    with BagWriter(out_dir, flush_period_s=None) as writer:
        for file in usable:
            channels: dict[int, str] = {}
            schemas: dict[int, Any] = {}
            for kind, rec in _stream_mcap(file):
                if kind == 'schema':
                    schemas[rec.id] = rec
                elif kind == 'channel' and rec.schema_id in schemas:
                    schema = schemas[rec.schema_id]
                    meta = dict(rec.metadata)
                    writer.add_topic(
                        rec.topic, schema.name, meta.get('offered_qos_profiles') or 'reliable',
                        msgdef=schema.data.decode() if schema.encoding == 'ros2msg' else None,
                        type_hash=meta.get('topic_type_hash') or None,
                    )
                    channels[rec.id] = rec.topic
                elif kind == 'message' and rec.channel_id in channels:
                    writer.write(channels[rec.channel_id], rec.log_time, bytes(rec.data))
    return out_dir
