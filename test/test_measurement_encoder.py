"""The measured channel's numerical core: encoder edge times -> orders 0.5 .. 12 at the station.

Independent references used here:
* the inverse: ``tva_ros.sim.encoder`` turns known order phasors into edge times (Newton on
  the mean angle), with every disturbance of a dyno; and, for a hand-sized case, edge times
  found by bracketing root search (scipy brentq) on the explicit shaft-angle formula;
* a second method for the same quantity: uniform resampling on the mean-rotation angle
  (periodic cubic spline) plus an FFT, against the least-squares fit on the edges;
* the fit's algebra (power sums + Levinson) against numpy's lstsq on the explicit design matrix;
* closed forms: the false 12th order of nominal-angle sampling, 3 A^2 for A of 6th order
  (theta(a - theta) ~ theta - theta theta', theta theta' = -3 A^2 sin 12a); the 0.5th order
  left by an ignored speed rate, alpha T^2 / (2 pi^2) (the Fourier series of -alpha t (T - t) / 2).
Run with ``-s`` to see the per-order accuracy table of the round trip.
"""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.interpolate  # noqa: E402
import scipy.optimize  # noqa: E402

from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.excitation import ORDERS  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.pressure import SyntheticPressure  # noqa: E402
from tva_ros.measurement.encoder import (MIN_EDGES, EncoderCycle, EncoderError,  # noqa: E402
                                         PitchCompensation, SpeedRateTracker, analyse, analyse_cycles,
                                         fit_orders, levinson_batch, solve_hermitian_toeplitz,
                                         speed_rate_rpm_per_s)
from tva_ros.sim.encoder import Wheel, cycle_edges, ramp_cycles, run_edges, station_phasors  # noqa: E402

RATE = 25.0                         # r/min/s, the run-up of issue 11
TOL_ABS_DEG, TOL_REL = 0.004, 0.02  # accuracy target: 2 % + 0.004 deg
I6, I12 = list(ORDERS).index(6.0), list(ORDERS).index(12.0)


def tolerance(truth_deg: np.ndarray) -> np.ndarray:
    return TOL_REL * truth_deg + TOL_ABS_DEG


@pytest.fixture(scope='module')
def runup():
    """A run-up 1000 -> 2550 r/min at 25 r/min/s through 6/I, no damper: truth phasors per cycle."""
    cfg = load_config('none')
    speeds, rates = ramp_cycles(1000.0, 2550.0, RATE)
    rng = np.random.default_rng(11)
    base = SyntheticPressure(cfg.engine).traces_bar(speeds, 1.0, 720)
    scale = 1.0 + 0.02 * rng.standard_normal((speeds.size, cfg.engine.cylinders))   # cycle-to-cycle
    pressure = 1.0 + (base[:, None, :] - 1.0) * scale[:, :, None]
    truth = station_phasors(Solver(cfg).solve(speeds, pressure))
    return speeds, rates, truth


def measure(wheel: Wheel, speeds, rates, truth, seed: int, pitch=None, **kw):
    rng = np.random.default_rng(seed)
    msgs = run_edges(wheel, speeds, rates, truth, rng=rng, **kw)
    rate = speed_rate_rpm_per_s(msgs[:, 1, -1])         # from consecutive cycles, as offline
    return msgs, analyse(msgs[0, 0], msgs[:, 1], rate, pitch=pitch)


def calibration_spin(wheel: Wheel, seed: int, **kw) -> PitchCompensation:
    """The wheel's pitch errors learned from 60 cycles at 800 r/min without vibration (bench spin)."""
    spin = run_edges(wheel, np.full(60, 800.0), 0.0, np.zeros((60, 24)), rng=np.random.default_rng(seed), **kw)
    return PitchCompensation.learn(spin[0, 0], spin[:, 1])


def pitch_floor(wheel: Wheel) -> np.ndarray:
    """The orders (24,) rad that the wheel's fixed pitch errors alone put into a cycle."""
    angles, pos = wheel.cycle_edges()
    x, _, _ = fit_orders(np.radians(angles[:-1])[None], -np.radians(wheel.pitch_error_deg[pos[:-1]])[None])
    return x[0]


