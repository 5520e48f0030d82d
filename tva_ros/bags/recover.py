"""Recovery of a bag cut short (see tva_ros.bags)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from tva_ros.bags.common import BagError
from tva_ros.bags.reader import (
    _check_mcap_magic,
    _NoRecords,
    _split_index,
    _stream_mcap,
)
from tva_ros.bags.writer import BagWriter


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
                    writer.write(channels[rec.channel_id], rec.log_time, bytes(rec.data), rec.publish_time)
    return out_dir
