"""``tva analyze`` on a damaged bag: one undecodable message costs that message only; log times
that go backwards or jump are reported in the summary.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')

from rclpy.serialization import serialize_message  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from tva_ros.apps.analyze import analyze, summary_text  # noqa: E402
from tva_ros.bags import BagWriter  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.messages import pressure_message  # noqa: E402

T0 = 1_700_000_000 * 10**9
CYCLE_NS = 60_000_000
N = 40


def write_run(out: Path, speeds, times_ns, damaged: set[int] = frozenset(), crash: bool = False) -> Path:
    """A bag of speed + pressure pairs; the pressure of the cycles in ``damaged`` is cut in half.

    ``crash``: flushed but never closed (no summary, no metadata.yaml), as after kill -9.
    """
    bag = BagWriter(out)
    try:
        bag.add_topic(T.SPEED.name, T.SPEED.type, T.SPEED.qos)
        bag.add_topic(T.PRESSURE.name, T.PRESSURE.type, T.PRESSURE.qos)
        for i, (n, t) in enumerate(zip(speeds, times_ns)):
            p = np.repeat(DigitisedPressure().traces_bar(n, 1.0, 360)[None, :], 6, axis=0) * (1 + 1e-4 * i)
            raw = serialize_message(pressure_message(p))
            bag.write(T.SPEED.name, t, serialize_message(Float64(data=float(n))))
            bag.write(T.PRESSURE.name, t + 1000, raw[:len(raw) // 2] if i in damaged else raw)
    finally:
        bag.flush() if crash else bag.close()
    return out


def test_undecodable_message_costs_that_message_only(tmp_path):
    speeds = np.linspace(1500.0, 2400.0, N)
    times = [T0 + i * CYCLE_NS for i in range(N)]
    cfg = load_config('rubber')
    whole = analyze(write_run(tmp_path / 'whole', speeds, times), cfg)
    damaged = analyze(write_run(tmp_path / 'damaged', speeds, times, damaged={10}), cfg)
    assert len(whole.time_s) == N
    assert len(damaged.time_s) == N - 1                       # the one damaged message only
    assert damaged.inputs.rejected == {'undecodable': 1}
    assert damaged.results.speed_rpm.max() == pytest.approx(2400.0)    # the part after it is there
    np.testing.assert_allclose(np.delete(whole.results.speed_rpm, 10), damaged.results.speed_rpm)
    text = summary_text(damaged, tmp_path / 'damaged')
    assert 'rejected: undecodable 1' in text
    assert ('note: 1 message(s) could not be decoded (damaged bag): left out, the worst loads may be missing '
            'from those cycles') in text
    assert 'first rejected [undecodable]: /engine/cylinder_pressure at t=' in text


def test_log_time_jump_reported(tmp_path):
    speeds = np.full(N, 1800.0)
    times = [T0 + i * CYCLE_NS for i in range(N)]
    times[20:] = [t + 30 * 10**9 for t in times[20:]]          # a 30 s gap
    a = analyze(write_run(tmp_path / 'jumps', speeds, times), load_config('rubber'))
    text = summary_text(a, tmp_path / 'jumps')
    for topic in (T.SPEED.name, T.PRESSURE.name):
        assert f'note: {topic}: log time jumped 1 time(s) by more than 5 s, up to 30.1 s (at t=' in text
    assert 'backwards' not in text


def test_log_time_backwards_reported(tmp_path):
    """In file order (a bag cut short is streamed as written) a clock set back is seen and reported.

    An intact bag is read in log-time order (rosbags): there a step back cannot be seen, the
    messages of the two stretches interleave (the pairing rules then reject what does not fit).
    """
    speeds = np.full(N, 1800.0)
    times = [T0 + i * CYCLE_NS for i in range(N)]
    times[30:] = [t - 10**9 for t in times[30:]]                # the clock set back by ~1 s
    bag = write_run(tmp_path / 'back', speeds, times, crash=True)    # cut short: streamed in file order
    a = analyze(bag, load_config('rubber'))
    text = summary_text(a, bag)
    for topic in (T.SPEED.name, T.PRESSURE.name):
        assert f'note: {topic}: log time went backwards 1 time(s), by up to 0.940 s (at t=0.800 s)' in text, text


def test_clean_bag_has_no_notes(tmp_path):
    a = analyze(write_run(tmp_path / 'clean', np.full(10, 1800.0), [T0 + i * CYCLE_NS for i in range(10)]),
                load_config('rubber'))
    assert 'note:' not in summary_text(a, tmp_path / 'clean')


@pytest.mark.parametrize('case', ['undecodable', 'cut short'])
def test_results_bag_of_a_damaged_bag_from_the_helper_equals_one_process(tmp_path, case):
    """The helper copies the input records from its own reader of the bag (``analyze_helper._InputCopy``):
    an undecodable message is left out there too, a bag cut short ends where the main process's
    stream ended; the inputs byte for byte, every record in the same order."""
    from mcap.reader import make_reader

    from tva_ros.apps.analyze import run_analyze
    speeds = np.linspace(1500.0, 2400.0, N)
    times = [T0 + i * CYCLE_NS for i in range(N)]
    bag = write_run(tmp_path / 'run', speeds, times, damaged={10, 25} if case == 'undecodable' else set(),
                    crash=case == 'cut short')
    cfg = load_config('rubber')
    for name, processes in (('one', 1), ('two', 2)):
        a = run_analyze(bag, tmp_path / name, cfg, plots=False, progress=False, processes=processes)
        assert ('helper: results bag' in a.cpu_timings) == (processes == 2)

    def records(d):
        out = []
        for path in sorted((tmp_path / d / 'results_bag').glob('*.mcap')):
            with open(path, 'rb') as f:
                out += [(ch.topic, m.log_time, bytes(m.data) if ch.topic in (T.SPEED.name, T.PRESSURE.name) else None)
                        for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
        return out
    one, two = records('one'), records('two')
    assert one == two
    pressures = sum(1 for r in one if r[0] == T.PRESSURE.name)
    assert pressures == (N - 2 if case == 'undecodable' else N), pressures
