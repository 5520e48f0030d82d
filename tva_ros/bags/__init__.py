"""Bag recording and reading for tva_ros, pure Python over ``rosbags`` (no rclpy).

- ``writer``: ``BagWriter``, rosbag2-compatible MCAP bags of raw CDR messages, crash-safe;
- ``reader``: ``open_bag`` / ``BagReader``, MCAP or sqlite3 bags, truncated MCAP streamed;
- ``order``: ``PublicationOrder``, messages of several topics back in publication order (bounded);
- ``recover``: ``recover_bag``, a complete bag rebuilt from a file cut short;
- ``common``: QoS kinds, ``BagError``, the typestore.
"""
from tva_ros.bags.common import (
           FLUSH_PERIOD_S,
           QOS_KINDS,
           BagError,
           qos_profiles,
           qos_yaml,
)
from tva_ros.bags.order import REORDER_WINDOW_S, PublicationOrder
from tva_ros.bags.reader import BagReader, open_bag
from tva_ros.bags.recover import recover_bag
from tva_ros.bags.writer import BagClaimError, BagExistsError, BagWriter, RowRecords

__all__ = ['BagClaimError', 'BagError', 'BagExistsError', 'BagReader', 'BagWriter', 'FLUSH_PERIOD_S', 'PublicationOrder', 'QOS_KINDS',
           'REORDER_WINDOW_S', 'RowRecords', 'open_bag', 'qos_profiles',
           'qos_yaml', 'recover_bag']
