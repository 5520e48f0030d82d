"""Tooth-pitch compensation wired through the chain (issue 11), and the speed rate across a gap.

Independent references used here:
* the simulated wheel's own pitch errors (``sim.encoder.Wheel``), against what the calibration
  learns; the standard error against the hand-sized jitter figure omega sigma_t / sqrt(2 B);
* the pitch-error floor of the uncompensated integer orders, computed from the wheel's errors
  alone (a least-squares fit of -e on the edges), against what ``tva analyze`` measures;
* the true engine each bag was simulated from (measured.csv against its orders);
* the live per-cycle path against the batched offline path (the same rule for the speed rate).
Run with ``-s`` to see the per-order table of the wired chain.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import yaml  # noqa: E402

from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.errors import TvaError  # noqa: E402
from tva_ros.core.excitation import ORDERS  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.measurement.channel import MeasuredChannel, MismatchBand  # noqa: E402
from tva_ros.measurement.encoder import (MAX_RATE_GAP_CYCLES, EncoderCycle, PitchCompensation,  # noqa: E402
                                         SpeedRateTracker, fit_orders, rate_across, rates_across_gaps)
from tva_ros.measurement.wheel import (WheelCalibration, WheelFileError, learn_wheel,  # noqa: E402
                                       load_wheel_calibration, parse_pitch_files)
from tva_ros.sim.encoder import Wheel, ramp_cycles, run_edges, station_phasors  # noqa: E402
from tva_ros.sim.measured_run import measured_ramp  # noqa: E402

TOPIC = '/engine/crank_encoder'
TOL_ABS_DEG, TOL_REL = 0.004, 0.02


def spin(wheel: Wheel, cycles: int, speed_rpm: float, seed: int) -> np.ndarray:
    """Calibration cycles of a wheel spun without vibration (bench spindle), all disturbances."""
    return run_edges(wheel, np.full(cycles, speed_rpm), 0.0, np.zeros((cycles, 24)), rng=np.random.default_rng(seed))


def true_errors(wheel: Wheel, cal: WheelCalibration) -> np.ndarray:
    """The simulated wheel's pitch errors at the calibration's table angles."""
    angles, pos = wheel.cycle_edges()
    by_angle = dict(zip(np.round(np.mod(angles[:-1], 360.0), 6), wheel.pitch_error_deg[pos[:-1]]))
    return np.array([by_angle[round(a, 6)] for a in cal.pitch.angle_mod360_deg])


def pitch_floor(wheel: Wheel) -> np.ndarray:
    """The orders (24,) rad that the wheel's fixed pitch errors alone put into a cycle."""
    angles, pos = wheel.cycle_edges()
    x, _, _ = fit_orders(np.radians(angles[:-1])[None], -np.radians(wheel.pitch_error_deg[pos[:-1]])[None])
    return x[0]


# --------------------------------------------------------------------------- learning and the file

def test_learned_errors_match_the_wheel_and_the_standard_error_is_the_jitters(tmp_path):
    wheel = Wheel.toothed(60, 2).with_pitch_errors(0.01, np.random.default_rng(3))
    edges = spin(wheel, 60, 800.0, 4)
    cal = learn_wheel(edges[:, 0], edges[:, 1], 0.0, None, encoder_topic=TOPIC, station='pulley')
    assert cal.edges_per_revolution == 58 and cal.pitch.cycles == 60
    err = cal.pitch.error_deg - true_errors(wheel, cal)
    std = cal.pitch.std_error_deg
    # hand-sized: 0.2 us of jitter at 800 r/min is 4800 deg/s x 0.2 us = 0.00096 deg per edge,
    # two samples per cycle -> / sqrt(120); the cycle's own duration jitter adds a little
    hand = 4800.0 * 0.2e-6 / math.sqrt(2 * 60)
    assert 0.8 * hand < np.median(std) < 1.6 * hand
    # the learned errors scatter about the wheel's as their standard errors say
    assert 0.6 < np.sqrt(np.mean(err ** 2)) / np.sqrt(np.mean(std ** 2)) < 1.6
    assert np.abs(err).max() < 5 * std.max()
    # the file round trip keeps every number to its printed precision
    path = cal.save(tmp_path / 'wheel.yaml')
    back = load_wheel_calibration(path)
    assert back.source == str(path) and back.encoder_topic == TOPIC and back.station == 'pulley'
    assert np.array_equal(back.pitch.angle_mod360_deg, np.round(cal.pitch.angle_mod360_deg, 6))
    assert np.allclose(back.pitch.error_deg, cal.pitch.error_deg, rtol=1e-5, atol=1e-12)
    assert np.allclose(back.pitch.std_error_deg, std, rtol=1e-3)
    text = path.read_text()
    assert 'kind: tva_ros wheel calibration' in text and 'angle_mod360_deg: 342.0' in text and '348.0' not in text


