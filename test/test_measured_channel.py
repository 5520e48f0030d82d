"""The measured channel wired in (issue 11 phase 2), without DDS: pairing, decoder, per-cycle
processing, alarms, ``tva analyze`` and ``tva calibrate`` on bags made as a dyno records them.

Independent references: the "true" engine each simulated bag was made from (its damping, its
aged damper), the model's own phasors (the encoder simulation is the inverse of the
processing), and the batched offline path against the live per-cycle path.
"""
from __future__ import annotations

import csv
import functools
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip('rclpy')

from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from tva_ros.apps import cli  # noqa: E402
from tva_ros.apps.analyze import MEASURED_COLUMNS, analyze  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.limits import Level  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.measurement.channel import (ChannelError, EncoderSpec, MeasuredChannel, MismatchBand,  # noqa: E402
                                         calibration_parameters, parse_encoders)
from tva_ros.measurement.encoder import EncoderCycle, EncoderError  # noqa: E402
from tva_ros.monitoring.alarms import AlarmState  # noqa: E402
from tva_ros.monitoring.pairing import Cycle, InputPairing, Rejection  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402
from tva_ros.ros.input_bag import write_input_bag  # noqa: E402
from tva_ros.ros.messages import decode_encoder, encoder_message  # noqa: E402
from tva_ros.sim.encoder import Wheel, cycle_edges  # noqa: E402
from tva_ros.sim.measured_run import measured_ramp  # noqa: E402

MS = 1_000_000
TOPIC = T.ENCODER.name


def edges(speed=2000.0, phasor=None):
    return cycle_edges(Wheel.toothed(60, 2), speed, 0.0, np.zeros(24) if phasor is None else phasor, rng=None)


# --------------------------------------------------------------------------- decoder and pairing

def test_encoder_message_round_trip_and_bad_layouts():
    e = edges()
    cyc = decode_encoder(encoder_message(e))
    assert np.array_equal(cyc.as_array(), e) and cyc.n_edges == 116
    msg = encoder_message(e)
    msg.layout.dim[0].label = 'quantity:time_s,nominal_angle_deg'
    with pytest.raises(EncoderError, match='expected "quantity:nominal_angle_deg,time_s"'):
        decode_encoder(msg)
    flat = Float64MultiArray(data=list(e.ravel()))
    flat.layout.dim = [MultiArrayDimension(label='edge', size=e.size, stride=e.size)]
    with pytest.raises(EncoderError, match='1 dimension'):
        decode_encoder(flat)
    short = encoder_message(e)
    short.data = short.data[:-3]
    with pytest.raises(EncoderError, match='layout says 2 x'):
        decode_encoder(short)
    for change, match in ((lambda a: a[0].__setitem__(5, a[0][4]), 'nominal angles must increase'),
                          (lambda a: a[1].__setitem__(7, a[1][6]), 'edge times must increase'),
                          (lambda a: a[1].__setitem__(9, math.nan), 'not finite')):
        bad = e.copy()
        change(bad)
        with pytest.raises(EncoderError, match=match):
            decode_encoder(encoder_message(bad))
    few = cycle_edges(Wheel.toothed(24, 1), 2000.0, 0.0, np.zeros(24), rng=None)   # 46 edges < 50
    with pytest.raises(EncoderError, match='order 12 needs at least 50'):
        decode_encoder(encoder_message(few))


def _pairing():
    return InputPairing(6000.0)


def _decode_ok(e):
    return lambda: EncoderCycle.from_array(e)


def _pressure():
    return lambda: (np.ones((6, 360)) * 2.0, ('layout',))


