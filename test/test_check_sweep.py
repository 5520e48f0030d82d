"""``core.sweep.CheckSweep``: the precomputed response of the checked quantities on a speed grid.

* its premise, by hand: the response is linear in the gauge gas pressure at a fixed speed (two
  pressures' responses add), with the plain solve;
* its response to a unit torque at each throw against the direct solve of the dynamic
  stiffness per order (``solve_orders``, another method than the modal one the grid uses);
* its checks against ``Solver.solve`` of the broadcast pressure, for the shipped configurations
  (none, viscous, rubber), a viscous film at another temperature (the prediction's model) and
  the direct path of several films (forced): values to ``RTOL``, levels identical; with a
  level, the values at or above it exact and the levels below it below it;
* the scaled pressure p0 + a (p - p0) against the plain solve of it;
* the envelope (the advice's) against the plain search written out here (each load solved):
  the same safe loads and limiting checks, and ``advise`` the same texts;
* the cache, and bad input.
"""
from __future__ import annotations

import numpy as np
import pytest

from tva_ros.condition import envelope as envelope_mod
from tva_ros.core.config import VARIANTS, load_config
from tva_ros.core.excitation import ORDERS
from tva_ros.core.limits import Level
from tva_ros.core.pipeline import InputError, Solver
from tva_ros.core.response import solve_orders
from tva_ros.core.sweep import CheckSweep

from test_scale import grid, pressure  # noqa: E402  (the held pressure and grid of the plain tests)

RTOL = 1e-6      # float32 cycle synthesis of both paths, sums in another order



def plain_checks(solver, p, speeds):
    return solver.solve(speeds, np.broadcast_to(p, (speeds.size,) + p.shape)).checks


def assert_checks_equal(fast, plain, what):
    assert [c.name for c in fast] == [c.name for c in plain]
    for f, q in zip(fast, plain):
        np.testing.assert_allclose(f.value, q.value, rtol=RTOL, err_msg=f'{what} {f.name}')
        assert np.array_equal(f.level, q.level), f'{what} {f.name}: levels differ'
        assert np.array_equal(f.error, q.error) and np.array_equal(f.warn, q.warn)


def test_response_is_linear_in_the_gauge_pressure():
    """f(pa) + f(pb) - f(p0) = f(pa + pb - p0), p0 the crankcase pressure: the gas part adds, the
    inertia part (in each once) does not depend on the pressure. Plain solve, three speeds."""
    cfg = load_config('viscous')
    s = Solver(cfg)
    p0 = cfg.engine.crankcase_pressure_bar
    pa, pb = pressure(cfg, 1500.0, 0.7), pressure(cfg, 2300.0, 0.5)
    base = np.full_like(pa, p0)
    speeds = np.array([1100.0, 1700.0, 2500.0])
    r = [s.solve(speeds, np.broadcast_to(x, (3,) + x.shape)) for x in (pa, pb, base, pa + pb - p0)]
    np.testing.assert_allclose(r[0].theta + r[1].theta - r[2].theta, r[3].theta, rtol=0, atol=1e-12 * np.abs(r[3].theta).max())
    for name in r[3].sections:
        ph = [x.sections[name].phasors_Nm for x in r]
        np.testing.assert_allclose(ph[0] + ph[1] - ph[2], ph[3], atol=1e-9 * np.abs(ph[3]).max())
    assert np.abs(r[0].theta - r[3].theta).max() > 1e-3 * np.abs(r[3].theta).max(), 'the two cases must differ'


@pytest.mark.parametrize('variant', VARIANTS + ('viscous at 120 C',))
def test_unit_responses_equal_the_direct_solve(variant):
    """G (the checked quantities per unit torque at a throw) against Z(Omega_n)^-1 e_throw by LU.
    At another film temperature, G comes from the film-free parts of the configured film's
    model (the rank-one correction with the film at 120 C): the same against the direct solve."""
    cfg = load_config(variant.split()[0])
    speeds = np.array([1000.0, 1660.0, 2550.0])
    if variant == 'viscous at 120 C':
        configured = CheckSweep(Solver(cfg), speeds)
        cfg = cfg.with_film_temperature(120.0)
    s = Solver(cfg)
    sweep = CheckSweep(s, speeds)
    if variant == 'viscous at 120 C':
        assert sweep._film_parts is configured._film_parts, 'the film-free parts must be shared'
        assert s.modal.k0 != configured.solver.modal.k0, 'the two films must differ'
    cols = list(range(sweep.n_sec + sweep.n_rub)) + [s._n_synth + i for i in range(sweep.n_film)] + [-1]
    n = s.model.n_stations
    for q, station in enumerate(s._crank_stations):
        exc = np.zeros((speeds.size, ORDERS.size, n), dtype=complex)
        exc[:, :, station] = 1.0
        direct = solve_orders(s.model, speeds * np.pi / 30.0, exc) @ s._derive[:, cols]      # (S, 24, C)
        np.testing.assert_allclose(sweep.unit_response()[q], direct, rtol=1e-8, atol=1e-12 * np.abs(direct).max())


