"""The condition pipeline wired into the alarm, ``tva analyze`` and ``tva sweep`` (no DDS).

* ``ConditionMonitor``: misfire events and rate against the injected misfires counted by hand,
  no false event in the healthy cycles with 2 % cycle-to-cycle variation; batched == cycle by
  cycle; the damper temperature against the closed-form first-order response; the film feedback
  of ``solve_run`` == the live node's loop, cycle by cycle;
* the alarm: the misfire text and rate, the precedence of the kinds, the temperature kind;
  the envelope's advice checked by solving the scaled pressure;
* ``tva analyze`` of a bag with misfires: events.csv rows = the injected misfires (time,
  speed, cylinder), the condition topics and the misfire alarm in the results bag; the sample
  run-up's fatigue per section = ``FatigueMonitor`` over ``Solver.solve`` of its inputs;
* ``tva sweep``: the envelope passes at its safe load and fails just above it.
"""
from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import numpy as np
import pytest

from tva_ros.condition.fatigue import FatigueMonitor
from tva_ros.condition.pipeline import (ConditionInputError, ConditionMonitor, ConditionSettings,
                                        concat_conditions, solve_run)
from tva_ros.condition.thermal import convection_coefficient_W_per_m2K
from tva_ros.core.config import load_config
from tva_ros.core.limits import Level
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import SyntheticPressure
from tva_ros.monitoring.alarms import (Alarm, AlarmState, advise, approach_warning, misfire_alarm,
                                       predict_barred_ranges)
from tva_ros.sim.perturbations import motored_traces_bar

from test_offline import bag_inputs, read_topic, run_cli, write_foreign_bag  # noqa: E402

RUBBER = load_config('rubber')
VISCOUS = load_config('viscous')
MISFIRE_CYL = 3
EVERY = 25                     # cylinder 3 misfires in cycles i % EVERY == PHASE after the healthy part
PHASE = 7
HEALTHY = 2000


def _run(n_cycles: int = 3500, speed: float = 1100.0, n_samples: int = 360, seed: int = 1):
    """Times, speeds, pressures (S, 6, N) with 2 % cycle-to-cycle variation of each cylinder's
    pressure above crankcase, and cylinder 3 motored in the injected cycles after ``HEALTHY``."""
    rng = np.random.default_rng(seed)
    e = RUBBER.engine
    fired = SyntheticPressure(e).traces_bar(speed, 1.0, n_samples)
    motored = motored_traces_bar(e, speed, 1.0, n_samples)
    p0 = e.crankcase_pressure_bar
    scale = 1.0 + 0.02 * rng.standard_normal((n_cycles, e.cylinders))
    p = p0 + (fired - p0)[None, None, :] * scale[..., None]
    injected = [i for i in range(HEALTHY, n_cycles) if i % EVERY == PHASE]
    p[injected, MISFIRE_CYL - 1] = motored
    speeds = np.full(n_cycles, speed)
    return np.cumsum(120.0 / speeds), speeds, p, injected


def test_misfire_events_rate_and_alarm_text():
    t, n, p, injected = _run()
    solver = Solver(RUBBER)
    res = solver.solve(n, p)
    mon = ConditionMonitor(RUBBER)
    c = mon.update(t, n, p, res)
    mis = [e for e in c.events if e.kind == 'misfire']
    print(f'\n{len(injected)} misfires injected in {len(t) - HEALTHY} cycles, {len(mis)} found; '
          f'{sum(1 for e in mis if e.time_s < t[HEALTHY])} in {HEALTHY} healthy cycles (2 % variation)')
    assert [e.time_s for e in mis] == [t[i] for i in injected]
    assert {e.subject for e in mis} == {f'cylinder {MISFIRE_CYL}'}
    assert all(e.speed_rpm == 1100.0 for e in mis)
    assert not [e for e in c.events if e.kind.startswith('imbalance')]
    # rate over the last 1000 cycles, counted by hand
    last = len(t) - 1
    by_hand = sum(1 for i in injected if i > last - 1000)
    assert c.misfire_rate_per_1000[last, MISFIRE_CYL - 1] == pytest.approx(by_hand)
    assert c.misfire_rate_per_1000[HEALTHY - 1].max() == 0.0
    alarm, imbalance = misfire_alarm(c.misfire_rate_per_1000[last], c.imbalanced[last], c.imbalance_loss[last])
    print(alarm.message)
    assert imbalance is None
    assert (alarm.level, alarm.kind, alarm.subject) == (Level.WARN, 'misfire', f'cylinder {MISFIRE_CYL}')
    assert alarm.message == f'misfire: cylinder {MISFIRE_CYL} misfires ({by_hand} per 1000 cycles)'
    # the solver kept solving the misfire cycles: their loads differ from the healthy ones
    assert not np.isclose(res.sections['rear_end'].peak_Nm[injected[0]], res.sections['rear_end'].peak_Nm[0])


