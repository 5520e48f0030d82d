"""Measured alarms (model_mismatch, damper_health) offline as live (issues 10 and 11).

1. The rule by hand: the band ratio, the debounce, the worst order, the damper verdict and the
   statuses of ``monitoring.measured.MeasuredMonitor`` (the monitor node's code).
2. The streamed measurement: ``MeasuredChannel.process_batch`` fed part by part (``carry``) gives
   the numbers of the whole run, rejections at the part boundaries included.
3. ``tva analyze`` of a bag of an engine whose first rubber ring has aged (80 % stiffness):
   model_mismatch and damper_health in the alarm timeline, its plot, events.csv, the summary
   and the results bag's /tva/alarm and /diagnostics in time order; a bag of an engine that
   matches its configuration raises neither.
4. Live == offline: the same bag replayed (with /clock) into real solver and monitor processes
   raises the same measured alarms (kind, subject, level) as ``tva analyze``; onsets compared in
   engine time (the monitor's /diagnostics stamps against the results bag's).
"""
from __future__ import annotations

import csv
import math
import time

import numpy as np
import pytest

from tva_ros.apps.analyze import analyze, mismatch_lines, run_analyze
from tva_ros.condition.health import HealthThresholds
from tva_ros.core.config import load_config
from tva_ros.core.excitation import ORDERS
from tva_ros.core.limits import Level
from tva_ros.core.pipeline import Solver
from tva_ros.measurement.channel import CalibrationSettings, MeasuredChannel, MismatchBand, concat_measured
from tva_ros.monitoring.alarms import AlarmState
from tva_ros.monitoring.measured import MeasuredMonitor, MeasuredSettings, calibration_table, worst_order
from tva_ros.ros import topics as T
from tva_ros.ros.input_bag import write_input_bag
from tva_ros.ros.messages import encoder_decoder, encoder_message
from tva_ros.sim.measured_run import measured_ramp

PERIOD = 40            # measured cycles between refits of the live calibration, live and offline here
MEASURED_KINDS = ('model_mismatch', 'damper_health')


@pytest.fixture(scope='module')
def aged_bag(tmp_path_factory):
    """Ring 1 at 80 % of its configured stiffness, light load (no check near its limit: the measured
    alarms are the alarm), a ramp across the 6th order's ring resonance."""
    cfg = load_config('rubber')
    run = measured_ramp(cfg, {'ring1.stiffness_rel': 0.8}, 1850.0, 2250.0, 50.0, seed=3, load=0.3)
    return write_input_bag(tmp_path_factory.mktemp('aged') / 'bag', run)


# --------------------------------------------------------------------------- 1. the rule by hand

def test_mismatch_rule_by_hand():
    state = AlarmState(debounce=3, hysteresis=0.05)
    mon = MeasuredMonitor(state, MeasuredSettings(mismatch_abs_deg=0.02, mismatch_rel=0.5))
    model = np.full((24, 1), 0.04)              # band 0.02 + 0.5 x 0.04 = 0.04 deg
    resid = np.zeros((24, 1))
    resid[11, 0] = 0.05                         # order 6: 0.05 / 0.04 = 1.25 x the band
    resid[3, 0] = -0.045                        # order 2: |-0.045| / 0.04 = 1.125
    assert ORDERS[11] == 6.0 and worst_order(np.abs(resid[:, 0]) / 0.04) == 11
    for k in range(2):                          # debounce: WARN on the 3rd cycle outside the band
        assert mon.residual(['pulley'], model, resid) is False and state.measured_alarm() is None
    assert mon.residual(['pulley'], model, resid) is True
    a = state.alarm(2000.0)
    assert (a.level, a.kind, a.subject) == (Level.WARN, 'model_mismatch', 'pulley/order 6')
    assert 'residual 1.2 x the band' in a.message
    st = mon.statuses()[0]
    assert st.name == 'tva_monitor: model_mismatch[pulley]' and st.level == Level.WARN
    assert dict(st.values)['ratio'] == '1.25' and dict(st.values)['residuals_received'] == '3'
    # hysteresis: 0.96 x the band is inside, but above 1 - 0.05: held
    resid[:] = 0.0
    resid[11, 0] = 0.0384
    for k in range(5):
        mon.residual(['pulley'], model, resid)
    assert state.mismatch['pulley'].level == Level.WARN
    resid[11, 0] = 0.03                         # 0.75: falls after 3 cycles
    assert [mon.residual(['pulley'], model, resid) for _ in range(3)] == [False, False, True]
    # a station not measured this cycle (NaN) keeps its state
    assert mon.residual(['pulley'], model, np.full((24, 1), math.nan)) is False
    with pytest.raises(ValueError, match=r'expected \(24, 2\)'):
        mon.residual(['pulley', 'flywheel'], model, resid)