def accuracy_table(label: str, measured, truth) -> float:
    """Print the per-order table; return the fraction of (cycle, order) values within tolerance."""
    true_amp = np.degrees(np.abs(truth))
    err = np.degrees(np.abs(measured.phasor_rad - truth))          # complex error: amplitude and phase
    amp_err = np.abs(measured.amplitude_deg - true_amp)
    ok = err <= tolerance(true_amp)
    print(f'\n{label}: {measured.speed_rpm.size} cycles, {ok.mean():.2%} of (cycle, order) within 2 % + 0.004 deg '
          f'(complex error, so amplitude and phase)')
    print(' order | truth max deg | amp err max | amp err p99 | complex err p99 | within tol')
    for j, k in enumerate(ORDERS):
        print(f' {k:5.1f} | {true_amp[:, j].max():13.4f} | {amp_err[:, j].max():11.5f} | '
              f'{np.percentile(amp_err[:, j], 99):11.5f} | {np.percentile(err[:, j], 99):15.5f} | '
              f'{ok[:, j].mean():9.1%}')
    return float(ok.mean())


# --------------------------------------------------------------------------- round trip

@pytest.mark.parametrize('wheel_fn, seed', [
    (lambda: Wheel.toothed(60, 2), 1),
    (lambda: Wheel.toothed(36, 1, offset_deg=3.0), 2),
    (lambda: Wheel.zebra(90, joint_edges=2, offset_deg=-1.0), 3),
], ids=['60-2', '36-1', 'zebra-90'])
def test_round_trip_with_all_disturbances(runup, wheel_fn, seed):
    """Run-up with 0.01 deg rms pitch errors, 0.2 us jitter, an 80 MHz counter, rate from durations.

    With the wheel's pitch errors learned from a calibration spin: >= 99 % within 2 % + 0.004 deg.
    Without: the half orders meet it, and each integer order is off by exactly the floor the
    wheel's pitch errors predict (plus jitter), which can exceed 0.004 deg on one wheel and not
    on the next (2 sigma / sqrt(teeth) rms per order).
    """
    speeds, rates, truth = runup
    wheel = wheel_fn().with_pitch_errors(0.01, np.random.default_rng(100 + seed))
    pitch = calibration_spin(wheel, 200 + seed)
    msgs, m = measure(wheel, speeds, rates, truth, seed, pitch=pitch)
    frac = accuracy_table(f'wheel {wheel.name}, pitch errors learned from a calibration spin', m, truth)
    assert frac >= 0.99
    # mean speed from the cycle duration: two edges of 0.2 us jitter on 47 .. 120 ms, within 5 sigma
    assert np.max(np.abs(m.speed_rpm / speeds - 1.0) * 120.0 / speeds / (0.2e-6 * math.sqrt(2))) < 5.0
    raw = analyse(msgs[0, 0], msgs[:, 1], speed_rate_rpm_per_s(msgs[:, 1, -1]))
    accuracy_table(f'wheel {wheel.name}, no pitch compensation', raw, truth)
    integer = np.isclose(ORDERS % 1.0, 0.0)
    true_amp = np.degrees(np.abs(truth))
    err = raw.phasor_rad - truth
    assert np.mean(np.degrees(np.abs(err[:, ~integer])) <= tolerance(true_amp[:, ~integer])) >= 0.99
    off_floor = np.degrees(np.abs(err[:, integer] - pitch_floor(wheel)[integer]))
    assert np.percentile(off_floor, 99) < 0.0025


def test_round_trip_360_teeth_coarse_counter(runup):
    """360 teeth through 6/I, a 20 MHz counter (coarser than 80 MHz) and 0.5 us jitter."""
    speeds, rates, truth = runup
    sel = (speeds > 1950) & (speeds < 2400)
    wheel = Wheel.toothed(360).with_pitch_errors(0.01, np.random.default_rng(7))
    pitch = calibration_spin(wheel, 8, counter_hz=20e6, jitter_s=0.5e-6)
    _, m = measure(wheel, speeds[sel], rates[sel], truth[sel], 4, pitch=pitch, counter_hz=20e6, jitter_s=0.5e-6)
    assert accuracy_table('360 teeth, 20 MHz, 0.5 us', m, truth[sel]) >= 0.99