def test_imbalance_of_a_weak_cylinder_is_an_alarm():
    t, n, p, _ = _run(n_cycles=300)
    p = p[:, :, :].copy()
    p0 = RUBBER.engine.crankcase_pressure_bar
    p[:, 1] = p0 + 0.7 * (p[:, 1] - p0)              # cylinder 2 at 70 %: a 30 % IMEP loss
    c = ConditionMonitor(RUBBER).update(t, n, p, Solver(RUBBER).solve(n, p))
    on = [e for e in c.events if e.kind == 'imbalance']
    assert [e.subject for e in on] == ['cylinder 2']
    _, imbalance = misfire_alarm(c.misfire_rate_per_1000[-1], c.imbalanced[-1], c.imbalance_loss[-1])
    assert imbalance.kind == 'imbalance' and imbalance.subject == 'cylinder 2'
    assert re.fullmatch(r'imbalance: cylinder 2 IMEP (2[89]|3[01]) % below the other cylinders', imbalance.message)


def test_batched_equals_cycle_by_cycle_and_temperature_against_closed_form():
    t, n, p, _ = _run(n_cycles=240)
    res = Solver(RUBBER).solve(n, p)
    whole = ConditionMonitor(RUBBER)
    a = whole.update(t, n, p, res)
    single = ConditionMonitor(RUBBER)
    b = concat_conditions([single.update(t[i], n[i], p[i], res.cycle(i)) for i in range(len(t))])
    assert [e.row() for e in a.events] == [e.row() for e in b.events]
    np.testing.assert_array_equal(a.misfire_rate_per_1000, b.misfire_rate_per_1000)
    for name in a.film_C:
        np.testing.assert_allclose(a.film_C[name], b.film_C[name], rtol=1e-12)
    assert [k for k, _ in a.fatigue] == [k for k, _ in b.fatigue] == list(range(19, 240, 20))
    for (_, ra), (_, rb) in zip(a.fatigue, b.fatigue):
        for s in ra.sections:
            assert ra.sections[s].damage == pytest.approx(rb.sections[s].damage, rel=1e-9)
            assert ra.sections[s].safety_factor == pytest.approx(rb.sections[s].safety_factor, rel=1e-12)
    # constant speed: T(t) = T_amb + P/G (1 - exp(-t G / C)) for the (nearly constant) ring power,
    # G = f A 7.56 (pi D n / 60)^0.8 from the YAML numbers (ring1: C 3200, A 0.096, D 0.30, f 0.2934)
    ring = RUBBER.rubber_elements[0]
    power = res.damper_power_W[ring.name]
    g = 0.2934 * 0.096 * 7.56 * (math.pi * 0.30 * n[0] / 60.0) ** 0.8
    assert g == pytest.approx(0.2934 * 0.096 * float(convection_coefficient_W_per_m2K(0.30, n[0])))
    # the exact response to the powers held over each cycle's duration 120 / n: a sum of
    # first-order steps (superposition)
    tau = 3200.0 / g
    dt = 120.0 / n
    elapsed = np.cumsum(dt)
    rise = np.array([np.sum(power[:k + 1] / g * (np.exp(-(elapsed[k] - elapsed[:k + 1]) / tau)
                                                 - np.exp(-(elapsed[k] - elapsed[:k + 1] + dt[:k + 1]) / tau)))
                     for k in range(len(t))])
    np.testing.assert_allclose(a.body_C[ring.name], 51.0 + rise, rtol=1e-9)
    temp = {c.name: c for c in a.checks}[f'damper_temperature[{ring.name}]']
    assert temp.unit == 'C' and float(temp.error[0]) == 120.0
    assert float(temp.warn[0]) == pytest.approx(51.0 + 0.9 * (120.0 - 51.0))