def test_damper_health_from_a_calibration_by_hand():
    state = AlarmState()
    mon = MeasuredMonitor(state, MeasuredSettings(thresholds=HealthThresholds(stiffness_service=0.15)))
    table = {'ring1.stiffness_rel': {'value': 0.8, 'std': 0.01, 'configured': 1.0, 'cycles_used': 20.0,
                                     'rms_residual_deg': 0.002},
             'ring2.stiffness_rel': {'value': 1.02, 'std': 0.01, 'configured': 1.0, 'cycles_used': 20.0,
                                     'rms_residual_deg': 0.002}}
    assert mon.calibrated(table) is True
    a = state.alarm(2000.0)
    assert (a.level, a.kind, a.subject) == (Level.WARN, 'damper_health', 'ring1.stiffness')
    assert 'stiffness at 80 %' in a.message and 'service' in a.message
    st = mon.statuses()[-1]
    assert st.name == 'tva_monitor: damper_health' and st.level == Level.WARN
    assert dict(st.values)['ring1.stiffness_rel.value'] == '0.8'
    table['ring1.stiffness_rel']['value'] = 0.9          # 10 % off: within the 15 % service band
    assert mon.calibrated(table) is True and state.alarm(2000.0).kind == 'ok'
    from tva_ros.condition.health import HealthInputError
    with pytest.raises(HealthInputError, match='must be positive'):
        mon.calibrated({'ring1.stiffness_rel': {'value': -1.0, 'std': 0.1}})


def test_calibration_table_is_what_the_topic_carries():
    """The offline replay judges exactly the numbers /tva/calibration carries live."""
    from tva_ros.measurement.calibration import fit_cycles
    from tva_ros.ros.messages import MeasuredMessages, decode_calibration
    cfg = load_config('rubber')
    run = measured_ramp(cfg, {'ring1.stiffness_rel': 0.8}, 1900.0, 2100.0, 100.0, seed=1, pitch_rms_deg=0.0)
    amp = np.degrees(np.abs(Solver(run.true_config).solve(run.speed_rpm, run.pressure_bar).theta[:, :, 0]))
    cal = fit_cycles(cfg, run.speed_rpm, run.pressure_bar, amp, ['ring1.stiffness_rel'])
    assert decode_calibration(MeasuredMessages(['pulley']).calibration(cal)) == calibration_table(cal)


# --------------------------------------------------------------------------- 2. streamed measurement

def test_measurement_in_parts_equals_the_whole_run():
    cfg = load_config('rubber')
    run = measured_ramp(cfg, {}, 1800.0, 2200.0, 100.0, seed=5)
    results = Solver(cfg).solve(run.speed_rpm, run.pressure_bar)
    topic = T.ENCODER.name
    enc = [{topic: encoder_decoder(encoder_message(e))()} for e in run.edges]
    n = len(enc)
    enc[9] = {}                                   # no encoder in the last cycle of a part
    enc[20] = {topic: enc[27][topic]}             # another cycle's edges (speed mismatch) first in a part
    gaps = np.zeros(n, dtype=bool)
    gaps[30] = True                               # pressures lost before the first cycle of a part
    whole, rej_whole = MeasuredChannel(cfg).process_batch(enc, results, gaps)
    ch, carry, parts, rej = MeasuredChannel(cfg), {}, [], []
    for a, b in ((0, 10), (10, 20), (20, 30), (30, 31), (31, n)):
        m, r = ch.process_batch(enc[a:b], results.cycles(slice(a, b)), gaps[a:b], carry)
        parts.append(m)
        rej += [(a + i, t, why) for i, t, why in r]
    joined = concat_measured(parts)
    assert rej == rej_whole and any(i == 20 for i, _, _ in rej)
    assert np.array_equal(joined.present, whole.present) and not whole.present[[9, 20]].any()
    np.testing.assert_array_equal(joined.amplitude_deg, whole.amplitude_deg)
    np.testing.assert_array_equal(joined.phase_deg, whole.phase_deg)
    # and the carry is what makes it so: without it, the first cycle of a part has rate 0
    alone, _ = MeasuredChannel(cfg).process_batch(enc[11:20], results.cycles(slice(11, 20)), gaps[11:20])
    assert not np.allclose(alone.amplitude_deg[0], whole.amplitude_deg[11], rtol=1e-6)
    np.testing.assert_array_equal(alone.amplitude_deg[1:], whole.amplitude_deg[12:20])


