"""The fixed-geometry order estimator of ``measurement.encoder`` (evenly spaced wheels, a zebra
tape with its butt joint) against independent references.

* the exact least squares on the mean-rotation angles (``fit_orders``, itself checked against
  numpy's lstsq in test_measurement_fast_fit), on generated evenly spaced wheels, clean and with
  every disturbance of issue 11 (80 MHz counter, 0.2 us jitter, 0.01 deg pitch errors, a
  25 r/min/s run-up and a 400 r/min/s rate) at resonance-size amplitudes (1.2 deg of
  6th order, which makes the intermodulation the estimator inverts): the two are different
  estimators of the same orders, and differ by at most the measured amount (``DIFF_BOUND_DEG``);
* the inverse: a synthetic angle signal with known orders turned into edge times (the
  simulator's Newton on the mean angle) and recovered, clean: the inversion's own error
  (M = 48 harmonics, the series, the grid), at most ``INVERSE_BOUND_DEG``;
* closed form: on evenly spaced edges the scaled basis is orthogonal (condition 1, noise gain 1);
* a wheel with a gap that takes the estimator (zebra 90 with its butt joint): against the exact
  least squares (``GAP_DIFF_BOUND_DEG``) and the truth (p99 within ``GAP_P99_MARGIN`` of the least
  squares', the issue's 2 % + 0.004 deg criterion), pitch errors learned from a spin.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tva_ros.core.excitation import ORDERS  # noqa: E402
from tva_ros.measurement import encoder  # noqa: E402
from tva_ros.measurement.encoder import (EncoderError, PitchCompensation, analyse,  # noqa: E402
                                         cycle_orders_deg)
from tva_ros.sim.encoder import Wheel, run_edges  # noqa: E402

R2D = 180.0 / math.pi
I6 = list(ORDERS).index(6.0)
#: largest |estimator - exact least squares| per order, measured on the cases below with every
#: disturbance: 1.2e-4 .. 2.6e-4 deg (seeds of this file and of tva_ros.bench.encoder_estimators);
#: the bound is twice the largest seen. It is the orders above 12 that G carries (1.2 deg of 6th
#: order puts about 0.08 deg into its 12th and 0.008 deg into its 18th) with noise weighted at the
#: nominal instead of the mean-rotation angles, a first-order effect of about k A x the noise.
DIFF_BOUND_DEG = 5.2e-4
#: the clean round trip's error, measured 2.7e-7 deg (G's content above order 24 left out): bound
INVERSE_BOUND_DEG = 1e-6
#: zebra 90 with its butt joint (noise gain 1.052), every disturbance, pitch learned: |estimator -
#: least squares| measured 3.3e-4 deg here and 2.2e-4 .. 5.0e-4 deg in the bench study (resonances
#: of order 4.5, 6 and 7.5; tva_ros.bench.encoder_estimators): the bound is twice the largest seen
GAP_DIFF_BOUND_DEG = 1.0e-3
#: p99 error against the truth measured equal to the least squares' (2.68e-3 deg both here; within
#: 1 % in the bench study): the adoption rule's margin (module comment at ``G_HARMONICS``)
GAP_P99_MARGIN = 0.05
EVEN = {
    '360 teeth': lambda: Wheel.toothed(360),
    '120 teeth, offset': lambda: Wheel.toothed(120, offset_deg=1.25),
}
GAPPED = {'zebra 90, butt joint': lambda: Wheel.zebra(90, joint_edges=2, offset_deg=-1.0)}


def resonance_phasors(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 24) rad: 1.2 deg of 6th order (random phase) with smaller other orders, as at 6/I."""
    x = (rng.normal(size=(n, 24)) + 1j * rng.normal(size=(n, 24))) * math.radians(0.02) / (1.0 + ORDERS)
    x[:, I6] = math.radians(1.2) * np.exp(1j * rng.uniform(0, 2 * math.pi, n))
    x[:, I6 - 6] += math.radians(0.15)                                # 3rd order
    return x