def test_film_feedback_solve_run_equals_the_live_loop():
    trace = SyntheticPressure(VISCOUS.engine).traces_bar(1300.0, 1.0, 360)
    size = 400
    p = np.repeat(np.repeat(trace[None, None], 6, axis=1), size, axis=0)
    n = np.full(size, 1300.0)
    t = np.arange(size) * 2.0                       # 2 s apart: the film heats by several K
    settings = ConditionSettings(film_feedback=True)
    batch_mon = ConditionMonitor(VISCOUS, settings)
    res, parts = solve_run(batch_mon, Solver(VISCOUS), t, n, list(p))
    c = concat_conditions(parts)
    live = ConditionMonitor(VISCOUS, settings)
    base = Solver(VISCOUS)
    powers = []
    for i in range(size):                           # what the solver node does per cycle
        r = live.solver(base).solve(n[i], p[i])
        live.update(t[i], n[i], p[i], r)
        powers.append(r.damper_power_W['viscous_damper'][0])
    np.testing.assert_array_equal(res.damper_power_W['viscous_damper'], powers)
    rise = c.model_film_C[-1] - c.model_film_C[0]
    print(f'\nfilm {c.model_film_C[0]:.1f} -> {c.model_film_C[-1]:.1f} C over {t[-1]:.0f} s at 1300 r/min; '
          f'damper power {powers[0]:.0f} -> {powers[-1]:.0f} W')
    assert rise > 5.0
    assert live.solver(base).config.viscous_elements[0].film_temperature_C == pytest.approx(live.model_film_C())
    # the film law follows the temperature: the power differs from a solver held at the start temperature
    held = Solver(VISCOUS.with_film_temperature(c.model_film_C[0])).solve(n[-1], p[-1]).damper_power_W['viscous_damper'][0]
    assert abs(powers[-1] - held) > 1e-3 * held
    with pytest.raises(ConditionInputError, match='film_feedback'):
        ConditionMonitor(RUBBER, settings)


# ----------------------------------------------------------------------------- the alarm

def _state(values: dict[str, tuple[float, float, float]]) -> AlarmState:
    s = AlarmState(debounce=1)
    s.update(list(values), np.array(list(values.values())))
    return s


