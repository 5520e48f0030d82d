"""Solver input checks (InputError naming the problem) and resolution independence."""
from __future__ import annotations

import sys
from pathlib import Path

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tva_ros.core.pipeline import InputError, Solver  # noqa: E402
from tva_ros.core.config import load_config  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure, SyntheticPressure  # noqa: E402


@pytest.fixture(scope='module')
def solver() -> Solver:
    return Solver(load_config('none'))


@pytest.fixture(scope='module')
def good_pressure(solver) -> np.ndarray:
    trace = DigitisedPressure().traces_bar(1800.0, 1.0, 720)
    return np.repeat(trace[None, :], solver.config.engine.cylinders, axis=0)


def with_value(p: np.ndarray, cyl: int, sample: int, value: float) -> np.ndarray:
    q = p.copy()
    q[cyl, sample] = value
    return q


def test_good_input_solves(solver, good_pressure):
    res = solver.solve(1800.0, good_pressure)
    assert res.theta.shape == (1, 24, 9)
    assert np.all(np.isfinite(res.theta))


@pytest.mark.parametrize('value', [np.nan, np.inf, -np.inf])
def test_non_finite_pressure(solver, good_pressure, value):
    p = with_value(good_pressure, 2, 100, value)
    with pytest.raises(InputError) as info:
        solver.solve(1800.0, p)
    msg = str(info.value)
    assert 'pressure' in msg and 'not finite' in msg
    assert 'cylinder 3' in msg and 'sample 100' in msg, msg


def test_negative_pressure(solver, good_pressure):
    with pytest.raises(InputError) as info:
        solver.solve(1800.0, with_value(good_pressure, 0, 5, -0.5))
    msg = str(info.value)
    assert 'negative' in msg and '-0.5' in msg, msg


def test_implausible_pressure(solver, good_pressure):
    with pytest.raises(InputError, match='exceeds the plausible maximum'):
        solver.solve(1800.0, with_value(good_pressure, 0, 5, 1.0e4))


@pytest.mark.parametrize('rows', [5, 7, 1])
def test_wrong_cylinder_count(solver, good_pressure, rows):
    p = np.resize(good_pressure, (rows, good_pressure.shape[1]))
    with pytest.raises(InputError) as info:
        solver.solve(1800.0, p)
    msg = str(info.value)
    assert f'{rows} cylinder rows' in msg and '6' in msg, msg


@pytest.mark.parametrize('n', [48, 10, 1])
def test_too_few_samples(solver, n):
    p = np.full((6, n), 50.0)
    with pytest.raises(InputError) as info:
        solver.solve(1800.0, p)
    msg = str(info.value)
    assert f'{n} samples' in msg and 'at least' in msg, msg


def test_minimum_sample_count_is_accepted(solver):
    """Nyquist for order 12 over 720 deg: 50 samples are enough and give finite amplitudes."""
    res = solver.solve(1800.0, DigitisedPressure().traces_bar(1800.0, 1.0, 50)[None, :].repeat(6, 0))
    assert np.all(np.isfinite(res.theta))


@pytest.mark.parametrize('speed, problem', [(0.0, 'positive'), (-1800.0, 'positive'),
                                            (np.nan, 'not finite'), (np.inf, 'not finite')])
def test_bad_speed(solver, good_pressure, speed, problem):
    with pytest.raises(InputError) as info:
        solver.solve(speed, good_pressure)
    msg = str(info.value)
    assert 'speed' in msg and problem in msg, msg


def test_bad_speed_in_a_batch(solver, good_pressure):
    with pytest.raises(InputError, match='speed must be positive'):
        solver.solve(np.array([1000.0, -5.0, 2000.0]), good_pressure)


def test_wrong_shape(solver, good_pressure):
    with pytest.raises(InputError, match='pressure must be'):
        solver.solve(1800.0, good_pressure[0])              # one trace, no cylinder axis
    with pytest.raises(InputError, match='pressure must be'):
        solver.solve(np.array([1000.0, 2000.0]), np.stack([good_pressure] * 3))


def test_empty_speed_batch(solver, good_pressure):
    """An empty batch is an InputError (or an empty result), never a bare numpy error."""
    try:
        res = solver.solve(np.array([]), good_pressure)
    except InputError:
        return
    assert res.theta.shape[0] == 0


# --------------------------------------------------------------------------- resolution
@pytest.mark.parametrize('variant', ['none', 'rubber'])
@pytest.mark.parametrize('pressure', ['digitised', 'synthetic'])
def test_resolution_independence(variant, pressure):
    cfg = load_config(variant)
    solver = Solver(cfg)
    model = DigitisedPressure() if pressure == 'digitised' else SyntheticPressure(cfg.engine)
    speeds = np.array([1200.0, 1733.0, 2166.0, 2500.0])
    coarse = solver.sweep(speeds, model, n_samples=720)        # 1 deg
    fine = solver.sweep(speeds, model, n_samples=7200)         # 0.1 deg
    j = cfg.index(cfg.measurement_station)
    a, b = coarse.amplitude_deg[:, :, j], fine.amplitude_deg[:, :, j]
    for s in range(len(speeds)):
        dominant = b[s] >= 0.05 * b[s].max()
        rel = np.abs(a[s, dominant] - b[s, dominant]) / b[s, dominant]
        assert rel.max() < 0.01, (speeds[s], rel)
    np.testing.assert_allclose(coarse.sections['front_end'].peak_Nm, fine.sections['front_end'].peak_Nm,
                               rtol=0.01)
    np.testing.assert_allclose(coarse.cylinder_mean_Nm, fine.cylinder_mean_Nm, rtol=0.01)