def test_encoder_belongs_to_the_pressure_that_follows_it():
    p = _pairing()
    e1, e2 = edges(2000.0), edges(2010.0)
    assert p.speed(0, 2000.0) is None
    assert p.encoder(TOPIC, 1 * MS, _decode_ok(e1)) is None
    c = p.pressure(2 * MS, _pressure())
    assert isinstance(c, Cycle) and np.array_equal(c.encoders[TOPIC].as_array(), e1) and not c.gap
    # the next cycle: no encoder -> none attached (the earlier one is not reused)
    assert p.speed(60 * MS, 2010.0) is None
    c = p.pressure(62 * MS, lambda: (np.ones((6, 360)) * 2.5, ('layout',)))
    assert isinstance(c, Cycle) and c.encoders == {}
    # two encoder messages before one pressure: the earlier is another cycle's (rejected when the
    # pressure shows it: the later one is taken)
    p.speed(120 * MS, 2010.0)
    assert p.encoder(TOPIC, 121 * MS, _decode_ok(e1)) is None
    assert p.encoder(TOPIC, 122 * MS, _decode_ok(e2)) is None
    c = p.pressure(123 * MS, lambda: (np.ones((6, 360)) * 3.0, ('layout',)))
    assert np.array_equal(c.encoders[TOPIC].as_array(), e2)
    [(topic, r)] = p.encoder_rejections
    assert topic == TOPIC and r.reason == 'encoder_cycle' and 'two encoder messages' in r.detail
    # an encoder published before a pressure already handled: another cycle's
    r = p.encoder(TOPIC, 122_500_000 + 1, _decode_ok(e1))
    assert r.reason == 'encoder_cycle' and 'another cycle' in r.detail
    # a bad encoder message: reason 'encoder', the cycle is solved without it
    r = p.encoder(TOPIC, 180 * MS, lambda: EncoderCycle.from_array(np.zeros((3, 5))))
    assert r.reason == 'encoder' and '(2, E)' in r.detail


def test_next_cycles_encoder_received_before_this_cycles_pressure_waits_for_its_own():
    """Received out of publication order (separate DDS readers; a bag recorded without publish
    times): encoder k, encoder k+1, pressure k, pressure k+1 by arrival, stamped in the order the
    source published them. Each pressure takes the encoder published before it, nothing rejected."""
    p = _pairing()
    e1, e2 = edges(2000.0), edges(2010.0)
    assert p.speed(0, 2000.0) is None
    assert p.encoder(TOPIC, 1 * MS, _decode_ok(e1)) is None
    assert p.speed(60 * MS, 2010.0) is None
    assert p.encoder(TOPIC, 61 * MS, _decode_ok(e2)) is None       # cycle 2's, before cycle 1's pressure
    c1 = p.pressure(2 * MS, _pressure())
    assert isinstance(c1, Cycle) and np.array_equal(c1.encoders[TOPIC].as_array(), e1)
    assert c1.speed_rpm == 2000.0 and p.encoder_rejections == []
    c2 = p.pressure(62 * MS, lambda: (np.ones((6, 360)) * 2.5, ('layout',)))
    assert isinstance(c2, Cycle) and np.array_equal(c2.encoders[TOPIC].as_array(), e2)
    assert c2.speed_rpm == 2010.0 and p.encoder_rejections == [] and not c2.gap


def test_encoders_without_pressures_are_bounded():
    """Pressures stop, encoders go on: at most MAX_PENDING_ENCODERS wait, the oldest is dropped."""
    from tva_ros.monitoring.pairing import MAX_PENDING_ENCODERS
    p = _pairing()
    p.speed(0, 2000.0)
    results = [p.encoder(TOPIC, (1 + 60 * k) * MS, _decode_ok(edges())) for k in range(MAX_PENDING_ENCODERS + 2)]
    assert results[:MAX_PENDING_ENCODERS] == [None] * MAX_PENDING_ENCODERS
    assert [r.reason for r in results[MAX_PENDING_ENCODERS:]] == ['encoder_cycle'] * 2
    assert 'two encoder messages before one pressure' in results[-1].detail


