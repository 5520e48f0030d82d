"""The textbook excitation path, for the tests: crank-throw torque on the pressure grid, then
its harmonics (``tva_ros.core.excitation.harmonics``) phased per cylinder onto the stations.

``ExcitationOperator`` (what ``Solver`` uses) fuses these steps; the tests check it against them.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.config import Engine
from tva_ros.core.excitation import N_ORDERS, ORDERS, Kinematics
from tva_ros.core.pressure import BAR


def cylinder_torque(kin: Kinematics, pressure_bar: NDArray, omega_rad_s: ArrayLike) -> NDArray:
    """Crank-throw torque (Nm) on the pressure grid: (..., n_cyl, n_samples)."""
    p = np.asarray(pressure_bar, dtype=float)
    lever, inertia_shape = kin.factors(p.shape[-1])
    e = kin.engine
    gas = (p - e.crankcase_pressure_bar) * (BAR * e.piston_area_m2)
    w2 = np.asarray(omega_rad_s, dtype=float) ** 2
    w2 = w2.reshape(w2.shape + (1,) * (p.ndim - w2.ndim))
    return gas * lever + w2 * inertia_shape


def station_excitation(cyl_harmonics: NDArray, engine: Engine,
                       cylinder_station: dict[int, int], n_stations: int) -> NDArray:
    """Torque phasors per order at every station: (..., 24, n_stations) from (..., n_cyl, 24)."""
    angles = engine.firing_angles_rad
    p = np.zeros((N_ORDERS, engine.cylinders, n_stations), dtype=complex)
    for q in range(1, engine.cylinders + 1):        # harmonic n of cylinder q at its crank throw
        p[:, q - 1, cylinder_station[q]] = np.exp(-1j * ORDERS * angles[q])
    return np.einsum('...qn,nqj->...nj', cyl_harmonics, p)
