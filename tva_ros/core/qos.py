"""The QoS kinds of the topic contract as plain data: the one table, no ROS import.

Every topic of ``tva_ros.ros.topics`` has one kind. Both sides read this table: the rclpy
profiles of the nodes (``tva_ros.ros.topics.qos_profile``) and the rosbags ``Qos`` recorded in
a bag's ``offered_qos_profiles`` (``tva_ros.bags.common.QOS_KINDS``), so they cannot drift.
History is always keep-last.
"""
from __future__ import annotations

from dataclasses import dataclass

from tva_ros.core.errors import ParameterError


@dataclass(frozen=True)
class QosKind:
    reliability: str       # 'best_effort' | 'reliable'
    durability: str        # 'volatile' | 'transient_local'
    depth: int             # keep-last history depth
    label: str = ''        # a usual name of the kind, for the topic table

    @property
    def latched(self) -> bool:
        """Transient local: a late subscriber gets the last ``depth`` messages."""
        return self.durability == 'transient_local'

    def history_depth(self, depth: int | None = None) -> int:
        """The kind's depth, or ``depth`` (a deeper queue for a reader that must not drop).

        A latched kind keeps its own: its depth is how many past messages a late subscriber gets.
        """
        return self.depth if depth is None or self.latched else int(depth)

    @property
    def text(self) -> str:
        """'best effort, volatile, depth 5' (with the label in front, if any)."""
        text = f"{self.reliability.replace('_', ' ')}, {self.durability.replace('_', ' ')}, depth {self.depth}"
        return f'{self.label} ({text})' if self.label else text


QOS_KINDS: dict[str, QosKind] = {
    # as rclpy's qos_profile_sensor_data
    'sensor': QosKind('best_effort', 'volatile', 5, label='sensor data'),
    'reliable': QosKind('reliable', 'volatile', 10),
    # latched alarms and configuration-dependent outputs: late subscribers get the last message
    'latched': QosKind('reliable', 'transient_local', 1),
}


#: History depth (cycles) of the live solver's input readers, above the kind's own: a burst of 200
#: cycles after a busy moment is caught up, and the longest coalescing of its wake-ups (100 ms,
#: ``min_wake_interval_ms``) holds at most 128 cycles at 60x the nominal rate of 2550 r/min.
INPUT_READER_DEPTH = 500
#: History depth of the live solver's per-cycle output writers (reliable kinds; a latched kind keeps
#: its own): a coalesced wake-up publishes what it took back to back, up to INPUT_READER_DEPTH cycles,
#: and a reliable keep-last writer must still hold a sample that a reader has not acknowledged yet
#: (at the kind's depth of 10, 40x nominal lost cycles with 20 ms batches).
OUTPUT_WRITER_DEPTH = INPUT_READER_DEPTH


#: Input bytes a reader may leave untaken while the live solver coalesces its wake-ups. Fast DDS's
#: shared-memory transport keeps a sample in the publisher's segment (512 KB per participant by
#: default) until the reader has taken it; a full segment loses samples (at 30x to 60x nominal
#: with 20 ms holds of 6 x 720 pressures, none with an 8 MB segment). The solver shortens a hold
#: so that, at the rate the cycles come, at most this much of them queues: half the segment.
HELD_INPUT_BYTES = 256 * 1024


def qos_kind(name: str) -> QosKind:
    """The kind called ``name``; a ParameterError naming the known kinds otherwise."""
    try:
        return QOS_KINDS[name]
    except KeyError:
        raise ParameterError(f'unknown QoS kind {name!r}: expected one of {", ".join(QOS_KINDS)}') from None