def test_a_rejected_pressure_drops_its_encoder_and_marks_a_gap():
    p = _pairing()
    p.speed(0, 2000.0)
    p.encoder(TOPIC, 1 * MS, _decode_ok(edges()))
    from tva_ros.core.pipeline import InputError

    def bad():
        raise InputError('pressure has 5 cylinder rows, the engine has 6')
    r = p.pressure(2 * MS, bad)
    assert isinstance(r, Rejection) and r.reason == 'pressure'
    assert [(t, x.reason) for t, x in p.encoder_rejections] == [(TOPIC, 'encoder_cycle')]
    p.speed(60 * MS, 2000.0)
    p.encoder(TOPIC, 61 * MS, _decode_ok(edges()))
    c = p.pressure(62 * MS, _pressure())
    assert c.gap and TOPIC in c.encoders and p.encoder_rejections == []


def test_parse_encoders():
    cfg = load_config('rubber')
    assert parse_encoders('/engine/crank_encoder', cfg) == (EncoderSpec(TOPIC, 'pulley'),)
    two = parse_encoders('/engine/crank_encoder, /engine/flywheel_encoder=flywheel', cfg)
    assert [s.station for s in two] == ['pulley', 'flywheel'] and parse_encoders('', cfg) == ()
    with pytest.raises(ChannelError, match="unknown station 'rear'"):
        parse_encoders('/a=rear', cfg)
    with pytest.raises(ChannelError, match='listed twice'):
        parse_encoders('/a,/a', cfg)
    assert calibration_parameters(load_config('none')) == ['absolute_damping_Nms_per_rad']
    assert calibration_parameters(load_config('viscous')) == ['viscous_damper.viscosity_rel']
    with pytest.raises(ChannelError, match='unknown'):
        calibration_parameters(cfg, 'nonsense')


# --------------------------------------------------------------------------- per-cycle processing

@functools.lru_cache(maxsize=None)
def run(variant: str, truth: tuple = (), pitch: float = 0.01, seed: int = 0, end: float = 2550.0):
    return measured_ramp(load_config(variant), dict(truth), 1000.0, end, 25.0, pitch_rms_deg=pitch, seed=seed)


def test_measured_equals_the_true_model_and_live_equals_batch():
    """Truth = configuration, no pitch errors: the encoder gives the model's own orders (the
    simulation inverts the processing), and the batched path gives the live path's numbers,
    also around a rejected cycle (a missed tooth still listed) and a cycle without encoder."""
    cfg = load_config('rubber')
    r = run('rubber', pitch=0.0, end=1600.0)
    res = Solver(cfg).solve(r.speed_rpm, r.pressure_bar)
    encs = [{TOPIC: EncoderCycle.from_array(e)} for e in r.edges]
    bad = r.edges[40].copy()
    bad[1, 10:60] = 0.5 * (bad[1, 10:60] + bad[1, 11:61])    # half a pitch late over 50 edges: wrong times
    encs[40] = {TOPIC: EncoderCycle.from_array(bad)}
    encs[80] = {}
    batch, rejected = MeasuredChannel(cfg).process_batch(encs, res)
    assert [(b, t) for b, t, _ in rejected] == [(40, TOPIC)] and 'do not follow' in rejected[0][2]
    ch = MeasuredChannel(cfg)
    live = []
    for i, e in enumerate(encs):
        m, rej = ch.process(e, res.cycle(i))
        assert (i == 40) == bool(rej)
        live.append(m)
    amp = np.concatenate([m.amplitude_deg for m in live])
    phase = np.concatenate([m.phase_deg for m in live])
    assert np.array_equal(np.isnan(amp), np.isnan(batch.amplitude_deg))
    assert np.nanmax(np.abs(amp - batch.amplitude_deg)) < 1e-12
    assert np.nanmax(np.abs(np.exp(1j * np.radians(phase)) - np.exp(1j * np.radians(batch.phase_deg)))) < 1e-9
    assert not batch.present[40, 0] and not batch.present[80, 0] and batch.present.sum() == len(encs) - 2
    ok = batch.present[:, 0]
    err = np.abs(batch.amplitude_deg[ok, 0] - batch.model_amplitude_deg[ok, 0])
    within = err <= 0.02 * batch.model_amplitude_deg[ok, 0] + 0.004
    print(f'\n{within.mean():.2%} of (cycle, order) values within 2 % + 0.004 deg of the model')
    assert within.mean() >= 0.99
    # within the default mismatch band, except at the first cycle, which has no speed rate (0):
    # there the run-up's speed change shows as a false 0.5th order (about 0.1 deg at 25 r/min/s),
    # which the alarm's debounce absorbs. After the rejected cycle and the one without encoder
    # (41, 81) the rate is differenced across the gap with the last good cycle: no false order.
    worst, where = batch.mismatch(MismatchBand())
    assert np.isnan(worst[[40, 80]]).all() and worst[0] > 0.6 and where[0, 1] == 0      # order 0.5
    assert np.nanmax(worst[1:]) < 0.3 and max(worst[41], worst[81]) < 0.1


