"""The recorder node with sim time: log times are the /clock stamps, and ``max_duration_s`` splits
the bag on that clock (one file per stretch, each no longer than the limit)."""
from __future__ import annotations

import threading
import time

import pytest

pytest.importorskip('rclpy')

from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from tva_ros.bags import open_bag  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402

SPLIT_S = 2.0
STEP_S = 0.1          # sim time per message
N = 55                # 5.5 s of sim time: three files of 2 s and a last of 1.5 s


def test_sim_time_stamps_and_duration_split(rclpy_context, tmp_path):
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from tva_ros.ros.nodes.recorder import RecorderNode
    out = tmp_path / 'bag'
    rec = RecorderNode(context=rclpy_context, parameter_overrides=[
        Parameter('record_dir', value=str(out)), Parameter('max_duration_s', value=SPLIT_S),
        Parameter('use_sim_time', value=True), Parameter('fsync', value=False)])
    feeder = Node('feeder', context=rclpy_context)
    clock = feeder.create_publisher(Clock, T.CLOCK.name, T.qos_profile(T.CLOCK.qos))
    speed = feeder.create_publisher(Float64, T.SCALAR_SPEED.name, T.qos_profile(T.SCALAR_SPEED.qos))
    ex = MultiThreadedExecutor(num_threads=2, context=rclpy_context)
    ex.add_node(rec)
    ex.add_node(feeder)
    stop, errors = threading.Event(), []

    def spin():
        while not stop.is_set():
            try:
                ex.spin_once(timeout_sec=0.02)
            except Exception as exc:       # noqa: BLE001 - re-raised below
                errors.append(exc)
    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    sim0_ns = 100 * 10**9                   # engine time 100 s: far below any wall-clock epoch stamp
    sent = []
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not (speed.get_subscription_count() and clock.get_subscription_count()):
            time.sleep(0.05)
        time.sleep(0.3)
        for i in range(N):
            t_ns = sim0_ns + int(i * STEP_S * 1e9)
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(t_ns, 10**9)
            clock.publish(msg)
            time.sleep(0.03)                 # the recorder's clock has taken the new time
            speed.publish(Float64(data=float(i)))
            sent.append(t_ns)
            time.sleep(0.01)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and rec.recorder.message_counts[T.SCALAR_SPEED.name] < N:
            time.sleep(0.05)
    finally:
        stop.set()
        thread.join(timeout=5)
        rec.close()
        rec.destroy_node()
        feeder.destroy_node()
    assert not errors, errors
    with open_bag(out) as bag:
        rows = [(t, bag.deserialize(raw, mt).data) for _, t, mt, raw in bag.messages([T.SCALAR_SPEED.name])]
    assert [v for _, v in rows] == [float(i) for i in range(N)]
    stamps = [t for t, _ in rows]
    # the /clock time when the recorder took the message (not wall time): at or after its publication,
    # a little later when the recorder was busy (opening the next file)
    for t, t_sent in zip(stamps, sent):
        assert t_sent <= t <= t_sent + 10**9, (t, t_sent)
    assert stamps == sorted(stamps) and stamps[-1] < 10**12          # sim time, far from epoch stamps
    files = sorted(out.glob('*.mcap'))
    assert len(files) == 3 or len(files) == 4, files          # 5.5 s at 2 s per file
    per_file = []
    for f in files:
        with open_bag(f) as part:
            ts = [t for _, t, _, _ in part.messages([T.SCALAR_SPEED.name])]
        if ts:
            per_file.append((min(ts), max(ts)))
    assert all(hi - lo < SPLIT_S * 1e9 for lo, hi in per_file), per_file
    assert len(per_file) >= 3