# --------------------------------------------------------------------------- 3. tva analyze

def _bag_messages(path, topic):
    from tva_ros.bags import open_bag
    with open_bag(path) as bag:
        return [(t, bag.deserialize(raw, mt)) for _, t, mt, raw in bag.messages([topic])]


def test_analyze_raises_the_measured_alarms_of_an_aged_ring(aged_bag, tmp_path):
    cfg = load_config('rubber')
    a = run_analyze(aged_bag, tmp_path, cfg, calibration=CalibrationSettings(period_cycles=PERIOD))
    kinds = [(al.level, al.kind, al.subject) for _, al, _ in a.timeline.changes]
    print('\n' + '\n'.join(mismatch_lines(a)))
    assert (Level.WARN, 'model_mismatch', 'pulley/order 6') in kinds
    assert (Level.WARN, 'damper_health', 'ring1.stiffness') in kinds
    ma = a.measured_alarms
    # the live calibration replayed: a refit every PERIOD measured cycles, each finding the aged ring
    assert [c for c, _ in ma.calibrations] == list(range(PERIOD - 1, len(a.time_s), PERIOD))
    for _, table in ma.calibrations:
        assert abs(table['ring1.stiffness_rel']['value'] - 0.8) < 0.03
    # damper_health from the first refit on, never before it
    first_cal = ma.calibrations[0][0]
    assert ma.levels[1, :first_cal].max() == 0 and ma.levels[1, first_cal:].min() == int(Level.WARN)
    # the mismatch state per cycle is the band rule over the measured orders, debounced (independent
    # of the replay: the ratio straight from measured.csv's arrays)
    m = a.measured
    ratio = np.nanmax(MismatchBand().ratio(m.amplitude_deg[:, 0], m.model_amplitude_deg[:, 0]), axis=1)
    outside = ratio > 1.0
    run3 = np.convolve(outside.astype(int), np.ones(3, dtype=int))[:len(outside)] == 3
    assert ma.levels[0].argmax() == run3.argmax() > 0
    # the alarm timeline's level follows: WARN from the first measured alarm on
    alarm_levels = a.timeline.alarm_levels(len(a.time_s))
    assert alarm_levels[:run3.argmax()].max() == 0 and alarm_levels[run3.argmax()] == 1
    # events.csv: the measured alarms' changes among the condition events, in time order
    rows = list(csv.DictReader(open(tmp_path / 'events.csv')))
    ev = [(r['kind'], r['subject']) for r in rows]
    assert ('model_mismatch', 'pulley/order 6') in ev and ('damper_health', 'ring1.stiffness') in ev
    times = [float(r['time_s']) for r in rows]
    assert times == sorted(times)
    onset = next(r for r in rows if r['kind'] == 'model_mismatch')
    assert float(onset['time_s']) == pytest.approx(a.time_s[run3.argmax()], abs=1e-6) and float(onset['value']) > 1
    assert 'model_mismatch' in (tmp_path / 'summary.txt').read_text().replace(' ', '_')
    # alarms.csv: the alarm at every change, the measured ones among them
    table = list(csv.DictReader(open(tmp_path / 'alarms.csv')))
    assert [(Level[r['level']], r['kind'], r['subject']) for r in table] == kinds
    assert [float(r['time_s']) for r in table] == pytest.approx([a.time_s[i] for i, _, _ in a.timeline.changes])
    assert (tmp_path / 'alarm_timeline.png').stat().st_size > 0
    # results bag: /tva/alarm in time order with the measured kinds, their subjects as KeyValues
    from tva_ros.ros.diagnostics import alarm_of
    alarms = _bag_messages(tmp_path / 'results_bag', T.ALARM.name)
    stamps = [t for t, _ in alarms]
    assert stamps == sorted(stamps)
    got = [(alarm_of(s).level, alarm_of(s).kind, alarm_of(s).subject) for _, s in alarms]
    assert got == kinds
    # /diagnostics: the monitor's measured statuses, the WARN from the onset cycle on
    t_on = int(stamps[kinds.index((Level.WARN, 'model_mismatch', 'pulley/order 6'))])
    diags = _bag_messages(tmp_path / 'results_bag', T.DIAGNOSTICS.name)
    first = _first_warn(diags, 'tva_monitor: model_mismatch[pulley]')
    assert first == t_on
    assert _first_warn(diags, 'tva_monitor: damper_health') == int(stamps[kinds.index(
        (Level.WARN, 'damper_health', 'ring1.stiffness'))])
    # /tva/calibration: each replayed refit at its cycle, the numbers the monitor judged
    from tva_ros.ros.messages import decode_calibration
    cals = _bag_messages(tmp_path / 'results_bag', T.CALIBRATION.name)
    assert [t for t, _ in cals] == [a.inputs.time_ns[c] for c, _ in ma.calibrations]
    assert [decode_calibration(msg) for _, msg in cals] == [table for _, table in ma.calibrations]


