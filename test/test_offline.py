"""``tva analyze``: offline recomputation of a bag (no DDS), through ``tva_ros.apps.cli.main``.

* the sample run-up recorded live (bags/sample_runup): outputs exist, and the recomputed solver
  outputs in results_bag equal the ones the live solver published ('live == analyze');
* the same run recomputed for the no-damper engine (--config none) against Solver.solve;
* bags written by rosbags directly (MCAP and SQLite3, extra unrelated topics, remapped names,
  a single .mcap file) against Solver.solve of the inputs written;
* errors with clear messages (exit code 2): missing topic, wrong type, empty directory, not a
  bag; a truncated MCAP (analysed as far as it goes); bad pressure cycles (rejected, counted);
* throughput (printed, not asserted).
"""
from __future__ import annotations

import contextlib
import csv
import io
import math
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from tva_ros.apps import cli
from tva_ros.core.pipeline import Solver
from tva_ros.bags import open_bag
from tva_ros.core.config import load_config
from tva_ros.ros.messages import decode_pressure
from tva_ros.apps.analyze import analyze
from tva_ros.core.pressure import SyntheticPressure

RTOL = 1e-9
SPEED = '/engine/speed'
PRESSURE = '/engine/cylinder_pressure'
AMPLITUDE = '/tva/order_amplitude'
SECTION = '/tva/section_torque'
SUMMARY = '/tva/summary'
SAMPLE_CYCLES = 229
PNGS = ('order_amplitudes.png', 'order_map.png', 'end_torques.png', 'damper.png', 'alarm_timeline.png')
STORE = get_typestore(Stores.ROS2_JAZZY)


# ----------------------------------------------------------------------------- helpers

@pytest.fixture(scope='module')
def sample_bag() -> Path:
    return Path(__file__).resolve().parents[1] / 'bags' / 'sample_runup'


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """cli.main with stdout and stderr captured (usable in module-scoped fixtures)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def read_topic(bag_path: Path, topic: str) -> list[tuple[int, object]]:
    """(timestamp ns, rosbags message) of every message of one topic, in bag order."""
    with open_bag(bag_path) as bag:
        return [(t, bag.deserialize(raw, mt)) for _, t, mt, raw in bag.messages([topic])]


def labels(msg) -> list[str]:
    return [d.label for d in msg.layout.dim]


def array_of(msg) -> np.ndarray:
    return np.asarray(msg.data, dtype=float)[msg.layout.data_offset:].reshape([d.size for d in msg.layout.dim])


def rel_close(actual, expected, what: str, rtol: float = RTOL) -> None:
    actual, expected = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    assert actual.shape == expected.shape, f'{what}: shape {actual.shape} != {expected.shape}'
    # relative to each value, with a floor at 1e-12 of the largest (exact zeros, rounding near 0)
    scale = np.maximum(np.abs(expected), 1e-12 * max(np.abs(expected).max(), 1e-300))
    err = np.abs(actual - expected) / scale
    assert np.all(err <= rtol), f'{what}: max relative difference {err.max():.3g} (at {np.unravel_index(err.argmax(), err.shape)})'


def summary_values(msg) -> dict[str, float]:
    """The summary's name -> value without the solve time (measured live, 0 offline)."""
    return {n: float(v) for n, v in zip(msg.name, msg.position) if n != 'solve_time_ms'}


VIBRATORY = 2       # /tva/section_torque column of the vibratory peak (max |T - mean| over the cycle)


