"""The test helpers do not hide a broken callback: its exception fails the test."""
from __future__ import annotations

import time

import pytest

pytest.importorskip('rclpy')

from std_msgs.msg import Float64  # noqa: E402

from graph_support import NodeGraph, SpinningNode  # noqa: E402


def test_callback_exception_fails_the_test():
    node = SpinningNode('tva_broken_probe')
    node.node.create_subscription(Float64, '/tva_test/broken', lambda m: 1 / 0, 10)
    pub = node.node.create_publisher(Float64, '/tva_test/broken', 10)
    try:
        with pytest.raises(AssertionError, match='ZeroDivisionError'):
            NodeGraph().wait(lambda: pub.publish(Float64(data=1.0)) and False, 10.0, 'never')
    finally:
        with pytest.raises(AssertionError, match=r'exception\(s\) in callbacks of tva_broken_probe'):
            node.close()


def test_clean_node_closes_quietly():
    node = SpinningNode('tva_clean_probe')
    time.sleep(0.2)
    node.close()
    assert node.errors == []
