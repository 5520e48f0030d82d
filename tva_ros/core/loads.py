"""Loads from the station amplitudes: section torques, damper power, rubber stress.

All functions take amplitude arrays with any leading axes (speeds) and the order axis
second to last: theta (..., 24, n_stations) complex rad.
"""
from __future__ import annotations

import math
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.config import EngineConfig, RubberElement, Section, Shaft, ViscousElement
from tva_ros.core.excitation import ORDERS
from tva_ros.core.model import FilmLaw


def section_stiffness(config: EngineConfig, section: Section) -> float:
    for c in config.connections:
        if isinstance(c, Shaft) and {c.front, c.rear} == {section.front, section.rear}:
            return c.stiffness_Nm_per_rad
    raise KeyError(section.name)


def stations_ahead(config: EngineConfig, section: Section) -> list[int]:
    """Indices of the stations on the front side of a section (the tree cut at the section)."""
    adjacency: dict[str, set[str]] = {n: set() for n in config.station_names}
    for c in config.connections:
        if {c.front, c.rear} != {section.front, section.rear}:
            adjacency[c.front].add(c.rear)
            adjacency[c.rear].add(c.front)
    seen, todo = {section.front}, [section.front]
    while todo:
        for nxt in adjacency[todo.pop()] - seen:
            seen.add(nxt)
            todo.append(nxt)
    return [config.index(n) for n in seen]


def relative_angle(config: EngineConfig, elem: RubberElement | ViscousElement, theta: NDArray) -> NDArray:
    """theta_ring - theta_hub per order (..., 24)."""
    return theta[..., config.index(elem.rear)] - theta[..., config.index(elem.front)]


def damper_power(config: EngineConfig, elem: RubberElement | ViscousElement, theta: NDArray,
                 omega_rad_s: ArrayLike) -> NDArray:
    """Power dissipated in a damper element, cycle mean summed over orders (W)."""
    return damper_power_from_relative(elem, relative_angle(config, elem, theta), omega_rad_s)


def damper_power_from_relative(elem: RubberElement | ViscousElement, relative: NDArray,
                               omega_rad_s: ArrayLike, damping_Nms_per_rad: NDArray | None = None) -> NDArray:
    """Damper power (W) from the relative angle phasors (..., 24) of ring and hub.

    ``damping_Nms_per_rad``: the film's c at the order frequencies (..., 24), if already known.
    """
    w = np.asarray(omega_rad_s, dtype=float)[..., None] * ORDERS
    rel2 = relative.real ** 2 + relative.imag ** 2
    if isinstance(elem, ViscousElement):
        c = FilmLaw.of(elem)(w / (2 * math.pi))[1] if damping_Nms_per_rad is None else damping_Nms_per_rad
        return (0.5 * c * w ** 2 * rel2).sum(axis=-1)
    return (0.5 * elem.loss_factor * elem.stiffness_Nm_per_rad * w * rel2).sum(axis=-1)


def permissible_power(elem: RubberElement | ViscousElement, speed_rpm: ArrayLike) -> NDArray:
    """Permissible dissipated power (W): Iwamoto for viscous, the configured value for rubber."""
    n = np.asarray(speed_rpm, dtype=float)
    if isinstance(elem, ViscousElement):
        return (elem.cooling_factor * 105.0 * elem.size_factor * elem.reference_area_m2 ** 1.3
                * (2 * math.pi * n / 60.0) ** 0.8
                * (elem.surface_temperature_C - elem.ambient_temperature_C))
    return np.full_like(n, elem.permissible_power_W)


def rubber_shear_stress(elem: RubberElement, relative_peak_rad: NDArray) -> NDArray:
    """Shear stress of a rubber ring (Pa) from the synthesised max relative angle over the cycle."""
    return relative_peak_rad * elem.stiffness_Nm_per_rad / elem.shear_section_modulus_m3


def deformation_per_stress(elem: RubberElement) -> float | None:
    """Shear deformation (%) per Pa of shear stress: W / k x R / e x 100; None without the geometry."""
    if elem.outer_radius_m is None or elem.thickness_m is None:
        return None
    return elem.shear_section_modulus_m3 / elem.stiffness_Nm_per_rad * elem.outer_radius_m / elem.thickness_m * 100.0

