"""A catalogue of bad inputs: each is rejected with a message naming the problem, and counted.

1. Pure (no DDS, hypothesis): ``decode_pressure`` + ``Solver.solve`` over generated bad pressure
   messages and speeds: every bad case raises ``InputError`` (never another exception type)
   with a message naming the problem; every good case gives finite results.
2. The solver node's input rules in-process (fabricated publisher timestamps): speed steps,
   duplicates, out-of-order messages, rejected speeds, stale and missing speeds.
3. The solver node live, in its own process over real Fast DDS (one process for the module):
   a sequence of good and bad cycles, the per-reason counters of the 'tva_solver: input'
   diagnostic, the process still alive, the good cycle after each bad one solved, a burst of
   200 cycles all solved.
4. Parameters of the wrong type or range for the solver and the monitor, at start (exit code 2,
   the parameter named) and at run time (SetParameters refused with a reason).

Covered elsewhere (see README "Bad input"): configuration files (test_core_config.py), bags
(test_bag.py, test_offline.py), source parameters (test_source_node.py), core validation cases
by example (test_core_input.py), film temperature at run time (test_live.py).
"""
from __future__ import annotations

import math
import os
import random
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

# test/conftest.py gives each session its own domain; without it, still stay off domain 0.
os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(1, 100)))

rclpy = pytest.importorskip('rclpy')

from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension  # noqa: E402

from graph_support import recording_solver  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.core.pipeline import MAX_PRESSURE_BAR, InputError, Solver  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.ros.messages import decode_pressure, pressure_message  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
N_CYL = 6
CONFIG = 'rubber'
PURE = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope='module')
def solver() -> Solver:
    return Solver(load_config(CONFIG))


def good_pressure(n_samples: int = 720, speed: float = 1800.0) -> np.ndarray:
    return np.repeat(DigitisedPressure().traces_bar(speed, 1.0, n_samples)[None, :], N_CYL, axis=0)


def solve_message(solver: Solver, msg: Float64MultiArray, speed: float):
    """What the solver node does with one cycle."""
    return solver.solve(speed, decode_pressure(msg, N_CYL))


def expect_input_error(solver: Solver, msg: Float64MultiArray, speed: float, *words: str) -> str:
    """The cycle raises InputError (no other exception, no numpy warning) naming the problem."""
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        try:
            solve_message(solver, msg, speed)
        except InputError as exc:
            text = str(exc)
        else:
            raise AssertionError(f'no InputError for {words}')
    assert all(w in text for w in words), (words, text)
    return text


def raw_message(dims: list[tuple[str, int]], data, offset: int = 0) -> Float64MultiArray:
    msg = Float64MultiArray()
    stride = int(np.prod([s for _, s in dims])) if dims else 0
    for label, size in dims:
        msg.layout.dim.append(MultiArrayDimension(label=label, size=size, stride=stride))
        stride //= max(size, 1)
    msg.layout.data_offset = offset
    msg.data = np.asarray(data, dtype=np.float64).ravel().tolist()
    return msg


def assert_finite(r) -> None:
    assert np.all(np.isfinite(r.theta))
    assert all(np.all(np.isfinite(s.peak_Nm)) for s in r.sections.values())
    assert all(np.all(np.isfinite(p)) for p in r.damper_power_W.values())
    assert all(np.all(np.isfinite(c.value)) for c in r.checks)


# =========================================================================== 1. pure
samples = st.sampled_from([50, 72, 360, 720, 1440])
labels = st.text(alphabet='abcdefghijklmnopqrstuvwxyz_:', max_size=12)


@PURE
@given(n=samples, speed=st.floats(600.0, 2550.0), data=st.data())
def test_good_pressures_give_finite_results(solver, n, speed, data):
    """Random valid pressures 1 .. 250 bar on every sample, any grid >= 50, speeds 600 .. 2550."""
    rng = np.random.default_rng(data.draw(st.integers(0, 2 ** 32 - 1)))
    p = rng.uniform(1.0, 250.0, (N_CYL, n))          # noise: every order excited
    for value in data.draw(st.lists(st.floats(1.0, 250.0), max_size=20)):   # and drawn extremes
        p[rng.integers(N_CYL), rng.integers(n)] = value
    msg = pressure_message(p)
    if data.draw(st.booleans()):                       # a valid data_offset: padding before the data
        pad = data.draw(st.integers(1, 5))
        msg.layout.data_offset = pad
        msg.data = [0.0] * pad + list(msg.data)
    if data.draw(st.booleans()):                       # labels may name their entries
        msg.layout.dim[0].label = 'cylinder:1,2,3,4,5,6'
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        assert_finite(solve_message(solver, msg, speed))