# --------------------------------------------------------------------------- alarms

def test_model_mismatch_and_damper_health_alarms():
    s = AlarmState(debounce=3)
    for _ in range(2):
        s.update_mismatch('pulley', 1.5, 6.0)
    assert s.alarm(2000.0).kind == 'ok'                 # debounced
    s.update_mismatch('pulley', 1.5, 6.0)
    a = s.alarm(2000.0)
    assert (a.level, a.kind, a.subject) == (Level.WARN, 'model_mismatch', 'pulley/order 6')
    assert s.update_mismatch('pulley', math.nan, 6.0) is False       # not measured: no change
    for _ in range(3):
        s.update_mismatch('pulley', 0.2, 6.0)
    assert s.alarm(2000.0).kind == 'ok'
    assert s.set_damper_health(Level.WARN, 'viscous_damper.viscosity', 'damper viscosity at 62 % of new: service')
    a = s.alarm(2000.0)
    assert (a.kind, a.subject) == ('damper_health', 'viscous_damper.viscosity') and '62 %' in a.message
    s.update(['x'], np.array([[5.0, 1.0, 2.0]]))
    for _ in range(3):
        s.update(['x'], np.array([[5.0, 1.0, 2.0]]))
    assert s.alarm(2000.0).kind == 'overload'            # a load ERROR beats the measured channel
    assert s.set_damper_health(Level.OK, '', '')
    assert s.damper_health is None


# --------------------------------------------------------------------------- tva analyze, tva calibrate

@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp('measured_bags')
    none3 = write_input_bag(root / 'none_3Nms', run('none', (('absolute_damping_Nms_per_rad', 3.0),)))
    plain = write_input_bag(root / 'none_3Nms_no_encoder', run('none', (('absolute_damping_Nms_per_rad', 3.0),)),
                            encoder=False)
    aged = write_input_bag(root / 'viscous_aged', run('viscous', (('viscous_damper.viscosity_rel', 0.62),), seed=1))
    healthy = write_input_bag(root / 'viscous_healthy', run('viscous', (), seed=2))
    return {'none3': none3, 'plain': plain, 'aged': aged, 'healthy': healthy}


def test_analyze_writes_measured_csv_and_plot(bags, tmp_path):
    out = tmp_path / 'a'
    assert cli.main(['analyze', str(bags['none3']), '--config', 'none', '--out', str(out), '--no-bag']) == 0
    rows = list(csv.DictReader(open(out / 'measured.csv')))
    assert list(rows[0]) == MEASURED_COLUMNS
    a = analyze(bags['none3'], load_config('none'))
    assert len(rows) == 24 * len(a.time_s) and {r['station'] for r in rows} == {'pulley'}
    # the rows are the analysis: measured 6th order at the 6/I resonance, model at 2.0 Nms/rad above it
    six = np.array([[float(r['speed_rpm']), float(r['amplitude_deg']), float(r['model_amplitude_deg'])]
                    for r in rows if r['order'] == '6'])
    k = int(np.argmax(six[:, 1]))
    assert abs(six[k, 0] - 2166) < 40 and six[k, 2] > six[k, 1]    # less damping in the model: higher peak
    assert (out / 'measured_orders.png').stat().st_size > 10_000
    assert 'measured: ' in (out / 'summary.txt').read_text()


