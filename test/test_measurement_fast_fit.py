"""The fast order fit of ``measurement.encoder`` against a slow, obviously correct reference.

The fast path builds the normal equations from power sums (one real matrix product per cycle)
and solves them by Cholesky; the reference here is written from the method's definition alone:
the mean rotation phi(t) = phi_0 + w0 t + alpha t^2 / 2 fixed by the cycle duration, the
deviations y, and numpy's lstsq (SVD) on the explicit basis [1, cos(k phi), sin(k phi)] sampled on
the mean-rotation angles, the phasors turned by the fitted constant. Realistic cycles of the four
wheels of issue 11 (60-2, 36-1, 360 teeth, zebra tape with a butt joint), with pitch errors,
jitter, an 80 MHz counter, teeth missed in the cycle and a strong speed rate, must agree within
1e-9 deg, live (one cycle), batched, and in a padded batch of mixed wheels; an ill-conditioned
cycle must leave the normal equations for the orthogonal fallback. The 360-tooth wheel takes the
fixed-geometry estimator by default (a different estimator: test_measurement_g_estimator); here
it is switched off (``exact_path``), so that the least squares is checked on all four wheels.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.excitation import ORDERS  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.pressure import SyntheticPressure  # noqa: E402
from tva_ros.measurement import encoder  # noqa: E402
from tva_ros.measurement.encoder import (EncoderCycle, analyse, analyse_cycles, fit_orders,  # noqa: E402
                                         validate_edges)
from tva_ros.sim.encoder import Wheel, run_edges, station_phasors  # noqa: E402

TOL_DEG = 1e-9
WHEELS = {
    '60-2': lambda: Wheel.toothed(60, 2),
    '36-1': lambda: Wheel.toothed(36, 1, offset_deg=3.0),
    '360 teeth': lambda: Wheel.toothed(360),
    'zebra': lambda: Wheel.zebra(90, joint_edges=2, offset_deg=-1.0),
}


def reference_orders(a_deg: np.ndarray, t_s: np.ndarray, rate_rpm_per_s: float) -> np.ndarray:
    """Phasors (24,) rad of one cycle (angles and times (E,), closing edge included), from the
    method's definition with numpy's lstsq on the explicit basis."""
    a = np.radians(a_deg)
    duration = t_s[-1]
    alpha = math.radians(rate_rpm_per_s * 6.0)                  # r/min/s -> rad/s^2 (360 deg / 60 s)
    w0 = 4.0 * math.pi / duration - 0.5 * alpha * duration      # 720 deg of mean rotation in the cycle
    u = w0 * t_s + 0.5 * alpha * t_s ** 2
    phi = (a[0] + u)[:-1]                                       # mean-rotation angle; closing edge out
    y = (a - a[0] - u)[:-1]                                     # = theta(phi) + constant
    basis = np.column_stack([np.ones(phi.size)] + [np.cos(k * phi) for k in ORDERS]
                            + [np.sin(k * phi) for k in ORDERS])
    coef = np.linalg.lstsq(basis, y, rcond=None)[0]
    x = coef[1:25] - 1j * coef[25:]                             # theta = sum Re(X e^{i k phi}) + c
    return x * np.exp(-1j * ORDERS * coef[0])                   # phi_0 = a_0 + c: phase from TDC


def assert_same_orders(fast: np.ndarray, ref: np.ndarray) -> float:
    """Amplitudes and phases agree within 1e-9 deg (the phase as an arc at the order's amplitude,
    so that an order of no amplitude, whose phase means nothing, does not count)."""
    amp_fast, amp_ref = np.degrees(np.abs(fast)), np.degrees(np.abs(ref))
    assert np.abs(amp_fast - amp_ref).max() <= TOL_DEG
    dphase = np.angle(fast * np.conj(ref))                      # wrapped phase difference, rad
    assert (np.abs(dphase) * amp_ref).max() <= TOL_DEG
    return float(np.degrees(np.abs(fast - ref)).max())


@pytest.fixture
def exact_path(monkeypatch):
    """Every cycle on the exact least squares (the fixed-geometry estimator of evenly spaced wheels off)."""
    monkeypatch.setattr(encoder, '_g_geometry', lambda *args: None)


@pytest.fixture(scope='module')
def solved():
    """The no-damper engine solved at speeds through its 6th-order resonance: ``Results`` (8 cycles)."""
    cfg = load_config('none')
    speeds = np.linspace(1400.0, 2500.0, 8)
    p = SyntheticPressure(cfg.engine).traces_bar(speeds, 1.0, 720)[:, None, :].repeat(cfg.engine.cylinders, axis=1)
    return Solver(cfg).solve(speeds, p)


@pytest.fixture(scope='module')
def vibration(solved):
    """Realistic station phasors (B, 24) of ``solved``, with its speeds."""
    return solved.speed_rpm, station_phasors(solved)


def cycles_of(wheel: Wheel, speeds, phasors, rate, seed: int, missing: int = 0) -> list[np.ndarray]:
    """Messages (2, E) with every dyno disturbance; ``missing`` teeth missed per cycle (edges dropped,
    never the first or the closing one, nor beside a gap that would exceed 30 deg)."""
    rng = np.random.default_rng(seed)
    wheel = wheel.with_pitch_errors(0.01, rng)
    msgs = run_edges(wheel, speeds, rate, phasors, rng=rng)
    out = []
    for m in msgs:
        keep = np.ones(m.shape[1], dtype=bool)
        while (~keep).sum() < missing:
            j = int(rng.integers(1, m.shape[1] - 1))
            trial = keep.copy()
            trial[j] = False
            if np.diff(m[0, trial]).max() <= encoder.MAX_GAP_DEG and trial.sum() - 1 >= encoder.MIN_EDGES:
                keep = trial
        out.append(m[:, keep])
    return out


@pytest.mark.parametrize('name', list(WHEELS))
@pytest.mark.parametrize('rate, missing', [(25.0, 0), (400.0, 3)], ids=['run-up', 'strong-rate-missed-teeth'])
def test_fast_fit_equals_the_lstsq_reference(vibration, name, rate, missing, monkeypatch, exact_path):
    """Live (one cycle at a time) and batched, on the normal equations (the fallback is not taken)."""
    def no_fallback(*args):
        raise AssertionError('a realistic cycle took the ill-conditioned fallback')
    monkeypatch.setattr(encoder, '_fit_lstsq', no_fallback)
    speeds, x = vibration
    msgs = cycles_of(WHEELS[name](), speeds, x, rate, seed=len(name) + int(rate), missing=missing)
    assert np.degrees(np.abs(x)).max() > 0.5                    # the resonance is in the run
    worst = 0.0
    for m in msgs:
        validate_edges(m[0][None], m[1][None])
        ref = reference_orders(m[0], m[1], rate)
        worst = max(worst, assert_same_orders(analyse(m[0], m[1], rate).phasor_rad[0], ref))
    if missing == 0:                                            # all cycles of one wheel size: one batch
        batch = analyse(msgs[0][0], np.stack([m[1] for m in msgs]), rate).phasor_rad
        for b, m in zip(batch, msgs):
            assert_same_orders(b, reference_orders(m[0], m[1], rate))
    print(f'\n{name}, rate {rate:g} r/min/s, {missing} teeth missed: fast - reference at most {worst:.2g} deg')


def test_padded_batch_of_mixed_wheels_equals_the_reference(vibration, exact_path):
    """Cycles of different sizes in one padded, weighted batch (``analyse_cycles``)."""
    speeds, x = vibration
    msgs = []
    for k, name in enumerate(WHEELS):
        msgs += cycles_of(WHEELS[name](), speeds[:2], x[:2], 25.0, seed=50 + k, missing=k)
    rates = np.linspace(-300.0, 300.0, len(msgs))
    got = analyse_cycles([EncoderCycle.from_array(m) for m in msgs], rates).phasor_rad
    for g, m, r in zip(got, msgs, rates):
        assert_same_orders(g, reference_orders(m[0], m[1], r))


def test_normal_matrix_tables_against_the_explicit_basis():
    """Twice the normal matrix and the right side as the index tables assemble them from the power
    sums, against B^T B and B^T y of the explicit (weighted) basis."""
    rng = np.random.default_rng(4)
    phi = np.sort(rng.uniform(0.0, 4.0 * np.pi, 130))
    y = rng.normal(size=130) * 0.01
    w = (rng.random(130) > 0.2).astype(float)
    m = encoder._sums(phi[None], y[None], w[None])[0]
    p = np.concatenate([m, -m])
    # the fit's unknowns: [a_1, b_1 .. a_24, b_24, c] on [cos(k phi), -sin(k phi) .. 1], so that
    # their first 48 read as complex are X = a - i (-b)
    basis = np.column_stack([f for k in ORDERS for f in (np.cos(k * phi), -np.sin(k * phi))] + [np.ones(130)])
    np.testing.assert_allclose(p[encoder._I1] + p[encoder._I2], 2.0 * (basis * w[:, None]).T @ basis,
                               rtol=0, atol=1e-12 * w.sum())
    np.testing.assert_allclose(p[encoder._IB], basis.T @ (w * y), rtol=0, atol=1e-12)


def ill_conditioned_cycle() -> tuple[np.ndarray, np.ndarray]:
    """A valid cycle (50 distinct edges, no gap above 30 deg) whose basis is nearly rank deficient:
    an edge every 30 deg, the other 26 within 0.02 deg of some of them."""
    base = np.arange(24) * 30.0
    extra = np.concatenate([base + 0.01, base[:2] + 0.02])
    a = np.sort(np.concatenate([base, extra, [720.0]]))
    t = a / 720.0 * 0.06                                          # 2000 r/min, no vibration
    return a, t


def test_ill_conditioned_cycle_takes_the_orthogonal_fallback(monkeypatch):
    a, t = ill_conditioned_cycle()
    validate_edges(a[None], t[None])                              # the input rules accept it
    phi = np.radians(a[:-1])
    basis = np.column_stack([np.ones(phi.size)] + [np.cos(k * phi) for k in ORDERS] + [np.sin(k * phi) for k in ORDERS])
    assert np.linalg.cond(basis) ** 2 > encoder.MAX_NORMAL_CONDITION
    y = 0.01 * np.cos(6.0 * phi + 0.3) + 1e-4 * np.random.default_rng(5).normal(size=phi.size)
    calls = []
    real_fallback = encoder._fit_lstsq
    monkeypatch.setattr(encoder, '_fit_lstsq', lambda *args: calls.append(1) or real_fallback(*args))
    x, c, _ = fit_orders(phi[None], y[None])
    assert calls == [1]
    coef = np.linalg.lstsq(basis, y, rcond=None)[0]
    np.testing.assert_allclose(x[0], coef[1:25] - 1j * coef[25:], rtol=0, atol=1e-9 * np.abs(coef).max())
    assert c[0] == pytest.approx(coef[0], abs=1e-9 * np.abs(coef).max())
    # without the check the normal equations answer differently from the orthogonal factorisation
    monkeypatch.setattr(encoder, 'MAX_NORMAL_CONDITION', math.inf)
    x_normal, _, _ = fit_orders(phi[None], y[None])
    assert calls == [1]
    assert np.abs(x_normal[0] - x[0]).max() > 1e-9 * np.abs(coef).max()


def test_condition_estimate_never_far_below_the_true_condition(monkeypatch):
    """The estimate ``_solve_normal`` checks (the Cholesky pivots', then the probes'), on random,
    clustered and jittered sample sets: at least 1 % of the true condition number (the margin
    ``MAX_NORMAL_CONDITION`` is chosen with), so no set with a true condition above 100 x the
    limit passes as well conditioned; never above the bound it is built on."""
    rng = np.random.default_rng(2)
    seen_ill = 0
    for trial in range(300):
        n = int(rng.integers(50, 150))
        if trial % 3 == 0:
            phi = np.sort(rng.uniform(0.0, 4.0 * np.pi, n))
        elif trial % 3 == 1:                        # clusters: few distinct places, near duplicates
            k = int(rng.integers(24, 50))
            base = np.sort(rng.uniform(0.0, 4.0 * np.pi, k))
            phi = np.sort(np.concatenate([base, base[rng.integers(0, k, n - k)] + rng.uniform(-1e-3, 1e-3, n - k)]))
        else:
            phi = np.sort(np.linspace(0.0, 4.0 * np.pi, n, endpoint=False) + rng.normal(0.0, 0.02, n))
        m = encoder._sums(phi[None], np.zeros((1, n)), None)[0]
        p = np.concatenate([m, -m])
        n2 = p[encoder._I1] + p[encoder._I2]
        true = np.linalg.cond(n2)
        if not true < 1e14:                         # numerically singular: posv may or may not see it
            continue
        seen_ill += true > 100.0 * encoder.MAX_NORMAL_CONDITION
        # the pivots' estimate, which alone accepts a set within 1 % of the limit: within the
        # bound it is built on, and above 1e-4 of the truth, so that it never accepts a true
        # condition above 100 x the limit either
        if true < 1e12:
            pivot_estimate = 2.0 * 49 * n / np.diag(np.linalg.cholesky(n2)).min() ** 2
            assert 1e-4 * true <= pivot_estimate <= 2.0 * 49 * n * np.linalg.norm(np.linalg.inv(n2), 2) * (1 + 1e-9)
        monkeypatch.setattr(encoder, 'MAX_NORMAL_CONDITION', true / 100.0)   # the estimate exceeds 1 % of it
        assert encoder._solve_normal(n2.copy(), np.ones(49), n) is None, (trial, true)
        # ... and stays within the bound it is built on: 2 sum w x 49 x ||N2^-1||
        monkeypatch.setattr(encoder, 'MAX_NORMAL_CONDITION', 2.0 * 49 * n * np.linalg.norm(np.linalg.inv(n2), 2))
        assert encoder._solve_normal(n2.copy(), np.ones(49), n) is not None, (trial, true)
        monkeypatch.undo()
    assert seen_ill > 20                            # the sets did include badly conditioned ones


def test_reused_rows_are_clean_after_a_weighted_fit():
    """The power rows are reused per thread and block shape: a weighted (padded) fit must leave
    them as an unweighted fit of the same shape needs them."""
    rng = np.random.default_rng(6)
    phi = np.sort(rng.uniform(0.0, 4.0 * np.pi, (1, 120)), axis=1)
    y = 0.01 * np.cos(3.0 * phi) + 1e-4 * rng.normal(size=phi.shape)
    before = fit_orders(phi, y)[0]
    w = np.ones_like(y)
    w[0, -7:] = 0.0
    fit_orders(phi, y, w)                                         # weighted, same shape (1, 120)
    basis = np.column_stack([np.ones(120)] + [np.cos(k * phi[0]) for k in ORDERS] + [np.sin(k * phi[0]) for k in ORDERS])
    coef = np.linalg.lstsq(basis, y[0], rcond=None)[0]
    np.testing.assert_allclose(fit_orders(phi, y)[0][0], coef[1:25] - 1j * coef[25:], rtol=0, atol=1e-13)
    np.testing.assert_array_equal(fit_orders(phi, y)[0], before)
    assert encoder._sums(phi, y, w).shape == (1, 154) and np.all(encoder._work_rows(1, 120)[1][:, 0] == 1.0)


@pytest.mark.parametrize('name', list(WHEELS))
def test_live_channel_equals_the_reference(solved, name, monkeypatch, exact_path):
    """``MeasuredChannel.process``, the solver node's path (the fit in degrees, the phasor read from the
    solution, measured, model and residual in one array): two consecutive cycles at each of two
    speeds (the second analysed with the tracker's rate from the first), amplitude and phase
    against the lstsq reference, the model's amplitude and phase and |measured - model| against
    the solver's phasors, within 1e-9 deg."""
    from tva_ros.measurement.channel import MeasuredChannel
    from tva_ros.measurement.encoder import rate_across
    monkeypatch.setattr(encoder, '_fit_lstsq', lambda *args: pytest.fail('a realistic cycle took the fallback'))
    x = station_phasors(solved)
    j = solved.config.index(solved.config.measurement_station)
    for b in (0, 5):                                             # 5: at the resonance, 1.2 deg of order 6
        res = solved.cycles(slice(b, b + 1))
        channel = MeasuredChannel(solved.config)
        msgs = cycles_of(WHEELS[name](), res.speed_rpm.repeat(2), x[[b, b]], 25.0, seed=70 + b)
        rates = [0.0, float(rate_across(msgs[0][1][-1], msgs[1][1][-1]))]
        assert rates[1] != 0.0
        model = res.theta[0, :, j]
        for m, rate in zip(msgs, rates):
            got, rejected = channel.process({channel.topics[0]: EncoderCycle.from_array(m)}, res)
            assert rejected == {} and got.present.tolist() == [[True]] and got.edges.tolist() == [[m.shape[1] - 1]]
            ref = reference_orders(m[0], m[1], rate)
            assert_same_orders(np.radians(got.amplitude_deg[0, 0]) * np.exp(1j * np.radians(got.phase_deg[0, 0])), ref)
            assert np.abs(got.residual_phasor_deg[0, 0] - np.degrees(np.abs(ref - model))).max() <= TOL_DEG
            assert np.abs(got.model_amplitude_deg[0, 0] - np.degrees(np.abs(model))).max() <= 1e-12
            assert np.abs(got.model_phase_deg[0, 0] - np.degrees(np.angle(model))).max() <= 1e-9


def test_live_buffers_are_not_shared_between_cycles_or_threads(vibration, exact_path):
    """The live fit writes into per-thread buffers (``encoder._OneCycle``, one per edge count):
    what a cycle returns must not change when later cycles are fitted (no result is a view of
    the buffers), cycles of other sizes (a tooth missed) must not disturb each other, and two
    threads fitting at once must get exactly the numbers of one thread alone; each within
    1e-9 deg of the lstsq reference."""
    import threading
    speeds, x = vibration
    msgs = (cycles_of(WHEELS['60-2'](), speeds[4:7], x[4:7], 25.0, seed=91)
            + cycles_of(WHEELS['36-1'](), speeds[4:6], x[4:6], 25.0, seed=92)
            + cycles_of(WHEELS['60-2'](), speeds[5:7], x[5:7], 25.0, seed=93, missing=1))
    assert len({m.shape[1] for m in msgs}) == 3                 # three buffer sizes in turn
    kept = [encoder.cycle_orders_deg(m[0], m[1], 25.0) for m in msgs]
    for (phasor, peak, resid), m in zip(kept, msgs):
        assert_same_orders(phasor * (math.pi / 180.0), reference_orders(m[0], m[1], 25.0))
        again = encoder.cycle_orders_deg(m[0], m[1], 25.0)
        np.testing.assert_array_equal(again[0], phasor)
        assert (again[1], again[2]) == (peak, resid)
    results: dict[int, list] = {}
    start = threading.Barrier(2)

    def work(k: int) -> None:
        start.wait()
        out = []
        for _ in range(20):
            out.append([encoder.cycle_orders_deg(m[0], m[1], 25.0) for m in msgs[k::2] + msgs])
        results[k] = out
    threads = [threading.Thread(target=work, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in (0, 1):
        order = msgs[k::2] + msgs
        expected = [kept[next(i for i, q in enumerate(msgs) if q is m)] for m in order]
        for rep in results[k]:
            for (phasor, peak, resid), (p0, k0, r0) in zip(rep, expected):
                np.testing.assert_array_equal(phasor, p0)
                assert (peak, resid) == (k0, r0)


def test_live_fit_of_an_ill_conditioned_cycle_takes_the_orthogonal_fallback(monkeypatch):
    """``cycle_orders_deg`` (the live path, its buffers) leaves the normal equations for the SVD of
    the explicit basis on a nearly rank-deficient cycle, as ``fit_orders`` does: the fallback is
    called once and the phasors equal the lstsq reference's."""
    a, t = ill_conditioned_cycle()
    phi = np.radians(a)
    t = t + 0.01 * np.cos(6.0 * phi + 0.3) / np.degrees(4.0 * np.pi / t[-1])   # 0.01 deg of 6th order
    t -= t[0]
    calls = []
    real_fallback = encoder._fit_lstsq
    monkeypatch.setattr(encoder, '_fit_lstsq', lambda *args: calls.append(1) or real_fallback(*args))
    phasor, _, _ = encoder.cycle_orders_deg(a, t, 0.0, None, None)
    assert calls == [1]
    ref = reference_orders(a, t, 0.0)
    assert np.abs(phasor - np.degrees(1.0) * ref).max() <= 1e-9 * max(1.0, np.degrees(np.abs(ref)).max())


def test_realistic_cycles_pass_the_condition_check_on_the_pivots(vibration, monkeypatch, exact_path):
    """The four wheels' cycles at a resonance, with every disturbance and missed teeth, live and
    batched: the Cholesky pivots alone show them well conditioned (the probes' second LAPACK call,
    ``_condition_ok``, is never made), and the fit is still the lstsq reference's."""
    encoder.load_scipy()
    posv, levinson, _ = encoder._SCIPY
    monkeypatch.setattr(encoder, '_SCIPY', (posv, levinson, lambda *a: pytest.fail('probes solved')))
    speeds, x = vibration
    for k, name in enumerate(WHEELS):
        for m in cycles_of(WHEELS[name](), speeds[4:7], x[4:7], 25.0, seed=110 + k, missing=k):
            ref = reference_orders(m[0], m[1], 25.0)
            assert_same_orders(encoder.cycle_orders_deg(m[0], m[1], 25.0)[0] * (math.pi / 180.0), ref)
            assert_same_orders(analyse(m[0], m[1][None].repeat(2, axis=0), 25.0).phasor_rad[1], ref)