def assert_same_outputs(result_bag: Path, recorded_bag: Path, config: str = 'rubber') -> int:
    """Amplitudes, section torques and summaries of two bags: same count, labels, values (1e-9 rel).

    The vibratory-peak column of the section torques is also compared with Solver.solve of the
    recorded inputs.
    """
    n = None
    for topic in (AMPLITUDE, SECTION):
        got, want = read_topic(result_bag, topic), read_topic(recorded_bag, topic)
        assert len(got) == len(want), f'{topic}: {len(got)} messages, recorded {len(want)}'
        for i, ((_, g), (_, w)) in enumerate(zip(got, want)):
            assert labels(g) == labels(w), f'{topic}[{i}] labels'
            if topic == SECTION:
                assert labels(g)[1] == 'quantity:peak,mean,vibratory_peak'
            rel_close(array_of(g), array_of(w), f'{topic}[{i}]')
        n = len(got)
    _, speeds, pressures = bag_inputs(recorded_bag)
    r = Solver(load_config(config)).solve(speeds[:n], np.stack(pressures[:n]))
    for i, (_, g) in enumerate(read_topic(result_bag, SECTION)):
        rel_close(array_of(g)[:, VIBRATORY], [r.sections['front_end'].vibratory_peak_Nm[i],
                                              r.sections['rear_end'].vibratory_peak_Nm[i]],
                  f'{SECTION}[{i}] vibratory_peak vs Solver.solve')
    got, want = read_topic(result_bag, SUMMARY), read_topic(recorded_bag, SUMMARY)
    assert len(got) == len(want) == n
    for i, ((_, g), (_, w)) in enumerate(zip(got, want)):
        gv, wv = summary_values(g), summary_values(w)
        assert list(gv) == list(wv), f'{SUMMARY}[{i}] names'
        rel_close(list(gv.values()), list(wv.values()), f'{SUMMARY}[{i}]')
    return n


def publication_ordered(bag_path: Path, topics: list[str]) -> list[tuple[str, int, str, bytes]]:
    """(topic, log time, msgtype, raw) of an MCAP bag's messages in publication order, read with
    the mcap library (independent of tva_ros.bags): sorted by publish time (the recorder writes
    the publishers' source timestamps), ties and bags without publish times by log time."""
    from mcap.reader import make_reader
    rows = []
    paths = sorted(Path(bag_path).glob('*.mcap')) if Path(bag_path).is_dir() else [Path(bag_path)]
    assert paths, f'{bag_path}: no MCAP file'
    for path in paths:
        with open(path, 'rb') as f:
            for schema, channel, message in make_reader(f).iter_messages(topics=topics):
                rows.append((message.publish_time or message.log_time, message.log_time, channel.topic,
                             schema.name, bytes(message.data)))
    rows.sort(key=lambda r: (r[0], r[1]))
    return [(topic, log, mt, raw) for _, log, topic, mt, raw in rows]


def bag_inputs(bag_path: Path, n_cyl: int = 6) -> tuple[list[int], np.ndarray, list[np.ndarray]]:
    """(pressure log times, paired speeds, pressures) of a well-formed bag, in publication order:
    each pressure with the speed published just before it (the sample bag was recorded on sim
    time: cycles share log times, and a speed can be logged before the previous pressure)."""
    stamps, speeds, pressures, last = [], [], [], None
    with open_bag(bag_path) as bag:
        for topic, t, mt, raw in publication_ordered(bag_path, [SPEED, PRESSURE]):
            msg = bag.deserialize(raw, mt)
            if topic == SPEED:
                last = msg.data
            else:
                stamps.append(t)
                speeds.append(last)
                pressures.append(decode_pressure(msg, n_cyl))
    return stamps, np.array(speeds, dtype=float), pressures


# ---------------------------------------------------------------------- foreign bags (rosbags)

def ros_float64(x: float):
    return STORE.types['std_msgs/msg/Float64'](data=float(x))


def ros_pressure(p: np.ndarray, n_cyl_label: int | None = None):
    """A Float64MultiArray like tva_ros.ros.messages.pressure_message, as a rosbags object."""
    dim = STORE.types['std_msgs/msg/MultiArrayDimension']
    layout = STORE.types['std_msgs/msg/MultiArrayLayout']
    rows, cols = p.shape
    rows_label = rows if n_cyl_label is None else n_cyl_label
    return STORE.types['std_msgs/msg/Float64MultiArray'](
        layout=layout(dim=[dim(label='cylinder', size=rows_label, stride=rows * cols),
                           dim(label='crank_angle', size=cols, stride=cols)], data_offset=0),
        data=np.ascontiguousarray(p, dtype=np.float64).ravel())


def ros_string(text: str):
    return STORE.types['std_msgs/msg/String'](data=text)


def ros_image(stamp_ns: int):
    Time = STORE.types['builtin_interfaces/msg/Time']
    Header = STORE.types['std_msgs/msg/Header']
    return STORE.types['sensor_msgs/msg/Image'](
        header=Header(stamp=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id='camera'),
        height=4, width=4, encoding='mono8', is_bigendian=0, step=4,
        data=np.arange(16, dtype=np.uint8))


