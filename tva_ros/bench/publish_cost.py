"""The floor of a live node on this machine: CPU per publication and per wake-up, no tva_ros code.

Publishes a 7-value JointState (the size of ``/tva/summary``) with the summary's QoS, back to
back and paced at ``rate_hz`` (a sleep between publications, as a node between cycles), first
with no subscriber, then with one in another process (this module, ``--subscribe``), and a
plain Python sleep loop for the cost of a wake-up alone. CPU is the publishing process's (all
its threads, DDS included). Nothing is asserted: the numbers are for the reader (README, live
headroom). Run: ``python -m tva_ros.bench.publish_cost [--count N] [--rate-hz R]``; the
transports can be compared through Fast DDS's own variables (``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``
or ``SHM``, ``RMW_FASTRTPS_PUBLICATION_MODE=ASYNCHRONOUS``).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

NAMES = ['speed_rpm', 'front_end_torque_Nm', 'rear_end_torque_Nm', 'damper_power_W', 'pulley_max_order',
         'pulley_max_amplitude_deg', 'solve_time_ms']


def _sleep_loop_cpu_us(count: int, rate_hz: float) -> float:
    c0 = time.process_time()
    for _ in range(count):
        time.sleep(1.0 / rate_hz)
    return (time.process_time() - c0) / count * 1e6


def _publish(count: int, rate_hz: float, subscribers: int) -> list[tuple[str, float]]:
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from tva_ros.ros import topics as T
    rclpy.init()
    node = Node('tva_bench_publish_cost')
    pub = node.create_publisher(JointState, T.SUMMARY.name, T.qos_profile(T.SUMMARY.qos))
    msg = JointState(name=NAMES, position=[1.0] * len(NAMES))
    deadline = time.monotonic() + 30.0
    while pub.get_subscription_count() < subscribers:
        if time.monotonic() > deadline:
            raise RuntimeError(f'the subscriber did not match within 30 s ({pub.get_subscription_count()} matched)')
        time.sleep(0.05)
    time.sleep(0.5)                    # the reader matches the writer a moment after the writer matched it
    rows = []
    try:
        for paced in (False, True):
            c0 = time.process_time()
            for _ in range(count):
                pub.publish(msg)
                if paced:
                    time.sleep(1.0 / rate_hz)
            rows.append((f'{"paced at %g Hz" % rate_hz if paced else "back to back"}, {subscribers} subscriber(s)',
                         (time.process_time() - c0) / count * 1e6))
    finally:
        node.destroy_node()
        rclpy.shutdown()
    return rows


def _subscribe(seconds: float) -> None:
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from tva_ros.ros import topics as T
    rclpy.init()
    node = Node('tva_bench_publish_cost_sub')
    node.create_subscription(JointState, T.SUMMARY.name, lambda m: None, T.qos_profile(T.SUMMARY.qos, depth=1000))
    from rclpy.executors import ExternalShutdownException
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
    except (ExternalShutdownException, KeyboardInterrupt):
        return                          # terminated by the publishing side: done
    node.destroy_node()
    rclpy.try_shutdown()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--count', type=int, default=2000, help='publications per figure (default 2000)')
    ap.add_argument('--rate-hz', type=float, default=2000.0, help='pacing of the paced figures (default 2000)')
    ap.add_argument('--subscribe', type=float, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.subscribe is not None:
        _subscribe(a.subscribe)
        return 0
    os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 50))
    print(f'load average {os.getloadavg()[0]:.2f}; CPU per publication of a {len(NAMES)}-value JointState '
          f'(the publishing process, DDS threads included):')
    rows = [('a plain Python sleep loop (the wake-up alone)', _sleep_loop_cpu_us(a.count, a.rate_hz))]
    rows += _publish(a.count, a.rate_hz, 0)
    sub = subprocess.Popen([sys.executable, '-m', 'tva_ros.bench.publish_cost', '--subscribe',
                            str(30.0 + 2 * a.count / a.rate_hz)], env=dict(os.environ))
    try:
        rows += _publish(a.count, a.rate_hz, 1)
    finally:
        sub.terminate()
        sub.wait(timeout=10)
    for what, us in rows:
        print(f'  {what:<48} {us:8.1f} us')
    return 0


if __name__ == '__main__':
    sys.exit(main())
