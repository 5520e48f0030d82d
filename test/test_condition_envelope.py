"""Safe operating envelope (tva_ros.condition.envelope)."""
import math
import re

import numpy as np
import pytest

from tva_ros.condition.envelope import (Envelope, EnvelopeInputError, envelope_from_model,
                                        envelope_from_pressure)
from tva_ros.core.config import load_config
from tva_ros.core.limits import Level
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import SyntheticPressure
from tva_ros.monitoring.alarms import predict_barred_ranges

SPEEDS = np.arange(1000.0, 2551.0, 25.0)


@pytest.fixture(scope='module', params=['none', 'rubber'])
def case(request):
    cfg = load_config(request.param)
    solver = Solver(cfg)
    model = SyntheticPressure(cfg.engine)
    return cfg, solver, model, envelope_from_model(solver, model, SPEEDS)


def _passes_model(solver, model, speeds, loads):
    res = solver.sweep(speeds, model, loads, 360)
    return np.array([c.value < c.error for c in res.checks]).all(axis=0)


def test_checks_pass_at_the_safe_load_and_fail_5_percent_above(case):
    cfg, solver, model, env = case
    limited = env.safe_load < env.max_load
    assert limited.any() and (~limited).any()                   # both kinds of speed in the range
    some = env.safe_load > 0.0                                   # elsewhere: fails at any load
    assert _passes_model(solver, model, SPEEDS[some], env.safe_load[some]).all()
    if (~some).any():
        assert not _passes_model(solver, model, SPEEDS[~some], np.zeros((~some).sum())).any()
    above = np.minimum(env.safe_load + 0.05, env.max_load)
    fails = ~_passes_model(solver, model, SPEEDS[limited], above[limited])
    assert fails.all()
    assert all(env.limiting_check[i] for i in np.flatnonzero(limited))
    assert not any(env.limiting_check[i] for i in np.flatnonzero(~limited))


def test_envelope_against_a_brute_force_grid(case):
    """Every speed solved at loads 0 .. 1 in steps of 0.0125 (four times finer than the envelope's
    grid, no bisection): the first failing load is where the envelope says."""
    cfg, solver, model, env = case
    fine = np.linspace(0.0, 1.0, 81)
    speeds = SPEEDS[::2]
    ok = _passes_model(solver, model, np.repeat(speeds, fine.size), np.tile(fine, speeds.size))
    ok = ok.reshape(speeds.size, fine.size)
    for i, n in enumerate(speeds):
        safe = env.safe_load[::2][i]
        if ok[i].all():
            assert safe == 1.0
            continue
        first_fail = fine[np.argmin(ok[i])]
        if first_fail == 0.0:
            assert safe == 0.0
        else:
            assert first_fail - 0.0125 - 0.002 <= safe < first_fail, (n, safe, first_fail)


def test_envelope_from_the_current_pressure_and_the_barred_range_advice():
    """The live view: the current cycle's pressure scaled. The advice for each barred range the
    monitor predicts names the lowest safe scale inside it."""
    cfg = load_config('rubber')
    solver = Solver(cfg)
    p = np.repeat(SyntheticPressure(cfg.engine).traces_bar(1800.0, 1.0, 360)[None], 6, axis=0)
    env = envelope_from_pressure(solver, p, SPEEDS)
    assert env.basis == 'pressure'
    p0 = cfg.engine.crankcase_pressure_bar
    res = solver.solve(SPEEDS, p0 + env.safe_load[:, None, None] * (p - p0))
    assert all((c.value < c.error).all() for c in res.checks)
    limited = env.safe_load < 1.0
    above = np.minimum(env.safe_load[limited] + 0.05, 1.0)
    res = solver.solve(SPEEDS[limited], p0 + above[:, None, None] * (p - p0))
    assert not np.array([c.value < c.error for c in res.checks]).all(axis=0).any()
    barred = predict_barred_ranges(solver, p, SPEEDS)
    assert barred
    for r in barred:
        text = env.advice(r.low_rpm, r.high_rpm)
        m = re.fullmatch(r'(\d+)-(\d+) r/min passes at <= (\d+) % of the current load', text)
        assert m, text
        inside = (SPEEDS >= r.low_rpm) & (SPEEDS <= r.high_rpm)
        assert int(m.group(3)) == math.floor(100 * env.safe_load[inside].min())
        assert int(m.group(3)) < 100                 # a barred range at full load needs less


def test_warn_envelope_is_inside_the_error_envelope(case):
    cfg, solver, model, env = case
    warn = envelope_from_model(solver, model, SPEEDS, level=Level.WARN)
    assert (warn.safe_load <= env.safe_load + 1e-12).all() and (warn.safe_load < env.safe_load).any()


def test_advice_texts_and_bad_input():
    env = Envelope(np.array([1000.0, 1100.0, 1200.0]), np.array([1.0, 0.456, 0.0]), ('', 'x', 'y'), 1.0, 'load')
    assert env.advice(1000.0, 1000.0) == '1000-1000 r/min passes at 100 % load'
    assert env.advice(1000.0, 1100.0) == '1000-1100 r/min passes at <= 45 % load'
    assert env.advice(1100.0, 1200.0) == '1100-1200 r/min does not pass at any load'
    with pytest.raises(EnvelopeInputError, match='no envelope speed'):
        env.advice(3000.0, 3100.0)
    solver = Solver(load_config('none'))
    with pytest.raises(EnvelopeInputError, match='strictly increasing'):
        envelope_from_pressure(solver, np.ones(360), [1200.0, 1100.0])
    with pytest.raises(EnvelopeInputError, match='6 cylinders'):
        envelope_from_pressure(solver, np.ones((4, 360)), [1200.0])
    with pytest.raises(EnvelopeInputError, match='positive'):
        envelope_from_model(solver, SyntheticPressure(solver.config.engine), [1200.0], grid_step=0.0)