def synthetic_cycles(speeds_rpm: list[float], per_speed: int, n_samples: int = 720):
    """(speed, pressure (6, N)) per cycle: synthetic pressure, each cylinder at a slightly different load."""
    engine = load_config('rubber').engine
    model = SyntheticPressure(engine)
    loads = np.linspace(0.85, 1.0, engine.cylinders)
    out = []
    for n in speeds_rpm:
        p = model.traces_bar(np.full(engine.cylinders, n), loads, n_samples)      # (6, N)
        for k in range(per_speed):
            out.append((n + 0.5 * k, p * (1.0 + 0.002 * k)))
    return out


def write_foreign_bag(path: Path, cycles, *, storage=StoragePlugin.MCAP, speed_topic=SPEED,
                      pressure_topic=PRESSURE, pressure_type='std_msgs/msg/Float64MultiArray',
                      with_pressure=True, extras=True, bad: dict[int, str] | None = None) -> Path:
    """A rosbag2 bag written by rosbags (not by tva_ros): speed then pressure per cycle at the
    cycle's timing, plus unrelated topics (/tf_like String, /camera/image_raw Image).

    ``bad`` maps a cycle index to 'cylinders' (5 rows) or 'nan' (a NaN sample).
    """
    bad = bad or {}
    with Writer(path, version=9, storage_plugin=storage) as w:
        c_speed = w.add_connection(speed_topic, 'std_msgs/msg/Float64', typestore=STORE)
        c_pres = w.add_connection(pressure_topic, pressure_type, typestore=STORE) if with_pressure else None
        c_tf = w.add_connection('/tf_like', 'std_msgs/msg/String', typestore=STORE) if extras else None
        c_cam = w.add_connection('/camera/image_raw', 'sensor_msgs/msg/Image', typestore=STORE) if extras else None
        t = 1_000_000_000
        for i, (n, p) in enumerate(cycles):
            if c_tf is not None:
                w.write(c_tf, t, STORE.serialize_cdr(ros_string(f'frame {i}'), 'std_msgs/msg/String'))
            w.write(c_speed, t + 1_000, STORE.serialize_cdr(ros_float64(n), 'std_msgs/msg/Float64'))
            if c_pres is not None:
                if pressure_type == 'std_msgs/msg/String':
                    raw = STORE.serialize_cdr(ros_string('not a pressure'), pressure_type)
                else:
                    q = p
                    if bad.get(i) == 'cylinders':
                        q = p[:5]
                    elif bad.get(i) == 'nan':
                        q = p.copy()
                        q[2, 100] = math.nan
                    raw = STORE.serialize_cdr(ros_pressure(q), pressure_type)
                w.write(c_pres, t + 2_000_000, raw)
            if c_cam is not None:
                w.write(c_cam, t + 3_000_000, STORE.serialize_cdr(ros_image(t), 'sensor_msgs/msg/Image'))
            t += int(120.0 / n * 1e9)                   # one 4-stroke cycle at this speed
    return path


def expected_results(cycles, config: str = 'rubber'):
    solver = Solver(load_config(config))
    return solver, [solver.solve(n, p) for n, p in cycles]


def assert_matches_solver(result_bag: Path, cycles, config: str = 'rubber') -> None:
    """results_bag amplitudes, section torques and summaries equal Solver.solve of each cycle."""
    solver, expected = expected_results(cycles, config)
    amp, sec, summ = (read_topic(result_bag, t) for t in (AMPLITUDE, SECTION, SUMMARY))
    assert len(amp) == len(sec) == len(summ) == len(cycles)
    meas = solver.config.index(solver.config.measurement_station)
    for i, r in enumerate(expected):
        assert labels(amp[i][1])[1] == 'station:' + ','.join(solver.config.station_names)
        rel_close(array_of(amp[i][1]), r.amplitude_deg[0], f'{AMPLITUDE}[{i}]')
        rel_close(array_of(sec[i][1])[:, 0], [r.sections['front_end'].peak_Nm[0], r.sections['rear_end'].peak_Nm[0]],
                  f'{SECTION}[{i}] peak')
        rel_close(array_of(sec[i][1])[:, 1], [r.sections['front_end'].mean_Nm[0], r.sections['rear_end'].mean_Nm[0]],
                  f'{SECTION}[{i}] mean')
        rel_close(array_of(sec[i][1])[:, 2], [r.sections['front_end'].vibratory_peak_Nm[0],
                                              r.sections['rear_end'].vibratory_peak_Nm[0]], f'{SECTION}[{i}] vibratory_peak')
        s = summary_values(summ[i][1])
        rel_close([s['speed_rpm'], s['rear_end_torque_Nm'], s['pulley_max_amplitude_deg']],
                  [r.speed_rpm[0], r.sections['rear_end'].peak_Nm[0], r.amplitude_deg[0, :, meas].max()],
                  f'{SUMMARY}[{i}]')