def exact(a_deg, t, rate, **kw):
    """``analyse`` on the exact least squares (the fixed-geometry estimator switched off)."""
    real = encoder._g_geometry
    encoder._g_geometry = lambda *_: None
    try:
        return analyse(a_deg, t, rate, **kw)
    finally:
        encoder._g_geometry = real


def test_the_rule_selects_evenly_spaced_wheels_and_zebra_with_a_butt_joint():
    for make in EVEN.values():
        a = make().cycle_edges()[0][:-1]
        geo = encoder._g_build(a, math.inf)
        assert geo.condition == pytest.approx(1.0, abs=1e-12)         # orthogonal: the DFT on even edges
        assert geo.noise_gain == pytest.approx(1.0, abs=1e-9)
        assert encoder._g_geometry(a) is not None
    # a wheel's own gaps (both revolutions alike): the noise gain decides; the zebra tape's butt
    # joint costs 5 % (taken), the 60-2 wheel's gap doubles the noise (refused, remembered with the
    # refused), a 36-1 wheel has fewer edges (70) than the 97 unknowns
    zebra = GAPPED['zebra 90, butt joint']().cycle_edges()[0][:-1]
    assert encoder._wheel_like(zebra) and encoder._g_geometry(zebra) is not None
    assert 1.0 < encoder._g_build(zebra, math.inf).noise_gain <= encoder.G_MAX_NOISE_GAIN
    a = Wheel.toothed(60, 2).cycle_edges()[0][:-1]
    assert encoder._wheel_like(a) and encoder._g_geometry(a) is None and a.tobytes() in encoder._g_uneven
    assert encoder._g_build(a, math.inf).noise_gain > 1.5
    a = Wheel.toothed(36, 1).cycle_edges()[0][:-1]
    assert encoder._g_geometry(a) is None and encoder._g_build(a, math.inf) is None
    # a dropped edge, anywhere (also the first: the step across 720 deg), is neither evenly spaced
    # nor a wheel's gap: least squares, decided before any SVD and kept apart from the geometries
    # (a wheel dropping random edges must not evict its own geometry)
    for teeth in (360, 120):
        a = Wheel.toothed(teeth).cycle_edges()[0][:-1]
        for drop in ([5, 67, 233], [0], [a.size - 1]):
            n_cached = len(encoder._g_cache)
            assert not encoder._wheel_like(np.delete(a, drop))
            assert encoder._g_geometry(np.delete(a, drop)) is None and len(encoder._g_cache) == n_cached
            assert np.delete(a, drop).tobytes() in encoder._g_uneven
        # its basis would still be nearly orthogonal on 720 edges: the step rule decides there
        assert encoder._g_build(np.delete(a, [5, 67, 233]), math.inf).condition < (1.1 if teeth == 360 else 1.4)
    # pitch-compensated true angles of an evenly spaced wheel, and of the zebra tape, keep their rule
    for make in (lambda: Wheel.toothed(360), GAPPED['zebra 90, butt joint']):
        w = make().with_pitch_errors(0.01, np.random.default_rng(1))
        a, pos = w.cycle_edges()
        assert encoder._g_geometry(a[:-1] + w.pitch_error_deg[pos[:-1]]) is not None


def test_geometry_cache_is_a_small_lru():
    encoder._g_cache.clear()
    base = Wheel.toothed(360).cycle_edges()[0][:-1]
    first = encoder._g_geometry(base)
    assert encoder._g_geometry(base.copy()) is first                    # keyed by the bytes, not the object
    for k in range(encoder.G_CACHE_SIZE + 3):
        encoder._g_geometry(base + 0.001 * (k + 1))
        encoder._g_geometry(base)                                       # kept: used most recently
    assert len(encoder._g_cache) == encoder.G_CACHE_SIZE and encoder._g_geometry(base) is first