def test_exact_without_disturbances(runup):
    """No jitter, exact times, no pitch error: the inverse is recovered to rounding."""
    speeds, rates, truth = runup
    msgs = run_edges(Wheel.toothed(60, 2), speeds, rates, truth, rng=None, counter_hz=None)
    m = analyse(msgs[0, 0], msgs[:, 1], rates)
    assert np.degrees(np.abs(m.phasor_rad - truth)).max() < 1e-9
    assert m.residual_rms_deg.max() < 1e-6


def test_hand_sized_pure_order_by_root_search():
    """A pure 6th order, 0.3 deg at phase 40 deg, 1500 r/min and +200 r/min/s: edge times from
    brentq on psi(t) = phi0 + w0 t + alpha t^2 / 2 + A cos(6 (phi0 + ...) + p), not the simulator."""
    amp, phase, k = math.radians(0.3), math.radians(40.0), 6.0
    speed, rate = 1500.0, 200.0
    w_mean = speed * math.pi / 30.0
    period = 4 * math.pi / w_mean
    alpha = rate * math.pi / 30.0
    w0 = w_mean - 0.5 * alpha * period
    nominal = np.arange(0.0, 720.0 + 1e-9, 5.0)                       # 72 teeth per rev, from TDC
    # the first edge: phi0 + A cos(k phi0 + p) = 0
    phi0 = scipy.optimize.brentq(lambda f: f + amp * math.cos(k * f + phase), -0.1, 0.1, xtol=1e-15)

    def psi(t: float) -> float:
        f = phi0 + w0 * t + 0.5 * alpha * t * t
        return f + amp * math.cos(k * f + phase)
    times = [0.0]
    for a in np.radians(nominal[1:]):
        lo = times[-1]
        times.append(scipy.optimize.brentq(lambda t: psi(t) - a, lo, lo + 0.01, xtol=1e-15))
    m = analyse(nominal, np.array(times), rate)
    j = list(ORDERS).index(k)
    assert m.amplitude_deg[0, j] == pytest.approx(0.3, abs=1e-9)
    assert m.phase_deg[0, j] == pytest.approx(40.0, abs=1e-7)
    others = np.delete(m.amplitude_deg[0], j)
    assert others.max() < 1e-9
    assert m.speed_rpm[0] == pytest.approx(speed, rel=1e-12)


def test_phase_convention_matches_the_model(runup):
    """The measured phase is the model's ``Results.phase_deg`` at the station (same convention)."""
    cfg = load_config('none')
    res = Solver(cfg).sweep([2166.0], SyntheticPressure(cfg.engine))
    x = station_phasors(res)
    msg = cycle_edges(Wheel.toothed(60, 2, offset_deg=2.5), 2166.0, 0.0, x[0], rng=None, counter_hz=None)
    m = analyse(msg[0], msg[1])
    j = cfg.index('pulley')
    np.testing.assert_allclose(m.phase_deg[0, I6], res.phase_deg[0, I6, j], atol=1e-9)
    np.testing.assert_allclose(m.amplitude_deg[0], res.amplitude_deg[0, :, j], atol=1e-10)


# --------------------------------------------------------------------------- second method

def resampled_fft(msg: np.ndarray, rate: float, n_grid: int = 1440) -> np.ndarray:
    """Orders by uniform resampling on the mean-rotation angle (periodic cubic spline) and an FFT."""
    a, t = np.radians(msg[0]), msg[1]
    period = t[-1]
    alpha = rate * math.pi / 30.0
    w0 = 4 * math.pi / period - 0.5 * alpha * period
    u = w0 * t + 0.5 * alpha * t * t                        # mean rotation since the first edge
    y = (a - a[0]) - u                                      # vibration + a constant
    y[-1] = y[0]                                            # periodic: equal but for rounding
    spline = scipy.interpolate.CubicSpline(u, y, bc_type='periodic')
    grid = np.arange(n_grid) * (4 * math.pi / n_grid)
    spec = np.fft.rfft(spline(grid)) / n_grid
    c = spec[0].real                                        # the constant: mean angle of edge 0 is a0 + c
    x_grid = 2.0 * spec[1:ORDERS.size + 1]                  # phasors against the grid's own angle
    return x_grid * np.exp(-1j * ORDERS * (a[0] + c))


