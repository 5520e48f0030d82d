"""Coalesced wake-ups of the solver (``min_wake_interval_ms``; ``BatchedInputs``) over real DDS, in-process.

1. With the coalescing on and cycles published faster than the interval, every cycle is solved
   once, in publication order, none dropped, in batches of several cycles; its results (the
   core's and the condition pipeline's checks, the order amplitudes) are those of a node fed
   the same messages one at a time (no deferral, no batch).
2. At 0 (the behaviour without coalescing) the spin never holds.
3. The interval is validated: negative, NaN or beyond the maximum is a clear error naming it.
4. With ``use_sim_time``, each cycle of a batch is timed with the /clock published before it.
5. The input reader depth holds the longest interval at 60x nominal.
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

pytest.importorskip('rclpy')

from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402

from tva_ros.core.pressure import DigitisedPressure  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.messages import pressure_message  # noqa: E402
from tva_ros.ros.nodes._run import MAX_WAKE_INTERVAL_S, BatchedInputs, check_wake_interval_s  # noqa: E402

from graph_support import wait_matched  # noqa: E402

N_CYCLES = 120
PACE_S = 0.002           # a cycle every 2 ms: ten per 20 ms interval (a slow machine batches more, not fewer)


def recording(node) -> list:
    """What the node publishes per cycle: speed, order amplitudes, every check's value."""
    out = []
    publish = node.publish_results

    def record(r, ms):
        out.append((float(r.speed_rpm[0]), r.amplitude_deg[0].copy(), {c.name: float(c.value[0]) for c in r.checks}))
        publish(r, ms)
    node.publish_results = record
    return out


def drive(context, loop: BatchedInputs, node, cycles, before_cycle=None) -> None:
    """Publish ``cycles`` (speed, pressure message) from a thread, PACE_S apart, while ``loop`` spins
    in this thread until the node has handled them all (or DDS reported some lost);
    ``before_cycle(i)`` is called before cycle i's messages are published."""
    source = Node('coalescing_engine', context=context)
    pub_speed = source.create_publisher(Float64, T.SPEED.name, T.qos_profile(T.SPEED.qos))
    pub_p = source.create_publisher(Float64MultiArray, T.PRESSURE.name, T.qos_profile(T.PRESSURE.qos))
    try:
        wait_matched([pub_speed, pub_p])

        def publish():
            t_next = time.perf_counter()
            for i, (speed, msg) in enumerate(cycles):
                if before_cycle is not None:
                    before_cycle(i)
                pub_speed.publish(Float64(data=speed))
                pub_p.publish(msg)
                t_next += PACE_S
                time.sleep(max(0.0, t_next - time.perf_counter()))
        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        deadline = time.monotonic() + 60.0
        while node.progress() + sum(node.lost.values()) < 2 * len(cycles):
            if time.monotonic() > deadline:
                raise AssertionError(f'timed out: {node.progress()} of {2 * len(cycles)} input messages handled')
            loop.spin_once(timeout_sec=0.05)
        thread.join(timeout=10)
    finally:
        source.destroy_node()


def _cycles():
    """Deterministic cycles: slowly rising speed, the load and cylinder 3 varying from cycle to cycle."""
    trace = DigitisedPressure().traces_bar(1800.0, 1.0, 360)
    rng = np.random.default_rng(11)
    out = []
    for i in range(N_CYCLES):
        p = np.repeat(trace[None, :], 6, axis=0) * (1.0 + 0.02 * rng.standard_normal())
        p[2] *= 0.6 if i % 17 == 5 else 1.0        # a weak cylinder now and then (misfire detector)
        out.append((1800.0 + 0.5 * i, pressure_message(p)))
    return out


def _solver(context, interval_ms: float):
    from tva_ros.ros.nodes.solver import SolverNode
    return SolverNode(context=context, parameter_overrides=[Parameter('min_wake_interval_ms', value=interval_ms)])


