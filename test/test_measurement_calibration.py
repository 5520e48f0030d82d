"""Calibration: model parameters recovered from measured order amplitudes.

The data are what a dyno would give: a run-up 1000 -> 2550 r/min at 25 r/min/s of a "true"
engine that differs from the configuration (absolute damping 3.0 Nms/rad instead of the
shipped 2.0; an aged damper), turned into encoder edge times with every disturbance (0.01 deg
rms tooth-pitch errors, uncompensated; 0.2 us jitter; an 80 MHz counter) and analysed by the
measured channel with the speed rate from the cycle durations. The calibration then sees only
the shipped configuration, the cycles' pressures and the measured amplitudes.

Independent references: the known truth of each simulated run; the model's sensitivity
recorded in measurement-notes.md (6/I pulley peak 1.45 / 1.14 / 0.94 / 0.80 deg at 1 / 2 / 3 /
4 Nms/rad, digitised pressure); the paper's own fitted value, 2.0 Nms/rad, for its no-damper
table. Run with ``-s`` for the fitted values and their uncertainty.
"""
from __future__ import annotations

import functools
import sys
from pathlib import Path

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.model import TorsionalModel  # noqa: E402
from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure, SyntheticPressure  # noqa: E402
from tva_ros.measurement.calibration import (ABSOLUTE_DAMPING, RUBBER_LOSS_FACTOR, CalibrationAccumulator,  # noqa: E402
                                             CalibrationError, Peak, apply_parameters, calibrated_config_yaml,
                                             fit_cycles, fit_peaks, model_peaks, parameters, read_peaks)
from tva_ros.core.excitation import ORDERS  # noqa: E402
from tva_ros.measurement.comparison import ComparisonError, compare  # noqa: E402
from tva_ros.measurement.encoder import analyse, speed_rate_rpm_per_s  # noqa: E402
from tva_ros.sim.encoder import Wheel, ramp_cycles, run_edges, station_phasors  # noqa: E402

PEAKS_CSV = Path(__file__).resolve().parents[1] / 'tva_ros' / 'data' / 'mendes2008' / 'no_damper_peaks.csv'


@functools.lru_cache(maxsize=None)
def runup(variant: str, truth: tuple[tuple[str, float], ...], seed: int = 0, disturbed: bool = True):
    """(speeds measured, pressures, measured amplitudes (B, 24)) of a simulated run-up of the true engine."""
    cfg = load_config(variant)
    true_cfg = apply_parameters(cfg, dict(truth))
    speeds, rates = ramp_cycles(1000.0, 2550.0, 25.0)
    rng = np.random.default_rng(seed)
    base = SyntheticPressure(cfg.engine).traces_bar(speeds, 1.0, 720)
    scale = 1.0 + 0.02 * rng.standard_normal((speeds.size, cfg.engine.cylinders))
    pressure = 1.0 + (base[:, None, :] - 1.0) * scale[:, :, None]
    x = station_phasors(Solver(true_cfg).solve(speeds, pressure))
    if disturbed:
        wheel = Wheel.toothed(60, 2).with_pitch_errors(0.01, rng)
        msgs = run_edges(wheel, speeds, rates, x, rng=rng)
    else:
        msgs = run_edges(Wheel.toothed(60, 2), speeds, rates, x, rng=None, counter_hz=None)
    m = analyse(msgs[0, 0], msgs[:, 1], speed_rate_rpm_per_s(msgs[:, 1, -1]))
    return m.speed_rpm, pressure, m.amplitude_deg


def check(cal, name: str, truth: float, rel: float) -> None:
    value, std = cal[name]
    print(f'\n{cal.summary()}\n  truth {truth:g}: error {value / truth - 1:+.2%}, {(value - truth) / std:+.1f} std')
    assert abs(value / truth - 1.0) < rel
    assert 0 < std and abs(value - truth) <= 3.0 * std          # the uncertainty is honest
    assert cal.success


# --------------------------------------------------------------------------- absolute damping

@pytest.mark.parametrize('variant', ['none', 'rubber'])
def test_absolute_damping_from_a_runup(variant):
    """Recorded from a model at 3.0 Nms/rad, analysed with the shipped 2.0: within 5 % of 3.0."""
    speed, pressure, amp = runup(variant, ((ABSOLUTE_DAMPING, 3.0),))
    cfg = load_config(variant)
    assert cfg.absolute_damping_Nms_per_rad == 2.0
    cal = fit_cycles(cfg, speed, pressure, amp)
    check(cal, ABSOLUTE_DAMPING, 3.0, 0.05)
    assert cal.n_cycles_used > 100 and cal.rms_residual_deg < 0.005
    assert cal.config.absolute_damping_Nms_per_rad == cal.value[0]