def test_alarm_precedence_of_the_kinds():
    rate = np.zeros(6)
    rate[2] = 40.0
    mis, _ = misfire_alarm(rate, np.zeros(6, bool), np.zeros(6))
    flags = np.zeros(6, bool)
    flags[4] = True
    _, imb = misfire_alarm(np.zeros(6), flags, np.full(6, 0.3))
    ok = {'front_end_torque': (100.0, 1800.0, 2000.0)}
    warn = {'front_end_torque': (1850.0, 1800.0, 2000.0)}
    error = {'front_end_torque': (2100.0, 1800.0, 2000.0)}
    # misfire beats a WARN check; an ERROR beats the misfire; imbalance comes after a WARN check
    s = _state(warn)
    s.set_condition('misfire', mis)
    s.set_condition('imbalance', imb)
    assert s.alarm(1500.0).kind == 'misfire'
    s = _state(error)
    s.set_condition('misfire', mis)
    assert s.alarm(1500.0).kind == 'overload'
    s = _state(warn)
    s.set_condition('imbalance', imb)
    assert s.alarm(1500.0).kind == 'warn'
    s = _state(ok)
    s.set_condition('imbalance', imb)
    assert (s.alarm(1500.0).kind, s.alarm(1500.0).subject) == ('imbalance', 'cylinder 5')
    assert s.set_condition('imbalance', None) and s.alarm(1500.0).kind == 'ok'
    # the approach warning beats the misfire; damper health at ERROR beats both
    solver = Solver(RUBBER)
    full = np.repeat(SyntheticPressure(RUBBER.engine).traces_bar(2000.0, 1.0, 360)[None], 6, axis=0)
    ranges = predict_barred_ranges(solver, full, np.arange(1000.0, 2551.0, 10.0))
    s = _state(ok)
    s.set_condition('misfire', mis)
    s.approach = approach_warning(ranges, 1650.0, 20.0, 15.0, 100.0)
    assert s.approach is not None and s.alarm(1650.0).kind == 'approach'
    assert s.set_damper_health(Level.ERROR, 'viscous_damper.viscosity', 'damper viscosity at 45 % of new: overhaul')
    a = s.alarm(1650.0)
    assert (a.level, a.kind, a.subject) == (Level.ERROR, 'damper_health', 'viscous_damper.viscosity')
    with pytest.raises(ValueError, match='condition alarm kind'):
        s.set_condition('overload', None)
    # the damper temperature check alarms with its own kind
    s = _state({'damper_temperature[ring1]': (125.0, 113.1, 120.0)})
    a = s.alarm(2000.0)
    assert (a.level, a.kind, a.subject) == (Level.ERROR, 'temperature', 'damper_temperature[ring1]')
    assert a.message.startswith('temperature: damper_temperature[ring1] 125 above limit 120')
    s = _state({'damper_temperature[ring1]': (115.0, 113.1, 120.0)})
    assert (s.alarm(2000.0).level, s.alarm(2000.0).kind) == (Level.WARN, 'temperature')


def test_envelope_advice_passes_at_its_load_and_fails_above():
    solver = Solver(RUBBER)
    p0 = RUBBER.engine.crankcase_pressure_bar
    full = np.repeat(SyntheticPressure(RUBBER.engine).traces_bar(2000.0, 1.0, 360)[None], 6, axis=0)
    grid = np.arange(1000.0, 2551.0, 10.0)
    ranges = predict_barred_ranges(solver, full, grid)
    approach = approach_warning(ranges, 1650.0, 20.0, 15.0, 100.0)
    advised, approach = advise(solver, full, ranges, 1650.0, approach, 10.0)
    print(f'\n{approach.describe()}: {approach.advice}')
    m = re.fullmatch(rf'{approach.low_rpm:.0f}-{approach.high_rpm:.0f} r/min passes at <= (\d+) % of the current load',
                     approach.advice)
    assert m, approach.advice
    safe = int(m.group(1)) / 100.0
    speeds = np.arange(approach.low_rpm, approach.high_rpm + 1e-9, 10.0)

    def worst_level(scale: float) -> int:
        res = solver.solve(speeds, np.broadcast_to(p0 + scale * (full - p0), (speeds.size,) + full.shape))
        return int(max(c.level.max() for c in res.checks))
    assert worst_level(safe) < Level.ERROR
    assert worst_level(safe + 0.03) == Level.ERROR
    # only the approached range is advised; a range with the same bounds keeps its advice
    assert [r.advice != '' for r in advised] == [r is approach or (r.low_rpm, r.high_rpm) ==
                                                 (approach.low_rpm, approach.high_rpm) for r in advised]
    again, _ = advise(solver, full * 0 + p0, ranges, 1650.0, ranges[advised.index(approach)], 10.0, previous=advised)
    assert again[advised.index(approach)].advice == approach.advice


# ----------------------------------------------------------------------------- tva analyze