def test_a_bag_without_encoder_analyses_as_before(bags, tmp_path):
    cfg = load_config('none')
    with_enc, without = analyze(bags['none3'], cfg), analyze(bags['plain'], cfg)
    assert without.measured is None and with_enc.measured is not None
    assert np.array_equal(with_enc.results.speed_rpm, without.results.speed_rpm)
    assert np.array_equal(with_enc.results.theta, without.results.theta)
    assert np.array_equal(with_enc.levels, without.levels)


def test_calibrate_recovers_the_true_damping_from_bags(bags, tmp_path):
    """Recorded from a model with 3.0 Nms/rad, analysed with the shipped 2.0: within 5 % of 3.0."""
    out = tmp_path / 'cal'
    cfg_out = tmp_path / 'calibrated.yaml'
    assert cli.main(['calibrate', str(bags['none3']), '--config', 'none', '--out', str(out),
                     '--write-config', str(cfg_out)]) == 0
    doc = yaml.safe_load((out / 'calibration.yaml').read_text())
    value, std = doc['absolute_damping_Nms_per_rad']['value'], doc['absolute_damping_Nms_per_rad']['std']
    print(f'\ncalibrated {value:.4f} +- {std:.4f} Nms/rad (truth 3.0)')
    assert abs(value / 3.0 - 1) < 0.05 and abs(value - 3.0) < 3 * std + 0.01
    assert doc['fit']['converged'] and doc['fit']['cycles_used'] > 100
    assert load_config(str(cfg_out)).absolute_damping_Nms_per_rad == pytest.approx(value)


def test_calibrate_two_bags_and_aged_damper(bags, tmp_path):
    """Several bags give one estimate; a bag of an aged damper (silicone at 62 % of new) gives its condition."""
    out = tmp_path / 'aged'
    assert cli.main(['calibrate', str(bags['aged']), '--config', 'viscous', '--out', str(out)]) == 0
    doc = yaml.safe_load((out / 'calibration.yaml').read_text())
    v = doc['viscous_damper.viscosity_rel']
    cond = doc['damper_condition'][0]
    print(f"\n{cond['text']}")
    assert abs(v['value'] - 0.62) < 0.03 and cond['verdict'] == 'service' and cond['quantity'] == 'viscosity'
    assert doc['absolute_damping_Nms_per_rad'] == {'value': 2.0, 'std': None, 'fitted': False, 'unit': 'Nms/rad'}
    both = tmp_path / 'both'
    assert cli.main(['calibrate', str(bags['none3']), str(bags['none3']), '--config', 'none',
                     '--out', str(both)]) == 0
    doc2 = yaml.safe_load((both / 'calibration.yaml').read_text())
    assert len(doc2['sources']) == 2 and doc2['fit']['residuals'] > 0
    assert abs(doc2['absolute_damping_Nms_per_rad']['value'] / 3.0 - 1) < 0.05


def test_calibrate_bad_input(bags, tmp_path, capsys):
    assert cli.main(['calibrate', str(bags['plain']), '--config', 'none', '--out', str(tmp_path)]) == 2
    assert 'no usable encoder cycle' in capsys.readouterr().err
    assert cli.main(['calibrate', '--config', 'none']) == 2
    assert 'give one or more bags' in capsys.readouterr().err


def test_calibrate_from_the_papers_peaks(repo_root, tmp_path):
    """The paper's no-damper table: the 6/I peak alone gives about its hand-fitted 2.0 Nms/rad."""
    peaks = repo_root / 'tva_ros' / 'data' / 'mendes2008' / 'no_damper_peaks.csv'
    assert cli.main(['calibrate', '--peaks', str(peaks), '--config', 'none', '--orders', '6',
                     '--out', str(tmp_path)]) == 0
    doc = yaml.safe_load((tmp_path / 'calibration.yaml').read_text())
    d = doc['absolute_damping_Nms_per_rad']
    assert abs(d['value'] - 2.0) < 2 * d['std'] and 1.0 < d['value'] < 3.0