@pytest.mark.parametrize('seed', [1, 2, 3])
def test_uncertainty_is_honest_over_wheels(seed):
    """Other wheels (pitch-error realisations) and cycles: the truth stays within 3 std."""
    speed, pressure, amp = runup('rubber', ((ABSOLUTE_DAMPING, 3.0),), seed)
    check(fit_cycles(load_config('rubber'), speed, pressure, amp), ABSOLUTE_DAMPING, 3.0, 0.05)


def test_clean_data_recover_the_truth_exactly():
    speed, pressure, amp = runup('none', ((ABSOLUTE_DAMPING, 3.0),), 0, False)
    cal = fit_cycles(load_config('none'), speed, pressure, amp)
    assert cal[ABSOLUTE_DAMPING][0] == pytest.approx(3.0, rel=1e-5)
    assert cal.rms_residual_deg < 1e-6


def test_damping_and_rubber_loss_factor_together():
    truth = {ABSOLUTE_DAMPING: 3.0, RUBBER_LOSS_FACTOR: 0.20}
    speed, pressure, amp = runup('rubber', tuple(truth.items()))
    cal = fit_cycles(load_config('rubber'), speed, pressure, amp, list(truth))
    check(cal, RUBBER_LOSS_FACTOR, 0.20, 0.02)
    check(cal, ABSOLUTE_DAMPING, 3.0, 0.10)          # the two trade off: the damping is the looser
    assert cal.covariance.shape == (2, 2) and cal.covariance[0, 1] == pytest.approx(cal.covariance[1, 0])


# --------------------------------------------------------------------------- aged dampers (issue 12)

def test_aged_viscous_damper():
    """Silicone at 60 % of its viscosity (the overhaul criterion is 50 %)."""
    name = 'viscous_damper.viscosity_rel'
    speed, pressure, amp = runup('viscous', ((name, 0.6),))
    check(fit_cycles(load_config('viscous'), speed, pressure, amp, [name]), name, 0.6, 0.03)


def test_aged_rubber_ring():
    """Ring 1 hardened and lossier: stiffness 85 %, loss factor 130 % of the configuration."""
    truth = {'ring1.stiffness_rel': 0.85, 'ring1.loss_factor_rel': 1.3}
    speed, pressure, amp = runup('rubber', tuple(truth.items()))
    cal = fit_cycles(load_config('rubber'), speed, pressure, amp, list(truth))
    for n, v in truth.items():
        check(cal, n, v, 0.02)


# --------------------------------------------------------------------------- live accumulation

def test_incremental_calibration_improves_and_stays_bounded():
    speed, pressure, amp = runup('none', ((ABSOLUTE_DAMPING, 3.0),))
    cfg = load_config('none')
    acc = CalibrationAccumulator(cfg, bin_rpm=10.0)
    shapes = (acc.count.shape, acc.amplitude_sum.shape)
    history = []
    for chunk in np.array_split(np.arange(speed.size), 5):        # cycles arrive in time order
        acc.add(speed[chunk], pressure[chunk], amp[chunk])
        try:
            cal = acc.fit()
        except CalibrationError:
            continue                                              # no resonance yet
        history.append((acc.n_cycles, *cal[ABSOLUTE_DAMPING]))
    print('\ncycles, estimate, std:', [(n, round(v, 3), round(s, 4)) for n, v, s in history])
    assert len(history) >= 3
    n, value, std = history[-1]
    assert n == speed.size and abs(value / 3.0 - 1) < 0.05 and abs(value - 3.0) <= 3 * std
    assert std < history[0][2]                                    # more resonances, smaller std
    # memory: fixed by the speed range, not by the number of cycles
    acc.add(speed, pressure, amp)
    assert (acc.count.shape, acc.amplitude_sum.shape) == shapes
    assert acc.pressure_sum.shape == (acc.n_bins, cfg.engine.cylinders, 720)
    assert acc.n_cycles == 2 * speed.size
    assert acc.fit()[ABSOLUTE_DAMPING][0] == pytest.approx(value, rel=1e-6)   # same bin means
    one = CalibrationAccumulator(cfg)
    one.add(speed[0], pressure[0], amp[0])                        # a single cycle
    one.add(3000.0, pressure[0], amp[0])                          # beyond the engine's speed range
    assert one.n_cycles == 1 and one.rejected == 1


# --------------------------------------------------------------------------- resonance peaks

def test_model_peaks_match_the_recorded_sensitivity():
    """measurement-notes.md: 6/I 1.45 / 1.14 / 0.94 / 0.80 deg at 1 / 2 / 3 / 4 Nms/rad."""
    cfg = load_config('none')
    peak = [Peak(6.0, 2166.0, 1.0)]
    got = [model_peaks(Solver(apply_parameters(cfg, {ABSOLUTE_DAMPING: c})), peak, DigitisedPressure())[0][0]
           for c in (1.0, 2.0, 3.0, 4.0)]
    np.testing.assert_allclose(got, [1.45, 1.14, 0.94, 0.80], atol=0.011)