def test_coalesced_cycles_are_solved_once_in_order_as_one_at_a_time(rclpy_context):
    cycles = _cycles()
    live = _solver(rclpy_context, 20.0)
    ref = _solver(rclpy_context, 0.0)
    try:
        assert live.min_wake_interval_s == pytest.approx(0.02)
        got, want = recording(live), recording(ref)
        calls = []                           # what the live node's callbacks got, in order
        for sub in live.input_subscriptions:
            cb = sub.callback
            sub.callback = lambda m, info, cb=cb, name=sub.topic_name: (calls.append((name, m, info)), cb(m, info))
        batches = []
        flush = live.flush_inputs
        live.flush_inputs = lambda: batches.append(flush()) or batches[-1]
        loop = BatchedInputs(context=rclpy_context, min_wake_interval_s=live.min_wake_interval_s)
        loop.add_node(live)
        assert live.deferring and not ref.deferring
        try:
            drive(rclpy_context, loop, live, cycles)
        finally:
            loop.shutdown()
        assert not live.lost, f'DDS lost {dict(live.lost)} at a rate the queue depth covers'
        assert live.processed == N_CYCLES and not live.rejected, dict(live.rejected)
        assert [g[0] for g in got] == [s for s, _ in cycles]          # each once, in publication order
        assert loop.held > 0 and max(batches) > 1, (loop.held, batches)  # coalesced: batches of cycles
        assert sum(batches) == N_CYCLES
        # the reference: the same messages and infos, one callback (and one solve) at a time
        for name, m, info in calls:
            (ref._on_speed if name == T.SPEED.name else ref._on_pressure)(m, info)
        assert ref.processed == N_CYCLES and [w[0] for w in want] == [g[0] for g in got]
        for (_, amp_live, checks_live), (speed, amp_ref, checks_ref) in zip(got, want):
            np.testing.assert_allclose(amp_live, amp_ref, rtol=1e-9, atol=1e-12, err_msg=f'{speed} r/min')
            assert checks_live.keys() == checks_ref.keys()
            assert any(k.startswith('damper_temperature[') for k in checks_live)   # the condition pipeline's
            np.testing.assert_allclose([checks_live[k] for k in checks_ref], list(checks_ref.values()),
                                       rtol=1e-9, atol=1e-9, err_msg=f'{speed} r/min')
        assert live.condition.misfire.cycles == ref.condition.misfire.cycles == N_CYCLES
        np.testing.assert_array_equal(live.condition.misfire.misfires, ref.condition.misfire.misfires)
    finally:
        live.destroy_node()
        ref.destroy_node()


def test_no_interval_never_holds(rclpy_context):
    node = _solver(rclpy_context, 0.0)
    try:
        loop = BatchedInputs(context=rclpy_context, min_wake_interval_s=node.min_wake_interval_s)
        loop.add_node(node)
        try:
            drive(rclpy_context, loop, node, _cycles()[:30])
        finally:
            loop.shutdown()
        assert node.processed + sum(node.lost.values()) == 30
        assert loop.held == 0
    finally:
        node.destroy_node()


@pytest.mark.parametrize('value', [-1.0, math.nan, MAX_WAKE_INTERVAL_S * 1e3 + 1.0])
def test_the_interval_is_validated(rclpy_context, value):
    with pytest.raises(SystemExit, match='min_wake_interval_ms'):
        _solver(rclpy_context, value)
    with pytest.raises(ValueError, match='min_wake_interval'):
        check_wake_interval_s(value * 1e-3)
    with pytest.raises(ValueError, match='min_wake_interval'):
        BatchedInputs(context=rclpy_context, min_wake_interval_s=value * 1e-3)


def test_the_interval_must_be_a_number():
    with pytest.raises(ValueError, match='expected a number of seconds'):
        check_wake_interval_s('fast')
    assert check_wake_interval_s(0) == 0.0


def test_the_input_queues_hold_the_longest_coalescing_at_60x_nominal():
    """What arrives in the longest interval, at 60x the nominal cycle rate of the fastest shipped
    engine (the bench's drive goes that far), fits the solver's input reader history."""
    from tva_ros.core.config import load_config
    from tva_ros.core.qos import INPUT_READER_DEPTH
    from tva_ros.ros.nodes.solver import QUEUE_DEPTH
    fastest = max(load_config(v).engine.speed_max_rpm for v in ('none', 'viscous', 'rubber'))
    cycles = MAX_WAKE_INTERVAL_S * 60 * fastest / 120.0
    assert QUEUE_DEPTH == INPUT_READER_DEPTH >= 2 * cycles, (INPUT_READER_DEPTH, cycles)


