"""Calibration against the paper's no-damper dyno measurement (method doc, section 8).

Measured maximum pulley order amplitudes (deg, zero-to-peak): 6/I 1.17, 7.5/I 0.17, 9/I 0.08.
With the digitised pressure (Fig. 18 scaled to Fig. 19) the 6/I maximum must be within 10 % of
1.17 deg and at the 6/I critical speed. The hand-digitised curve (~72 points) carries noise above
the 8th order, so for 7.5/I and 9/I only the location is asserted; the values are printed.
Expected critical speeds come from an own eigen computation of the YAML numbers.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.linalg  # noqa: E402
import yaml  # noqa: E402

from tva_ros.core.pipeline import Solver  # noqa: E402
from tva_ros.core.config import load_config, shipped_config_path  # noqa: E402
from tva_ros.core.pressure import DigitisedPressure, SyntheticPressure  # noqa: E402

MEASURED = {6.0: 1.17, 7.5: 0.17, 9.0: 0.08}
ORD = list(np.arange(1, 25) / 2.0)


def raw(variant: str) -> dict:
    return yaml.safe_load(shipped_config_path(variant).read_text(encoding='utf-8'))


def first_mode_hz(data: dict) -> float:
    names = [s['name'] for s in data['stations']]
    m = np.diag([s['inertia_kgm2'] for s in data['stations']])
    k = np.zeros_like(m)
    for c in data['connections']:
        a, b = names.index(c['from']), names.index(c['to'])
        kk = c['stiffness_Nm_per_rad']
        k[[a, b], [a, b]] += kk
        k[a, b] -= kk
        k[b, a] -= kk
    w2 = scipy.linalg.eigh(k, m, eigvals_only=True)
    return math.sqrt(w2[1]) / (2 * math.pi)


@pytest.fixture(scope='module')
def sweep():
    cfg = load_config('none')
    speeds = np.arange(1000.0, 2550.0 + 1e-9, 5.0)
    res = Solver(cfg).sweep(speeds, DigitisedPressure(cfg.engine.crankcase_pressure_bar))
    return speeds, res.amplitude_deg[:, :, cfg.index('pulley')]


def test_6_I_maximum_matches_measurement(sweep):
    speeds, amp = sweep
    f1 = first_mode_hz(raw('none'))
    a6 = amp[:, ORD.index(6.0)]
    i = int(np.argmax(a6))
    print(f'6/I: max {a6[i]:.3f} deg at {speeds[i]:.0f} r/min (measured 1.17, paper 1.12; '
          f'critical speed {60 * f1 / 6:.0f} r/min)')
    assert abs(a6[i] - MEASURED[6.0]) <= 0.10 * MEASURED[6.0]
    assert abs(speeds[i] - 60 * f1 / 6) <= 0.02 * 60 * f1 / 6
    assert 0 < i < len(speeds) - 1                       # a real peak, not an end of the sweep


@pytest.mark.parametrize('order', [7.5, 9.0])
def test_minor_resonances_at_the_right_speeds(sweep, order):
    speeds, amp = sweep
    f1 = first_mode_hz(raw('none'))
    n_crit = 60 * f1 / order
    a = amp[:, ORD.index(order)]
    # the resonance peak: largest amplitude within +-10 % of the critical speed
    near = np.abs(speeds - n_crit) <= 0.10 * n_crit
    i = int(np.flatnonzero(near)[np.argmax(a[near])])
    print(f'{order:g}/I: max {a[i]:.3f} deg at {speeds[i]:.0f} r/min (measured {MEASURED[order]}, '
          f'critical speed {n_crit:.0f} r/min); overall max over the sweep {a.max():.3f} deg '
          f'at {speeds[np.argmax(a)]:.0f} r/min')
    assert a[i] > 0
    assert abs(speeds[i] - n_crit) <= 0.02 * n_crit
    # it is a resonance: clearly above the level away from it
    far = np.abs(speeds - n_crit) >= 0.15 * n_crit
    assert a[i] > 2.0 * np.median(a[far])


# --------------------------------------------------------------------------- synthetic pressure
def own_imep_bar(data: dict, p_bar: np.ndarray) -> float:
    """Closed-cycle integral of p dV over the swept volume, own geometry (bar)."""
    e = data['engine']
    r, l = e['stroke_m'] / 2, e['conrod_length_m']
    area = math.pi * e['bore_m'] ** 2 / 4
    n = p_bar.shape[-1]
    a = np.arange(n) * (4 * math.pi / n)
    dx = r * np.sin(a) + r * r * np.sin(a) * np.cos(a) / np.sqrt(l * l - (r * np.sin(a)) ** 2)
    return float(np.sum(p_bar * area * dx) * (4 * math.pi / n) / (area * e['stroke_m']))


def target_imep_bar(data: dict, rpm: float) -> float:
    """IMEP consistent with the full-load brake torque plus the gear-train torque (doc, 1 and 8)."""
    e = data['engine']
    torque = np.interp(rpm, e['full_load_torque']['speed_rpm'], e['full_load_torque']['torque_Nm'])
    vd = math.pi * e['bore_m'] ** 2 / 4 * e['stroke_m'] * e['cylinders']
    return (torque + e['gear_train_torque_Nm']) * 4 * math.pi / vd / 1e5


@pytest.mark.parametrize('rpm', [1000.0, 1200.0, 1600.0, 2200.0])
def test_synthetic_imep_equals_target(rpm):
    data = raw('none')
    sp = SyntheticPressure(load_config('none').engine)
    trace = sp.traces_bar(rpm, 1.0, 3600)
    imep = own_imep_bar(data, trace)
    target = target_imep_bar(data, rpm)
    print(f'{rpm:.0f} r/min: synthetic IMEP {imep:.2f} bar, target {target:.2f} bar')
    assert imep == pytest.approx(target, rel=0.01)


def test_digitised_curve_imep_is_plausible():
    """The measured 2200 r/min curve delivers about the full-load torque (doc: 18.8 vs 19.0 bar)."""
    data = raw('none')
    imep = own_imep_bar(data, DigitisedPressure().traces_bar(2200.0, 1.0, 3600))
    assert imep == pytest.approx(target_imep_bar(data, 2200.0), rel=0.05)


def test_synthetic_peak_pressure_at_2200_near_digitised():
    sp = SyntheticPressure(load_config('none').engine)
    synth = sp.traces_bar(2200.0, 1.0, 7200).max()
    digit = DigitisedPressure().traces_bar(2200.0, 1.0, 7200).max()
    print(f'2200 r/min peak pressure: synthetic {synth:.1f} bar, digitised {digit:.1f} bar')
    assert digit == pytest.approx(151.0, abs=3.0)        # Fig. 19
    assert abs(synth - digit) <= 0.15 * digit