@pytest.mark.parametrize('wheel', [Wheel.toothed(360), Wheel.toothed(60), Wheel.toothed(60, 2)],
                         ids=['360', '60', '60-2'])
def test_least_squares_agrees_with_resampling_and_fft(runup, wheel):
    speeds, rates, truth = runup
    sel = slice(0, None, 23)                                 # 40 cycles across the run-up
    wheel = wheel.with_pitch_errors(0.01, np.random.default_rng(5))
    rng = np.random.default_rng(6)
    msgs = run_edges(wheel, speeds[sel], rates[sel], truth[sel], rng=rng)
    ls = analyse(msgs[0, 0], msgs[:, 1], rates[sel]).phasor_rad
    ref = np.stack([resampled_fft(m, r) for m, r in zip(msgs, rates[sel])])
    diff = np.degrees(np.abs(ls - ref))
    true_amp = np.degrees(np.abs(truth[sel]))
    # the spline's own error: small with even pitch (1 and 6 deg); across the 18 deg gap of a
    # 60-2 wheel it reaches about 0.003 deg, so there the two agree within the accuracy target
    bound = {360: 0.0005 + 0.002 * true_amp, 60: 0.001 + 0.005 * true_amp}.get(
        int(wheel.present.sum()), tolerance(true_amp))
    print(f'\n{wheel.name}: LS - resampled FFT, max {diff.max():.5f} deg; largest ratio to bound '
          f'{(diff / bound).max():.2f}')
    assert np.all(diff <= bound)


def test_fit_algebra_against_lstsq():
    """Power sums + Levinson give numpy lstsq's solution on the explicit design matrix."""
    rng = np.random.default_rng(0)
    phi = np.sort(rng.uniform(0, 4 * np.pi, (20, 90)), axis=1)
    y = rng.normal(size=(20, 90)) * 0.01
    x, c, rms = fit_orders(phi, y)                          # a batch
    x1, c1, _ = fit_orders(phi[:1], y[:1])                  # the single-cycle path
    for i in range(20):
        a = np.concatenate([np.ones((90, 1)), np.cos(np.outer(phi[i], ORDERS)), np.sin(np.outer(phi[i], ORDERS))], 1)
        p, rss, *_ = np.linalg.lstsq(a, y[i], rcond=None)
        np.testing.assert_allclose(x[i], p[1:25] - 1j * p[25:], atol=1e-12)
        assert c[i] == pytest.approx(p[0], abs=1e-11)
        assert rms[i] == pytest.approx(math.sqrt(rss[0] / 90), rel=1e-6)
    np.testing.assert_allclose(x1, x[:1], atol=1e-13)


def test_levinson_against_dense_solve():
    rng = np.random.default_rng(1)
    z = np.exp(1j * rng.uniform(0, 2 * np.pi, (16, 80)))
    row = (z[:, :, None] ** np.arange(49)).sum(axis=1)      # Hermitian PD Toeplitz of power sums
    b = rng.normal(size=(16, 49)) + 1j * rng.normal(size=(16, 49))
    x = solve_hermitian_toeplitz(row, b)
    np.testing.assert_allclose(levinson_batch(row, b), x, atol=1e-12)      # the fallback, vectorised
    i, j = np.meshgrid(np.arange(49), np.arange(49), indexing='ij')
    for s in range(16):
        t = np.where(j >= i, row[s][np.abs(j - i)], np.conj(row[s][np.abs(j - i)]))
        np.testing.assert_allclose(x[s], np.linalg.solve(t, b[s]), atol=1e-12)


# --------------------------------------------------------------------------- the physics of sampling