@pytest.mark.parametrize('name', list(EVEN))
def test_inverse_clean_cycles_recovered(name):
    """Known orders -> exact edge times -> orders: within the inversion's own error."""
    rng = np.random.default_rng(3)
    x = resonance_phasors(12, rng)
    msgs = run_edges(EVEN[name](), np.linspace(1500.0, 2500.0, 12), 25.0, x, rng=None, counter_hz=None)
    got = analyse(msgs[0, 0], msgs[:, 1], 25.0)
    err = np.abs(got.phasor_rad - x).max() * R2D
    print(f'\n{name}: clean round trip at 1.2 deg of 6th order, largest error {err:.2g} deg')
    assert err <= INVERSE_BOUND_DEG
    # the exact least squares recovers them too (to rounding): the two agree as closely
    assert np.abs(exact(msgs[0, 0], msgs[:, 1], 25.0).phasor_rad - x).max() * R2D < 1e-9


@pytest.mark.parametrize('name, rate', [('360 teeth', 25.0), ('120 teeth, offset', 25.0), ('360 teeth', 400.0)],
                         ids=['360-run-up', '120-run-up', '360-strong-rate'])
def test_against_the_exact_least_squares_with_every_disturbance(name, rate):
    rng = np.random.default_rng(17 + int(rate))
    wheel = EVEN[name]().with_pitch_errors(0.01, rng)
    n = 40
    msgs = run_edges(wheel, np.linspace(1800.0, 2400.0, n), rate, resonance_phasors(n, rng), rng=rng)
    a, t = msgs[0, 0], msgs[:, 1]
    assert encoder._g_geometry(a[:-1]) is not None
    got, ref = analyse(a, t, rate), exact(a, t, rate)
    diff = np.abs(got.phasor_rad - ref.phasor_rad).max(axis=0) * R2D
    print(f'\n{name}, rate {rate:g}: |estimator - least squares| largest {diff.max():.2g} deg '
          f'(order {ORDERS[np.argmax(diff)]:g}); bound {DIFF_BOUND_DEG:g}')
    assert diff.max() <= DIFF_BOUND_DEG
    # the plausibility numbers keep their meaning: the same peak (about the fitted constant, which
    # differs as the orders do), a residual of the same size
    assert np.abs(got.peak_deviation_deg - ref.peak_deviation_deg).max() <= DIFF_BOUND_DEG
    assert np.all(np.abs(got.residual_rms_deg / ref.residual_rms_deg - 1.0) < 0.2)


def test_live_equals_batch_with_pitch_compensation():
    """``cycle_orders_deg`` (live) and ``analyse`` (batch) take the same estimator: 1e-9 deg."""
    rng = np.random.default_rng(8)
    wheel = Wheel.toothed(360).with_pitch_errors(0.01, rng)
    spin = run_edges(wheel, np.full(20, 800.0), 0.0, np.zeros((20, 24)), rng=rng)
    pitch = PitchCompensation.learn(spin[0, 0], spin[:, 1])
    msgs = run_edges(wheel, np.full(10, 2100.0), 25.0, resonance_phasors(10, rng), rng=rng)
    batch = analyse(msgs[0, 0], msgs[:, 1], 25.0, pitch=pitch)
    true = pitch.true_angle_deg(msgs[0, 0])
    assert encoder._g_geometry(true[:-1]) is not None
    for b, m in enumerate(msgs):
        live, peak, resid = cycle_orders_deg(np.append(true[:-1], m[0, -1]), m[1], 25.0)
        assert np.abs(live - batch.phasor_rad[b] * R2D).max() <= 1e-9
        assert abs(peak - batch.peak_deviation_deg[b]) <= 1e-9 and abs(resid - batch.residual_rms_deg[b]) <= 1e-9
        assert np.abs(analyse(m[0], m[1], 25.0, pitch=pitch).phasor_rad[0] - batch.phasor_rad[b]).max() * R2D <= 1e-9