def good_file(tmp_path) -> Path:
    wheel = Wheel.toothed(36, 1).with_pitch_errors(0.01, np.random.default_rng(5))
    edges = spin(wheel, 10, 1000.0, 6)
    return learn_wheel(edges[:, 0], edges[:, 1], 0.0, None, encoder_topic=TOPIC).save(tmp_path / 'good.yaml')


def _edit(tmp_path, change) -> Path:
    doc = yaml.safe_load(good_file(tmp_path).read_text())
    change(doc)
    path = tmp_path / 'bad.yaml'
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize('change, words', [
    (lambda d: d.update(kind='tva_ros calibration'), 'is not a wheel calibration file'),
    (lambda d: d.update(version=2), 'version 2'),
    (lambda d: d.pop('edges'), "missing key 'edges'"),
    (lambda d: d['wheel'].pop('edges_per_revolution'), 'missing key wheel.edges_per_revolution'),
    (lambda d: d['edges'][3].pop('error_deg'), "edges[3] is missing key 'error_deg'"),
    (lambda d: d['edges'][4].update(error_deg=float('nan')), 'edges[4].error_deg is not finite'),
    (lambda d: d['edges'][2].update(angle_mod360_deg='ten'), 'must be a number'),
    (lambda d: d['wheel'].update(edges_per_revolution=58), '35 edges listed, wheel.edges_per_revolution says 58'),
    (lambda d: d['edges'][5].update(angle_mod360_deg=0.0), 'angle_mod360_deg must increase'),
    (lambda d: d['edges'][1].update(error_deg=3.0), 'is not a tooth-pitch error'),
    (lambda d: d['learned'].update(cycles=0), 'learned.cycles must be a positive integer'),
], ids=['kind', 'version', 'edges', 'count-key', 'error-key', 'nan', 'type', 'count', 'order', 'size', 'cycles'])
def test_loader_names_the_problem(tmp_path, change, words):
    with pytest.raises(WheelFileError, match=None) as info:
        load_wheel_calibration(_edit(tmp_path, change))
    assert words in str(info.value) and isinstance(info.value, TvaError)


def test_loader_refuses_other_files(tmp_path, repo_root):
    with pytest.raises(WheelFileError, match='not found'):
        load_wheel_calibration(tmp_path / 'none.yaml')
    config = repo_root / 'tva_ros' / 'data' / 'config' / 'engine_none.yaml'
    with pytest.raises(WheelFileError, match='is not a wheel calibration file'):
        load_wheel_calibration(config)
    (tmp_path / 'broken.yaml').write_text('kind: [unclosed\n')
    with pytest.raises(WheelFileError, match='is not YAML'):
        load_wheel_calibration(tmp_path / 'broken.yaml')


def test_pitch_files_are_assigned_to_their_encoders(tmp_path):
    path = good_file(tmp_path)
    assert list(parse_pitch_files([str(path)], [TOPIC])) == [TOPIC]
    assert list(parse_pitch_files(f'/engine/other={path}', [TOPIC, '/engine/other'])) == ['/engine/other']
    with pytest.raises(WheelFileError, match='is not an encoder topic here'):
        parse_pitch_files([f'/engine/x={path}'], [TOPIC])
    with pytest.raises(WheelFileError, match='two wheel calibration files'):
        parse_pitch_files([str(path), f'{TOPIC}={path}'], [TOPIC])