def test_mean_angle_sampling_avoids_the_false_12th_order():
    """1.2 deg of 6th order: sampling on the nominal tooth angle shows a false 12th of about
    3 A^2; sampling on the mean-rotation angle shows none."""
    amp = math.radians(1.2)
    x = np.zeros(24, dtype=complex)
    x[I6] = amp * np.exp(1j * 0.7)
    msg = cycle_edges(Wheel.toothed(60, 2), 2166.0, 0.0, x, rng=None, counter_hz=None)
    ours = analyse(msg[0], msg[1])
    assert ours.amplitude_deg[0, I12] < 1e-9
    # the same samples attributed to the nominal angle
    a, t = np.radians(msg[0][:-1]), msg[1][:-1]
    y = (a - a[0]) - t * (4 * math.pi / msg[1][-1])
    x_nom, _, _ = fit_orders(a[None], y[None])
    false_12 = math.degrees(abs(x_nom[0, I12]))
    print(f'\nfalse 12th on nominal angles: {false_12:.4f} deg (3 A^2 = {math.degrees(3 * amp ** 2):.4f} deg)')
    assert false_12 == pytest.approx(math.degrees(3 * amp ** 2), rel=0.1)
    assert false_12 > 10 * TOL_ABS_DEG


def test_speed_change_inside_the_cycle():
    """25 r/min/s at 1000 r/min: the rate given, exact; ignored, a false 0.5th order of
    alpha T^2 / (2 pi^2) (about 0.11 deg)."""
    x = np.zeros(24, dtype=complex)
    x[I6] = math.radians(0.2)
    msg = cycle_edges(Wheel.toothed(60, 2), 1000.0, RATE, x, rng=None, counter_hz=None)
    right = analyse(msg[0], msg[1], RATE)
    wrong = analyse(msg[0], msg[1], 0.0)
    np.testing.assert_allclose(right.phasor_rad[0], x, atol=1e-12)
    alpha, period = RATE * math.pi / 30.0, 0.12
    expected = math.degrees(alpha * period ** 2 / (2 * math.pi ** 2))
    got = math.degrees(abs(wrong.phasor_rad[0, 0] - x[0]))
    print(f'\nignored rate: false 0.5th order {got:.4f} deg, alpha T^2 / (2 pi^2) = {expected:.4f} deg')
    assert got == pytest.approx(expected, rel=0.02)
    assert got > 10 * TOL_ABS_DEG


def test_speed_rate_from_consecutive_cycles(runup):
    speeds, rates, truth = runup
    msgs = run_edges(Wheel.toothed(60, 2), speeds, rates, truth, rng=np.random.default_rng(3))
    est = speed_rate_rpm_per_s(msgs[:, 1, -1])
    # central differences inside the ramp; speed noise of 0.2 us jitter on the durations
    assert np.abs(est[1:-1] - RATE).max() < 1.0 and np.median(np.abs(est[1:-1] - RATE)) < 0.1
    tracker = SpeedRateTracker()
    live = np.array([tracker.update(float(d)) for d in msgs[:, 1, -1]])
    assert live[0] == 0.0
    assert np.abs(live[1:] - RATE).max() < 2.0 and np.median(np.abs(live[1:] - RATE)) < 0.2   # backward
    assert speed_rate_rpm_per_s([0.1]).tolist() == [0.0]


# --------------------------------------------------------------------------- batches and wheels

