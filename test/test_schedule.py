"""Schedules, the cycle clock, the pressure perturbations and the cycle pressures of tva_ros.sim (no ROS)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tva_ros.core.config import load_config
from tva_ros.core.pressure import DigitisedPressure, SyntheticPressure, crank_grid_deg, imep_bar
from tva_ros.sim.clock import CycleClock, cycle_period_s
from tva_ros.sim.cycle_pressure import CyclePressure, TraceCache
from tva_ros.sim.perturbations import (Perturbation, cycle_variation, cylinder_variation, measurement_noise,
                                       misfire_mask, motored_model)
from tva_ros.sim.schedule import Ramp, Schedule, ScheduleError, Steady, load_schedule, parse_schedule, resolve_schedule_path

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def engine():
    return load_config('rubber').engine


# ------------------------------------------------------------------ profiles

def test_steady_and_ramp_profiles():
    s = Steady(1500.0, 10.0, load=0.5)
    assert s.speed_load_at(0.0) == s.speed_load_at(9.9) == (1500.0, 0.5)
    up = Ramp(1000.0, 2550.0, 50.0)
    assert up.duration_s == pytest.approx(31.0)
    assert up.speed_load_at(0.0) == (1000.0, 1.0)
    assert up.speed_load_at(10.0)[0] == pytest.approx(1500.0)
    assert up.speed_load_at(100.0)[0] == 2550.0
    down = Ramp(2000.0, 1000.0, 100.0, load=0.3)
    assert down.duration_s == pytest.approx(10.0)
    assert down.speed_load_at(2.5) == pytest.approx((1750.0, 0.3))


def test_schedule_chains_segments_and_holds_the_end():
    sch = Schedule([Steady(1000.0, 5.0), Ramp(1000.0, 2000.0, 100.0, 0.8), Steady(2000.0, 2.0, 0.4)])
    assert sch.duration_s == pytest.approx(17.0)
    assert sch.speed_load_at(4.999) == (1000.0, 1.0)
    assert sch.speed_load_at(5.0) == (1000.0, 0.8)           # the ramp starts at 5 s
    assert sch.speed_load_at(10.0) == pytest.approx((1500.0, 0.8))
    assert sch.speed_load_at(15.0) == (2000.0, 0.4)
    assert sch.speed_load_at(1e6) == (2000.0, 0.4)
    assert sch.speed_load_at(-1.0) == (1000.0, 1.0)
    assert sch.speed_range() == (1000.0, 2000.0)
    assert sch.loads() == (0.4, 0.8, 1.0)


@pytest.mark.parametrize('make, words', [
    (lambda: Steady(-10.0, 1.0), ('speed_rpm', 'positive')),
    (lambda: Steady(1000.0, 0.0), ('duration_s', 'positive')),
    (lambda: Steady(1000.0, 1.0, load=1.3), ('load', '0 .. 1.2')),
    (lambda: Ramp(1000.0, 2000.0, 0.0), ('rate_rpm_per_s', 'positive')),
    (lambda: Ramp(1000.0, 1000.0, 10.0), ('to_rpm', 'steady')),
    (lambda: Schedule([]), ('no segments',)),
])
def test_segment_validation(make, words):
    with pytest.raises(ScheduleError) as err:
        make()
    assert all(w in str(err.value) for w in words), str(err.value)


# ------------------------------------------------------------------ cycle clock

@pytest.mark.parametrize('speed', [600.0, 1800.0, 2550.0])
def test_cycle_clock_period_is_120_over_n(speed):
    clock = CycleClock(Schedule([Steady(speed, 2.0)]))
    cycles = list(clock)
    assert cycle_period_s(speed) == 120.0 / speed
    starts = np.array([c.t_start_s for c in cycles])
    np.testing.assert_allclose(np.diff(starts), 120.0 / speed, rtol=1e-12)
    assert len(cycles) == math.ceil(2.0 / (120.0 / speed) - 1e-9)   # 1800 r/min: 15 cycles per s
    assert all(c.speed_rpm == speed and c.load == 1.0 for c in cycles)
    assert clock.finished
    with pytest.raises(StopIteration):
        clock.next_cycle()


def test_cycle_clock_integrates_a_ramp():
    ramp = Ramp(1000.0, 2550.0, 50.0)
    cycles = list(CycleClock(Schedule([ramp])))
    t = np.array([c.t_start_s for c in cycles])
    n = np.array([c.speed_rpm for c in cycles])
    np.testing.assert_allclose(np.diff(t), 120.0 / n[:-1], rtol=1e-12)     # speed taken at the cycle start
    np.testing.assert_allclose(n, 1000.0 + 50.0 * t, rtol=1e-12)
    assert t[-1] < ramp.duration_s <= t[-1] + 120.0 / n[-1]
    # number of cycles = integral of n/120 dt over the run-up
    expected = (1000.0 + 2550.0) / 2 * ramp.duration_s / 120.0
    assert len(cycles) == pytest.approx(expected, abs=2)


def test_cycle_clock_loop_and_set_schedule():
    clock = CycleClock(Schedule([Ramp(1200.0, 1300.0, 100.0)]), loop=True)
    speeds = [clock.next_cycle().speed_rpm for _ in range(60)]     # ~ 6 s of engine time: 6 passes
    assert not clock.finished
    assert sum(b < a for a, b in zip(speeds, speeds[1:])) >= 4    # it restarted at 1200 several times
    assert min(speeds) == 1200.0 and max(speeds) < 1300.0
    t = clock.t
    clock.set_schedule(Schedule([Steady(2000.0, 1.0)]))
    c = clock.next_cycle()
    assert (c.t_start_s, c.speed_rpm) == (t, 2000.0)               # engine time continues


# ------------------------------------------------------------------ YAML

def test_shipped_schedules_load():
    runup = load_schedule(REPO / 'config' / 'schedule_runup.yaml')
    assert runup.speed_range() == (1000.0, 2550.0)
    ramps = [s for s in runup.segments if isinstance(s, Ramp)]
    assert ramps and ramps[0].rate_rpm_per_s == 50.0 and ramps[0].load == 1.0
    test = load_schedule(REPO / 'config' / 'schedule_test.yaml')
    kinds = {type(s) for s in test.segments}
    assert kinds == {Steady, Ramp}
    assert any(s.load < 1.0 for s in test.segments)                # part load
    eng = load_config('rubber').engine
    for sch in (runup, test):
        lo, hi = sch.speed_range()
        assert eng.speed_min_rpm <= lo and hi <= eng.speed_max_rpm
    assert resolve_schedule_path('schedule_runup.yaml').exists()


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / 'sched.yaml'
    path.write_text(text, encoding='utf-8')
    return path


@pytest.mark.parametrize('text, words', [
    ('- steady: {speed_rpm: 1000.0, duration_s: 1.0}\n- sine: {speed_rpm: 1000.0}\n',
     ('segments[1]', 'unknown segment kind', "'sine'")),
    ('- ramp: {from_rpm: 1000.0, rate_rpm_per_s: 10.0}\n', ('segments[0]', 'ramp.to_rpm', 'missing')),
    ('- steady: {speed_rpm: 1000.0, duration_s: 1.0}\n- ramp: {from_rpm: 1000.0, to_rpm: 2000.0, '
     'rate_rpm_per_s: 0.0}\n', ('segments[1]', 'ramp.rate_rpm_per_s', 'positive')),
    ('- ramp: {from_rpm: 1000.0, to_rpm: 2000.0, rate_rpm_per_s: -5.0}\n', ('ramp.rate_rpm_per_s', 'positive')),
    ('- steady: {speed_rpm: 1000.0, duration_s: -1.0}\n', ('segments[0]', 'steady.duration_s', 'positive')),
    ('- steady: {speed_rpm: -1000.0, duration_s: 1.0}\n', ('segments[0]', 'steady.speed_rpm', 'positive')),
    ('- ramp: {from_rpm: -10.0, to_rpm: 2000.0, rate_rpm_per_s: 5.0}\n', ('ramp.from_rpm', 'positive')),
    ('- steady: {speed_rpm: 1000.0, duration_s: 1.0, load: 1.5}\n', ('steady.load', '0 .. 1.2')),
    ('- steady: {speed_rpm: 1000.0, duration_s: 1.0, load: -0.1}\n', ('steady.load', '0 .. 1.2')),
    ('- steady: {speed_rpm: fast, duration_s: 1.0}\n', ('steady.speed_rpm', 'number', "'fast'")),
    ('- steady: {speed_rpm: 1000.0, duration_s: 1.0, lod: 1.0}\n', ('steady.lod', 'unknown key')),
    ('segments: []\n', ('no segments',)),
    ('speed: 1000\n', ('unknown top-level key',)),
    ('- steady: [1000, 1]\n', ('segments[0]', 'steady', 'mapping')),
    ('- {steady: {speed_rpm: 1000.0, duration_s: 1.0}, ramp: {}}\n', ('segments[0]', 'one key')),
    ('- steady: {speed_rpm: 1000.0\n', ('not valid YAML',)),
])
def test_schedule_yaml_errors_name_file_segment_and_key(tmp_path, text, words):
    path = write(tmp_path, text)
    with pytest.raises(ScheduleError) as err:
        load_schedule(path)
    msg = str(err.value)
    assert msg.startswith(str(path)), msg
    assert all(w in msg for w in words), msg


def test_schedule_yaml_forms_and_missing_file(tmp_path):
    plain = parse_schedule([{'steady': {'speed_rpm': 1000, 'duration_s': 2}}])     # ints accepted
    assert plain.segments == (Steady(1000.0, 2.0, 1.0),)
    named = load_schedule(write(tmp_path, 'name: x\nsegments:\n  - ramp: {from_rpm: 1000, to_rpm: 900, '
                                          'rate_rpm_per_s: 50, load: 0.5}\n'))
    assert named.name == 'x' and named.segments == (Ramp(1000.0, 900.0, 50.0, 0.5),)
    with pytest.raises(ScheduleError, match='nope.yaml: file not found'):
        load_schedule(tmp_path / 'nope.yaml')


# ------------------------------------------------------------------ perturbations

def test_cylinder_variation_spread_and_mean():
    rng = np.random.default_rng(1)
    for _ in range(200):
        s = cylinder_variation(6, 2.0, rng)
        assert s.mean() == pytest.approx(1.0, abs=1e-12)
        assert np.all(np.abs(s - 1.0) <= 0.02 + 1e-12)
        assert s.std() > 0.0
    np.testing.assert_array_equal(cylinder_variation(6, 2.0, np.random.default_rng(5)),
                                  cylinder_variation(6, 2.0, np.random.default_rng(5)))
    np.testing.assert_array_equal(cylinder_variation(6, 0.0, rng), np.ones(6))


def test_cycle_variation_and_noise_statistics():
    rng = np.random.default_rng(2)
    draws = np.array([cycle_variation(6, 3.0, rng) for _ in range(4000)])
    assert draws.mean() == pytest.approx(1.0, abs=0.002)
    assert draws.std() == pytest.approx(0.03, rel=0.05)
    assert abs(np.corrcoef(draws[:, 0], draws[:, 1])[0, 1]) < 0.05     # independent cylinders
    noise = measurement_noise((6, 20000), 0.5, rng)
    assert noise.mean() == pytest.approx(0.0, abs=0.01)
    assert noise.std() == pytest.approx(0.5, rel=0.02)
    assert not measurement_noise((2, 3), 0.0, rng).any()


def test_misfire_mask_probability():
    rng = np.random.default_rng(3)
    masks = np.array([misfire_mask(6, 4, 0.1, rng) for _ in range(5000)])
    assert not masks[:, [0, 1, 2, 4, 5]].any()
    assert masks[:, 3].mean() == pytest.approx(0.1, abs=0.015)
    assert misfire_mask(6, 4, 1.0, rng).tolist() == [False, False, False, True, False, False]
    assert not misfire_mask(6, 0, 1.0, rng).any()
    with pytest.raises(ValueError, match='does not exist'):
        misfire_mask(6, 7, 1.0, rng)


def test_motored_curve_has_no_combustion(engine):
    n = 720
    fired = SyntheticPressure(engine).traces_bar(1800.0, 1.0, n)
    motored = motored_model(engine).traces_bar(1800.0, 1.0, n)
    assert motored.max() < 0.75 * fired.max()
    assert int(np.argmax(motored)) == 0                           # peak at TDC, not after it
    # isentropic compression and expansion: symmetric about TDC inside the closed part
    a = np.where(crank_grid_deg(n) >= 360, crank_grid_deg(n) - 720, crank_grid_deg(n))
    for deg in (10, 40, 90, 120):
        i, j = np.argmin(np.abs(a - deg)), np.argmin(np.abs(a + deg))
        assert motored[i] == pytest.approx(motored[j], rel=1e-6)
    assert abs(imep_bar(motored, engine)) < 0.5                   # no indicated work (pumping only)
    assert imep_bar(fired, engine) > 15.0
    # same boost as the firing engine at that point (the turbocharger keeps running)
    assert motored[-180] == pytest.approx(fired[-180])


# ------------------------------------------------------------------ cycle pressure

def test_cycle_pressure_without_perturbation_is_the_model(engine):
    model = SyntheticPressure(engine)
    cp = CyclePressure(engine, model, 720)
    cp.prepare(Schedule([Steady(1800.0, 1.0)]))
    out = cp.cycle(1800.0, 1.0)
    assert out.shape == (6, 720)
    np.testing.assert_array_equal(out, np.broadcast_to(model.traces_bar(1800.0), (6, 720)))


def test_cycle_pressure_ramp_table_matches_model(engine):
    for model in (SyntheticPressure(engine), DigitisedPressure(engine.crankcase_pressure_bar)):
        cp = CyclePressure(engine, model, 360)
        cp.prepare(Schedule([Ramp(1000.0, 2550.0, 50.0, 0.8)]))
        for speed in (1000.0, 1234.567, 2001.25, 2550.0):
            np.testing.assert_allclose(cp.cycle(speed, 0.8)[0], model.traces_bar(speed, 0.8, 360),
                                       rtol=1e-6, atol=1e-6)
        cp.cycle(900.0, 0.3)                                       # outside the table: computed directly


def test_trace_cache_bounds_table_memory():
    calls = []

    def fn(speed, load, n):
        calls.append(np.size(speed))
        return np.asarray(speed, dtype=float)[..., None] * np.ones(n)

    cache = TraceCache(fn, 7200, max_table_bytes=8 * 7200 * 100)
    cache.add_range(1000.0, 2550.0, 1.0)
    assert calls == [100]                                          # one vectorised call, capped rows
    assert cache.get(1777.7, 1.0)[0] == pytest.approx(1777.7)


def test_cycle_pressure_perturbations(engine):
    model = SyntheticPressure(engine)
    base = model.traces_bar(1800.0)
    p0 = engine.crankcase_pressure_bar
    cp = CyclePressure(engine, model, 720, Perturbation(cylinder_variation_pct=2.0), seed=7)
    out = cp.cycle(1800.0, 1.0)
    ratio = (out[:, 0] - p0) / (base[0] - p0)
    np.testing.assert_allclose(ratio, cp.cylinder_scale)
    assert ratio.mean() == pytest.approx(1.0) and np.ptp(ratio) > 0.0
    np.testing.assert_array_equal(cp.cycle(1800.0, 1.0), out)     # fixed spread: same every cycle

    cp = CyclePressure(engine, model, 720, Perturbation(cycle_variation_pct=2.0), seed=7)
    peaks = np.array([cp.cycle(1800.0, 1.0)[:, 0] for _ in range(2000)])
    assert ((peaks - p0) / (base[0] - p0)).std() == pytest.approx(0.02, rel=0.1)

    cp = CyclePressure(engine, model, 720, Perturbation(noise_bar=0.2), seed=7)
    resid = np.array([cp.cycle(1800.0, 1.0) - base for _ in range(50)])
    assert resid.std() == pytest.approx(0.2, rel=0.05)

    motored = motored_model(engine).traces_bar(1800.0, 1.0)
    cp = CyclePressure(engine, model, 720, Perturbation(misfire_cylinder=3), seed=7)
    cp.prepare(Schedule([Steady(1800.0, 1.0)]))
    out = cp.cycle(1800.0, 1.0)
    np.testing.assert_allclose(out[2], motored)
    np.testing.assert_array_equal(np.delete(out, 2, axis=0), np.broadcast_to(base, (5, 720)))
    assert cp.last_misfire.tolist() == [False, False, True, False, False, False] and cp.misfires == 1

    cp = CyclePressure(engine, model, 720, Perturbation(misfire_cylinder=5, misfire_probability=0.25), seed=7)
    hits = [cp.cycle(1800.0, 1.0)[4].max() < 0.8 * base.max() for _ in range(2000)]
    assert np.mean(hits) == pytest.approx(0.25, abs=0.03) and cp.misfires == sum(hits)

    with pytest.raises(ValueError, match='1..6'):
        CyclePressure(engine, model, 720, Perturbation(misfire_cylinder=7))


def test_seeded_streams_are_reproducible_and_independent(engine):
    model = SyntheticPressure(engine)
    a = CyclePressure(engine, model, 720, Perturbation(noise_bar=0.1), seed=11)
    b = CyclePressure(engine, model, 720, Perturbation(noise_bar=0.1), seed=11)
    np.testing.assert_array_equal(a.cycle(1800.0, 1.0), b.cycle(1800.0, 1.0))
    # switching on the cycle variation does not change the noise draws
    c = CyclePressure(engine, model, 720, Perturbation(noise_bar=0.1, cycle_variation_pct=1.0), seed=11)
    d = CyclePressure(engine, model, 720, Perturbation(noise_bar=0.1), seed=11)
    base = model.traces_bar(1800.0)
    above = base - engine.crankcase_pressure_bar
    diff = (c.cycle(1800.0, 1.0) - d.cycle(1800.0, 1.0))[:, above > 1.0] / above[above > 1.0]
    # the difference is only the cycle scale (one factor per row): the noise draws are the same
    np.testing.assert_allclose(diff, np.broadcast_to(diff[:, :1], diff.shape), atol=1e-9)
    assert np.abs(diff).max() > 0.0
    assert c.cylinder_scale.tolist() == d.cylinder_scale.tolist() == [1.0] * 6
