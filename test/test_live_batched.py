"""The solver's spin (``tva_ros.ros.nodes._run.BatchedInputs``) over real DDS, in-process.

1. A backlog on three input topics is handed to the callbacks in publication order, in fewer
   wake-ups than messages; rclpy's executor inside it never takes those inputs.
2. Timers still run while input keeps coming; with ``use_sim_time`` the node's clock, at each
   message, is the /clock published before it (/clock is taken with the inputs).
3. The solver node spun this way solves and rejects exactly what a node fed the same messages
   one at a time, in publication order, does (bad speed, speed glitch, duplicate, a backlog).
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

pytest.importorskip('rclpy')

from rclpy.node import Node  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402

from graph_support import recording_solver, wait_matched  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.messages import pressure_message  # noqa: E402
from tva_ros.ros.nodes._run import BatchedInputs  # noqa: E402

DEEP = T.qos_profile('reliable', depth=500)


def spin_until(loop: BatchedInputs, cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f'timed out waiting for {what}')
        loop.spin_once(timeout_sec=0.05)


def test_a_backlog_arrives_in_publication_order_in_few_wake_ups(rclpy_context):
    sink = Node('batched_sink', context=rclpy_context)
    source = Node('batched_source', context=rclpy_context)
    got: list[tuple[str, float]] = []
    topics = ('/batched_test/speed', '/batched_test/encoder', '/batched_test/pressure')
    kinds = (Float64, Float64MultiArray, Float64MultiArray)
    subs = [sink.create_subscription(kind, name, lambda m, info, name=name: got.append(
        (name, m.data if isinstance(m, Float64) else m.data[0])), DEEP) for name, kind in zip(topics, kinds)]
    pubs = [source.create_publisher(kind, name, DEEP) for name, kind in zip(topics, kinds)]
    loop = BatchedInputs(context=rclpy_context)
    loop.add_node(sink)
    try:
        wait_matched(pubs)
        sent = []
        rng = np.random.default_rng(3)
        for cycle in range(40):          # each cycle: speed, an encoder most of the time, pressure
            for k in (0, 1, 2):
                if k == 1 and rng.random() < 0.3:
                    continue
                value = float(cycle * 10 + k)
                pubs[k].publish(Float64(data=value) if k == 0 else Float64MultiArray(data=[value]))
                sent.append((topics[k], value))
        # rclpy's executor inside the loop leaves the inputs alone: nothing is taken by it
        for _ in range(3):
            loop.executor.spin_once(timeout_sec=0.05)
        assert got == []
        spin_until(loop, lambda: len(got) >= len(sent), 20.0, f'{len(sent)} messages')
        assert got == sent
        assert loop.taken == len(sent)
        assert loop.wake_ups < len(sent), (loop.wake_ups, len(sent))   # taken in batches
    finally:
        loop.shutdown()
        sink.destroy_node()
        source.destroy_node()


def test_timers_run_while_input_keeps_coming(rclpy_context):
    sink = Node('batched_timer_sink', context=rclpy_context)
    source = Node('batched_timer_source', context=rclpy_context)
    got, fired = [], []
    sink.create_subscription(Float64, '/batched_test/flood', lambda m, info: got.append(m.data), DEEP)
    sink.create_timer(0.02, lambda: fired.append(time.monotonic()))
    pub = source.create_publisher(Float64, '/batched_test/flood', DEEP)
    loop = BatchedInputs(service_period_s=0.01, context=rclpy_context)
    loop.add_node(sink)
    try:
        wait_matched([pub])
        deadline = time.monotonic() + 30.0
        while len(fired) < 3:            # a message before every wake-up: the inputs never go quiet
            assert time.monotonic() < deadline, 'the timer never fired while input kept coming'
            pub.publish(Float64(data=float(len(got))))
            loop.spin_once(timeout_sec=0.05)
        assert len(got) >= 3
    finally:
        loop.shutdown()
        sink.destroy_node()
        source.destroy_node()


def test_sim_time_is_the_clock_published_before_each_message(rclpy_context):
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    sink = Node('batched_clock_sink', context=rclpy_context,
                parameter_overrides=[Parameter('use_sim_time', value=True)])
    source = Node('batched_clock_source', context=rclpy_context)
    seen = []
    sink.create_subscription(Float64, '/batched_test/timed',
                             lambda m, info: seen.append((m.data, sink.get_clock().now().nanoseconds)), DEEP)
    pub_clock = source.create_publisher(Clock, '/clock', T.qos_profile(T.CLOCK.qos))
    pub = source.create_publisher(Float64, '/batched_test/timed', DEEP)
    loop = BatchedInputs(context=rclpy_context)
    loop.add_node(sink)
    try:
        wait_matched([pub_clock, pub])
        for i in range(1, 21):           # 0.25 s of sim time per message, far more than the wall time
            clock = Clock()
            clock.clock.sec, clock.clock.nanosec = divmod(i * 250_000_000, 1_000_000_000)
            pub_clock.publish(clock)
            pub.publish(Float64(data=float(i)))
            spin_until(loop, lambda: len(seen) >= i, 20.0, f'message {i}')
        assert seen == [(float(i), i * 250_000_000) for i in range(1, 21)]
    finally:
        loop.shutdown()
        sink.destroy_node()
        source.destroy_node()


def _cycles():
    """(speed, pressure message) per cycle: a NaN speed, a one-message speed glitch, a duplicate."""
    trace = DigitisedPressure().traces_bar(1800.0, 1.0, 360)
    out = []
    for i in range(30):
        speed = 1800.0 + 0.5 * i
        if i == 5:
            speed = math.nan                 # 'speed', then its pressure 'no_speed'
        if i == 12:
            speed = 2600.0                   # 'speed_jump' (a glitch), its pressure 'no_speed'
        p = np.repeat(trace[None, :], 6, axis=0) * (1.0 + 1e-4 * i)
        out.append((speed, pressure_message(p)))
    out.insert(21, (None, out[20][1]))       # the pressure of cycle 20 again, no new speed: 'duplicate'
    return out


def test_solver_spun_in_batches_solves_and_rejects_as_one_message_at_a_time(rclpy_context):
    source = Node('batched_engine', context=rclpy_context)
    pub_speed = source.create_publisher(Float64, T.SPEED.name, T.qos_profile(T.SPEED.qos))
    pub_p = source.create_publisher(Float64MultiArray, T.PRESSURE.name, T.qos_profile(T.PRESSURE.qos))
    with recording_solver(rclpy_context) as live, recording_solver(rclpy_context) as ref:
        calls = []                           # what the batched node's callbacks got, in order
        for sub in live.input_subscriptions:
            cb = sub.callback
            sub.callback = lambda m, info, cb=cb, name=sub.topic_name: (calls.append((name, m, info)), cb(m, info))
        loop = BatchedInputs(context=rclpy_context)
        loop.add_node(live)
        try:
            wait_matched([pub_speed, pub_p])
            cycles = _cycles()
            for speed, msg in cycles:        # a backlog: all published before the node spins
                if speed is not None:
                    pub_speed.publish(Float64(data=speed))
                pub_p.publish(msg)
            n_messages = sum(1 + (s is not None) for s, _ in cycles)
            spin_until(loop, lambda: live.progress() + sum(live.lost.values()) >= n_messages, 30.0,
                       f'{n_messages} input messages handled')
        finally:
            loop.shutdown()
        assert not live.lost, f'best effort in-process lost {dict(live.lost)}: no reference'
        # in publication order: speeds and pressures interleaved as published
        order = [(name, m.data if name == T.SPEED.name else m.data[100]) for name, m, _ in calls]
        published = []
        for s, m in cycles:
            if s is not None:
                published.append((T.SPEED.name, s))
            published.append((T.PRESSURE.name, m.data[100]))
        assert [(n, v if not (isinstance(v, float) and math.isnan(v)) else 'nan') for n, v in order] == \
            [(n, v if not (isinstance(v, float) and math.isnan(v)) else 'nan') for n, v in published]
        # the reference: the same messages and infos, one callback at a time
        for name, m, info in calls:
            (ref._on_speed if name == T.SPEED.name else ref._on_pressure)(m, info)
        assert live.solved == ref.solved and len(live.solved) == 30 - 2
        assert dict(live.rejected) == dict(ref.rejected) == {'speed': 1, 'speed_jump': 1, 'no_speed': 2,
                                                              'duplicate': 1}
    source.destroy_node()