def _first_warn(diags, name) -> int | None:
    from tva_ros.ros.diagnostics import level_of
    for t, arr in diags:
        for s in arr.status:
            if s.name == name and level_of(s) >= Level.WARN:
                return int(t)
    return None


def test_an_engine_as_configured_raises_no_measured_alarm(tmp_path):
    """Truth = configuration, every dyno disturbance (pitch errors, jitter, counter, cycle variation),
    a run-up across the resonances at full load: no model_mismatch, no damper_health."""
    cfg = load_config('rubber')
    run = measured_ramp(cfg, {}, 1000.0, 2550.0, 100.0, seed=7)
    a = analyze(write_input_bag(tmp_path / 'bag', run), cfg)
    ma = a.measured_alarms
    print('\n' + '\n'.join(mismatch_lines(a)))
    assert a.measured.present[:, 0].mean() > 0.99 and ma.calibrations
    assert ma.levels.max() == 0
    assert not [al for _, al, _ in a.timeline.changes if al.kind in MEASURED_KINDS]
    for _, table in ma.calibrations:              # the estimates say so too
        for name, q in table.items():
            assert abs(q['value'] - 1.0) < 0.1, (name, q)


# --------------------------------------------------------------------------- 4. live == offline

REPLAY_RATE = 0.5
CYCLE_TOLERANCE = 2        # cycles: a cycle lost in DDS (best-effort inputs) shifts the debounce count by
#                            one, and the monitor stamps with the /clock of the cycle it is in (<= 1 later)
FIT_LATENCY_S = 3.0        # live, the refit runs in the solver's worker thread (0.2 s here, 3 cycles; allowed
#                            for a CI machine 3x slower and loaded) before /tva/calibration reaches the monitor


