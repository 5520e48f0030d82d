"""What the bag writer, reader and recovery share: QoS kinds, BagError, typestore helpers.

Package overview (see ``tva_ros.bags``):

Bags are rosbag2-compatible directories (metadata.yaml version 9, as in Jazzy)
holding MCAP files with zstd chunk compression, named like rosbag2 names its
splits: ``<dir>/<dir-name>_0.mcap``, ``<dir-name>_1.mcap``, ...  Messages are
stored as the serialized CDR bytes received from DDS, never re-encoded, each with its log
time (arrival) and publish time (the publisher's source timestamp, as rosbag2 records it);
``order.PublicationOrder`` reads them back in publication order.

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
import warnings
from collections.abc import Iterable
from pathlib import Path

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore
from ruamel.yaml import YAML

from tva_ros.core.errors import TvaError
from tva_ros.core.qos import QOS_KINDS as CONTRACT_QOS
from tva_ros.core.qos import QosKind

#: rmw "infinite" duration as rosbag2 Jazzy writes it (sec, nsec).
_INFINITE = QosTime(9223372036, 854775807)


def _qos(kind: QosKind) -> Qos:
    """The rosbags Qos of a kind of the topic contract, as rosbag2 records a publisher's."""
    return Qos(
        QosHistory.KEEP_LAST, kind.depth, QosReliability[kind.reliability.upper()],
        QosDurability[kind.durability.upper()], _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC, _INFINITE, False,
    )


#: Publisher QoS kinds used in tva_ros (``tva_ros.core.qos``), as recorded in offered_qos_profiles.
QOS_KINDS: dict[str, Qos] = {name: _qos(kind) for name, kind in CONTRACT_QOS.items()}

#: Default longest time (wall seconds) a written message stays in memory before it is on disk.
FLUSH_PERIOD_S = 0.5

_STREAM_WARNING = 'truncated MCAP: read by streaming the complete records only'


class BagError(TvaError, ValueError):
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


def typestore() -> Typestore:
    """A new rosbags typestore of the ROS distribution the bags are written for (ROS 2 Jazzy).

    The one place that names the distribution. New for each bag: a reader or writer registers
    the message definitions of its bag's unknown types into its own store.
    """
    return get_typestore(Stores.ROS2_JAZZY)


def _register_msgdef(store: Typestore, msgtype: str, msgdef: str, fmt: str = 'ros2msg') -> None:
    """Add the types of a bag's message definition to a typestore, if missing."""
    if msgtype in store.fielddefs or not msgdef or fmt != 'ros2msg':
        return
    try:
        store.register(get_types_from_msg(msgdef, msgtype))
    except Exception as exc:  # noqa: BLE001 - unknown type stays undecodable, not fatal
        warnings.warn(f'cannot parse message definition of {msgtype}: {exc}', stacklevel=3)