def _cases(cfg):
    return np.stack([pressure(cfg, 1500.0), pressure(cfg, 2400.0, 1.2), pressure(cfg, 2000.0, 2.2)])


@pytest.mark.parametrize('variant', VARIANTS + ('viscous at 120 C', 'viscous, several-films path'))
def test_checks_equal_the_plain_solve(variant):
    cfg = load_config(variant.split()[0].rstrip(','))
    if variant == 'viscous at 120 C':
        cfg = cfg.with_film_temperature(120.0)
    s = Solver(cfg)
    if variant.endswith('several-films path'):
        s.modal = None            # the path of several viscous films: the direct solve per order
    speeds = grid(cfg)
    ps = _cases(cfg)
    sweep = CheckSweep(s, speeds)
    exact = sweep.checks(ps)
    for level in (Level.ERROR, Level.WARN):
        bounded = sweep.checks(ps, level)
        for k, p in enumerate(ps):
            plain = plain_checks(s, p, speeds)
            assert_checks_equal([type(c)(c.name, c.unit, c.value[k], c.warn[k], c.error[k]) for c in exact],
                                plain, variant)
            for b, q in zip(bounded, plain):
                at = q.level >= level
                assert np.array_equal(b.level[k] >= level, at), f'{variant} {b.name}: levels at {level!r} differ'
                np.testing.assert_allclose(b.value[k][at], q.value[at], rtol=RTOL)
                assert (b.value[k] >= q.value * (1 - RTOL)).all(), 'the bound is below the value'
    reached = sum(int((c.level >= Level.ERROR).sum()) for c in exact)
    assert reached > 0 and reached < sum(c.value.size for c in exact), 'the cases must have both verdicts'


@pytest.mark.parametrize('variant', ('viscous', 'rubber'))
def test_scaled_pressure_equals_the_plain_solve(variant):
    cfg = load_config(variant)
    s = Solver(cfg)
    speeds = grid(cfg, 50.0)
    sweep = CheckSweep(s, speeds)
    p = pressure(cfg, 1800.0, 1.5)
    p0 = cfg.engine.crankcase_pressure_bar
    held = sweep.held(p)
    idx = np.repeat(np.arange(speeds.size), 3)
    scale = np.tile([0.0, 0.45, 1.3], speeds.size)
    fast = sweep.scaled_checks(held, idx, scale)
    plain = s.solve(speeds[idx], p0 + scale[:, None, None] * (p - p0)).checks
    assert_checks_equal(fast, plain, variant)


def plain_envelope(solver, p, speeds, grid_step, tolerance, level=Level.ERROR):
    """The envelope as before the precomputed sweep: every load of the search solved."""
    p0 = solver.config.engine.crankcase_pressure_bar

    def evaluate(n, scale):
        res = solver.solve(n, p0 + scale[:, None, None] * (p - p0))
        ok, worst = envelope_mod._passes(res, level)
        return ok, worst, [c.name for c in res.checks]
    return envelope_mod._search(evaluate, speeds, 1.0, grid_step, tolerance, 'pressure')


@pytest.mark.parametrize('variant', VARIANTS)
def test_envelope_equals_the_plain_search(variant):
    cfg = load_config(variant)
    s = Solver(cfg)
    speeds = grid(cfg, 20.0)
    p = pressure(cfg, 2000.0, 1.6)
    for level in (Level.ERROR, Level.WARN):
        fast = envelope_mod.envelope_from_pressure(s, p, speeds, grid_step=0.1, tolerance=0.01, level=level)
        want = plain_envelope(s, p, speeds, 0.1, 0.01, level)
        assert np.array_equal(fast.safe_load, want.safe_load), f'{variant} {level!r}'
        assert fast.limiting_check == want.limiting_check
        inner = (want.safe_load > 0) & (want.safe_load < 1)
        assert inner.any(), 'no speed with a bisection: the comparison would not exercise it'