def test_a_file_of_another_wheel_is_refused_not_mis_keyed():
    """A 360-edge table covers every edge of a 60-2 wheel by key (6 deg steps), but not by count;
    a 36-1 table not even by key; the wheel it was learned on passes."""
    w360 = Wheel.toothed(360)
    e360 = spin(w360, 3, 1000.0, 1)
    table = PitchCompensation.learn(e360[:, 0], e360[:, 1])
    e60 = spin(Wheel.toothed(60, 2), 2, 1000.0, 2)
    why = table.wheel_problem(e60[:, 0])
    assert all('360 edges per revolution' in w and '116 edges (58 per revolution)' in w for w in why)
    e36 = spin(Wheel.toothed(36, 1, offset_deg=3.0), 1, 1000.0, 3)
    t60 = PitchCompensation.learn(e60[:, 0], e60[:, 1])
    t36 = PitchCompensation.learn(e36[:, 0], e36[:, 1])
    assert 'another wheel' in t60.wheel_problem(e36[:, 0])[0]
    e36b = spin(Wheel.toothed(36, 1), 1, 1000.0, 3)          # same wheel, other angle offset
    assert 'not in the wheel calibration' in t36.wheel_problem(e36b[:, 0])[0]
    assert t60.wheel_problem(e60[:, 0]) == ['', ''] and t36.wheel_problem(e36[:, 0]) == ['']
    # the channel rejects such a cycle live with that reason, and offline refuses the file
    cfg = load_config('none')
    res = Solver(cfg).solve([1000.0], SyntheticPressure_traces(cfg, [1000.0]))
    ch = MeasuredChannel(cfg, pitch={TOPIC: table})
    m, rejected = ch.process({TOPIC: EncoderCycle.from_array(e60[0])}, res)
    assert not m.present.any() and '360 edges per revolution' in rejected[TOPIC]
    with pytest.raises(WheelFileError, match='does not fit the wheel of /engine/crank_encoder'):
        ch.process_batch([{TOPIC: EncoderCycle.from_array(e60[0])}], res)
    # live, cycle after cycle (the lookup is cached per topic): only the foreign cycle is rejected
    ch = MeasuredChannel(cfg, pitch={TOPIC: t60})
    seen = [bool(ch.process({TOPIC: EncoderCycle.from_array(e)}, res)[1]) for e in (e60[0], e36[0], e60[1], e60[0])]
    assert seen == [False, True, False, False]


def SyntheticPressure_traces(cfg, speeds):
    from tva_ros.core.pressure import SyntheticPressure
    base = SyntheticPressure(cfg.engine).traces_bar(np.asarray(speeds), 1.0, 720)
    return np.repeat(base[:, None, :], cfg.engine.cylinders, axis=1)


# --------------------------------------------------------------------------- the speed rate across a gap

def test_rate_across_a_gap_is_the_ramps_rate():
    """Cycle durations of a 25 r/min/s ramp: the difference across k missing cycles gives 25
    to far below the 3 % that would matter for the 0.5th order (hand-sized: alpha T^2 / 2 pi^2)."""
    speeds, _ = ramp_cycles(1000.0, 1100.0, 25.0)
    dur = 120.0 / speeds
    for steps in (1, 2, 3, 5):
        r = rate_across(dur[:-steps], dur[steps:], steps)
        assert np.abs(r / 25.0 - 1.0).max() < 1e-3
    # the tracker and the batch function: the same numbers, and the gap limit
    usable = np.ones(dur.size, dtype=bool)
    usable[[5, 9, 10, 20, 21, 22, 23, 24]] = False
    skipped = np.zeros(dur.size, dtype=int)
    skipped[15] = 2                                  # two pressures lost before cycle 15
    batch = rates_across_gaps(np.arange(dur.size), dur, usable, skipped)
    tracker, live = SpeedRateTracker(), []
    for k in range(dur.size):
        tracker.skip(skipped[k])
        live.append(tracker.rate(dur[k]))
        tracker.accept(dur[k]) if usable[k] else tracker.skip()
    assert np.array_equal(np.array(live), batch)
    assert batch[0] == 0.0 and batch[25] == 0.0          # first cycle; after 5 > MAX_RATE_GAP_CYCLES unusable
    assert MAX_RATE_GAP_CYCLES == 4
    # cycle 15 is differenced with 14 over 3 steps (the lost pressures' cycles counted; this
    # synthetic list has them not really missing, so only the arithmetic is checked there)
    assert batch[15] == rate_across(dur[14], dur[15], 3)
    keep = np.setdiff1d(np.arange(1, dur.size), [15, 25])
    assert np.abs(batch[keep] / 25.0 - 1.0).max() < 2e-3