@PURE
@given(ndims=st.sampled_from([0, 1, 3, 4]), size=st.integers(0, 8))
def test_wrong_number_of_dimensions(solver, ndims, size):
    names = ['cylinder', 'crank_angle', 'extra', 'more'][:ndims]
    msg = raw_message([(n, size) for n in names], np.full(size ** ndims if ndims else 0, 50.0))
    expect_input_error(solver, msg, 1800.0, f'{ndims} dimension(s)', 'expected 2')


def test_empty_message(solver):
    expect_input_error(solver, Float64MultiArray(), 1800.0, '0 dimension(s)')


@PURE
@given(a=labels, b=labels)
def test_wrong_labels(solver, a, b):
    if (a.partition(':')[0], b.partition(':')[0]) == ('cylinder', 'crank_angle'):
        return
    msg = raw_message([(a, N_CYL), (b, 72)], good_pressure(72))
    expect_input_error(solver, msg, 1800.0, 'labels', 'expected')


def test_swapped_axes(solver):
    msg = raw_message([('crank_angle', 720), ('cylinder', N_CYL)], good_pressure().T)
    expect_input_error(solver, msg, 1800.0, "('crank_angle', 'cylinder')")


@PURE
@given(rows=st.integers(0, 24).filter(lambda r: r != N_CYL), n=samples)
def test_wrong_cylinder_count(solver, rows, n):
    msg = raw_message([('cylinder', rows), ('crank_angle', n)], np.full((rows, n), 50.0))
    expect_input_error(solver, msg, 1800.0, f'{rows} cylinder rows', f'has {N_CYL}')


def test_zero_cylinders_and_zero_samples(solver):
    expect_input_error(solver, raw_message([('cylinder', 0), ('crank_angle', 720)], []), 1800.0, '0 cylinder rows')
    expect_input_error(solver, raw_message([('cylinder', N_CYL), ('crank_angle', 0)], []), 1800.0,
                       '0 samples', 'at least')


@PURE
@given(n=samples, delta=st.integers(-300, 300).filter(lambda d: d != 0))
def test_data_length_does_not_match_layout(solver, n, delta):
    size = max(N_CYL * n + delta, 0)
    msg = raw_message([('cylinder', N_CYL), ('crank_angle', n)], np.full(size, 50.0))
    expect_input_error(solver, msg, 1800.0, f'{size} values', f'{N_CYL} x {n}')


@PURE
@given(offset=st.integers(1, 10_000))
def test_data_offset_beyond_the_data(solver, offset):
    """The offset eats into the data (or past its end): the count no longer fits the layout."""
    msg = pressure_message(good_pressure(72))
    msg.layout.data_offset = offset
    expect_input_error(solver, msg, 1800.0, 'values', 'layout says')


@PURE
@given(n=samples, bad=st.lists(st.tuples(st.integers(0, N_CYL - 1), st.integers(0, 1439),
                                         st.sampled_from([math.nan, math.inf, -math.inf])), min_size=1, max_size=5))
def test_non_finite_pressure_anywhere(solver, n, bad):
    p = good_pressure(n)
    for cyl, sample, value in bad:
        p[cyl, sample % n] = value
    first = np.argwhere(~np.isfinite(p))[0]
    expect_input_error(solver, pressure_message(p), 1800.0, 'not finite',
                       f'cylinder {first[0] + 1}', f'sample {first[1]}')


@PURE
@given(cyl=st.integers(0, N_CYL - 1), sample=st.integers(0, 719),
       value=st.floats(-1e300, -1e-9))
def test_negative_pressure(solver, cyl, sample, value):
    p = good_pressure()
    p[cyl, sample] = value
    expect_input_error(solver, pressure_message(p), 1800.0, 'negative', f'{value:g}')


@PURE
@given(cyl=st.integers(0, N_CYL - 1), sample=st.integers(0, 719),
       value=st.floats(MAX_PRESSURE_BAR * (1 + 1e-9), 1e300))
def test_absurd_pressure(solver, cyl, sample, value):
    p = good_pressure()
    p[cyl, sample] = value
    expect_input_error(solver, pressure_message(p), 1800.0, 'exceeds the plausible maximum', '400 bar')


@pytest.mark.parametrize('speed, words', [
    (0.0, ('speed must be positive',)), (-0.0, ('speed must be positive',)), (-1800.0, ('positive', '-1800')),
    (math.nan, ('speed is not finite',)), (math.inf, ('speed is not finite',)), (-math.inf, ('not finite',)),
])
def test_bad_speed(solver, speed, words):
    expect_input_error(solver, pressure_message(good_pressure()), speed, *words)


@PURE
@given(speed=st.floats(allow_nan=True, allow_infinity=True).filter(lambda x: not (x > 0 and math.isfinite(x))))
def test_any_non_positive_or_non_finite_speed(solver, speed):
    expect_input_error(solver, pressure_message(good_pressure(72)), speed, 'speed')


