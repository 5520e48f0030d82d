"""Natural frequencies and critical speeds of the lumped model against independent computations.

Expected values come from (a) a generalised eigenproblem assembled here from the YAML numbers,
(b) the closed-form two-inertia result, (c) the method document / paper (first elastic mode of
the no-damper engine about 216.6 Hz), (d) n = 60 f / k, (e) the silicone law of the method doc.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import pytest
import scipy.linalg
import yaml

from tva_ros.core.config import load_config, parse_config, shipped_config_path
from tva_ros.core.excitation import ORDERS
from tva_ros.core.dampers import viscous_film_properties
from tva_ros.core.model import TorsionalModel

KELVIN = 273.15


def raw_yaml(variant: str) -> dict:
    return yaml.safe_load(shipped_config_path(variant).read_text(encoding='utf-8'))


def own_assembly(data: dict) -> tuple[list[str], np.ndarray, np.ndarray]:
    """M and elastic K (shafts and rubber only) straight from the YAML numbers."""
    names = [s['name'] for s in data['stations']]
    n = len(names)
    m = np.zeros((n, n))
    for i, s in enumerate(data['stations']):
        m[i, i] = float(s['inertia_kgm2'])
    k = np.zeros((n, n))
    for c in data['connections']:
        if c['type'] not in ('shaft', 'rubber'):
            continue
        a, b = names.index(c['from']), names.index(c['to'])
        kk = float(c['stiffness_Nm_per_rad'])
        k[a, a] += kk
        k[b, b] += kk
        k[a, b] -= kk
        k[b, a] -= kk
    return names, m, k


def eig_hz(k: np.ndarray, m: np.ndarray) -> np.ndarray:
    w2 = scipy.linalg.eigh(k, m, eigvals_only=True)
    return np.sqrt(np.clip(w2, 0.0, None)) / (2 * math.pi)


def film_law(data_elem: dict, f_hz, temp_c: float):
    """Silicone film k and c from the method doc, section 3 (own implementation)."""
    s = data_elem['silicone']
    t = temp_c + KELVIN
    f = np.asarray(f_hz, dtype=float)
    g_s = s['G01'] * np.exp(s['B01'] / t) * f ** (s['A01'] - s['a11'] / t)
    g_v = s['G02'] * np.exp(s['B02'] / t) * f ** (s['a02'] - s['a12'] / t)
    S = data_elem['clearance_factor_m3']
    return g_s * S, g_v * S / (2 * math.pi * f)


# --------------------------------------------------------------------------- (a)
@pytest.mark.parametrize('variant', ['none', 'rubber'])
def test_natural_frequencies_match_independent_eigensolution(variant):
    _, m, k = own_assembly(raw_yaml(variant))
    expected = eig_hz(k, m)
    modes = TorsionalModel(load_config(variant)).modes()
    got = np.array([md.frequency_hz for md in modes])
    assert len(got) == len(expected)
    assert got[0] == pytest.approx(0.0, abs=1e-6)          # rigid body
    np.testing.assert_allclose(got[1:], expected[1:], rtol=1e-9)


def test_mode_shapes_satisfy_eigenproblem():
    _, m, k = own_assembly(raw_yaml('none'))
    for md in TorsionalModel(load_config('none')).modes()[1:]:
        w2 = (2 * math.pi * md.frequency_hz) ** 2
        v = md.shape
        assert np.max(np.abs(v)) == pytest.approx(1.0)
        resid = (k - w2 * m) @ v
        assert np.linalg.norm(resid) <= 1e-8 * np.linalg.norm(k @ v)


# --------------------------------------------------------------------------- (b)
def two_inertia_dict(j1: float, j2: float, k: float) -> dict:
    return {
        'engine': {
            'name': 'two-inertia test rig', 'cylinders': 1, 'firing_order': [1], 'strokes': 4,
            'bore_m': 0.1, 'stroke_m': 0.1, 'conrod_length_m': 0.2, 'oscillating_mass_kg': 1.0,
            'speed_min_rpm': 100.0, 'speed_max_rpm': 100000.0, 'gear_train_torque_Nm': 0.0,
            'crankcase_pressure_bar': 1.0,
            'full_load_torque': {'speed_rpm': [100.0, 1000.0], 'torque_Nm': [10.0, 10.0]},
        },
        'stations': [{'name': 'a', 'inertia_kgm2': j1, 'cylinder': 1},
                     {'name': 'b', 'inertia_kgm2': j2}],
        'connections': [{'type': 'shaft', 'from': 'a', 'to': 'b',
                         'stiffness_Nm_per_rad': k, 'loss_factor': 0.0}],
        'absolute_damping': {'damping_Nms_per_rad': 0.0, 'stations': []},
        'sections': {'front_end': {'from': 'a', 'to': 'b'}, 'rear_end': {'from': 'a', 'to': 'b'}},
        'measurement_station': 'a',
        'limits': {'front_end_torque_Nm': {'warn': 1.0, 'error': 2.0},
                   'rear_end_torque_Nm': {'warn': 1.0, 'error': 2.0},
                   'order_amplitude_deg': {'warn': 1.0, 'error': 2.0}},
    }


@pytest.mark.parametrize('j1, j2, k', [(0.1, 2.0, 1.0e6), (0.05, 0.05, 3.0e5), (1.0, 0.01, 7.5e4)])
def test_two_inertia_hand_case(j1, j2, k):
    cfg = parse_config(two_inertia_dict(j1, j2, k), source='two-inertia')
    modes = TorsionalModel(cfg).modes()
    assert len(modes) == 2
    f_hand = math.sqrt(k * (j1 + j2) / (j1 * j2)) / (2 * math.pi)
    assert modes[0].frequency_hz == pytest.approx(0.0, abs=1e-6)
    assert modes[1].frequency_hz == pytest.approx(f_hand, rel=1e-9)
    # node of the elastic mode: the two inertias swing in opposition, J1 v1 + J2 v2 = 0
    v = modes[1].shape
    assert j1 * v[0] + j2 * v[1] == pytest.approx(0.0, abs=1e-9)
    assert v[0] * v[1] < 0


# --------------------------------------------------------------------------- (c)
def test_first_elastic_mode_no_damper_about_216_6_hz():
    f1 = TorsionalModel(load_config('none')).modes()[1].frequency_hz
    assert abs(f1 - 216.6) < 0.5, f1


# --------------------------------------------------------------------------- (d)
@pytest.mark.parametrize('variant', ['none', 'rubber'])
def test_critical_speeds_are_60_f_over_k_inside_speed_range(variant):
    data = raw_yaml(variant)
    _, m, k = own_assembly(data)
    freqs = eig_hz(k, m)[1:]
    lo, hi = data['engine']['speed_min_rpm'], data['engine']['speed_max_rpm']
    expected = sorted((60 * f / o, o, i + 1) for o in (np.arange(1, 25) / 2) for i, f in enumerate(freqs)
                      if lo <= 60 * f / o <= hi)
    got = TorsionalModel(load_config(variant)).critical_speeds(ORDERS)
    assert len(got) == len(expected)
    for cs, (n, order, mode) in zip(got, expected):
        assert cs.order == order and cs.mode == mode
        assert cs.speed_rpm == pytest.approx(n, rel=1e-9)
        assert lo <= cs.speed_rpm <= hi
    labels = {cs.label for cs in got}
    if variant == 'none':
        # the paper's calibration resonances are inside the speed range
        assert {'6/I', '7.5/I', '9/I'} <= labels


# --------------------------------------------------------------------------- (e)
def test_viscous_modes_are_self_consistent():
    data = raw_yaml('viscous')
    names, m, k = own_assembly(data)
    elem = next(c for c in data['connections'] if c['type'] == 'viscous')
    a, b = names.index(elem['from']), names.index(elem['to'])
    modes = TorsionalModel(load_config('viscous')).modes()
    assert modes[0].frequency_hz == pytest.approx(0.0, abs=1e-6)
    assert len(modes) == len(names)
    for md in modes[1:]:
        f = md.frequency_hz
        kf, _ = film_law(elem, f, elem['film_temperature_C'])
        kt = k.copy()
        kt[a, a] += kf
        kt[b, b] += kf
        kt[a, b] -= kf
        kt[b, a] -= kf
        fr = eig_hz(kt, m)
        # f is a natural frequency of K + K_film(f), and it is the one with the same index
        assert np.min(np.abs(fr - f)) < 1e-4 * f, (md.number, f, fr)
        assert fr[md.number] == pytest.approx(f, rel=1e-4)
    freqs = [md.frequency_hz for md in modes]
    assert all(x < y for x, y in zip(freqs, freqs[1:])), freqs


def test_viscous_film_law_and_temperature_trend():
    data = raw_yaml('viscous')
    elem_d = next(c for c in data['connections'] if c['type'] == 'viscous')
    elem = load_config('viscous').viscous_elements[0]
    f = np.array([10.0, 50.0, 100.0, 216.0, 500.0])
    for t in (60.0, 115.0, 150.0):
        k_code, c_code = viscous_film_properties(elem, f, temperature_C=t)
        k_ref, c_ref = film_law(elem_d, f, t)
        np.testing.assert_allclose(k_code, k_ref, rtol=1e-12)
        np.testing.assert_allclose(c_code, c_ref, rtol=1e-12)
    # higher temperature: lower stiffness and lower damping (method doc, section 3)
    temps = [60.0, 90.0, 115.0, 140.0]
    ks, cs = zip(*(viscous_film_properties(elem, f, temperature_C=t) for t in temps))
    for lo, hi in zip(ks, ks[1:]):
        assert np.all(hi < lo)
    for lo, hi in zip(cs, cs[1:]):
        assert np.all(hi < lo)
    # the configured film temperature is the default
    k_def, c_def = viscous_film_properties(elem, f)
    k_115, c_115 = viscous_film_properties(elem, f, temperature_C=elem_d['film_temperature_C'])
    np.testing.assert_allclose(k_def, k_115)
    np.testing.assert_allclose(c_def, c_115)


def test_hotter_film_lowers_damper_mode():
    cfg = load_config('viscous')
    cold = TorsionalModel(cfg.with_film_temperature(80.0)).modes()[1].frequency_hz
    hot = TorsionalModel(cfg.with_film_temperature(140.0)).modes()[1].frequency_hz
    assert hot < cold