def test_dropped_cycles_in_a_run_up_keep_the_half_order():
    """25 r/min/s run-up (truth = configuration, no pitch errors): cycles without encoder, with a
    rejected encoder. The 0.5th order after each gap stays within
    2 % + 0.004 deg of the model, live and batch alike; after a gap longer than the limit the
    rate restarts at 0 and the false 0.5th order of about 0.1 deg shows (the check can fail)."""
    cfg = load_config('none')
    r = measured_ramp(cfg, {}, 1000.0, 1400.0, 25.0, pitch_rms_deg=0.0, seed=9)
    res = Solver(cfg).solve(r.speed_rpm, r.pressure_bar)
    encs = [{TOPIC: EncoderCycle.from_array(e)} for e in r.edges]
    n = len(encs)
    gaps = np.zeros(n, dtype=int)
    for b in (10, 30, 31, 50, 51, 52, 53):             # no encoder: 1, 2 and 4 cycles
        encs[b] = {}
    bad = r.edges[70].copy()
    bad[1, 10:60] = 0.5 * (bad[1, 10:60] + bad[1, 11:61])  # times that do not follow the angles
    encs[70] = {TOPIC: EncoderCycle.from_array(bad)}
    for b in range(110, 116):                          # 6 cycles: beyond the limit
        encs[b] = {}
    after = [11, 32, 54, 71]
    batch, rejected = MeasuredChannel(cfg).process_batch(encs, res, gaps)
    assert [b for b, _, _ in rejected] == [70]
    ch, live = MeasuredChannel(cfg), []
    for b in range(n):
        m, _ = ch.process(encs[b], res.cycle(b), gaps[b])
        live.append(m.amplitude_deg[0, 0])
    live = np.array(live)
    assert np.array_equal(np.isnan(live), np.isnan(batch.amplitude_deg[:, 0]))
    assert np.nanmax(np.abs(live - batch.amplitude_deg[:, 0])) < 1e-12
    true_half = batch.model_amplitude_deg[:, 0, 0]
    phasor = lambda amp, ph: amp * np.exp(1j * np.radians(ph))                      # noqa: E731
    err = np.abs(phasor(batch.amplitude_deg[:, 0, 0], batch.phase_deg[:, 0, 0])
                 - phasor(true_half, batch.model_phase_deg[:, 0, 0]))               # complex: amplitude and phase
    tol = TOL_REL * true_half + TOL_ABS_DEG
    print(f"\n0.5th order complex error after gaps {np.round(err[after], 5)} deg "
          f"(tolerance {np.round(tol[after], 4)}); "
          f"rate restarted at 0: {err[0]:.4f}, {err[116]:.4f} deg")
    assert (err[after] <= tol[after]).all(), err[after]
    assert err[116] > 0.05 and err[0] > 0.05                     # restarted at 0: the false half order
    ok = ~np.isnan(err)
    ok[[0, 116]] = False
    assert np.mean(err[ok] <= tol[ok]) == 1.0
    worst, _ = batch.mismatch(MismatchBand())
    assert np.nanmax(worst[after]) < 0.3


def test_lost_pressures_are_differenced_across():
    """Two pressures really lost before a cycle (their cycles removed from the run): with the
    count the pairing gives (``Cycle.skipped``), the rate spans three cycle steps and the 0.5th
    order is right; taken as consecutive (count 0) it is not."""
    cfg = load_config('none')
    r = measured_ramp(cfg, {}, 1000.0, 1200.0, 25.0, pitch_rms_deg=0.0, seed=10)
    keep = np.r_[0:40, 42:r.speed_rpm.size]
    res = Solver(cfg).solve(r.speed_rpm[keep], r.pressure_bar[keep])
    encs = [{TOPIC: EncoderCycle.from_array(r.edges[k])} for k in keep]
    gaps = np.zeros(keep.size, dtype=int)
    gaps[40] = 2
    right, _ = MeasuredChannel(cfg).process_batch(encs, res, gaps)
    wrong, _ = MeasuredChannel(cfg).process_batch(encs, res)
    half = right.model_amplitude_deg[40, 0, 0] * np.exp(1j * np.radians(right.model_phase_deg[40, 0, 0]))
    tol = TOL_REL * abs(half) + TOL_ABS_DEG
    for m, good in ((right, True), (wrong, False)):
        x = m.amplitude_deg[40, 0, 0] * np.exp(1j * np.radians(m.phase_deg[40, 0, 0]))
        assert (abs(x - half) <= tol) == good