@pytest.fixture(scope='module')
def misfire_analysis(tmp_path_factory):
    out = tmp_path_factory.mktemp('misfire_analysis')
    t, n, p, injected = _run(n_cycles=2300, n_samples=360)
    cycles = [(float(n[i]), p[i]) for i in range(len(n))]
    bag = write_foreign_bag(out / 'bag', cycles, extras=False)
    code, stdout, stderr = run_cli(['analyze', bag, '--out', out / 'analysis'])
    assert code == 0, stderr
    return out / 'analysis', bag, injected


def test_analyze_writes_one_event_row_per_misfire(misfire_analysis):
    out, bag, injected = misfire_analysis
    stamps, speeds, _ = bag_inputs(bag)
    t0 = stamps[0]
    with open(out / 'events.csv', newline='') as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:6] == ['time_s', 'speed_rpm', 'kind', 'subject', 'value', 'unit']
    assert list(rows[0])[-1] == 'message'
    mis = [r for r in rows if r['kind'] == 'misfire']
    assert len(mis) == len(rows) == len(injected)
    for r, i in zip(mis, injected):
        assert float(r['time_s']) == pytest.approx((stamps[i] - t0) * 1e-9, abs=1e-6)
        assert float(r['speed_rpm']) == pytest.approx(speeds[i], abs=0.01)
        assert r['subject'] == f'cylinder {MISFIRE_CYL}'
        assert float(r['value']) < 10.0                   # gross IMEP, % of the others: a complete misfire
        assert r['message'].startswith(f'misfire: cylinder {MISFIRE_CYL}, IMEP ')
    summary = (out / 'summary.txt').read_text()
    assert f'misfire events: {len(injected)} in {len(speeds)} cycles' in summary
    assert re.search(r'^rear_end\s+\S+\s+\d+\s+\S+\s+\d+\.\d\d$', summary, re.M), summary
    assert 'crankshaft fatigue: worst section' in summary
    # the results bag carries the condition topics and the misfire alarm
    imep = read_topic(out / 'results_bag', '/tva/cylinder_imep')
    assert len(imep) == len(speeds)
    flags = np.array([np.asarray(m.data).reshape(6, 7)[:, 3] for _, m in imep])
    assert np.flatnonzero(flags[:, MISFIRE_CYL - 1]).tolist() == injected and flags.sum() == len(injected)
    alarms = [m for _, m in read_topic(out / 'results_bag', '/tva/alarm')]
    kinds = [{kv.key: kv.value for kv in m.values} for m in alarms]
    first = next(i for i, k in enumerate(kinds) if k['kind'] == 'misfire')
    assert kinds[first]['subject'] == f'cylinder {MISFIRE_CYL}'
    assert re.fullmatch(rf'misfire: cylinder {MISFIRE_CYL} misfires \(\d+ per 1000 cycles\)', alarms[first].message)
    with open(out / 'cycles.csv', newline='') as f:
        header = next(csv.reader(f))
    assert 'damper_temperature[ring1]' in header and 'level[damper_temperature[ring1]]' in header


def test_sample_runup_fatigue_per_section_against_fatigue_monitor(sample_bag_path, tmp_path):
    from tva_ros.apps.analyze import analyze
    a = analyze(sample_bag_path, RUBBER)
    _, speeds, pressures = bag_inputs(sample_bag_path)
    ref = FatigueMonitor(RUBBER)
    ref.update(Solver(RUBBER).solve(speeds, np.stack(pressures)))      # the whole run in one batch
    got, want = a.monitor.fatigue_report(), ref.report()
    print(f'\nsample run-up ({len(speeds)} cycles): ' + '; '.join(
        f'{s}: damage {got.sections[s].damage:.3g}, safety factor {got.sections[s].safety_factor:.2f}'
        for s in got.sections))
    for s in ('front_end', 'rear_end'):
        assert got.sections[s].damage == pytest.approx(want.sections[s].damage, rel=1e-9)
        assert got.sections[s].safety_factor == pytest.approx(want.sections[s].safety_factor, rel=1e-12)
        assert got.sections[s].damage > 0
    film = a.condition.film_C['ring1']
    assert film[0] == pytest.approx(51.0, abs=1.0) and film[-1] > film[0]
    assert not a.condition.events                        # the sample run-up fires every cylinder