# ------------------------------------------------------------------ a. the sample run-up

@pytest.fixture(scope='module')
def sample_analysis(sample_bag, tmp_path_factory):
    out = tmp_path_factory.mktemp('analyze_sample')
    t0 = time.perf_counter()
    code, stdout, stderr = run_cli(['analyze', sample_bag, '--out', out])
    return out, code, stdout, stderr, time.perf_counter() - t0


def test_sample_outputs(sample_analysis):
    out, code, stdout, stderr, _ = sample_analysis
    assert code == 0, stderr
    assert (out / 'results_bag' / 'metadata.yaml').is_file()
    assert list((out / 'results_bag').glob('*.mcap'))
    for png in PNGS:
        assert (out / png).stat().st_size > 1000, png
    with open(out / 'cycles.csv', newline='') as f:
        rows = list(csv.reader(f))
    header = rows[0]
    checks = [h for h in header[2:] if not h.startswith('level[')]
    assert header[:2] == ['time_s', 'speed_rpm']
    assert {'front_end_torque', 'rear_end_torque', 'order_amplitude[pulley]', 'damper_power[ring1]',
            'damper_power[ring2]', 'rubber_shear_stress[ring1]'} <= set(checks)
    assert header[2 + len(checks):] == [f'level[{c}]' for c in checks]
    assert len(rows) == 1 + SAMPLE_CYCLES
    assert {r[-1] for r in rows[1:]} <= {'OK', 'WARN', 'ERROR'}
    with open(out / 'amplitudes.csv', newline='') as f:
        arows = list(csv.reader(f))
    assert arows[0][:3] == ['time_s', 'speed_rpm', 'order_0.5_deg[pulley]']
    assert arows[0][-1] == 'order_12_deg[pulley]' and len(arows[0]) == 2 + 24
    assert len(arows) == 1 + SAMPLE_CYCLES
    summary = (out / 'summary.txt').read_text()
    assert f'{SAMPLE_CYCLES} cycles' in summary
    lines = summary.splitlines()
    for c in checks:                      # every check listed once with its verdict
        line = [ln for ln in lines if ln.split() and ln.split()[0] == c]
        assert len(line) == 1, f'{c} not listed in summary.txt:\n{summary}'
        assert line[0].split()[-1] in ('pass', 'FAIL'), line[0]
    # the run-up goes through the ring1 overload: some FAIL, some pass
    verdicts = {ln.split()[0]: ln.split()[-1] for ln in lines if ln.split() and ln.split()[0] in checks}
    assert 'FAIL' in verdicts.values() and 'pass' in verdicts.values()
    assert stdout.startswith(summary.splitlines()[0])