def test_pairing_counts_the_lost_cycles():
    from tva_ros.monitoring.pairing import InputPairing
    from tva_ros.core.pipeline import InputError
    p = InputPairing(5000.0)
    good = (lambda: (np.ones((6, 720)) * 2.0, 'k'))
    other = (lambda: (np.ones((6, 720)) * 3.0, 'k'))

    def bad():
        raise InputError('broken')
    ms = 1_000_000
    p.speed(0, 1000.0)
    assert p.pressure(1 * ms, good).skipped == 0
    assert p.pressure(2 * ms, good).reason == 'duplicate'          # the same cycle again: none lost
    p.speed(3 * ms, 1000.0)
    assert p.pressure(4 * ms, bad).reason == 'pressure'
    assert p.pressure(5 * ms, bad).reason == 'pressure'
    c = p.pressure(6 * ms, other)
    assert c.gap and c.skipped == 2
    p.speed(7 * ms, 1000.0)
    assert p.pressure(8 * ms, good).skipped == 0


# --------------------------------------------------------------------------- the wired chain

@pytest.fixture(scope='module')
def chain(tmp_path_factory):
    pytest.importorskip('rclpy')
    from tva_ros.bench.wheel_calibration import run_chain
    return run_chain(tmp_path_factory.mktemp('wheel_chain'))


def test_wired_chain_meets_the_target_with_the_file(chain):
    """Calibration bag and run-up bag of the same wheel, tva calibrate-wheel, tva analyze with and
    without --pitch-file: with it >= 99 % of (cycle, order) within 2 % + 0.004 deg of the truth;
    without it the integer orders sit on the floor the wheel's pitch errors predict."""
    from tva_ros.bench.wheel_calibration import WHEEL_SEED, table
    print('\n' + chain.summary + table(chain))
    ok_file, ok_plain = chain.within('compensated'), chain.within('plain')
    assert ok_file.mean() >= 0.99
    integer = np.isclose(np.asarray(ORDERS) % 1.0, 0.0)
    wheel = Wheel.toothed(60, 2).with_pitch_errors(0.01, np.random.default_rng(WHEEL_SEED))
    floor = pitch_floor(wheel)
    err_plain = chain.plain_phasor_rad - chain.truth_phasor_rad
    # the uncompensated integer orders are off by the floor (plus jitter): the file removes it
    assert np.percentile(np.degrees(np.abs(err_plain[:, integer] - floor[integer])), 99) < 0.0025
    worst = int(np.argmax(np.abs(floor) * integer))
    assert math.degrees(abs(floor[worst])) > 0.75 * TOL_ABS_DEG   # this wheel's floor alone nearly fills 0.004 deg
    assert ok_plain[:, worst].mean() < 0.9 and ok_file[:, worst].mean() >= 0.99
    assert 'rms pitch error' in chain.summary and 'per-edge standard error' in chain.summary


def test_calibrate_wheel_warns_on_a_run_near_resonance(tmp_path):
    """A 'calibration' through the 6/I resonance of the undamped engine: the model's damping
    uncertainty moves the integer orders far more than the pitch errors: the verb warns."""
    pytest.importorskip('rclpy')
    from tva_ros.apps import cli
    from tva_ros.ros.input_bag import write_input_bag
    cfg = load_config('none')
    bag = write_input_bag(tmp_path / 'resonance', measured_ramp(cfg, {}, 2100.0, 2250.0, 25.0, seed=1, wheel_seed=42))
    out = tmp_path / 'w.yaml'
    import contextlib
    import io
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        assert cli.main(['calibrate-wheel', str(bag), '--config', 'none', '--out', str(out)]) == 0
    assert 'WARNING' in text.getvalue() and 'not a good calibration run' in text.getvalue()
    assert load_wheel_calibration(out).warning