def test_a_vibration_beyond_the_series_takes_the_least_squares(monkeypatch):
    """4 deg of 6th order: the series' truncation bound is above its tolerance (sum |Gamma| above
    ``G_SERIES_LIMIT_DEG``), so the cycle is fitted by the exact least squares (equal to it to
    rounding), live and batched; 1.2 deg is not. Below the limit the bound holds: the series with
    one term fewer moves the orders by less than its own bound for that many terms."""
    x = np.zeros((2, 24), dtype=complex)
    x[0, I6], x[1, I6] = math.radians(4.0), math.radians(1.2)
    msgs = run_edges(Wheel.toothed(360), np.full(2, 2000.0), 0.0, x, rng=np.random.default_rng(2))
    calls = []
    real = encoder.fit_orders
    monkeypatch.setattr(encoder, 'fit_orders', lambda *a, **k: calls.append(a[1].shape[0]) or real(*a, **k))
    got = analyse(msgs[0, 0], msgs[:, 1], 0.0)
    assert calls == [1]                                              # the 4 deg cycle alone
    ref = exact(msgs[0, 0], msgs[:, 1], 0.0)
    assert np.abs(got.phasor_rad[0] - ref.phasor_rad[0]).max() * R2D < 1e-12
    assert np.abs(got.phasor_rad[1] - ref.phasor_rad[1]).max() * R2D > 1e-9     # the other: the estimator
    live = cycle_orders_deg(msgs[0, 0], msgs[0, 1], 0.0)[0]
    assert np.abs(live - ref.phasor_rad[0] * R2D).max() < 1e-9
    # the bound, on the 1.2 deg cycle: term T (the difference of T and T - 1 terms) within the
    # bound of everything after T - 1 terms
    a, t = msgs[0, 0], msgs[1:, 1]
    geo = encoder._g_geometry(a[:-1])
    y = (a[None, :] - t * (720.0 / t[:, -1:]))[:, :-1]
    s_deg = np.abs((geo.proj @ y[0])[:-1].view(complex)).sum()
    full = encoder._g_fit(geo, y)[0]
    terms = encoder.G_TERMS
    monkeypatch.setattr(encoder, 'G_TERMS', terms - 1)
    monkeypatch.setattr(encoder, '_G_ANALYSIS', encoder._g_series_matrices()[1])
    fewer = encoder._g_fit(geo, y)[0]
    kappa = 12.0 * math.pi / 180.0
    bound = 2.0 / kappa * (math.exp(kappa * s_deg) - sum((kappa * s_deg) ** n / math.factorial(n) for n in range(terms)))
    assert 0.0 < np.abs(full - fewer).max() <= bound


def test_times_that_do_not_follow_the_angles_on_an_even_wheel():
    """A tooth the pickup missed but row 0 still lists, on the 360-tooth wheel (a 1 deg step over
    part of the cycle): the residual about G shows it as the least squares' residual does (on this
    fine wheel both stay below the default limit of 0.1 deg, a limitation of that limit, not of the
    estimator); a tighter limit refuses it."""
    x = resonance_phasors(1, np.random.default_rng(4))
    m = run_edges(Wheel.toothed(360), [2000.0], 25.0, x, rng=np.random.default_rng(5))[0]
    angles, times = np.delete(m[0], 300), np.delete(m[1], 301)
    kw = dict(max_vibration_deg=None, max_residual_deg=None)
    broken, broken_ls = analyse(angles, times, 25.0, **kw), exact(angles, times, 25.0, **kw)
    intact = analyse(m[0], m[1], 25.0).residual_rms_deg[0]
    assert broken.residual_rms_deg[0] > 0.75 * broken_ls.residual_rms_deg[0]
    assert broken.residual_rms_deg[0] > 5.0 * intact
    with pytest.raises(EncoderError, match='scatter .* do not follow the nominal angles'):
        analyse(angles, times, 25.0, max_vibration_deg=None, max_residual_deg=0.5 * broken.residual_rms_deg[0])