def test_replayed_bag_raises_the_alarms_tva_analyze_shows(aged_bag, tmp_path):
    pytest.importorskip('rclpy')
    from tva_ros.apps.live import node_specs
    from tva_ros.ros.diagnostics import alarm_of
    from tva_ros.ros.messages import decode_calibration
    from tva_ros.ros.replay import replay
    from graph_support import NodeGraph, SpinningNode, write_params

    cfg = load_config('rubber')
    out = tmp_path / 'offline'
    a = run_analyze(aged_bag, out, cfg, plots=False, calibration=CalibrationSettings(period_cycles=PERIOD))
    off_alarms = [(t, alarm_of(s)) for t, s in _bag_messages(out / 'results_bag', T.ALARM.name)]
    off_diags = _bag_messages(out / 'results_bag', T.DIAGNOSTICS.name)
    cycle_ns = float(np.median(np.diff(a.inputs.time_ns)))

    params = write_params(tmp_path / 'p.yaml', {'config': 'rubber'},
                          tva_solver={'use_sim_time': True, 'calibration_period_cycles': PERIOD},
                          tva_monitor={'use_sim_time': True})
    probe = SpinningNode('tva_measured_alarm_probe')
    graph = NodeGraph(stop_timeout_s=10.0)
    got: dict[str, list] = {}
    try:
        for topic in (T.ALARM, T.DIAGNOSTICS, T.CALIBRATION, T.ORDER_RESIDUAL):
            store = got.setdefault(topic.name, [])
            profile = T.qos_profile(topic.qos, depth=None if topic.qos == 'latched' else 1000)
            probe.node.create_subscription(T.message_class(topic.type), topic.name, store.append, profile)
        graph.start([s for s in node_specs(params) if s.name in ('solver', 'monitor')])
        graph.wait(lambda: got[T.ALARM.name] and got[T.DIAGNOSTICS.name], 40.0, 'the monitor')
        # at half speed (engine time follows the bag's /clock): a loaded CI machine keeps up
        counts = replay(aged_bag, rate=REPLAY_RATE, quiet=True, wait_s=30.0)
        assert counts[T.PRESSURE.name] == len(a.time_s)
        n_cal = len(a.measured_alarms.calibrations)
        graph.wait(lambda: len(got[T.CALIBRATION.name]) >= n_cal - 1, 30.0, 'the live refits')
        # the graph has worked off the replay: no new residual for 2 s (the last alarms come after it)
        seen = [-1, time.monotonic()]

        def quiet() -> bool:
            n = len(got[T.ORDER_RESIDUAL.name])
            if n != seen[0]:
                seen[:] = [n, time.monotonic()]
            return time.monotonic() - seen[1] > 2.0
        graph.wait(quiet, 60.0, 'the residuals to stop')
    finally:
        graph.stop()
        probe.close()
    measured_live = len(got[T.ORDER_RESIDUAL.name])
    print(f'\nlive: {measured_live} of {len(a.time_s)} cycles measured (best-effort inputs: a loaded machine '
          f'loses some), {len(got[T.CALIBRATION.name])} refits (offline {n_cal})')
    assert measured_live >= 0.8 * len(a.time_s)
    live_alarms = [alarm_of(s) for s in got[T.ALARM.name]]
    for al in live_alarms:
        print(f'  live    {al.level.name:5s} {al.kind:15s} {al.subject:18s} {al.message[:70]}')
    for _, al in off_alarms:
        print(f'  offline {al.level.name:5s} {al.kind:15s} {al.subject:18s} {al.message[:70]}')
    # the same measured alarms: kind, subject, level (and the same text up to the numbers in it)
    key = lambda al: (al.level, al.kind, al.subject)            # noqa: E731
    live_measured = [key(al) for al in live_alarms if al.kind in MEASURED_KINDS]
    off_measured = [key(al) for _, al in off_alarms if al.kind in MEASURED_KINDS]
    assert off_measured and _dedup(live_measured) == _dedup(off_measured)
    # and the others alike (none at this load); an 'ok' between two measured alarms may show live only,
    # where the mismatch clears while the refit that raises damper_health is still running
    skip = MEASURED_KINDS + ('ok', 'stale')
    assert _dedup([key(al) for al in live_alarms if al.kind not in skip]) == \
        _dedup([key(al) for _, al in off_alarms if al.kind not in skip])
    for k in set(off_measured):
        words = lambda al: al.message.split(':')[0]             # noqa: E731
        assert {words(al) for al in live_alarms if key(al) == k} == {words(al) for _, al in off_alarms if key(al) == k}
    # the live refits are the offline ones: same bins used, same estimate (a cycle lost in DDS moves it a little)
    live_cal = [decode_calibration(m) for m in got[T.CALIBRATION.name]]
    for lc, (_, oc) in zip(live_cal, a.measured_alarms.calibrations):
        for name, q in oc.items():
            assert abs(lc[name]['value'] - q['value']) < 0.01 and abs(lc[name]['cycles_used'] - q['cycles_used']) <= 1
    # onsets in engine time: the monitor's /diagnostics stamps (sim time) against the results bag's
    live_diags = [(int(arr.header.stamp.sec) * 1_000_000_000 + int(arr.header.stamp.nanosec), arr)
                  for arr in got[T.DIAGNOSTICS.name]]
    for name, lo, hi in (('tva_monitor: model_mismatch[pulley]', -CYCLE_TOLERANCE, CYCLE_TOLERANCE),
                         ('tva_monitor: damper_health', -CYCLE_TOLERANCE,
                          CYCLE_TOLERANCE + FIT_LATENCY_S * 1e9 / cycle_ns)):
        t_off, t_live = _first_warn(off_diags, name), _first_warn(live_diags, name)
        assert t_off is not None and t_live is not None, name
        shift = (t_live - t_off) / cycle_ns
        print(f'{name}: live onset {shift:+.1f} cycles from offline (allowed {lo:+.0f} .. {hi:+.0f})')
        assert lo <= shift <= hi, name