def test_with_sim_time_each_coalesced_cycle_is_timed_by_the_clock_published_before_it(rclpy_context):
    """rclpy's own /clock reader keeps one message: without the solver's deep one, the cycles of a
    coalesced batch would be timed with a clock published before earlier cycles."""
    from rosgraph_msgs.msg import Clock
    node = _sim_time_solver(rclpy_context)
    stamps = []
    publish = node.publish_results
    node.publish_results = lambda r, ms: (stamps.append(node._cycle_stamp.nanoseconds), publish(r, ms))
    source = Node('coalescing_clock', context=rclpy_context)
    pub_clock = source.create_publisher(Clock, T.CLOCK.name, T.qos_profile(T.CLOCK.qos))
    loop = BatchedInputs(context=rclpy_context, min_wake_interval_s=node.min_wake_interval_s)
    loop.add_node(node)
    cycles = _cycles()[:60]
    step_ns = 250_000_000                     # 0.25 s of engine time per cycle
    clock_ns = [(i + 1) * step_ns for i in range(len(cycles))]
    published = []

    def before(i):                            # each cycle's /clock goes out just before its speed
        c = Clock()
        c.clock.sec, c.clock.nanosec = divmod(clock_ns[i], 1_000_000_000)
        pub_clock.publish(c)
        published.append(clock_ns[i])
    try:
        wait_matched([pub_clock])
        drive(rclpy_context, loop, node, cycles, before_cycle=before)
    finally:
        loop.shutdown()
        source.destroy_node()
        node.destroy_node()
    assert not node.lost and node.processed == len(cycles)
    assert loop.held > 0
    assert stamps == published, [(a, b) for a, b in zip(stamps, published) if a != b][:5]


def _sim_time_solver(context):
    """A solver on the /clock time, coalescing 20 ms."""
    from tva_ros.ros.nodes.solver import SolverNode
    return SolverNode(context=context, parameter_overrides=[Parameter('min_wake_interval_ms', value=20.0),
                                                            Parameter('use_sim_time', value=True)])


def test_the_hold_lets_at_most_the_limit_queue_at_the_rate_cycles_came():
    from tva_ros.ros.nodes._run import coalesced_hold_s
    assert coalesced_hold_s(0.02, 4, 0.02, 7) == 0.02                       # 200 cycles/s: 7 take 35 ms
    assert coalesced_hold_s(0.02, 12, 0.02, 7) == pytest.approx(7 * 0.02 / 12)   # 600/s: 7 in 11.7 ms
    assert coalesced_hold_s(0.02, 12, 0.02, 0) == pytest.approx(0.02 / 12)      # at least one cycle
    assert coalesced_hold_s(0.02, 12, 0.02, None) == coalesced_hold_s(0.02, 12, None, 7) == 0.02


def test_the_solvers_limit_is_what_its_last_pressure_lets_fit(rclpy_context):
    """Half Fast DDS's shared-memory segment: 7 cycles of 6 x 720 pressures, 1 of 6 x 7200."""
    from tva_ros.core.qos import HELD_INPUT_BYTES
    node = _solver(rclpy_context, 20.0)
    try:
        assert node.hold_limit() == HELD_INPUT_BYTES // (6 * 720 * 8) == 7
        fine = DigitisedPressure().traces_bar(1800.0, 1.0, 7200)
        node._on_speed(Float64(data=1800.0), {'source_timestamp': 1_000, 'publication_sequence_number': 1})
        node._on_pressure(pressure_message(np.repeat(fine[None, :], 6, axis=0)),
                          {'source_timestamp': 2_000, 'publication_sequence_number': 1})
        assert node.processed == 1 and node.hold_limit() == 1
    finally:
        node.destroy_node()