def test_live_equals_analyze(sample_analysis, sample_bag):
    out, code, _, stderr, _ = sample_analysis
    assert code == 0, stderr
    result_bag = out / 'results_bag'
    n = assert_same_outputs(result_bag, sample_bag)
    assert n == SAMPLE_CYCLES
    # analyze stamps each cycle with its pressure message's bag time; the live solver with its
    # (sim) clock when it solved: that time, or later by its processing delay, which at 4x real
    # time (the sample's time_scale) is up to a few cycles of engine time
    stamps, _, _ = bag_inputs(sample_bag)
    for i, ((t, g), (_, w)) in enumerate(zip(read_topic(result_bag, SUMMARY), read_topic(sample_bag, SUMMARY))):
        gs = g.header.stamp.sec * 10**9 + g.header.stamp.nanosec
        ws = w.header.stamp.sec * 10**9 + w.header.stamp.nanosec
        assert gs == t == stamps[i]
        assert abs(gs - ws) < 500_000_000, f'cycle {i}: stamp {gs} vs live {ws}'
    # the inputs are copied as they were recorded
    for topic in (SPEED, PRESSURE):
        assert [t for t, _ in read_topic(result_bag, topic)] == [t for t, _ in read_topic(sample_bag, topic)]
    with open_bag(result_bag) as bag:
        assert bag.message_counts['/tva/natural_frequencies'] == 1
        assert bag.message_counts['/diagnostics'] > 0 and bag.message_counts['/tva/alarm'] > 0


# ------------------------------------------------------------ b. another damper variant

def test_config_none_recomputes_no_damper_engine(sample_bag, tmp_path):
    code, _, stderr = run_cli(['analyze', sample_bag, '--out', tmp_path, '--config', 'none', '--no-plots'])
    assert code == 0, stderr
    assert not list(tmp_path.glob('*.png'))
    result_bag = tmp_path / 'results_bag'
    amp = read_topic(result_bag, AMPLITUDE)
    live_amp = read_topic(sample_bag, AMPLITUDE)
    assert len(amp) == SAMPLE_CYCLES
    stations = labels(amp[0][1])[1].partition(':')[2].split(',')
    live_stations = labels(live_amp[0][1])[1].partition(':')[2].split(',')
    assert stations == list(load_config('none').station_names)
    assert 'ring1' not in stations and 'ring2' not in stations
    assert {'ring1', 'ring2'} <= set(live_stations)

    # expectation computed independently, one cycle at a time, near the 6/I critical speed
    none = Solver(load_config('none'))
    crit = next(c for c in none.critical_speeds if c.order == 6 and c.mode == 1)
    stamps, speeds, pressures = bag_inputs(sample_bag)
    sec = read_topic(result_bag, SECTION)
    live_sec = read_topic(sample_bag, SECTION)
    near = np.flatnonzero(np.abs(speeds - crit.speed_rpm) < 40.0)
    assert near.size >= 3, (crit.speed_rpm, speeds.min(), speeds.max())
    for i in near:
        r = none.solve(speeds[i], pressures[i])
        got = array_of(sec[i][1])
        rel_close(got[1, 0], r.sections['rear_end'].peak_Nm[0], f'rear-end peak, cycle {i}')
        rel_close(array_of(amp[i][1]), r.amplitude_deg[0], f'amplitudes, cycle {i}')
        live_rear = array_of(live_sec[i][1])[1, 0]
        assert got[1, 0] > 1.5 * live_rear, f'{speeds[i]:.0f} r/min: no damper {got[1, 0]:.0f} Nm vs rubber {live_rear:.0f} Nm'
    # the no-damper rear-end torque peaks at the 6/I resonance
    rear = np.array([array_of(m)[1, 0] for _, m in sec])
    assert abs(speeds[int(rear.argmax())] - crit.speed_rpm) < 60.0
    assert 'engine_none' in (tmp_path / 'summary.txt').read_text()


# ----------------------------------------------------------------- c. bags tva did not write

FOREIGN_SPEEDS = [1200.0, 1650.0, 2100.0, 2450.0]


@pytest.fixture(scope='module')
def foreign_cycles():
    return synthetic_cycles(FOREIGN_SPEEDS, per_speed=5)          # 20 cycles


@pytest.mark.parametrize('storage', [StoragePlugin.MCAP, StoragePlugin.SQLITE3], ids=['mcap', 'sqlite3'])
def test_foreign_bag(tmp_path, foreign_cycles, storage):
    bag = write_foreign_bag(tmp_path / 'foreign', foreign_cycles, storage=storage)
    out = tmp_path / 'out'
    code, stdout, stderr = run_cli(['analyze', bag, '--out', out, '--no-plots'])
    assert code == 0, stderr
    assert_matches_solver(out / 'results_bag', foreign_cycles)
    with open_bag(out / 'results_bag') as rb:           # inputs copied, unrelated topics not
        assert rb.message_counts[SPEED] == rb.message_counts[PRESSURE] == len(foreign_cycles)
        assert '/camera/image_raw' not in rb.topics and '/tf_like' not in rb.topics
    assert f'{len(foreign_cycles)} cycles' in stdout
    assert 'rejected' not in (out / 'summary.txt').read_text()