def test_batch_equals_single_cycles_and_mixed_wheels(runup):
    speeds, rates, truth = runup
    sel = slice(100, 140)
    rng = np.random.default_rng(9)
    a = run_edges(Wheel.toothed(60, 2), speeds[sel], rates[sel], truth[sel], rng=rng)
    b = run_edges(Wheel.toothed(36, 1), speeds[sel], rates[sel], truth[sel], rng=rng)
    batch = analyse(a[0, 0], a[:, 1], rates[sel])
    single = np.concatenate([analyse(m[0], m[1], r).phasor_rad for m, r in zip(a, rates[sel])])
    np.testing.assert_allclose(batch.phasor_rad, single, atol=1e-13)
    cycles = [EncoderCycle.from_array(m) for pair in zip(a, b) for m in pair]      # alternating wheels
    mixed = analyse_cycles(cycles, np.repeat(rates[sel], 2))
    sep_b = analyse(b[0, 0], b[:, 1], rates[sel]).phasor_rad
    np.testing.assert_allclose(mixed.phasor_rad[0::2], batch.phasor_rad, atol=1e-13)
    np.testing.assert_allclose(mixed.phasor_rad[1::2], sep_b, atol=1e-13)
    np.testing.assert_allclose(mixed.speed_rpm[1::2], 120.0 / b[:, 1, -1], rtol=1e-14)
    np.testing.assert_allclose(cycles[2].orders(rates[sel][1]).phasor_rad[0], batch.phasor_rad[1], atol=1e-13)


def test_wheels_and_disturbances_of_the_simulator():
    w = Wheel.toothed(60, 2, offset_deg=1.5)
    angles, pos = w.cycle_edges(0.0)
    assert angles.size == 2 * 58 + 1 and angles[-1] == angles[0] + 720.0 and pos[-1] == pos[0]
    assert angles[0] == 1.5 and np.diff(angles).max() == pytest.approx(18.0)
    assert Wheel.toothed(36, 1).cycle_edges()[0].size == 2 * 35 + 1
    assert Wheel.zebra(90, 2).cycle_edges()[0].size == 2 * 88 + 1
    werr = Wheel.toothed(360).with_pitch_errors(0.01, np.random.default_rng(0))
    assert abs(werr.pitch_error_deg.mean()) < 1e-15 and werr.pitch_error_deg.std() == pytest.approx(0.01, rel=0.15)
    x = np.zeros(24, dtype=complex)
    x[I6] = 0.01
    exact = cycle_edges(w, 2000.0, 0.0, x, rng=None, counter_hz=None)
    rng = np.random.default_rng(1)
    jit = run_edges(w, np.full(200, 2000.0), 0.0, np.tile(x, (200, 1)), rng=rng, counter_hz=None)[:, 1]
    d = (jit - exact[1])[:, 1:]                               # relative to a jittered first edge
    assert d.std() == pytest.approx(0.2e-6 * math.sqrt(2), rel=0.05)
    q = cycle_edges(w, 2000.0, 0.0, x, rng=np.random.default_rng(2), jitter_s=0.0, counter_hz=80e6)
    ticks = q[1] * 80e6
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-4)
    assert np.abs(q[1] - exact[1]).max() <= 1.0 / 80e6