def test_analyze_refuses_a_file_of_another_wheel(tmp_path, capsys):
    pytest.importorskip('rclpy')
    from tva_ros.apps import cli
    from tva_ros.ros.input_bag import write_input_bag
    cfg = load_config('none')
    bag = write_input_bag(tmp_path / 'run', measured_ramp(cfg, {}, 1000.0, 1100.0, 25.0, seed=2))
    w = Wheel.toothed(36, 1).with_pitch_errors(0.01, np.random.default_rng(1))
    e = spin(w, 5, 900.0, 1)
    path = learn_wheel(e[:, 0], e[:, 1], 0.0, None, encoder_topic=TOPIC).save(tmp_path / 'w36.yaml')
    code = cli.main(['analyze', str(bag), '--config', 'none', '--out', str(tmp_path / 'o'), '--no-bag', '--no-plots',
                     '--pitch-file', str(path)])
    err = capsys.readouterr().err
    assert code == 2 and 'w36.yaml does not fit the wheel of /engine/crank_encoder' in err and '35 edges' in err
    code = cli.main(['analyze', str(bag), '--config', 'none', '--out', str(tmp_path / 'o'), '--no-bag', '--no-plots',
                     '--pitch-file', str(tmp_path / 'missing.yaml')])
    assert code == 2 and 'not found' in capsys.readouterr().err
    # a bag without the encoder: analysed as before, and the summary says the file was not used
    from tva_ros.apps.analyze import analyze
    plain = write_input_bag(tmp_path / 'no_encoder', measured_ramp(cfg, {}, 1000.0, 1050.0, 25.0, seed=2),
                            encoder=False)
    a = analyze(plain, cfg, pitch=parse_pitch_files([str(path)], [TOPIC]))
    assert a.measured is None and any('w36.yaml not used: the bag has no /engine/crank_encoder' in p
                                      for p in a.inputs.problems)
    code = cli.main(['calibrate-wheel', str(plain), '--config', 'none', '--out', str(tmp_path / 'x.yaml')])
    assert code == 2 and 'no usable encoder cycle on /engine/crank_encoder' in capsys.readouterr().err
    assert not (tmp_path / 'x.yaml').exists()


def test_fleet_and_calibrate_take_the_file(tmp_path, capsys):
    """--pitch-file flows through tva analyze over several bags (fleet workers) and tva calibrate:
    each run's measured.csv is the single-bag analysis with the file, not the one without."""
    pytest.importorskip('rclpy')
    import csv

    from tva_ros.apps import cli
    from tva_ros.apps.analyze import analyze
    from tva_ros.ros.input_bag import write_input_bag
    cfg = load_config('none')
    bags = [write_input_bag(tmp_path / f'run{k}', measured_ramp(cfg, {}, 1000.0, 1080.0, 25.0, seed=20 + k,
                                                                 wheel_seed=42)) for k in (1, 2)]
    cal = measured_ramp(cfg, {}, 800.0, 900.0, 25.0, seed=30, wheel_seed=42)
    from tva_ros.measurement.encoder import speed_rate_rpm_per_s
    path = learn_wheel(cal.edges[:, 0], cal.edges[:, 1], speed_rate_rpm_per_s(cal.edges[:, 1, -1]), None,
                       encoder_topic=TOPIC).save(tmp_path / 'wheel.yaml')
    import contextlib
    import io
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(['analyze', *map(str, bags), '--config', 'none', '--out', str(tmp_path / 'fleet'), '--workers',
                         '1', '--no-plots', '--no-bag', '--pitch-file', str(path)]) == 0
    pitch = parse_pitch_files([str(path)], [TOPIC])
    for bag in bags:
        rows = list(csv.DictReader(open(tmp_path / 'fleet' / bag.name / 'measured.csv')))
        amp = np.array([float(r['amplitude_deg']) for r in rows])
        with_file = analyze(bag, cfg, pitch=pitch).measured.amplitude_deg[:, 0].ravel()
        without = analyze(bag, cfg).measured.amplitude_deg[:, 0].ravel()
        assert np.allclose(amp, with_file, rtol=1e-5, atol=1e-9)
        assert np.abs(amp - without).max() > 1e-4
    # tva calibrate hands the file to the same channel: one of another wheel is refused there too
    w36 = Wheel.toothed(36, 1).with_pitch_errors(0.01, np.random.default_rng(1))
    e = spin(w36, 5, 900.0, 1)
    other = learn_wheel(e[:, 0], e[:, 1], 0.0, None, encoder_topic=TOPIC).save(tmp_path / 'w36.yaml')
    code = cli.main(['calibrate', str(bags[0]), '--config', 'none', '--out', str(tmp_path / 'cal'),
                     '--pitch-file', str(other)])
    assert code == 2 and 'does not fit the wheel' in capsys.readouterr().err