def test_foreign_bag_remapped_names(tmp_path, foreign_cycles):
    bag = write_foreign_bag(tmp_path / 'dyno', foreign_cycles, speed_topic='/dyno/speed',
                            pressure_topic='/indicom/pressure')
    code, _, stderr = run_cli(['analyze', bag, '--out', tmp_path / 'plain', '--no-plots'])
    assert code == 2
    assert PRESSURE in stderr and 'topics present' in stderr and '/indicom/pressure' in stderr
    out = tmp_path / 'out'
    code, _, stderr = run_cli(['analyze', bag, '--out', out, '--no-plots', '--no-bag',
                               '--remap', '/dyno/speed:=/engine/speed',
                               '--remap', '/indicom/pressure:=/engine/cylinder_pressure'])
    assert code == 0, stderr
    assert not (out / 'results_bag').exists()
    code, _, stderr = run_cli(['analyze', bag, '--out', out, '--no-plots',
                               '--remap', '/dyno/speed:=/engine/speed',
                               '--remap', '/indicom/pressure:=/engine/cylinder_pressure'])
    assert code == 0, stderr
    assert_matches_solver(out / 'results_bag', foreign_cycles)
    with open_bag(out / 'results_bag') as rb:           # written under the contract names
        assert rb.message_counts[SPEED] == len(foreign_cycles) and '/dyno/speed' not in rb.topics


def test_single_mcap_file(tmp_path, foreign_cycles, sample_bag):
    bag = write_foreign_bag(tmp_path / 'foreign', foreign_cycles)
    files = list(bag.glob('*.mcap'))
    assert len(files) == 1
    out = tmp_path / 'out'
    code, _, stderr = run_cli(['analyze', files[0], '--out', out, '--no-plots'])
    assert code == 0, stderr
    assert_matches_solver(out / 'results_bag', foreign_cycles)
    # the sample's .mcap alone, without its metadata.yaml
    lone = tmp_path / 'lone.mcap'
    shutil.copy(sample_bag / 'sample_runup_0.mcap', lone)
    code, _, stderr = run_cli(['analyze', lone, '--out', tmp_path / 'out2', '--no-plots'])
    assert code == 0, stderr
    assert assert_same_outputs(tmp_path / 'out2' / 'results_bag', sample_bag) == SAMPLE_CYCLES


# ------------------------------------------------------------------------------ d. errors

def test_missing_pressure_topic(tmp_path, foreign_cycles, capsys):
    bag = write_foreign_bag(tmp_path / 'nopress', foreign_cycles[:3], with_pressure=False)
    assert cli.main(['analyze', str(bag), '--out', str(tmp_path / 'out')]) == 2
    err = capsys.readouterr().err
    assert err.startswith('tva analyze: ')
    assert PRESSURE in err and 'not in bag' in err
    assert 'topics present' in err
    for present in (SPEED, '/tf_like', '/camera/image_raw', 'sensor_msgs/msg/Image'):
        assert present in err, err


def test_pressure_topic_wrong_type(tmp_path, foreign_cycles, capsys):
    bag = write_foreign_bag(tmp_path / 'strpress', foreign_cycles[:3], pressure_type='std_msgs/msg/String')
    assert cli.main(['analyze', str(bag), '--out', str(tmp_path / 'out')]) == 2
    err = capsys.readouterr().err
    assert PRESSURE in err and 'std_msgs/msg/String' in err and 'std_msgs/msg/Float64MultiArray' in err, err