def test_padded_batch_of_mixed_wheels_equals_cycle_by_cycle():
    """``analyse_cycles`` pads cycles of different wheels into one weighted batch: the ones that take
    the estimator (grouped by geometry: evenly spaced, the zebra tape's butt joint) and the others
    (least squares) give each cycle's own numbers."""
    from tva_ros.measurement.encoder import EncoderCycle, analyse_cycles
    rng = np.random.default_rng(12)
    cycles, rates = [], []
    wheels = [Wheel.toothed(360), Wheel.toothed(60, 2), Wheel.toothed(360), Wheel.toothed(120),
              GAPPED['zebra 90, butt joint']()]
    for k, wheel in enumerate(wheels):
        msgs = run_edges(wheel.with_pitch_errors(0.01, rng), np.full(2, 2000.0 + 50 * k), 25.0,
                         resonance_phasors(2, rng), rng=rng)
        if k == 2:                                           # 360 teeth, one dropped: least squares
            msgs = np.delete(msgs, 100, axis=2)
        cycles += [EncoderCycle.from_array(m) for m in msgs]
        rates += [25.0 - 10 * k, 25.0 + 10 * k]
    got = analyse_cycles(cycles, np.array(rates))
    for g, c, r, i in zip(got.phasor_rad, cycles, rates, range(len(cycles))):
        one = analyse(c.nominal_angle_deg, c.time_s, r)
        assert np.abs(g - one.phasor_rad[0]).max() * R2D <= 1e-9, i
        assert abs(got.residual_rms_deg[i] - one.residual_rms_deg[0]) <= 1e-9
        assert abs(got.peak_deviation_deg[i] - one.peak_deviation_deg[0]) <= 1e-9
    uses_g = [encoder._g_geometry(c.nominal_angle_deg[:-1]) is not None for c in cycles]
    assert uses_g == [True, True, False, False, False, False, True, True, True, True]


def test_channel_live_equals_batch_on_the_360_tooth_wheel():
    """``MeasuredChannel.process`` cycle by cycle (the solver node) and ``process_batch`` (``tva
    analyze``) on a 360-tooth wheel with its pitch calibration, a run-up through the resonance
    with a rejected cycle in it: the same estimator, the same numbers (1e-9 deg)."""
    from tva_ros.core.config import load_config
    from tva_ros.core.pipeline import Solver
    from tva_ros.core.pressure import SyntheticPressure
    from tva_ros.measurement.channel import MeasuredChannel
    from tva_ros.measurement.encoder import EncoderCycle
    from tva_ros.sim.encoder import station_phasors
    cfg = load_config('none')
    speeds = np.linspace(1900.0, 2300.0, 16)
    p = SyntheticPressure(cfg.engine).traces_bar(speeds, 1.0, 720)[:, None, :].repeat(cfg.engine.cylinders, axis=1)
    res = Solver(cfg).solve(speeds, p)
    rng = np.random.default_rng(21)
    wheel = Wheel.toothed(360).with_pitch_errors(0.01, rng)
    spin = run_edges(wheel, np.full(20, 800.0), 0.0, np.zeros((20, 24)), rng=rng)
    pitch = PitchCompensation.learn(spin[0, 0], spin[:, 1])
    edges = run_edges(wheel, speeds, 25.0, station_phasors(res), rng=rng)
    assert np.degrees(np.abs(station_phasors(res))).max() > 0.5            # the resonance is in the run
    encs = [{'/engine/crank_encoder': EncoderCycle.from_array(e)} for e in edges]
    bad = edges[7].copy()
    bad[1, 100:400] = 0.5 * (bad[1, 100:400] + bad[1, 101:401])            # half a pitch late: wrong times
    encs[7] = {'/engine/crank_encoder': EncoderCycle.from_array(bad)}
    channel = MeasuredChannel(cfg, pitch={'/engine/crank_encoder': pitch}, max_residual_deg=0.02)
    batch, rejected = channel.process_batch(encs, res)
    assert [b for b, _, _ in rejected] == [7]
    live = MeasuredChannel(cfg, pitch={'/engine/crank_encoder': pitch}, max_residual_deg=0.02)
    for i, e in enumerate(encs):
        m, rej = live.process(e, res.cycle(i))
        assert bool(rej) == (i == 7)
        if i != 7:
            z_live = m.amplitude_deg[0, 0] * np.exp(1j * np.radians(m.phase_deg[0, 0]))
            z_batch = batch.amplitude_deg[i, 0] * np.exp(1j * np.radians(batch.phase_deg[i, 0]))
            assert np.abs(z_live - z_batch).max() <= 1e-9
    true = pitch.true_angle_deg(edges[0, 0])
    assert encoder._g_geometry(true[:-1]) is not None                     # the cycles took the estimator