def test_peak_fit_recovers_a_known_damping():
    """A table of the model's own peaks at 3.0 Nms/rad, fitted from the shipped 2.0."""
    cfg = load_config('none')
    crit = {c.order: c.speed_rpm for c in Solver(cfg).critical_speeds if c.mode == 1}
    probe = [Peak(k, crit[k], 1.0) for k in (6.0, 7.5, 9.0)]
    amp, where = model_peaks(Solver(apply_parameters(cfg, {ABSOLUTE_DAMPING: 3.0})), probe, DigitisedPressure())
    np.testing.assert_allclose(where, [crit[k] for k in (6.0, 7.5, 9.0)], rtol=0.01)   # at the critical speeds
    table = [Peak(p.order, p.speed_rpm, a) for p, a in zip(probe, amp)]
    cal = fit_peaks(cfg, table)
    assert cal[ABSOLUTE_DAMPING][0] == pytest.approx(3.0, rel=1e-3)


def test_paper_no_damper_table():
    """The paper's measured 6/I, 7.5/I, 9/I maxima (1.17, 0.17, 0.08 deg). The authors fitted
    2.0 Nms/rad to them: the 6/I peak alone gives that within 15 %. All three together cannot be
    matched (the model's 7.5/I and 9/I are 1.4 to 3 times the measurement, an excitation
    limit, see the README): the fit says so by its residual."""
    peaks = read_peaks(PEAKS_CSV)
    assert [(p.order, p.amplitude_deg) for p in peaks] == [(6.0, 1.17), (7.5, 0.17), (9.0, 0.08)]
    cfg = load_config('none')
    six = fit_peaks(cfg, peaks[:1])
    every = fit_peaks(cfg, peaks)
    synthetic = fit_peaks(cfg, peaks[:1], pressure=SyntheticPressure(cfg.engine))
    print(f'\n6/I alone, digitised pressure: {six.summary()}\n6/I alone, synthetic pressure: '
          f'{synthetic.summary()}\nall three, digitised pressure: {every.summary()}')
    assert six[ABSOLUTE_DAMPING][0] == pytest.approx(2.0, rel=0.15)
    assert six.rms_residual_deg < 1e-4 and six[ABSOLUTE_DAMPING][1] > 0
    assert every.rms_residual_deg > 0.1


# --------------------------------------------------------------------------- parameters

def test_parameters_modify_the_model_as_named():
    rub = load_config('rubber')
    names = set(parameters(rub))
    assert {ABSOLUTE_DAMPING, RUBBER_LOSS_FACTOR, 'ring1.stiffness_rel', 'ring2.loss_factor_rel'} <= names
    assert set(parameters(load_config('none'))) == {ABSOLUTE_DAMPING}
    assert 'viscous_damper.viscosity_rel' in parameters(load_config('viscous'))
    base = TorsionalModel(rub)
    mod = TorsionalModel(apply_parameters(rub, {ABSOLUTE_DAMPING: 4.0, 'ring1.stiffness_rel': 0.5}))
    np.testing.assert_allclose(mod.C_abs, 2.0 * base.C_abs)
    i, j = rub.index('pulley'), rub.index('ring1')
    assert base.K[i, j] - mod.K[i, j] == pytest.approx(-0.5 * 70000.0)
    assert (mod.K_loss[i, j], base.K_loss[i, j]) == (pytest.approx(-0.15 * 35000.0), pytest.approx(-0.15 * 70000.0))
    vis = load_config('viscous')
    aged = apply_parameters(vis, {'viscous_damper.viscosity_rel': 0.5})
    assert aged.viscous_elements[0].clearance_factor_m3 == 0.5 * vis.viscous_elements[0].clearance_factor_m3


def test_calibrated_copy_of_the_configuration(tmp_path):
    values = {ABSOLUTE_DAMPING: 2.7, 'ring1.stiffness_rel': 0.9, RUBBER_LOSS_FACTOR: 0.2}
    path = tmp_path / 'calibrated.yaml'
    path.write_text(calibrated_config_yaml('rubber', values), encoding='utf-8')
    got, want = load_config(path), apply_parameters(load_config('rubber'), values)
    assert got.connections == want.connections
    assert got.absolute_damping_Nms_per_rad == 2.7


# --------------------------------------------------------------------------- bad input