@PURE
@given(speed=st.floats(2550.0, 1e5))
def test_high_speed_beyond_the_range_stays_finite(solver, speed):
    """The core accepts speeds up to 1e5 r/min (the node bounds them to the configuration: rejected[speed])."""
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        assert_finite(solver.solve(speed, good_pressure(72)))


@pytest.mark.parametrize('speed', [1.0001e5, 1e12, 1e155, 1e300])
def test_absurd_speed_in_the_core(solver, speed):
    expect_input_error(solver, pressure_message(good_pressure(72)), speed, 'speed')


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ndims=st.integers(0, 3), sizes=st.lists(st.sampled_from([0, 1, 5, 6, 7, 49, 50, 72]), min_size=3, max_size=3),
       names=st.lists(st.sampled_from(['cylinder', 'crank_angle', 'cylinder:1,2', 'x', '']), min_size=3, max_size=3),
       length_delta=st.sampled_from([0, 0, 0, -1, 1, 10]), offset=st.sampled_from([0, 0, 1, 3]),
       fill=st.sampled_from([50.0, -1.0, 1e4, math.nan, math.inf, 0.0]),
       speed=st.sampled_from([1800.0, 0.0, -5.0, math.nan, math.inf, 1e9]))
def test_fuzzed_messages_raise_only_input_error(solver, ndims, sizes, names, length_delta, offset, fill, speed):
    """Whatever the layout and data, a cycle either solves to finite results or raises InputError."""
    dims = list(zip(names[:ndims], sizes[:ndims]))
    count = max((int(np.prod([s for _, s in dims])) if dims else 0) + length_delta, 0) + offset
    msg = raw_message(dims, np.full(count, fill), offset)
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        try:
            r = solve_message(solver, msg, speed)
        except InputError as exc:
            assert str(exc)
            return
    assert_finite(r)


# =========================================================================== 2. node rules, in-process
MS = 1_000_000          # ns


@pytest.fixture()
def node(rclpy_context):
    with recording_solver(rclpy_context) as node:
        yield node


class Feed:
    """Feeds a node's input callbacks with fabricated publisher timestamps (ms)."""

    def __init__(self, node):
        self.node = node
        self.p = pressure_message(good_pressure(360))

    def speed(self, t_ms: float, n: float) -> None:
        self.node._on_speed(Float64(data=float(n)), {'source_timestamp': int(t_ms * MS)})

    def pressure(self, t_ms: float, msg: Float64MultiArray | None = None) -> None:
        self.node._on_pressure(msg if msg is not None else self.p, {'source_timestamp': int(t_ms * MS)})

    def cycle(self, t_ms: float, n: float) -> None:
        self.speed(t_ms, n)
        self.pressure(t_ms + 1, pressure_message(good_pressure(360) + 1e-3 * t_ms))   # a distinct cycle


def test_node_speed_jump_glitch_and_confirmed_step(node):
    f = Feed(node)
    f.cycle(0, 1000.0)
    f.cycle(100, 2500.0)                 # +1500 r/min in one message: a glitch? rejected
    f.cycle(200, 1000.0)                 # back: the glitch is dropped, 1000 solved
    assert node.solved == [1000.0, 1000.0]
    assert node.rejected == {'speed_jump': 1, 'no_speed': 1}
    f.cycle(300, 2500.0)                 # a real step: the first message is rejected ...
    f.cycle(400, 2510.0)                 # ... and confirmed by the next one
    f.cycle(500, 2520.0)
    assert node.solved == [1000.0, 1000.0, 2510.0, 2520.0]
    assert node.rejected == {'speed_jump': 2, 'no_speed': 2}
    f.cycle(600, 2020.0)                 # a step of 500 is credible
    assert node.solved[-1] == 2020.0
    f.cycle(5000, 700.0)                 # after a pause longer than speed_timeout_s: no reference
    assert node.solved[-1] == 700.0


def test_node_bad_speed_rejects_its_cycle_only(node):
    f = Feed(node)
    f.cycle(0, 1000.0)
    f.pressure(50, pressure_message(good_pressure(360) + 0.5))     # a second pressure for the 1000 speed
    f.speed(60, math.nan)                # the next speed is NaN ...
    f.pressure(61)                       # ... so its pressure has no usable speed
    f.pressure(55, pressure_message(good_pressure(360) + 0.7))     # late pressure published before the NaN
    assert node.rejected == {'speed': 1, 'no_speed': 1, 'out_of_order': 1}
    f.cycle(100, 1010.0)
    assert node.solved == [1000.0, 1000.0, 1010.0]