@pytest.fixture(scope='module')
def sample_bag_path() -> Path:
    return Path(__file__).resolve().parents[1] / 'bags' / 'sample_runup'


# ----------------------------------------------------------------------------- tva sweep

def test_sweep_envelope_passes_at_its_safe_load(tmp_path):
    code, stdout, stderr = run_cli(['sweep', 'rubber', '--pressure', 'synthetic', '--rpm-step', '25',
                                    '--out', tmp_path])
    assert code == 0, stderr
    assert (tmp_path / 'envelope.png').stat().st_size > 1000
    with open(tmp_path / 'envelope.csv', newline='') as f:
        rows = list(csv.DictReader(f))
    speeds = np.array([float(r['speed_rpm']) for r in rows])
    safe = np.array([float(r['safe_load']) for r in rows])
    print('\n' + stdout.split('safe operating envelope')[1].split('\nwrote')[0])
    solver = Solver(RUBBER)
    model = SyntheticPressure(RUBBER.engine)

    def levels(load: np.ndarray) -> np.ndarray:
        out = []
        for n, x in zip(speeds, load):
            r = solver.sweep([n], model, float(x), 720)
            out.append(max(int(c.level[0]) for c in r.checks))
        return np.array(out)
    full = solver.sweep(speeds, model, 1.0, 720)
    fails_full = np.max([c.level for c in full.checks], axis=0) == Level.ERROR
    np.testing.assert_array_equal(safe < 1.0, fails_full)
    assert fails_full.any() and not fails_full.all()
    assert (levels(safe) < Level.ERROR).all()
    below = safe < 1.0
    assert (levels(np.minimum(safe + 0.01, 1.0))[below] == Level.ERROR).all()
    assert re.search(r'\d+-\d+ r/min passes at <= \d+ % load \(lowest at \d+ r/min: damper_power\[ring1\]\)', stdout)


def test_analyze_with_film_feedback_follows_the_film_temperature(misfire_analysis, tmp_path):
    _, bag, _ = misfire_analysis
    code, stdout, stderr = run_cli(['analyze', bag, '--out', tmp_path, '--config', 'viscous', '--film-feedback',
                                    '--no-plots'])
    assert code == 0, stderr
    msgs = [m for _, m in read_topic(tmp_path / 'results_bag', '/tva/damper_temperature')]
    model_C = np.array([np.asarray(m.data)[4] for m in msgs])
    film = np.array([np.asarray(m.data)[0] for m in msgs])
    assert np.isfinite(model_C).all() and model_C[-1] > model_C[0]      # not monotone: a misfire cycle dissipates less
    assert np.all(np.abs(model_C[1:] - film[:-1]) < 0.75 * 0.5 + 1e-9)    # the last film temperature, quantised
    assert 'damper temperature [viscous_damper]' in stdout
    code, _, stderr = run_cli(['analyze', bag, '--out', tmp_path / 'x', '--film-feedback', '--no-plots', '--no-bag'])
    assert code == 2 and 'film_feedback' in stderr                  # rubber: no viscous film to feed back


def test_temperature_steps_are_cycle_durations_and_gaps_count():
    """A cycle stands for its own duration 120 / n whatever the clock jitter; after a gap (cycles
    not received) for the time since the previous one."""
    mon = ConditionMonitor(RUBBER)
    n = np.array([1000.0, 1000.0, 1000.0, 1000.0])
    t = np.array([0.0, 0.12 + 0.3, 0.24 + 0.3, 30.0])          # a 0.3 s late cycle, then a 29.8 s gap
    np.testing.assert_allclose(mon.steps_s(t, n), [0.12, 0.12, 0.12, 30.0 - 0.54])
