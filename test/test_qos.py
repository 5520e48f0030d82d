"""The QoS kinds (``tva_ros.core.qos``) are the one table: the rclpy profiles of the nodes and
the recorder and the rosbags ``Qos`` written into bags say the same for every kind."""
import pytest
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy, qos_profile_sensor_data

from tva_ros.bags import QOS_KINDS as BAG_QOS
from tva_ros.bags import qos_yaml
from tva_ros.core.errors import ParameterError
from tva_ros.core.qos import QOS_KINDS
from tva_ros.ros import topics
from tva_ros.ros.recording import RECORDER_DEPTH, subscription_qos


@pytest.mark.parametrize('name', sorted(QOS_KINDS))
def test_rclpy_and_bag_profiles_agree(name):
    node, bag = topics.qos_profile(name), BAG_QOS[name]
    assert node.history == HistoryPolicy.KEEP_LAST and bag.history.name == 'KEEP_LAST'
    assert node.reliability.name == bag.reliability.name
    assert node.durability.name == bag.durability.name
    assert node.depth == bag.depth
    text = qos_yaml(name)          # what a bag's metadata.yaml records
    assert f'depth: {bag.depth}' in text and f'reliability: {bag.reliability.name.lower()}' in text


def test_kinds_mean_what_the_contract_says():
    assert topics.qos_profile('sensor') == qos_profile_sensor_data
    assert topics.qos_profile('reliable').reliability == ReliabilityPolicy.RELIABLE
    latched = topics.qos_profile('latched', depth=500)         # a latched depth is not overridden
    assert (latched.durability, latched.depth) == (DurabilityPolicy.TRANSIENT_LOCAL, 1)
    for name in ('sensor', 'reliable'):                       # a deep reader queue, same policies
        deep, base = subscription_qos(name), topics.qos_profile(name)
        assert deep.depth == RECORDER_DEPTH != base.depth
        assert (deep.reliability, deep.durability) == (base.reliability, base.durability)
    assert subscription_qos('latched') == topics.qos_profile('latched')
    with pytest.raises(ParameterError, match="unknown QoS kind 'fast'.*sensor, reliable, latched"):
        topics.qos_profile('fast')