def test_pure_modules_import_no_ros():
    code = ('import sys; import tva_ros.measurement.encoder, tva_ros.measurement.calibration, tva_ros.sim.encoder; '
            'bad = [m for m in sys.modules if m.split(".")[0] in ("rclpy", "std_msgs", "ament_index_python")]; '
            'print(bad); sys.exit(1 if bad else 0)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stdout + out.stderr


# --------------------------------------------------------------------------- bad input

def good_message() -> np.ndarray:
    x = np.zeros(24, dtype=complex)
    x[I6] = 0.01
    return cycle_edges(Wheel.toothed(60, 2), 2000.0, 0.0, x, rng=None)


def _broken(edit) -> np.ndarray:
    m = good_message().copy()
    edit(m)
    return m


def _drop_last_edge(m):
    return np.delete(m, -2, axis=1)


BAD = {
    'not 2 rows': (lambda: good_message()[:1], r'\(2, E\) array'),
    'three rows': (lambda: np.vstack([good_message(), good_message()[:1]]), r'\(2, E\) array'),
    '1-D': (lambda: good_message()[0], r'\(2, E\) array'),
    'not numeric': (lambda: [['a', 'b'], ['c', 'd']], 'not a numeric array'),
    'NaN angle': (lambda: _broken(lambda m: m.__setitem__((0, 5), np.nan)), r'nominal angle is not finite .* edge 5'),
    'inf time': (lambda: _broken(lambda m: m.__setitem__((1, 7), np.inf)), r'time is not finite .* edge 7'),
    'angles not increasing': (lambda: _broken(lambda m: m.__setitem__((0, 10), m[0, 9])),
                              'nominal angles must increase'),
    'times not increasing': (lambda: _broken(lambda m: m.__setitem__((1, 10), m[1, 9] - 1e-6)),
                             'edge times must increase'),
    'first time not 0': (lambda: _broken(lambda m: m.__setitem__(1, m[1] + 0.5)), 'first must be 0'),
    'not 720 deg': (lambda: np.delete(good_message(), -1, axis=1), 'must be 720'),
    'cycle of 360 deg': (lambda: _broken(lambda m: m.__setitem__(0, m[0] * 0.5)), 'must be 720'),
    'too few edges': (lambda: cycle_edges(Wheel.toothed(24), 2000.0, 0.0, np.zeros(24), rng=None),
                      f'order 12 needs at least {MIN_EDGES}'),
    'gap too wide': (lambda: cycle_edges(Wheel.toothed(72, 8), 2000.0, 0.0, np.zeros(24), rng=None),
                     'gap of 45 deg .* exceeds 30 deg'),
    'speed implausible': (lambda: _broken(lambda m: m.__setitem__(1, m[1] * 1e-3)), 'above the plausible maximum'),
}


@pytest.mark.parametrize('case', list(BAD))
def test_bad_input_is_named(case):
    make, pattern = BAD[case]
    with pytest.raises(EncoderError, match=pattern):
        EncoderCycle.from_array(make())
    assert issubclass(EncoderError, ValueError)


@pytest.mark.parametrize('case', list(BAD))
def test_bad_input_is_named_after_a_valid_cycle_of_the_same_wheel(case):
    """A valid message's angle row is remembered, its checks skipped the next time it comes: a
    broken message after it is still refused with its reason, whether its angle row is that one
    (the time rules) or another (the angle rules)."""
    from tva_ros.measurement import encoder
    EncoderCycle.from_array(good_message())
    assert good_message()[0].tobytes() in encoder._VALID_ANGLE_ROWS
    make, pattern = BAD[case]
    with pytest.raises(EncoderError, match=pattern):
        EncoderCycle.from_array(make())


def test_times_that_do_not_follow_the_angles():
    """A tooth the pickup missed but row 0 still lists: every later time pairs with the wrong angle."""
    m = good_message()
    angles, times = np.delete(m[0], 30), np.delete(m[1], 31)
    with pytest.raises(EncoderError, match='deviate .* do not follow the nominal angles'):
        analyse(angles, times)
    with pytest.raises(EncoderError, match='scatter .* do not follow the nominal angles'):
        analyse(angles, times, max_vibration_deg=None)
    assert analyse(m[0], m[1]).residual_rms_deg[0] < 0.01      # the intact cycle passes


def test_bad_rate_and_batch_shapes():
    m = good_message()
    with pytest.raises(EncoderError, match='speed rate is not finite'):
        analyse(m[0], m[1], np.nan)
    with pytest.raises(EncoderError, match='same shape'):
        analyse(m[0][:-3], m[1][None])
    with pytest.raises(EncoderError, match='cycle 1: .*first must be 0'):
        analyse(m[0], np.stack([m[1], m[1] + 1.0]))
    with pytest.raises(EncoderError, match='empty batch'):
        analyse_cycles([])
    with pytest.raises(EncoderError, match='positive'):
        SpeedRateTracker().update(-1.0)


def test_bench_encoder_reports_each_wheel():
    from tva_ros.bench.encoder import bench_encoder
    rows = bench_encoder(repeat=1, batch=12, calibration=False)
    names = [r.what for r in rows]
    assert names[0].startswith('one-cycle solve')
    for wheel in ('60-2', '36-1', '360 teeth', 'zebra 90'):
        mine = [r for r in rows if wheel in r.what]
        assert len(mine) == 3                                       # live per cycle, its fit alone, in a batch
        assert all('x the solve' in r.note for r in mine)           # each with its ratio to the solve beside it
    assert all(v > 0 for r in rows for v in r.values)
