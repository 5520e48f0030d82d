"""Synthetic cycle-by-cycle perturbations of the cylinder pressure (pure numpy, no ROS).

Seeded ``numpy.random.Generator`` draws, all acting on the pressure above the crankcase
pressure p0, ``p = p0 + s (p_model - p0)``:

* :func:`cylinder_variation`: fixed per-cylinder scale factors (cylinder-to-cylinder spread),
  mean exactly 1 and every factor within +- spread;
* :func:`cycle_variation`: per cycle and cylinder, gaussian, standard deviation in percent;
* :func:`measurement_noise`: gaussian noise in bar added to every sample;
* :func:`misfire_mask` / :func:`motored_model`: a misfiring cylinder's trace is replaced by
  its motored curve. Choice made here, for both pressure models: the synthetic cycle's closed
  part with zero heat release (isentropic compression and expansion of the charge) and the same
  gas exchange, with the intake (boost) pressure of the current operating point, because the
  turbocharger is still driven by the firing cylinders. (``SyntheticPressure`` at load 0 would
  still burn fuel to overcome the gear-train torque, so it is not a motored curve.)

:class:`Perturbation` holds the settings; :class:`tva_ros.sim.cycle_pressure.CyclePressure`
applies them to every cycle.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.config import Engine
from tva_ros.core.errors import ParameterError
from tva_ros.core.pressure import SyntheticCycle, SyntheticPressure


def cylinder_variation(n_cylinders: int, spread_pct: float, rng: np.random.Generator) -> NDArray:
    """Fixed per-cylinder scale factors: mean exactly 1, each within 1 +- spread_pct / 100.

    Drawn uniformly, the mean removed, then shrunk if needed to stay within the spread.
    """
    if spread_pct < 0:
        raise ParameterError(f'spread_pct must not be negative, got {spread_pct}')
    spread = spread_pct / 100.0
    if spread == 0.0 or n_cylinders < 2:
        return np.ones(n_cylinders)
    dev = rng.uniform(-spread, spread, n_cylinders)
    dev -= dev.mean()
    peak = np.abs(dev).max()
    if peak > spread:
        dev *= spread / peak
    return 1.0 + dev


def cycle_variation(n_cylinders: int, std_pct: float, rng: np.random.Generator) -> NDArray:
    """Per-cycle scale factors, one per cylinder: gaussian around 1, std ``std_pct`` % (>= 0)."""
    if std_pct <= 0.0:
        return np.ones(n_cylinders)
    return np.maximum(1.0 + (std_pct / 100.0) * rng.standard_normal(n_cylinders), 0.0)


def measurement_noise(shape: tuple[int, ...], sigma_bar: float, rng: np.random.Generator) -> NDArray:
    """Gaussian measurement noise (bar), standard deviation ``sigma_bar``."""
    if sigma_bar <= 0.0:
        return np.zeros(shape)
    return sigma_bar * rng.standard_normal(shape)


def misfire_mask(n_cylinders: int, cylinder: int, probability: float, rng: np.random.Generator) -> NDArray:
    """Boolean (n_cyl,) mask of misfiring cylinders this cycle: ``cylinder`` (1-based, 0 = none)
    misfires with ``probability`` (>= 1: always, no random draw)."""
    mask = np.zeros(n_cylinders, dtype=bool)
    if cylinder <= 0 or probability <= 0.0:
        return mask
    if cylinder > n_cylinders:
        raise ParameterError(f'misfire cylinder {cylinder} does not exist (engine has {n_cylinders})')
    mask[cylinder - 1] = True if probability >= 1.0 else bool(rng.random() < probability)
    return mask


def scale_above(trace_bar: NDArray, scale: NDArray, p0_bar: float) -> NDArray:
    """Rows p0 + scale_i (trace - p0): (N,) trace and (n_cyl,) scales -> (n_cyl, N)."""
    return p0_bar + (np.asarray(trace_bar)[None, :] - p0_bar) * np.asarray(scale)[:, None]


def motored_model(engine: Engine):
    """A pressure model whose ``traces_bar`` is the motored curve (no heat release) at the boost
    of the given operating point (see the module docstring)."""
    # A target IMEP far below the motored IMEP makes SyntheticPressure clip the heat to zero.
    return SyntheticPressure(engine, replace(SyntheticCycle(), friction_mep_bar=-1.0e4))


def motored_traces_bar(engine: Engine, speed_rpm, load=1.0, n_samples: int = 720) -> NDArray:
    """Motored (compression-only) trace(s), bar abs, on the topic grid: a misfiring cylinder."""
    return motored_model(engine).traces_bar(speed_rpm, load, n_samples)


@dataclass(frozen=True)
class Perturbation:
    """Settings of the perturbations applied to every cycle (all off by default)."""
    cylinder_variation_pct: float = 0.0   # fixed spread between cylinders (+-)
    cycle_variation_pct: float = 0.0      # cycle-to-cycle std
    noise_bar: float = 0.0                # measurement noise std
    misfire_cylinder: int = 0             # 1-based; 0 = none
    misfire_probability: float = 1.0      # per cycle; 1 = always
