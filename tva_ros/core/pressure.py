"""Cylinder pressure models: the paper's measured curve and a physics-based synthetic cycle.

Both give the absolute pressure (bar) of one cylinder on the grid alpha_m = 720 m / N deg,
m = 0 .. N-1 (end point excluded), alpha = 0 at that cylinder's firing TDC; the same layout
as the ``/engine/cylinder_pressure`` topic. ``traces_bar`` takes many speeds at once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.config import Engine
from tva_ros.core.errors import ParameterError
from tva_ros.core.shipped import shipped_path

BAR = 1.0e5


def crank_grid_deg(n_samples: int) -> NDArray:
    """Crank angles (deg) of a pressure trace with n_samples over the 720 deg cycle."""
    return np.arange(n_samples) * (720.0 / n_samples)


class PressureModel(Protocol):
    name: str

    def traces_bar(self, speed_rpm: ArrayLike, load: ArrayLike = 1.0,
                   n_samples: int = 720) -> NDArray:
        """Absolute pressure (bar), shape speed.shape + (n_samples,)."""


def _read_csv(name: str) -> NDArray:
    text = shipped_path('mendes2008', name).read_text(encoding='utf-8')
    rows = [line.split(';') for line in text.splitlines() if line.strip()]
    return np.array(rows, dtype=float)


class DigitisedPressure:
    """The paper's measured curve (Fig. 18, 2200 r/min) scaled to the peak pressure of Fig. 19.

    The paper states the curve is similar in shape at every speed. The absolute trace is scaled
    by peak(n) / peak(2200 r/min). Part load (``load`` < 1) scales the pressure above the
    crankcase pressure linearly: a crude approximation, the synthetic model does part load
    properly. Speeds outside the digitised 1000 .. 2550 r/min use the nearest end point.
    """

    name = 'digitised'

    def __init__(self, crankcase_pressure_bar: float = 1.0):
        trace = _read_csv('pressure_2200rpm_digitised.csv')
        peak = _read_csv('peak_pressure_vs_speed_digitised.csv')
        angle = trace[:, 0] - 360.0            # firing TDC at 0
        order = np.argsort(angle)
        self._angle = angle[order]
        self._p_bar = trace[order, 1] * 10.0   # MPa -> bar
        self._peak_speed = peak[:, 0]
        self._peak_bar = peak[:, 1] * 10.0
        self._ref_peak = float(self._p_bar.max())
        self.crankcase_pressure_bar = crankcase_pressure_bar
        self._shape_cache: dict[int, NDArray] = {}

    def shape_bar(self, n_samples: int) -> NDArray:
        """The digitised curve on the topic grid (periodic linear interpolation), bar abs."""
        if n_samples not in self._shape_cache:
            grid = crank_grid_deg(n_samples)
            grid = np.where(grid >= 360.0, grid - 720.0, grid)   # -360 .. 360
            self._shape_cache[n_samples] = np.interp(grid, self._angle, self._p_bar, period=720.0)
        return self._shape_cache[n_samples]

    def peak_pressure_bar(self, speed_rpm: ArrayLike) -> NDArray:
        return np.interp(np.asarray(speed_rpm, dtype=float), self._peak_speed, self._peak_bar)

    def traces_bar(self, speed_rpm: ArrayLike, load: ArrayLike = 1.0, n_samples: int = 720) -> NDArray:
        speed = np.asarray(speed_rpm, dtype=float)
        scale = (self.peak_pressure_bar(speed) / self._ref_peak)[..., None]
        p_abs = self.shape_bar(n_samples) * scale
        load = np.asarray(load, dtype=float)[..., None]
        p0 = self.crankcase_pressure_bar
        return p0 + load * (p_abs - p0)


@dataclass(frozen=True)
class SyntheticCycle:
    """Parameters of the single-zone synthetic diesel cycle (documented defaults).

    Closed part (IVC .. EVO): first law with constant ratio of specific heats,
    dp/da = (gamma - 1)/V dQ/da - gamma p/V dV/da, integrated in closed form,
    p V^gamma = p_ivc V_ivc^gamma + (gamma - 1) int V^(gamma-1) dQ. Heat release by a
    single Wiebe law. Because p is affine in the total heat Q, Q is solved exactly so that the
    indicated mean effective pressure meets the target from the torque curve:
    IMEP = BMEP(load x full-load torque) + gear-train MEP + friction_mep_bar. The paper's model
    carries only the 86 Nm gear-train torque as a loss, and the measured 2200 r/min trace has
    IMEP 18.8 bar against 19.0 bar for BMEP + gear train: so no further friction by default.
    Gas exchange: exponential blow-down after EVO to the exhaust back pressure, exhaust stroke
    at back pressure, intake stroke at boost pressure.
    """
    compression_ratio: float = 17.0
    gamma: float = 1.34
    ivc_deg: float = -146.0            # intake valve closes 34 deg after BDC
    evo_deg: float = 128.0             # exhaust valve opens 52 deg before BDC
    soc_deg: float = -6.0              # start of combustion
    duration_deg: float = 60.0         # combustion duration (Wiebe, 99.9 % burnt)
    wiebe_a: float = 6.9
    wiebe_m: float = 0.9
    blowdown_deg: float = 18.0         # e-folding angle of the blow-down
    boost_max_bar: float = 2.5         # intake manifold pressure (abs) at full load above boost_speed
    boost_speed_rpm: float = 1400.0    # turbocharger boost rises linearly up to this speed
    back_pressure_ratio: float = 0.85  # exhaust back pressure / intake pressure at full load
    friction_mep_bar: float = 0.0      # losses beyond the gear-train torque (see below)


class SyntheticPressure:
    """Physics-based synthetic cycle whose IMEP follows the engine's torque curve."""

    name = 'synthetic'

    def __init__(self, engine: Engine, cycle: SyntheticCycle | None = None):
        self.engine = engine
        self.cycle = cycle or SyntheticCycle()
        self._cache: dict[int, tuple] = {}
        self._torque_curve = None

    # ---------------------------------------------------------------- geometry
    def _volume(self, alpha_rad: NDArray) -> NDArray:
        e = self.engine
        r, l = e.crank_radius_m, e.conrod_length_m
        lam = r / l
        vd = e.piston_area_m2 * e.stroke_m
        vc = vd / (self.cycle.compression_ratio - 1.0)
        x = r * (1 - np.cos(alpha_rad)) + l * (1 - np.sqrt(1 - (lam * np.sin(alpha_rad)) ** 2))
        return vc + e.piston_area_m2 * x

    def _unit_curves(self, n_samples: int) -> tuple[NDArray, NDArray, float, float]:
        """The cycle as p = p_int x shape_int + Q x shape_heat (affine in boost and heat), and the
        IMEP of each shape (bar IMEP per Pa of boost, per J of heat). Cached per grid size."""
        if n_samples in self._cache:
            return self._cache[n_samples]
        c = self.cycle
        deg = crank_grid_deg(n_samples)
        a = np.where(deg >= 360.0, deg - 720.0, deg)          # -360 .. 360, 0 = firing TDC
        # closed part: integrate on a fine grid from IVC to EVO, then sample onto the topic grid
        fine = np.linspace(c.ivc_deg, c.evo_deg, 4001)
        v = self._volume(np.radians(fine))
        xb = 1.0 - np.exp(-c.wiebe_a * np.clip((fine - c.soc_deg) / c.duration_deg, 0, None) ** (c.wiebe_m + 1))
        dq = np.gradient(xb, fine)                             # burnt fraction per deg, unit Q
        integrand = v ** (c.gamma - 1.0) * dq
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (integrand[1:] + integrand[:-1]) * np.diff(fine))])
        motored = (v[0] / v) ** c.gamma                        # per unit p_ivc
        fired = (c.gamma - 1.0) * cum / v ** c.gamma           # per joule of heat
        closed = (a >= c.ivc_deg) & (a <= c.evo_deg)
        intake = (a < c.ivc_deg) & (a > -360.0 + 1e-9)            # after the exhaust TDC at -360
        blow = ~closed & ~intake                               # EVO .. exhaust TDC (incl. a = -360)
        decay = np.where(blow, np.exp(-((a - c.evo_deg) % 720.0) / c.blowdown_deg), 0.0)
        # blow-down from p_evo to the back pressure r p_int, then the exhaust stroke at r p_int
        shape_int = (np.where(closed, np.interp(a, fine, motored), 0.0) + intake
                     + decay * motored[-1] + np.where(blow, (1.0 - decay) * c.back_pressure_ratio, 0.0))
        shape_heat = np.where(closed, np.interp(a, fine, fired), 0.0) + decay * fired[-1]
        imep_int = float(imep_bar(shape_int, self.engine))
        imep_heat = float(imep_bar(shape_heat, self.engine))
        out = (shape_int, shape_heat, imep_int, imep_heat)
        self._cache[n_samples] = out
        return out

    # ---------------------------------------------------------------- operating point
    def intake_pressure_bar(self, speed_rpm: NDArray, load: NDArray) -> NDArray:
        c = self.cycle
        rise = np.clip(speed_rpm / c.boost_speed_rpm, 0.0, 1.0)
        return 1.0 + (c.boost_max_bar - 1.0) * rise * np.clip(load, 0.0, None) ** 1.5

    def full_load_torque_Nm(self, speed_rpm: ArrayLike) -> NDArray:
        """Full-load brake torque through the configuration's points, held at the end values.

        Monotone piecewise-cubic Hermite interpolation (PCHIP, Fritsch-Carlson): through every
        point, no overshoot between them (a flat stretch stays flat), and a continuous slope,
        so the swept amplitudes have no kink at the points (a piecewise-linear curve put kinks
        at 2200 and 2400 r/min, where its slope jumps).
        """
        e = self.engine
        if self._torque_curve is None:
            from scipy.interpolate import PchipInterpolator
            self._torque_curve = PchipInterpolator(e.full_load_speed_rpm, e.full_load_torque_Nm)
        lo, hi = e.full_load_speed_rpm[0], e.full_load_speed_rpm[-1]
        return self._torque_curve(np.clip(np.asarray(speed_rpm, dtype=float), lo, hi))

    def target_imep_bar(self, speed_rpm: ArrayLike, load: ArrayLike = 1.0) -> NDArray:
        """IMEP that delivers load x full-load brake torque plus friction and gear train."""
        e = self.engine
        n = np.asarray(speed_rpm, dtype=float)
        vd = e.displacement_m3
        bmep = np.asarray(load) * self.full_load_torque_Nm(n) * 4.0 * math.pi / vd / BAR
        gear = e.gear_train_torque_Nm * 4.0 * math.pi / vd / BAR
        return bmep + gear + self.cycle.friction_mep_bar

    def traces_bar(self, speed_rpm: ArrayLike, load: ArrayLike = 1.0, n_samples: int = 720) -> NDArray:
        speed, load = np.broadcast_arrays(np.asarray(speed_rpm, dtype=float), np.asarray(load, dtype=float))
        shape_int, shape_heat, imep_int, imep_heat = self._unit_curves(n_samples)
        p_int = self.intake_pressure_bar(speed, load) * BAR                    # Pa
        # the heat that meets the target IMEP (IMEP is linear in boost and heat), never negative
        heat = np.clip((self.target_imep_bar(speed, load) * BAR - p_int * imep_int) / imep_heat, 0.0, None)
        return (p_int[..., None] * shape_int + heat[..., None] * shape_heat) / BAR


def imep_bar(trace_bar: ArrayLike, engine: Engine) -> NDArray:
    """Net indicated mean effective pressure of traces on the topic grid (bar)."""
    p = np.asarray(trace_bar, dtype=float)
    n = p.shape[-1]
    alpha = np.radians(crank_grid_deg(n))
    r, l = engine.crank_radius_m, engine.conrod_length_m
    lam = r / l
    # dV/dalpha per unit area = r (sin a + lam sin 2a / (2 sqrt(1 - lam^2 sin^2 a)))
    dx = r * (np.sin(alpha) + lam * np.sin(2 * alpha) / (2 * np.sqrt(1 - (lam * np.sin(alpha)) ** 2)))
    return np.sum(p * dx, axis=-1) * (4 * math.pi / n) / engine.stroke_m


def make_pressure_model(name: str, engine: Engine) -> PressureModel:
    """'digitised' or 'synthetic'."""
    if name == 'digitised':
        return DigitisedPressure(engine.crankcase_pressure_bar)
    if name == 'synthetic':
        return SyntheticPressure(engine)
    raise ParameterError(f'unknown pressure model {name!r}: expected digitised or synthetic')