def test_truncated_mcap(tmp_path, sample_bag):
    data = (sample_bag / 'sample_runup_0.mcap').read_bytes()
    cut_dir = tmp_path / 'cut'
    cut_dir.mkdir()
    cut = cut_dir / 'cut_0.mcap'
    cut.write_bytes(data[:int(0.6 * len(data))])
    for bag, name in ((cut, 'file'), (cut_dir, 'dir')):
        out = tmp_path / f'out_{name}'
        code, stdout, stderr = run_cli(['analyze', bag, '--out', out, '--no-plots'])
        assert code == 0, stderr
        summary = (out / 'summary.txt').read_text()
        assert 'truncated' in summary, summary
        with open(out / 'cycles.csv', newline='') as f:
            n = len(list(csv.reader(f))) - 1
        assert 0 < n < SAMPLE_CYCLES
        assert f'{n} cycles' in summary.splitlines()[0]
        print(f'truncated at 60 % ({name}): {n} of {SAMPLE_CYCLES} cycles analysed')
        # what was analysed equals the live results of the same cycles
        got = read_topic(out / 'results_bag', AMPLITUDE)
        want = read_topic(sample_bag, AMPLITUDE)[:len(got)]
        assert len(got) == n
        for i, ((_, g), (_, w)) in enumerate(zip(got, want)):
            rel_close(array_of(g), array_of(w), f'truncated {AMPLITUDE}[{i}]')


def test_empty_directory(tmp_path, capsys):
    empty = tmp_path / 'empty'
    empty.mkdir()
    assert cli.main(['analyze', str(empty), '--out', str(tmp_path / 'out')]) == 2
    err = capsys.readouterr().err
    assert str(empty) in err and 'not a bag' in err, err


def test_not_a_bag(tmp_path, capsys):
    text = tmp_path / 'notes.txt'
    text.write_text('hello\n')
    assert cli.main(['analyze', str(text), '--out', str(tmp_path / 'out')]) == 2
    err = capsys.readouterr().err
    assert 'notes.txt' in err and 'unknown bag format' in err, err
    fake = tmp_path / 'fake.mcap'
    fake.write_bytes(b'this is not an mcap file at all' * 10)
    assert cli.main(['analyze', str(fake), '--out', str(tmp_path / 'out')]) == 2
    err = capsys.readouterr().err
    assert 'fake.mcap' in err and 'not an MCAP file' in err, err
    missing = tmp_path / 'nonexistent_bag'
    assert cli.main(['analyze', str(missing), '--out', str(tmp_path / 'out')]) == 2
    err = capsys.readouterr().err
    assert 'nonexistent_bag' in err and 'no such bag' in err, err


def test_bad_pressure_cycles_rejected_and_counted(tmp_path, foreign_cycles):
    bad = {3: 'cylinders', 7: 'nan', 12: 'cylinders', 17: 'nan'}
    bag = write_foreign_bag(tmp_path / 'bad', foreign_cycles, bad=bad)
    out = tmp_path / 'out'
    code, stdout, stderr = run_cli(['analyze', bag, '--out', out, '--no-plots'])
    assert code == 0, stderr
    good = [c for i, c in enumerate(foreign_cycles) if i not in bad]
    assert_matches_solver(out / 'results_bag', good)
    summary = (out / 'summary.txt').read_text()
    assert f'{len(good)} cycles' in summary.splitlines()[0]
    assert f'rejected: pressure {len(bad)}' in summary, summary
    # one note per rejection reason (the first occurrence): here the 5-cylinder cycle 3
    assert 'pressure has 5 cylinder rows, the engine has 6' in summary, summary
    with open(out / 'cycles.csv', newline='') as f:
        assert len(list(csv.reader(f))) - 1 == len(good)
    # the library call reports the same counts
    a = analyze(bag, load_config('rubber'))
    assert a.inputs.rejected == {'pressure': len(bad)}
    assert len(a.time_s) == len(good)


# --------------------------------------------------------------------------- e. throughput

def test_throughput(sample_bag, sample_analysis, capsys):
    cfg = load_config('rubber')
    t0 = time.perf_counter()
    a = analyze(sample_bag, cfg)
    wall = time.perf_counter() - t0
    assert len(a.time_s) == SAMPLE_CYCLES
    *_, cli_s = sample_analysis
    with capsys.disabled():
        print(f'\n[throughput] analyze of {SAMPLE_CYCLES} cycles: {a.cycles_per_s:.0f} cycles/s '
              f'(read + pair + solve {wall:.2f} s); whole `tva analyze` with results bag, CSVs, '
              f'plots: {cli_s:.2f} s ({SAMPLE_CYCLES / cli_s:.0f} cycles/s)')