def _within(phasor, truth):
    err = np.abs(phasor - truth) * R2D
    return np.mean(err <= 0.02 * np.abs(truth) * R2D + 0.004)


@pytest.mark.parametrize('name', list(GAPPED))
def test_gapped_wheel_against_the_least_squares_and_the_truth(name):
    """A wheel with a gap that takes the estimator (noise gain within ``G_MAX_NOISE_GAIN``): every
    disturbance of issue 11 and the pitch errors learned from a calibration spin, at 1.2 deg of 6th
    order, 200 cycles of a run-up. Against the exact least squares: at most ``GAP_DIFF_BOUND_DEG``
    per order; against the truth: the p99 of each cycle's largest error no more than
    ``GAP_P99_MARGIN`` above the least squares', and the issue's criterion (>= 99 % of (cycle, order)
    within 2 % + 0.004 deg)."""
    rng = np.random.default_rng(31)
    wheel = GAPPED[name]().with_pitch_errors(0.01, rng)
    spin = run_edges(wheel, np.full(60, 800.0), 0.0, np.zeros((60, 24)), rng=rng)
    pitch = PitchCompensation.learn(spin[0, 0], spin[:, 1])
    n = 200
    x = resonance_phasors(n, rng)
    msgs = run_edges(wheel, np.linspace(1800.0, 2400.0, n), 25.0, x, rng=rng)
    a, t = msgs[0, 0], msgs[:, 1]
    assert encoder._g_geometry(pitch.true_angle_deg(a)[:-1]) is not None
    got, ref = analyse(a, t, 25.0, pitch=pitch), exact(a, t, 25.0, pitch=pitch)
    diff = np.abs(got.phasor_rad - ref.phasor_rad).max(axis=0) * R2D
    p99_g = np.percentile(np.abs(got.phasor_rad - x).max(axis=1), 99) * R2D
    p99_ls = np.percentile(np.abs(ref.phasor_rad - x).max(axis=1), 99) * R2D
    print(f'\n{name}: |estimator - least squares| largest {diff.max():.2g} deg (order {ORDERS[np.argmax(diff)]:g}); '
          f'p99 against the truth {p99_g:.3g} (least squares {p99_ls:.3g}); within 2 % + 0.004 deg '
          f'{_within(got.phasor_rad, x):.2%} (least squares {_within(ref.phasor_rad, x):.2%})')
    assert diff.max() <= GAP_DIFF_BOUND_DEG
    assert p99_g <= (1.0 + GAP_P99_MARGIN) * p99_ls
    assert _within(got.phasor_rad, x) >= 0.99
    # the same choice live, cycle by cycle
    for b in (0, n // 2, n - 1):
        live = analyse(a, t[b], 25.0, pitch=pitch).phasor_rad[0]
        assert np.abs(live - got.phasor_rad[b]).max() * R2D <= 1e-9