def test_advise_gives_the_plain_advice():
    """``advise`` (through the prediction grid's sweep) against the plain envelope's texts."""
    from tva_ros.monitoring.alarms import advise, predict_barred_ranges
    cfg = load_config('rubber')
    s = Solver(cfg)
    speeds = grid(cfg)
    seen = 0
    for p in (pressure(cfg, 2000.0, 1.6), pressure(cfg, 1400.0, 1.0)):
        ranges = predict_barred_ranges(s, p, speeds)
        for r in ranges:
            advised, _ = advise(s, p, ranges, r.low_rpm, None, 10.0)
            got = next(a for a in advised if (a.low_rpm, a.high_rpm) == (r.low_rpm, r.high_rpm))
            want = plain_envelope(s, p, np.arange(r.low_rpm, r.high_rpm + 1e-9, 10.0), 0.1, 0.01)
            assert got.advice == want.advice(r.low_rpm, r.high_rpm)
            seen += 1
    assert seen >= 2


def test_cache_and_bad_input():
    cfg = load_config('viscous')
    s = Solver(cfg)
    speeds = grid(cfg)
    assert CheckSweep.of(s, speeds) is CheckSweep.of(s, speeds.copy())
    other = Solver(cfg.with_film_temperature(140.0))
    assert CheckSweep.of(other, speeds) is not CheckSweep.of(s, speeds)
    sweep = CheckSweep.of(s, speeds)
    assert np.array_equal(sweep.index(speeds[3:9]), np.arange(3, 9))
    assert sweep.index([1005.0]) is None
    with pytest.raises(InputError, match='not finite'):
        CheckSweep(s, [1000.0, np.nan])
    with pytest.raises(InputError, match='1-d array of speeds'):
        CheckSweep(s, np.zeros((2, 2)))
    with pytest.raises(InputError, match='pressures must be'):
        sweep.checks(pressure(cfg))
    with pytest.raises(InputError, match='cylinder rows'):
        sweep.checks(pressure(cfg)[None, :4])
    with pytest.raises(InputError, match='negative'):
        sweep.checks(pressure(cfg)[None] - 10.0)


def test_speed_trend_slope_equals_the_polynomial_fit():
    """The closed-form slope of ``SpeedTrend`` against ``np.polyfit`` over the same window."""
    from tva_ros.monitoring.speed_trend import SpeedTrend
    rng = np.random.default_rng(3)
    trend = SpeedTrend()
    t = np.cumsum(rng.uniform(0.04, 0.12, 150)) + 1.0e4          # a large offset: the fit is centred
    n = 1500.0 + 35.0 * (t - t[0]) + rng.normal(0.0, 2.0, t.size)
    for ti, ni in zip(t, n):
        trend.add(float(ti), float(ni))
    recent = t >= t[-1] - trend.window_s
    want = np.polyfit(t[recent], n[recent], 1)[0]
    assert recent.sum() >= 3 and abs(want - 35.0) < 10.0
    assert trend.rate_rpm_per_s() == pytest.approx(want, rel=1e-9)


def test_extremes_in_blocks_equal_one_product():
    """``extremes(block_rows=)`` (the sweep's, products that BLAS keeps in its thread) against the
    one product, and both against a dense synthesis (within the 0.1 % of the parabolic peak)."""
    from tva_ros.core.response import extremes
    rng = np.random.default_rng(1)
    x = (rng.normal(size=(47, 3, 24)) + 1j * rng.normal(size=(47, 3, 24))) / np.arange(1, 25)
    one, blocked = extremes(x), extremes(x, block_rows=15)
    for a, b in zip(one, blocked):
        assert b.shape == (47, 3)
        np.testing.assert_allclose(b, a, rtol=RTOL)
    phi = np.linspace(0.0, 4.0 * np.pi, 20000, endpoint=False)
    dense = (x[..., None] * np.exp(1j * ORDERS[:, None] * phi)).real.sum(axis=-2)
    np.testing.assert_allclose(blocked[0], dense.max(axis=-1), rtol=1e-3)
    np.testing.assert_allclose(blocked[1], -dense.min(axis=-1), rtol=1e-3)
