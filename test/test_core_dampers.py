"""Damper loads (``tva_ros.core.dampers``) against independent computations.

* permissible power: Iwamoto's formula of the method doc evaluated by hand from the YAML numbers,
  and the README's published value for the viscous engine (948 W at 2195 r/min);
* dissipated power: the time average over one cycle of damping torque x relative angular
  velocity, sampled densely (a different method than the closed form per order);
* rubber shear stress and deformation: the method doc's formulas from the YAML numbers.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import yaml

from tva_ros.core import dampers
from tva_ros.core.config import load_config, shipped_config_path
from tva_ros.core.excitation import ORDERS

SPEEDS = np.array([1000.0, 1600.0, 2195.0, 2550.0])


def raw_element(variant: str, name: str) -> dict:
    data = yaml.safe_load(shipped_config_path(variant).read_text(encoding='utf-8'))
    return next(c for c in data['connections'] if c.get('name') == name)


def test_iwamoto_permissible_power():
    cfg = load_config('viscous')
    elem = cfg.viscous_elements[0]
    e = raw_element('viscous', elem.name)
    hand = (e['cooling_factor'] * 105 * e['size_factor'] * e['reference_area_m2'] ** 1.3
            * (2 * math.pi * SPEEDS / 60) ** 0.8 * (e['surface_temperature_C'] - e['ambient_temperature_C']))
    got = dampers.permissible_power(elem, SPEEDS)
    np.testing.assert_allclose(got, hand, rtol=1e-12)
    assert got[2] == pytest.approx(948.0, abs=0.5)         # README, viscous sweep: limit 948 W at 2195


def test_rubber_permissible_power_is_the_configured_value():
    cfg = load_config('rubber')
    for elem in cfg.rubber_elements:
        got = dampers.permissible_power(elem, SPEEDS)
        assert got.shape == SPEEDS.shape
        assert np.all(got == raw_element('rubber', elem.name)['permissible_power_W'])


def time_averaged_power(relative: np.ndarray, omega: float, damping_per_order: np.ndarray) -> float:
    """Mean over one 720 deg cycle of sum_n c_n x_n'(t)^2, x_n = Re(X_n e^{i k_n omega t}),
    sampled at 20 000 points (the damping force of order n is c_n x_n')."""
    t = np.linspace(0.0, 4 * math.pi / omega, 20000, endpoint=False)
    w = ORDERS * omega
    velocity = np.real(1j * w[:, None] * relative[:, None] * np.exp(1j * w[:, None] * t[None, :]))
    return float((damping_per_order[:, None] * velocity ** 2).sum(axis=0).mean())


@pytest.mark.parametrize('variant', ['rubber', 'viscous'])
def test_dissipated_power_is_the_time_average(variant):
    cfg = load_config(variant)
    rng = np.random.default_rng(3)
    for elem in cfg.dampers:
        rel = (rng.normal(size=24) + 1j * rng.normal(size=24)) * 1e-4          # rad, every order
        for n in (1200.0, 2040.0):
            omega = 2 * math.pi * n / 60
            w = ORDERS * omega
            if variant == 'rubber':      # hysteretic d k |x| in phase with the velocity: c_eq = d k / Omega
                c = elem.loss_factor * elem.stiffness_Nm_per_rad / w
            else:
                c = dampers.FilmLaw.of(elem)(w / (2 * math.pi))[1]
            want = time_averaged_power(rel, omega, c)
            assert dampers.damper_power(elem, rel, omega) == pytest.approx(want, rel=1e-9), (elem.name, n)
    if variant == 'rubber':
        elem = cfg.rubber_elements[0]
        assert dampers.rubber_power_factor(elem) == 0.5 * elem.loss_factor * elem.stiffness_Nm_per_rad


def test_rubber_stress_and_deformation():
    cfg = load_config('rubber')
    angle = 2.5e-3                                          # rad, synthesised maximum relative angle
    for elem in cfg.rubber_elements:
        e = raw_element('rubber', elem.name)
        tau = angle * e['stiffness_Nm_per_rad'] / e['shear_section_modulus_m3']
        assert angle * dampers.shear_stress_per_rad(elem) == pytest.approx(tau, rel=1e-12)
        eps = tau * e['shear_section_modulus_m3'] / e['stiffness_Nm_per_rad'] * e['outer_radius_m'] / e['thickness_m'] * 100
        assert tau * dampers.deformation_per_stress(elem) == pytest.approx(eps, rel=1e-12)
    assert dampers.deformation_per_stress(replace(cfg.rubber_elements[0], outer_radius_m=None)) is None
