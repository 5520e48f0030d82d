"""Lumped-mass torsional model: inertia, stiffness and damping matrices, modes, critical speeds.

The dynamic stiffness of order n at excitation frequency Omega is

    Z(Omega) = K_h - Omega^2 M + i Omega C_a + Z_viscous(Omega)

with K_h the complex (hysteretic) stiffness of the shafts and rubber elements, k (1 + i d),
C_a the absolute damping at the crank throws, and the silicone film's k(f) + i Omega c(f).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.config import EngineConfig, RubberElement, Shaft
from tva_ros.core.dampers import viscous_film_properties
from tva_ros.core.units import roman


@dataclass(frozen=True)
class Mode:
    number: int          # 0 = rigid body, 1 = first elastic mode (I), ...
    frequency_hz: float
    shape: NDArray       # normalised to 1 at the largest absolute entry


@dataclass(frozen=True)
class CriticalSpeed:
    order: float
    mode: int
    speed_rpm: float
    frequency_hz: float

    @property
    def label(self) -> str:
        return f'{self.order:g}/{roman(self.mode)}'


class TorsionalModel:
    """Matrices of one engine configuration, built once and reused for every cycle."""

    def __init__(self, config: EngineConfig):
        self.config = config
        names = config.station_names
        self.n_stations = len(names)
        idx = {n: i for i, n in enumerate(names)}
        n = self.n_stations
        self.inertia = np.array([s.inertia_kgm2 for s in config.stations])
        self.M = np.diag(self.inertia)
        self.K = np.zeros((n, n))            # elastic (real) stiffness of shafts and rubber
        self.K_loss = np.zeros((n, n))       # loss part: imaginary stiffness d k
        for c in config.connections:
            if isinstance(c, (Shaft, RubberElement)):
                _add_spring(self.K, idx[c.front], idx[c.rear], c.stiffness_Nm_per_rad)
                _add_spring(self.K_loss, idx[c.front], idx[c.rear],
                            c.loss_factor * c.stiffness_Nm_per_rad)
        self.C_abs = np.zeros((n, n))
        for s in config.absolute_damping_stations:
            self.C_abs[idx[s], idx[s]] += config.absolute_damping_Nms_per_rad
        self.viscous = [(c, idx[c.front], idx[c.rear]) for c in config.viscous_elements]
        self.K_h = self.K + 1j * self.K_loss
        # crank throw station of each cylinder number
        self.cylinder_station = {s.cylinder: i for i, s in enumerate(config.stations)
                                 if s.cylinder is not None}

    # ------------------------------------------------------------------ matrices
    def viscous_stiffness(self, frequency_hz: ArrayLike) -> NDArray:
        """Real stiffness matrix of the viscous film(s) at each frequency: (..., n, n)."""
        f = np.asarray(frequency_hz, dtype=float)
        out = np.zeros(f.shape + (self.n_stations,) * 2)
        for elem, a, b in self.viscous:
            k, _ = viscous_film_properties(elem, f)
            _add_spring(out, a, b, k)
        return out

    def dynamic_stiffness(self, omega: ArrayLike) -> NDArray:
        """Z(Omega) for an array of excitation frequencies Omega (rad/s): (..., n, n) complex."""
        w = np.asarray(omega, dtype=float)[..., None, None]
        z = self.K_h - w ** 2 * self.M + 1j * w * self.C_abs
        if self.viscous:
            f = np.asarray(omega, dtype=float) / (2.0 * np.pi)
            for elem, a, b in self.viscous:
                k, c = viscous_film_properties(elem, f)
                _add_spring(z, a, b, k + 1j * np.asarray(omega) * c)
        return z

    # ------------------------------------------------------------------ modes
    def modes(self, *, tol_hz: float = 1e-6, max_iter: int = 100) -> list[Mode]:
        """Undamped natural frequencies and mode shapes, K v = omega^2 M v.

        With a viscous damper the film stiffness depends on frequency: each mode is iterated
        until it is a natural frequency of K(f) evaluated at its own frequency.
        """
        freqs, shapes = _eig(self.K, self.inertia)
        if self.viscous:
            # start from the film stiffness at 100 Hz: without it the ring is a free body
            freqs, shapes = _eig(self.K + self.viscous_stiffness(100.0), self.inertia)
            for m in range(1, len(freqs)):
                f = freqs[m]
                for _ in range(max_iter):
                    fk, vk = _eig(self.K + self.viscous_stiffness(f), self.inertia)
                    f_new = fk[m]
                    if abs(f_new - f) < tol_hz:
                        break
                    f = f_new
                freqs[m], shapes[:, m] = f_new, vk[:, m]
        out = []
        for m in range(len(freqs)):
            v = shapes[:, m]
            v = v / v[np.argmax(np.abs(v))]
            out.append(Mode(m, float(freqs[m]) if m else 0.0, v))
        return out

    def critical_speeds(self, orders: ArrayLike, modes: list[Mode] | None = None,
                        speed_range_rpm: tuple[float, float] | None = None) -> list[CriticalSpeed]:
        """n_crit = 60 f_mode / k for every order and elastic mode inside the speed range."""
        modes = self.modes() if modes is None else modes
        lo, hi = speed_range_rpm or (self.config.engine.speed_min_rpm, self.config.engine.speed_max_rpm)
        out = []
        for k in np.asarray(orders, dtype=float):
            for mode in modes[1:]:
                n = 60.0 * mode.frequency_hz / k
                if lo <= n <= hi:
                    out.append(CriticalSpeed(float(k), mode.number, float(n), mode.frequency_hz))
        return sorted(out, key=lambda c: c.speed_rpm)


def _add_spring(mat: NDArray, a: int, b: int, k: ArrayLike) -> None:
    """Add a spring of stiffness k (scalar or array over leading axes) between DOFs a and b."""
    mat[..., a, a] += k
    mat[..., b, b] += k
    mat[..., a, b] -= k
    mat[..., b, a] -= k


def _eig(k: NDArray, inertia: NDArray) -> tuple[NDArray, NDArray]:
    """Natural frequencies (Hz, ascending) and M-orthonormal shapes of K v = w^2 M v."""
    s = 1.0 / np.sqrt(inertia)
    w2, u = np.linalg.eigh(s[:, None] * k * s[None, :])
    w2 = np.clip(w2, 0.0, None)
    return np.sqrt(w2) / (2.0 * np.pi), s[:, None] * u