def test_results_bag_carries_the_measured_topics(bags, tmp_path):
    from tva_ros.apps.analyze import run_analyze
    from tva_ros.bags import open_bag
    from tva_ros.ros.messages import decode_labelled
    a = run_analyze(bags['aged'], tmp_path, load_config('viscous'), plots=False)
    with open_bag(tmp_path / 'results_bag') as bag:
        counts = bag.message_counts
        first = next(iter(bag.messages([T.MEASURED_AMPLITUDE.name])))
        amp = decode_labelled(bag.deserialize(first[3], first[2]))[1]
    n = int(a.measured.present[:, 0].sum())
    assert counts[T.ENCODER.name] == counts[T.PRESSURE.name] == len(a.time_s)
    assert counts[T.MEASURED_AMPLITUDE.name] == counts[T.ORDER_RESIDUAL.name] == n == len(a.time_s)
    assert np.array_equal(amp[:, 0], a.measured.amplitude_deg[0, 0])


def test_bench_rows_of_the_wired_channel():
    """``bench_measured_wiring`` gives its four rows with finite numbers (no timing asserted)."""
    from tva_ros.bench.encoder import bench_measured_wiring
    rows = bench_measured_wiring(repeat=3, cycles_end_rpm=1300.0)
    names = [r.what for r in rows]
    assert len(rows) == 4 and 'encoder per cycle in the solver node, 60-2' in names
    assert any('with the encoder topic' in n for n in names) and any('without' in n for n in names)
    assert all(np.all(np.isfinite(r.values)) and min(r.values) > 0 for r in rows)


def test_analyze_applies_the_monitors_mismatch_rule(bags):
    """The aged silicone (62 %) leaves the band near the 6/II resonance; the healthy damper, measured
    with every disturbance, never does (debounced as the monitor)."""
    from tva_ros.apps.analyze import mismatch_lines
    cfg = load_config('viscous')
    aged = mismatch_lines(analyze(bags['aged'], cfg))[0]
    healthy = mismatch_lines(analyze(bags['healthy'], cfg))[0]
    print(f'\naged: {aged}\nhealthy: {healthy}')
    assert 'WARN' in aged and 'pulley/order 6' in aged
    assert healthy.startswith('model mismatch: none')


def test_a_second_encoder_at_the_flywheel(tmp_path):
    """Two encoders (pulley and flywheel) in one bag: each station measured, each against the true
    model at its own station (truth = configuration here, no pitch errors)."""
    cfg = load_config('rubber')
    pulley = measured_ramp(cfg, {}, 1900.0, 2100.0, 50.0, pitch_rms_deg=0.0, seed=4)
    fly = measured_ramp(cfg, {}, 1900.0, 2100.0, 50.0, pitch_rms_deg=0.0, seed=4, station='flywheel')
    assert np.array_equal(pulley.pressure_bar, fly.pressure_bar)
    bag = write_input_bag(tmp_path / 'two', pulley, extra_encoders={'/engine/flywheel_encoder': fly.edges})
    out = tmp_path / 'a'
    assert cli.main(['analyze', str(bag), '--config', 'rubber', '--out', str(out), '--no-bag', '--no-plots',
                     '--encoder', '/engine/crank_encoder', '--encoder', '/engine/flywheel_encoder=flywheel']) == 0
    rows = list(csv.DictReader(open(out / 'measured.csv')))
    assert {r['station'] for r in rows} == {'pulley', 'flywheel'} and len(rows) == 2 * 24 * len(pulley.speed_rpm)
    m = analyze(bag, cfg, encoders=parse_encoders('/engine/crank_encoder,/engine/flywheel_encoder=flywheel', cfg)).measured
    assert m.stations == ['pulley', 'flywheel'] and m.present.all()
    ok = m.present.copy()
    ok[0] = False                                      # the first cycle: speed rate unknown (0)
    err = np.abs(m.amplitude_deg - m.model_amplitude_deg)[ok]
    within = err <= 0.02 * m.model_amplitude_deg[ok] + 0.004
    assert within.mean() >= 0.99
    # the stations differ: the flywheel barely moves at the pulley's 6/II-ring resonance
    assert np.nanmax(m.amplitude_deg[:, 1]) < 0.5 * np.nanmax(m.amplitude_deg[:, 0])