def _dedup(seq: list) -> list:
    """The sequence without immediate repeats (live republishes on a change of the barred ranges too)."""
    return [x for i, x in enumerate(seq) if i == 0 or x != seq[i - 1]]


def test_refits_in_the_worker_thread_give_the_numbers_of_fitting_in_line(aged_bag, monkeypatch):
    from tva_ros.monitoring.measured import MeasuredReplay
    cfg = load_config('rubber')
    settings = CalibrationSettings(period_cycles=PERIOD)
    runs = {}
    for threaded in (True, False):
        monkeypatch.setattr(MeasuredReplay, 'refit_in_thread', threaded)
        runs[threaded] = analyze(aged_bag, cfg, calibration=settings)
    a, b = runs[True], runs[False]
    assert a.measured_alarms.calibrations == b.measured_alarms.calibrations and a.measured_alarms.calibrations
    np.testing.assert_array_equal(a.measured_alarms.levels, b.measured_alarms.levels)
    assert [(i, al) for i, al, _ in a.timeline.changes] == [(i, al) for i, al, _ in b.timeline.changes]


def test_measured_alarms_do_not_depend_on_how_the_stream_is_cut(aged_bag, monkeypatch):
    import tva_ros.apps.analyze as analyze_mod
    cfg = load_config('rubber')
    settings = CalibrationSettings(period_cycles=PERIOD)
    whole = analyze(aged_bag, cfg, calibration=settings)
    original = analyze_mod.stream_cycles
    monkeypatch.setattr(analyze_mod, 'stream_cycles', lambda *args, **kw: original(*args, **kw, batch=7))
    cut = analyze(aged_bag, cfg, calibration=settings)
    assert len(whole.time_s) > 7 * 10
    np.testing.assert_array_equal(cut.measured.amplitude_deg, whole.measured.amplitude_deg)
    assert cut.measured_alarms.calibrations == whole.measured_alarms.calibrations
    np.testing.assert_array_equal(cut.measured_alarms.levels, whole.measured_alarms.levels)
    assert [(i, al) for i, al, _ in cut.timeline.changes] == [(i, al) for i, al, _ in whole.timeline.changes]


def test_offline_defaults_are_the_nodes_parameters():
    """``tva analyze`` replays the monitor and the solver with their shipped parameters."""
    pytest.importorskip('rclpy')
    from tva_ros.ros.nodes import measured as solver_measured
    from tva_ros.ros.nodes import monitor_measured
    mon = {p.name: p.default for p in monitor_measured.PARAMETERS}
    s, t = MeasuredSettings(), MeasuredSettings().thresholds
    assert (mon['mismatch_abs_deg'], mon['mismatch_rel']) == (s.mismatch_abs_deg, s.mismatch_rel)
    assert (mon['viscosity_service'], mon['viscosity_overhaul'], mon['stiffness_service']) == \
        (t.viscosity_service, t.viscosity_overhaul, t.stiffness_service)
    sol = {p.name: p.default for p in solver_measured.PARAMETERS}
    c = CalibrationSettings()
    assert (sol['calibrate'], sol['calibration_period_cycles'], sol['calibration_bin_rpm']) == \
        (c.parameters, c.period_cycles, c.bin_rpm)
