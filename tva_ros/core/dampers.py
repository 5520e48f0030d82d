"""Torsional vibration dampers: the silicone film law, damper power, permissible power, rubber
shear stress and deformation (method doc, sections 4 and 7).

A damper element sits between a hub and a ring (``relative`` = theta_ring - theta_hub, complex
phasors per order). Viscous: a silicone film of stiffness k(f) and damping c(f); rubber: a ring
of stiffness k and loss factor d (hysteretic damping).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.config import RubberElement, ViscousElement
from tva_ros.core.excitation import ORDERS
from tva_ros.core.units import rpm_to_rad_s

KELVIN = 273.15

Damper = RubberElement | ViscousElement


# --------------------------------------------------------------------------- silicone film law

@dataclass(frozen=True)
class FilmLaw:
    """The silicone law of one film at a fixed temperature: k(f) = k1 f^k_exp, c(f) = c1 f^c_exp.

    The temperature terms (exponentials and exponents) are evaluated once, so a cycle costs two
    powers of the speed (``ViscousSolver``).
    """
    k1: float        # Nm/rad at 1 Hz
    k_exp: float
    c1: float        # Nms/rad at 1 Hz
    c_exp: float

    @classmethod
    def of(cls, elem: ViscousElement, temperature_C: float | None = None) -> 'FilmLaw':
        t_k = (elem.film_temperature_C if temperature_C is None else temperature_C) + KELVIN
        s = elem.silicone
        return cls(k1=s.G01 * math.exp(s.B01 / t_k) * elem.clearance_factor_m3,
                   k_exp=s.A01 - s.a11 / t_k,
                   c1=s.G02 * math.exp(s.B02 / t_k) * elem.clearance_factor_m3 / (2.0 * math.pi),
                   c_exp=s.a02 - s.a12 / t_k - 1.0)

    def __call__(self, frequency_hz: ArrayLike) -> tuple[NDArray, NDArray]:
        """Stiffness (Nm/rad) and damping (Nms/rad) at frequency f (Hz)."""
        f = np.asarray(frequency_hz, dtype=float)
        with np.errstate(divide='ignore', invalid='ignore'):
            return self.k1 * f ** self.k_exp, self.c1 * f ** self.c_exp


def viscous_film_properties(elem: ViscousElement, frequency_hz: ArrayLike,
                            temperature_C: float | None = None) -> tuple[NDArray, NDArray]:
    """Stiffness (Nm/rad) and damping (Nms/rad) of a silicone film at frequency f (Hz)."""
    return FilmLaw.of(elem, temperature_C)(frequency_hz)


# --------------------------------------------------------------------------- power

def rubber_power_factor(elem: RubberElement) -> float:
    """1/2 d k: the cycle-mean power of a rubber ring is this times sum_n Omega_n |rel_n|^2 (W)."""
    return 0.5 * elem.loss_factor * elem.stiffness_Nm_per_rad


def damper_power(elem: Damper, relative: NDArray, omega_rad_s: ArrayLike,
                 damping_Nms_per_rad: NDArray | None = None) -> NDArray:
    """Power dissipated in a damper (W), cycle mean summed over the orders, from the relative
    angle phasors (..., 24) of ring and hub at mean speeds omega (...).

    Viscous: 1/2 c(Omega_n) Omega_n^2 |rel_n|^2; rubber: 1/2 d k Omega_n |rel_n|^2.
    ``damping_Nms_per_rad``: the film's c at the order frequencies (..., 24), if already known.
    """
    w = np.asarray(omega_rad_s, dtype=float)[..., None] * ORDERS
    rel2 = relative.real ** 2 + relative.imag ** 2
    if isinstance(elem, ViscousElement):
        c = FilmLaw.of(elem)(w / (2 * math.pi))[1] if damping_Nms_per_rad is None else damping_Nms_per_rad
        return (0.5 * c * w ** 2 * rel2).sum(axis=-1)
    return rubber_power_factor(elem) * (w * rel2).sum(axis=-1)


def permissible_power(elem: Damper, speed_rpm: ArrayLike) -> NDArray:
    """Permissible dissipated power (W): Iwamoto for viscous, the configured value for rubber."""
    n = np.asarray(speed_rpm, dtype=float)
    if isinstance(elem, ViscousElement):
        return (elem.cooling_factor * 105.0 * elem.size_factor * elem.reference_area_m2 ** 1.3
                * rpm_to_rad_s(n) ** 0.8
                * (elem.surface_temperature_C - elem.ambient_temperature_C))
    return np.full_like(n, elem.permissible_power_W)


# --------------------------------------------------------------------------- rubber ring

def shear_stress_per_rad(elem: RubberElement) -> float:
    """Shear stress of a rubber ring (Pa) per rad of relative angle: k / W (W the shear
    section modulus); times the synthesised maximum relative angle over the cycle."""
    return elem.stiffness_Nm_per_rad / elem.shear_section_modulus_m3


def deformation_per_stress(elem: RubberElement) -> float | None:
    """Shear deformation (%) per Pa of shear stress: W / k x R / e x 100; None without the geometry."""
    if elem.outer_radius_m is None or elem.thickness_m is None:
        return None
    return elem.shear_section_modulus_m3 / elem.stiffness_Nm_per_rad * elem.outer_radius_m / elem.thickness_m * 100.0