def test_node_duplicate_and_out_of_order(node):
    f = Feed(node)
    f.speed(0, 1500.0)
    f.pressure(1)
    f.pressure(2)                        # identical data, same speed message: duplicate
    assert node.solved == [1500.0] and node.rejected == {'duplicate': 1}
    f.speed(10, 1500.0)                  # a new cycle with identical data (steady, noiseless): solved
    f.pressure(11)
    assert node.solved == [1500.0, 1500.0]
    f.speed(5, 1500.0)                   # a speed published before the last one handled
    f.pressure(8)                        # a pressure published before the last one handled
    assert node.rejected == {'duplicate': 1, 'out_of_order': 2}
    f.cycle(20, 1510.0)
    assert node.solved == [1500.0, 1500.0, 1510.0]
    assert 'out_of_order' in node.rejected and node.processed == 3


def test_node_missing_and_stale_speed(node):
    f = Feed(node)
    f.pressure(0)                                       # no speed yet
    f.speed(10, 1200.0)
    f.pressure(10 + 1500)                               # 1.5 s later: stale (speed_timeout_s 1.0)
    assert node.rejected == {'no_speed': 1, 'stale_speed': 1}
    assert 'old (speed_timeout_s 1 s)' in node.last_rejection
    f.cycle(2000, 1200.0)
    assert node.solved == [1200.0]


def test_node_unexpected_exception_is_counted(node):
    bad = pressure_message(good_pressure(360))          # a good message ...
    node.solver.solve = lambda *a, **k: 1 / 0           # a bug in the core must not stop the node
    f = Feed(node)
    f.speed(0, 1500.0)
    f.pressure(1, bad)
    assert node.rejected == {'internal': 1}
    assert 'ZeroDivisionError' in node.last_rejection


# =========================================================================== 3. the live node
START_TIMEOUT_S = 30.0
SPEED_TIMEOUT_S = 0.3          # the live solver's speed_timeout_s: the stale cases wait 0.5 s
GOOD = 1800.0
BURST = 200


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(REPO)] + ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    env['PYTHONUNBUFFERED'] = '1'
    return env


def node_cmd(node: str, *params: str) -> list[str]:
    argv = [sys.executable, '-m', f'tva_ros.ros.nodes.{node}', '--ros-args']
    for p in params:
        argv += ['-p', p]
    return argv


def layout_msg(dims: list[tuple[str, int]], n_values: int, value: float = 50.0) -> Float64MultiArray:
    return raw_message(dims, np.full(n_values, value))


def with_value(value: float) -> Float64MultiArray:
    p = good_pressure()
    p[2, 100] = value
    return pressure_message(p)


# name, bad messages ('s', r/min) / ('p', message) / ('wait', s), reasons counted, outputs of the
# bad part (speeds of the solved cycles), speed of the good cycle that follows
Step = tuple
CASES: list[tuple[str, list[Step], dict[str, int], list[float], float]] = [
    ('pressure before any speed', [('p', None)], {'no_speed': 1}, [], GOOD),
    ('pressure data shorter than its layout', [('s', GOOD), ('p', layout_msg([('cylinder', 6), ('crank_angle', 720)], 4000))],
     {'pressure': 1}, [], GOOD),
    ('pressure with too few samples', [('s', GOOD), ('p', layout_msg([('cylinder', 6), ('crank_angle', 10)], 60))],
     {'pressure': 1}, [], GOOD),
    ('pressure with 4 cylinders', [('s', GOOD), ('p', layout_msg([('cylinder', 4), ('crank_angle', 720)], 2880))],
     {'pressure': 1}, [], GOOD),
    ('pressure with 3 dimensions', [('s', GOOD), ('p', layout_msg([('cylinder', 6), ('crank_angle', 720), ('x', 1)], 4320))],
     {'pressure': 1}, [], GOOD),
    ('pressure with swapped axes', [('s', GOOD), ('p', layout_msg([('crank_angle', 720), ('cylinder', 6)], 4320))],
     {'pressure': 1}, [], GOOD),
    ('pressure NaN', [('s', GOOD), ('p', with_value(math.nan))], {'pressure': 1}, [], GOOD),
    ('pressure inf', [('s', GOOD), ('p', with_value(math.inf))], {'pressure': 1}, [], GOOD),
    ('pressure negative', [('s', GOOD), ('p', with_value(-3.0))], {'pressure': 1}, [], GOOD),
    ('pressure absurd (1e4 bar)', [('s', GOOD), ('p', with_value(1e4))], {'pressure': 1}, [], GOOD),
    ('empty pressure message', [('s', GOOD), ('p', Float64MultiArray())], {'pressure': 1}, [], GOOD),
    ('speed zero', [('s', 0.0), ('p', None)], {'speed': 1, 'no_speed': 1}, [], GOOD),
    ('speed negative', [('s', -GOOD), ('p', None)], {'speed': 1, 'no_speed': 1}, [], GOOD),
    ('speed NaN', [('s', math.nan), ('p', None)], {'speed': 1, 'no_speed': 1}, [], GOOD),
    ('speed inf', [('s', math.inf), ('p', None)], {'speed': 1, 'no_speed': 1}, [], GOOD),
    ('speed beyond the range (3000 > 2550 x 1.1)', [('s', 3000.0), ('p', None)], {'speed': 1, 'no_speed': 1}, [], GOOD),
    ('speed older than speed_timeout_s', [('s', GOOD), ('wait', 0.5), ('p', None)], {'stale_speed': 1}, [], GOOD),
    ('pressure before its speed, after a pause', [('wait', 0.5), ('p', None), ('s', GOOD)], {'stale_speed': 1}, [], GOOD),
    ('pressure before its speed, in a stream', [('p', None), ('s', 1850.0)], {}, [GOOD], GOOD),
    ('speed step 1800 -> 1000 (confirmed by the next speed)', [('s', 1000.0), ('p', None)],
     {'speed_jump': 1, 'no_speed': 1}, [], 1000.0),
    ('speed jump 1000 -> 2500 (glitch)', [('s', 2500.0), ('p', None)], {'speed_jump': 1, 'no_speed': 1}, [], 1000.0),
    ('speed step 1000 -> 2500 (confirmed)', [('s', 2500.0), ('p', None), ('s', 2510.0), ('p', None)],
     {'speed_jump': 1, 'no_speed': 1}, [2510.0], 2520.0),
    ('speed step back 2520 -> 1800', [('s', GOOD), ('p', None)], {'speed_jump': 1, 'no_speed': 1}, [], GOOD),
    ('duplicated pressure', [('s', GOOD), ('p', 'same'), ('p', 'same')], {'duplicate': 1}, [GOOD], GOOD),
    ('duplicated speed', [('s', GOOD), ('s', GOOD), ('p', None)], {}, [GOOD], GOOD),
]


