"""Record topics of a running node into a bag (rclpy side of ``tva_ros.bags``).

Subscriptions are raw (``raw=True``): the serialized CDR bytes go to the bag
unchanged, stamped with the node clock when they arrive (MCAP log time; sim time during
replay) and with the publisher's DDS source timestamp (MCAP publish time, as rosbag2 records
it: the wall clock of the publishing process). Each topic has its own DDS reader, so across
topics the arrival order is not the publication order; ``tva analyze`` and ``tva replay``
restore the latter from the publish times (``tva_ros.bags.order``).  Write
failures never escape a callback; they are kept in ``error``/``write_errors``
so the owning node can report them in its diagnostics.

Crash safety: a wall-clock timer (steady time, not the node clock: it runs with sim time
and while nothing arrives) calls ``BagWriter.flush_due`` every quarter ``flush_period_s``,
so a message stays in memory at most about 1.25 x ``flush_period_s`` before it is in the
file (in the OS page cache: it survives kill -9 of the recording process).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile

from tva_ros.bags import FLUSH_PERIOD_S, BagClaimError, BagExistsError, BagWriter
from tva_ros.ros.topics import qos_profile

__all__ = ['TopicRecorder', 'subscription_qos', 'msgtype_name']


RECORDER_DEPTH = 1000    # deep reader queues: a busy moment of the owner must not drop messages


def subscription_qos(kind: str, depth: int = RECORDER_DEPTH) -> QoSProfile:
    """QoS a recorder subscribes with, matching a publisher of QoS ``kind`` (a deep queue)."""
    return qos_profile(kind, depth)


def msgtype_name(msg_class: type) -> str:
    """'std_msgs/msg/Float64' for rclpy's ``std_msgs.msg.Float64``."""
    pkg, kind = msg_class.__module__.split('.')[:2]
    return f'{pkg}/{kind}/{msg_class.__name__}'


class TopicRecorder:
    """Subscribe raw to ``topics`` ({topic: (msg_class, qos_kind)}) and write them to a bag.

    ``split_opts`` go to BagWriter (``max_bag_size_bytes``, ``max_bag_duration_s``, ``fsync``);
    ``flush_period_s`` (wall s, 0/None = off) bounds what a crash can lose, see the module doc.
    If the bag cannot be created or a write fails (full disk), subscriptions still run
    and every message counts as a write error; ``error`` holds the first reason.
    """

    def __init__(
        self,
        node: Node,
        out_dir: Path | str,
        topics: Mapping[str, tuple[type, str]],
        *,
        flush_period_s: float | None = FLUSH_PERIOD_S,
        **split_opts: Any,
    ) -> None:
        self.node = node
        self.out_dir = Path(out_dir)
        self.message_counts: dict[str, int] = dict.fromkeys(topics, 0)
        self.write_errors = 0
        self.error: str | None = None
        self.close_error: str | None = None
        self._lock = threading.Lock()
        self._closed = False
        self.writer: BagWriter | None = None
        try:
            self.writer = BagWriter(self.out_dir, flush_period_s=flush_period_s, **split_opts)
            for topic, (msg_class, kind) in topics.items():
                self.writer.add_topic(topic, msgtype_name(msg_class), kind)
            self.writer.flush()  # schemas and channels on disk: a bag killed now still opens
        except (BagClaimError, BagExistsError):
            raise                 # another recorder has this directory: the caller fails loudly
        except Exception as exc:  # noqa: BLE001 - reported, not raised
            self._fail(str(exc) if 'cannot create bag' in str(exc) else f'cannot create bag {self.out_dir}: {exc}')
        # own callback group: with a multi-threaded executor the owner's slow callbacks
        # (the monitor's prediction) do not hold up recording
        self.callback_group = MutuallyExclusiveCallbackGroup()
        self._subscriptions = [
            node.create_subscription(
                msg_class, topic, self._callback(topic), subscription_qos(kind), raw=True,
                callback_group=self.callback_group,
            )
            for topic, (msg_class, kind) in topics.items()
        ]
        self.flush_timer = None
        if flush_period_s:
            self.flush_timer = node.create_timer(
                max(0.01, flush_period_s / 4), self.flush_due, callback_group=self.callback_group,
                clock=Clock(clock_type=ClockType.STEADY_TIME),
            )

    def _fail(self, message: str) -> None:
        if self.error is None:
            self.error = message
        self.node.get_logger().error(message, throttle_duration_sec=5.0)

    def flush_due(self) -> None:
        """Timer callback: close the pending chunk once it is flush_period_s old."""
        with self._lock:
            if self._closed or self.writer is None or self.writer.failed:
                return
            try:
                self.writer.flush_due()
            except Exception as exc:  # noqa: BLE001 - disk full etc.: keep the node alive
                self._fail(f'bag flush to {self.out_dir} failed: {exc}')

    def _callback(self, topic: str):  # noqa: ANN202 - rclpy callback
        def on_message(rawdata: bytes, info: Mapping[str, Any]) -> None:
            stamp = self.node.get_clock().now().nanoseconds
            published = info.get('source_timestamp') or None    # 0: the middleware gave none
            with self._lock:
                if self._closed:
                    return
                if self.writer is None:
                    self.write_errors += 1
                    return
                try:
                    self.writer.write(topic, stamp, rawdata, published)
                except Exception as exc:  # noqa: BLE001 - disk full etc.: keep the node alive
                    self.write_errors += 1
                    self._fail(f'bag write to {self.out_dir} failed on {topic}: {exc}')
                else:
                    self.message_counts[topic] += 1
        return on_message

    @property
    def readable_messages(self) -> int:
        """Messages a reader gets back from the bag (metadata.yaml): after a failed write, fewer
        than ``message_counts`` (taken), since the failed file's messages are not listed."""
        return sum(self.writer.message_counts.values()) if self.writer is not None else 0

    def count_readable(self) -> int:
        """Messages a reader gets back from the bag now, counted by reading it (after an error:
        the complete splits plus the complete chunks of the failed file, as ``open_bag`` streams it)."""
        import warnings

        from tva_ros.bags import open_bag
        try:
            with warnings.catch_warnings():
                warnings.simplefilter('ignore')     # 'truncated MCAP': expected after a failed write
                with open_bag(self.out_dir) as bag:
                    return sum(1 for _ in bag.messages())
        except Exception:  # noqa: BLE001 - nothing readable at all
            return 0

    @property
    def paths(self) -> list[Path]:
        """Bag files written so far."""
        return list(self.writer.paths) if self.writer else []

    def close(self) -> None:
        """Stop recording, destroy the subscriptions and finish the bag (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            for sub in self._subscriptions:
                self.node.destroy_subscription(sub)
            self._subscriptions = []
            if self.flush_timer is not None:
                self.node.destroy_timer(self.flush_timer)
                self.flush_timer = None
            if self.writer is not None:
                try:
                    self.writer.close()
                except Exception as exc:  # noqa: BLE001
                    message = f'closing bag {self.out_dir} failed: {exc}'
                    if self.error is None:
                        self.error = message
                    self.close_error = message
                    self.node.get_logger().error(message)     # not throttled: the last word of the bag