def test_bad_calibration_input_is_named(tmp_path):
    cfg = load_config('none')
    speed, pressure, amp = runup('none', ((ABSOLUTE_DAMPING, 3.0),))
    with pytest.raises(CalibrationError, match='unknown parameter'):
        fit_cycles(cfg, speed, pressure, amp, ['rubber_loss_factor'])
    with pytest.raises(CalibrationError, match='measured amplitudes must be'):
        fit_cycles(cfg, speed, pressure, amp[:, :12])
    with pytest.raises(CalibrationError, match='pressure must be'):
        fit_cycles(cfg, speed, pressure[:, :3], amp)
    bad = amp.copy()
    bad[5, 3] = np.nan
    with pytest.raises(CalibrationError, match='finite'):
        fit_cycles(cfg, speed, pressure, bad)
    low = speed < 1100
    with pytest.raises(CalibrationError, match='near a resonance'):
        fit_cycles(cfg, speed[low] * 0.6, pressure[low], amp[low])        # 600 .. 660 r/min: none
    with pytest.raises(CalibrationError, match='outside'):
        apply_parameters(cfg, {ABSOLUTE_DAMPING: -1.0})
    with pytest.raises(CalibrationError, match='unknown station'):
        fit_cycles(cfg, speed, pressure, amp, station='nowhere')
    with pytest.raises(CalibrationError, match='order must be one of'):
        fit_peaks(cfg, [Peak(6.3, 2000.0, 1.0)])
    with pytest.raises(CalibrationError, match='no resonance peak'):
        fit_peaks(cfg, [])
    (tmp_path / 'p.csv').write_text('order,speed\n6,2000\n')
    with pytest.raises(CalibrationError, match='expected a header'):
        read_peaks(tmp_path / 'p.csv')
    (tmp_path / 'q.csv').write_text('order,speed_rpm,amplitude_deg\n6,fast,1\n')
    with pytest.raises(CalibrationError, match='row 2: .* numbers'):
        read_peaks(tmp_path / 'q.csv')
    with pytest.raises(CalibrationError, match='cannot read'):
        read_peaks(tmp_path / 'missing.csv')
    acc = CalibrationAccumulator(cfg)
    with pytest.raises(CalibrationError, match='no cycle'):
        acc.fit()
    acc.add(speed[:3], pressure[:3], amp[:3])
    with pytest.raises(CalibrationError, match='samples per cycle'):
        acc.add(speed[:3], pressure[:3, :, ::2], amp[:3])
    assert issubclass(CalibrationError, ValueError)
    assert acc.n_cycles == 3                                             # the rejected batch left no trace


# --------------------------------------------------------------------------- model against measurement

def test_model_against_measurement_flags_a_wrong_damping():
    """Measured from the 3.0 Nms/rad engine: the shipped 2.0 model leaves the band at its
    resonances (nowhere else); the true model stays inside it."""
    speed, pressure, amp = runup('none', ((ABSOLUTE_DAMPING, 3.0),))
    cfg = load_config('none')
    # the measured phasors, redone from the cached run (amplitudes only are cached)
    true_cfg = apply_parameters(cfg, {ABSOLUTE_DAMPING: 3.0})
    rng = np.random.default_rng(0)
    speeds, rates = ramp_cycles(1000.0, 2550.0, 25.0)
    x = station_phasors(Solver(true_cfg).solve(speeds, pressure))
    msgs = run_edges(Wheel.toothed(60, 2).with_pitch_errors(0.01, rng), speeds, rates, x, rng=rng)
    measured = analyse(msgs[0, 0], msgs[:, 1], speed_rate_rpm_per_s(msgs[:, 1, -1]))
    shipped = compare(measured, Solver(cfg).solve(measured.speed_rpm, pressure))
    truth = compare(measured, Solver(true_cfg).solve(measured.speed_rpm, pressure))
    band = dict(abs_deg=0.01, rel=0.05)
    out = shipped.outside(**band)
    assert out[:, list(ORDERS).index(6.0)].any()                      # 6/I: the model is 20 % high
    crit = Solver(cfg).critical_speeds
    near = np.zeros_like(out)
    for c in crit:
        near[:, list(ORDERS).index(c.order)] |= np.abs(shipped.speed_rpm - c.speed_rpm) <= 0.1 * c.speed_rpm
    assert not (out & ~near).any()
    assert truth.outside(**band).mean() < 0.001 and truth.outside(**band, phase=True).mean() < 0.001
    np.testing.assert_allclose(shipped.residual_amplitude_deg, measured.amplitude_deg - shipped.model_amplitude_deg)
    with pytest.raises(ComparisonError, match='not the same cycle'):         # paired 20 cycles apart
        compare(analyse(msgs[0, 0], msgs[20:, 1], 25.0), Solver(cfg).solve(measured.speed_rpm[:-20], pressure[:-20]))
    with pytest.raises(ComparisonError, match='against'):
        compare(measured, Solver(cfg).solve(measured.speed_rpm[:3], pressure[:3]))