class Live:
    """One solver process; a test publisher of speed and pressure; summary and diagnostics listeners."""

    def __init__(self, context, log_path: Path):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from sensor_msgs.msg import JointState

        self.log_path = log_path
        self.log = open(log_path, 'w')
        self.proc = subprocess.Popen(node_cmd('solver', f'config:={CONFIG}', f'speed_timeout_s:={SPEED_TIMEOUT_S}'),
                                     env=child_env(), stdin=subprocess.DEVNULL, stdout=self.log,
                                     stderr=subprocess.STDOUT)
        self.node = Node('tva_bad_input_test', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        # writer history deep enough for the burst (best effort, as the topic contract)
        self.pub_speed = self.node.create_publisher(Float64, T.SPEED.name, T.qos_profile(T.SPEED.qos, depth=2 * BURST))
        self.pub_pressure = self.node.create_publisher(Float64MultiArray, T.PRESSURE.name,
                                                       T.qos_profile(T.PRESSURE.qos, depth=2 * BURST))
        self.summaries: list[float] = []
        self.diagnostics: list[dict[str, str]] = []
        self.levels: list[tuple[bytes, str]] = []
        self.node.create_subscription(
            JointState, T.SUMMARY.name,
            lambda m: self.summaries.append(m.position[list(m.name).index('speed_rpm')]),
            T.qos_profile('reliable', depth=4 * BURST))
        self.node.create_subscription(DiagnosticArray, T.DIAGNOSTICS.name, self._on_diag, T.qos_profile('reliable', 100))
        self.cycle_no = 0

    def _on_diag(self, msg) -> None:
        for s in msg.status:
            if s.name == 'tva_solver: input':
                self.diagnostics.append({kv.key: kv.value for kv in s.values})
                self.levels.append((s.level, s.message))

    def output(self) -> str:
        self.log.flush()
        return self.log_path.read_text()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait(self, cond, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > end:
                raise AssertionError(f'timed out waiting for {what}:\n{self.output()[-3000:]}')
            if not self.alive():
                raise AssertionError(f'the solver exited ({self.proc.returncode}) waiting for {what}:\n{self.output()}')
            self.executor.spin_once(timeout_sec=0.01)

    def start(self) -> None:
        self.wait(lambda: self.diagnostics and self.pub_pressure.get_subscription_count() >= 1
                  and self.pub_speed.get_subscription_count() >= 1
                  and self.node.count_publishers(T.SUMMARY.name) >= 1, START_TIMEOUT_S, 'the solver to start')
        others = (self.node.count_publishers(T.PRESSURE.name) - 1) + (self.node.count_subscribers(T.PRESSURE.name) - 1)
        assert not others, (f'{others} other publisher(s)/subscriber(s) of {T.PRESSURE.name} in ROS domain '
                            f"{os.environ['ROS_DOMAIN_ID']}: set TVA_TEST_DOMAIN_ID to a free domain")

    def good_message(self) -> Float64MultiArray:
        """A distinct cycle each time (so that none is a duplicate of another)."""
        self.cycle_no += 1
        return pressure_message(good_pressure() + 1e-3 * self.cycle_no)

    def speed(self, n: float) -> None:
        self.pub_speed.publish(Float64(data=float(n)))
        time.sleep(0.002)            # speed taken before the pressure that follows

    def pressure(self, msg: Float64MultiArray) -> None:
        self.pub_pressure.publish(msg)
        time.sleep(0.002)

    def counters(self) -> dict[str, int]:
        d = self.diagnostics[-1] if self.diagnostics else {}
        return {k[len('rejected['):-1]: int(v) for k, v in d.items() if k.startswith('rejected[')}

    def close(self) -> int | None:
        code = None
        if self.alive():
            self.proc.send_signal(2)
            try:
                code = self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.executor.shutdown()
        self.node.destroy_node()
        self.log.close()
        return code


@pytest.fixture(scope='module')
def live(rclpy_context, tmp_path_factory):
    lv = Live(rclpy_context, tmp_path_factory.mktemp('bad_input') / 'solver.log')
    try:
        lv.start()
        yield lv
    finally:
        lv.exit_code = lv.close()


@pytest.fixture(scope='module')
def sequence(live):
    """Runs every case, each followed by a good cycle; returns what each produced."""
    from collections import Counter
    expected: Counter = Counter()
    outcome = {}
    t0 = time.monotonic()
    for name, steps, reasons, outputs, good_speed in CASES:
        before = len(live.summaries)
        same = live.good_message()
        for kind, value in steps:
            if kind == 'wait':
                time.sleep(value)
            elif kind == 's':
                live.speed(value)
            else:
                live.pressure(same if value == 'same' else value if value is not None else live.good_message())
        live.speed(good_speed)
        live.pressure(live.good_message())
        n_expected = before + len(outputs) + 1
        live.wait(lambda: len(live.summaries) >= n_expected, 10.0, f'the good cycle after "{name}"')
        live.executor.spin_once(timeout_sec=0.05)         # anything more would be a wrong extra output
        outcome[name] = live.summaries[before:]
        expected.update(reasons)
    t_cases = time.monotonic() - t0

    # the counters before the burst (a diagnostic sent after the last case was handled)
    n_out = len(live.summaries)
    live.wait(lambda: live.diagnostics and int(live.diagnostics[-1]['processed_cycles']) >= n_out, 5.0,
              'diagnostics after the cases')
    base = dict(live.diagnostics[-1])

    # a burst: 200 cycles published at once (no pause): each is solved, or counted lost (best
    # effort transport) or rejected; none silently lost
    before = len(live.summaries)
    t1 = time.monotonic()
    msgs = [live.good_message() for _ in range(BURST)]
    for i, msg in enumerate(msgs):
        live.pub_speed.publish(Float64(data=GOOD + 0.5 * i))
        live.pub_pressure.publish(msg)
    t_sent = time.monotonic() - t1

    def accounted() -> int:
        d = live.diagnostics[-1]
        return sum(int(d.get(k, 0)) - int(base.get(k, 0)) for k in ('processed_cycles', 'rejected_cycles',
                                                                     'lost[pressure]'))
    live.wait(lambda: accounted() >= BURST and len(live.summaries) - before == int(live.diagnostics[-1]['processed_cycles'])
              - int(base['processed_cycles']), 20.0, f'the {BURST} burst cycles solved or counted')
    t_burst = time.monotonic() - t1
    live.executor.spin_once(timeout_sec=0.1)
    outcome['burst'] = live.summaries[before:]
    after = dict(live.diagnostics[-1])
    print(f'\n{len(CASES)} cases in {t_cases:.1f} s; burst of {BURST} published in {t_sent * 1e3:.0f} ms, '
          f'{len(outcome["burst"])} solved, counters {after}, all accounted for after {t_burst:.2f} s')
    return outcome, dict(expected), base, after


@pytest.mark.parametrize('case', CASES, ids=[c[0] for c in CASES])
def test_live_case_then_good_cycle(sequence, live, case):
    """Each bad case produces only the outputs it should, and the good cycle after it is solved."""
    name, _, _, outputs, good_speed = case
    got = sequence[0][name]
    assert got == outputs + [good_speed], (name, got)
    assert live.alive()


def test_live_burst_solved_or_counted(sequence, live):
    """Every cycle of the burst is solved, or counted: lost in transport (best effort) or rejected."""
    got, base, after = sequence[0]['burst'], sequence[2], sequence[3]

    def delta(k: str) -> int:
        return int(after.get(k, 0)) - int(base.get(k, 0))
    assert delta('processed_cycles') == len(got)
    assert len(got) + delta('lost[pressure]') + delta('rejected_cycles') == BURST, (len(got), after)
    # how many of a back-to-back burst of best-effort 35 kB messages survive the transport's
    # buffers depends on how fast the solver process gets the CPU meanwhile: 15 to 116 of 200
    # were seen (15 on a fresh CI clone). What must hold is the accounting above; and some arrive.
    assert len(got) >= 1, f'none of {BURST} solved: {after}'
    # in order; a pressure whose own speed was lost is paired with the speed before it
    assert np.all(np.diff(got) >= 0) and GOOD <= min(got) and max(got) <= GOOD + 0.5 * (BURST - 1), got
    if not delta('lost[speed]'):
        np.testing.assert_allclose(got, GOOD + 0.5 * np.arange(BURST))
    assert live.alive()


def test_live_counters_in_diagnostics(sequence, live):
    expected, base = sequence[1], sequence[2]
    print('\ntva_solver: input before the burst', base)
    counted = {k[len('rejected['):-1]: int(v) for k, v in base.items() if k.startswith('rejected[')}
    assert counted == expected, (counted, expected)
    assert int(base['rejected_cycles']) == sum(expected.values())
    assert not any(k.startswith('lost[') for k in base), base
    warn = [m for level, m in live.levels if level == b'\x01']
    assert warn and all(m.startswith('rejected input: ') or 'lost' in m for m in warn), live.levels[-5:]
    assert live.alive()


# =========================================================================== 4. parameters
START_PARAMS = [
    ('solver', 'speed_timeout_s:=1', ('speed_timeout_s', 'wrong type', 'decimal point')),
    ('solver', 'speed_timeout_s:=100.0', ('speed_timeout_s', 'out of range')),
    ('solver', 'speed_margin:=-0.5', ('speed_margin', 'out of range')),
    ('solver', 'film_temperature_C:=80', ('film_temperature_C', 'wrong type')),
    ('solver', 'film_temperature_C:=300.0', ('film_temperature_C', 'outside -40 .. 250')),
    ('solver', 'config:=5', ('config', 'wrong type')),
    ('monitor', 'debounce_cycles:=2.5', ('debounce_cycles', 'type')),
    ('monitor', 'debounce_cycles:=0', ('debounce_cycles', 'out of range')),
    ('monitor', 'hysteresis:=1', ('hysteresis', 'type')),
    ('monitor', 'hysteresis:=0.9', ('hysteresis', 'out of range')),
    ('monitor', 'lookahead_s:=-1.0', ('lookahead_s', 'out of range')),
]

@pytest.fixture(scope='module')
def started_with_bad_params():
    """Every node start with a bad parameter, all at once (each takes ~2 s to import and fail)."""
    procs = {(node, p): subprocess.Popen(node_cmd(node, p), env=child_env(), stdin=subprocess.DEVNULL,
                                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for node, p, _ in START_PARAMS}
    out = {}
    try:
        for key, proc in procs.items():
            text, _ = proc.communicate(timeout=60)
            out[key] = (proc.returncode, text)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return out


@pytest.mark.parametrize('node, param, words', START_PARAMS,
                         ids=[f'{c[0]}-{c[1]}' for c in START_PARAMS])
def test_bad_parameter_at_start(started_with_bad_params, node, param, words):
    code, out = started_with_bad_params[(node, param)]
    assert code == 2, (code, out)
    assert all(w in out for w in words), (words, out)
    assert 'Traceback' not in out, out


def _set(live, node_name: str, name: str, value):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    client = AsyncParameterClient(live.node, node_name)
    assert client.wait_for_services(timeout_sec=START_TIMEOUT_S), f'{node_name} parameter services'
    future = client.set_parameters([Parameter(name, value=value)])
    live.wait(future.done, 10.0, 'the SetParameters response')
    return future.result().results[0]


@pytest.mark.parametrize('name, value, words', [
    ('speed_timeout_s', 100.0, ('out of range',)),
    ('speed_timeout_s', 0.0, ('out of range',)),
    ('speed_timeout_s', 'soon', ('type',)),
    ('speed_timeout_s', 1, ('type',)),
    ('speed_margin', 0.2, ('read-only',)),
    ('config', 'none', ('read-only',)),
    ('film_temperature_C', 'hot', ('type',)),
])
def test_solver_bad_parameter_at_run_time(live, name, value, words):
    """SetParameters is refused with a reason over DDS; the node goes on (film temperature: test_live)."""
    result = _set(live, 'tva_solver', name, value)
    assert not result.successful and all(w in result.reason for w in words), result.reason
    assert live.alive()
    assert _set(live, 'tva_solver', 'speed_timeout_s', SPEED_TIMEOUT_S).successful


@pytest.mark.parametrize('name, value, words', [
    ('debounce_cycles', 0, ('out of range',)),
    ('debounce_cycles', 2.5, ('type',)),
    ('hysteresis', 0.9, ('out of range',)),
    ('hysteresis', 'x', ('type',)),
    ('stale_timeout_s', 1, ('type',)),
    ('lookahead_s', -1.0, ('out of range',)),
    ('diagnostics_period_s', 2.0, ('read-only',)),
    ('config', 'none', ('read-only',)),
])
def test_monitor_bad_parameter_at_run_time(rclpy_context, name, value, words):
    from rclpy.parameter import Parameter

    from tva_ros.ros.nodes.monitor import MonitorNode
    node = MonitorNode(context=rclpy_context)
    try:
        result = node.set_parameters([Parameter(name, value=value)])[0]
        assert not result.successful and all(w in result.reason for w in words), result.reason
        assert node.set_parameters([Parameter('hysteresis', value=0.1)])[0].successful
    finally:
        node.destroy_node()


def test_live_solver_still_running_and_logged(sequence, live):
    """At the end: alive, every reason logged (the first of each at least), no traceback."""
    out = live.output()
    for reason in sequence[1]:
        assert f'rejected input [{reason}]: ' in out, (reason, out[-3000:])
    assert 'Traceback' not in out, out
    assert live.alive()


def test_monitor_alarm_text_while_a_level_is_held(rclpy_context):
    """The alarm names the value and the limit truthfully: above it, or back below it but held by
    the hysteresis and debounce (with what it takes to fall), then the lower level."""
    import numpy as np
    from std_msgs.msg import Float64

    from tva_ros.ros.messages import labelled_array
    from tva_ros.ros.nodes.monitor import MonitorNode
    node = MonitorNode(context=rclpy_context)
    name = 'damper_power[ring1]'

    def cycle(value: float) -> tuple[int, str]:
        node._on_checks(labelled_array([('check', [name]), ('quantity', ['value', 'warn', 'error'])],
                                       np.array([[value, 225.0, 250.0]])))
        alarm = node.alarm()
        assert alarm.kind == {0: 'ok', 1: 'warn', 2: 'overload'}[alarm.level]
        assert alarm.subject == (name if alarm.level else '')
        return int(alarm.level), alarm.message
    try:
        node._on_solved_speed(Float64(data=2040.0))
        texts = [cycle(v) for v in (260.0, 260.0, 260.0, 240.0, 236.0, 236.0, 236.0)]
    finally:
        node.destroy_node()
    assert [lv for lv, _ in texts] == [0, 0, 2, 2, 2, 2, 1], texts
    assert texts[2][1] == f'overload: {name} 260 above limit 250 at 2040 r/min'
    assert texts[3][1] == (f'overload: {name} 240, back below limit 250: held until below 237.5 '
                           f'for 3 cycles at 2040 r/min')
    assert texts[5][1].startswith(f'overload: {name} 236, back below limit 250: held')
    assert texts[6][1] == f'{name} 236 above warning level 225 at 2040 r/min'


@pytest.mark.parametrize('speed_source', ['engine_speed', 'solved_speed', 'none'])
def test_monitor_approach_warning_without_engine_speed(rclpy_context, speed_source):
    """/engine/speed is best effort and its endpoints can match seconds late: the approach warning
    then runs on the solved cycles' speed (reliable). With no speed at all there is none."""
    import numpy as np
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64

    from tva_ros.ros.messages import labelled_array, pressure_message
    from tva_ros.ros.nodes.monitor import MonitorNode
    from tva_ros.core.pressure import SyntheticPressure
    node = MonitorNode(context=rclpy_context)
    try:
        engine = node.config.engine
        trace = SyntheticPressure(engine).traces_bar(1850.0, 0.55)
        node._on_pressure(serialize_message(pressure_message(np.tile(trace, (engine.cylinders, 1)))))
        clock = iter(np.arange(0.0, 10.0, 120.0 / 1850.0))            # engine time of each cycle
        node._engine_time = lambda: float(next(clock))
        ok = labelled_array([('check', ['damper_power[ring1]']), ('quantity', ['value', 'warn', 'error'])],
                            np.array([[100.0, 225.0, 250.0]]))
        for i in range(30):                                            # 1800 -> 1850 r/min, ~27 r/min/s
            n = 1800.0 + 50.0 * i / 29
            node._on_checks(ok)
            if speed_source == 'engine_speed':
                node._on_speed(Float64(data=n))
            elif speed_source == 'solved_speed':
                node._on_solved_speed(Float64(data=n))
        node.predict()
        alarm = node.alarm()
        level, message = int(alarm.level), alarm.message
    finally:
        node.destroy_node()
    assert node.barred and node.barred[0].low_rpm > 1900.0, [r.describe() for r in node.barred]
    if speed_source == 'none':
        assert node.alarms.approach is None and message == 'all checks within limits', message
        assert alarm.kind == 'ok'
    else:
        assert level == 1 and message.startswith(
            f'approaching barred speed range {node.barred[0].low_rpm:.0f}-'), message
        assert alarm.kind == 'approach' and alarm.subject == (
            f'barred_range[{node.barred[0].low_rpm:.0f}-{node.barred[0].high_rpm:.0f}]')
        assert node.speed_rate() == pytest.approx(50.0 / (29 * 120.0 / 1850.0), rel=1e-9)
