"""Calibration: model parameters fitted to measured order amplitudes (the paper's step, by program).

Mendes et al. (2008) fitted the absolute damping (2.0 Nms/rad) by hand: "running the engine
without TVD and measuring the torsional vibration amplitudes ... the calculated amplitudes
should then be adjusted to the measured ones". Here a weighted nonlinear least-squares fit
(``scipy.optimize.least_squares``) does it, from either

* measured cycles (``fit_cycles``): per cycle the speed, the cylinder pressures and the order
  amplitudes at the encoder's station; the model's prediction of every cycle comes from one
  batched ``Solver`` solve per parameter evaluation; or from speed bins accumulated live
  (``CalibrationAccumulator``), bounded in memory, refitted on demand;
* a table of measured resonance peaks (``fit_peaks``): order, speed, amplitude at the
  measurement station, as the paper publishes them; the model's peak is searched in a speed
  window around each listed resonance (one sweep per evaluation).

Parameters are generic (``parameters``): a name -> how it modifies the configuration. Absolute
values: ``absolute_damping_Nms_per_rad``, ``rubber_loss_factor`` (every ring). Relative to the
configuration (condition monitoring, 1 = as configured): ``<ring>.stiffness_rel``,
``<ring>.loss_factor_rel``, ``<film>.viscosity_rel``.

Residuals. Only (cycle, order) values near a resonance carry information about damping:
those within ``window`` (10 %) of a critical speed of that order (the configuration's modes)
whose measured amplitude is at least ``min_amplitude_deg``. Each residual is
(model - measured) / sigma with sigma = ``floor_deg`` + ``rel`` x measured (defaults 0.004 deg
+ 2 %, the measured channel's accuracy), so large and small resonances both count.

Uncertainty: the fit runs in log(parameter) (positive by construction), and the covariance is
s^2 (J'J)^-1 from the Jacobian at the optimum, s^2 = sum r^2 / (m - p) the residuals' own
scatter (so a model that cannot match the data gets a larger std, not a falsely small one).
Consecutive cycles share errors (a fixed tooth-pitch error at an integer order, model error),
so the residual count overstates the independent information. Two guards: the covariance is
scaled by the (cycle, order) residuals per speed bin of ``bin_rpm`` (10 r/min), as if each bin
were one measurement; and for a fit from cycles it is the cluster-robust (sandwich) covariance
with one cluster per order, whose variances are floored by the binned ones. On simulated run-ups
with fixed pitch errors (test_measurement_calibration) the plain Jacobian std left the truth
3 to 5 std away in some wheels' realisations; the cluster-robust one keeps it within 2.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.config import EngineConfig
from tva_ros.core.errors import TvaError
from tva_ros.core.excitation import N_ORDERS, ORDERS
from tva_ros.core.pipeline import Solver
from tva_ros.core.pressure import DigitisedPressure, PressureModel

ABSOLUTE_DAMPING = 'absolute_damping_Nms_per_rad'
RUBBER_LOSS_FACTOR = 'rubber_loss_factor'


class CalibrationError(TvaError, ValueError):
    """Calibration input that cannot be fitted; the message names the problem."""


# --------------------------------------------------------------------------- parameters

@dataclass(frozen=True)
class Parameter:
    """One fittable quantity: its configured value and how a value modifies a configuration."""
    name: str
    unit: str
    description: str
    initial: float
    lower: float
    upper: float
    apply: Callable[[EngineConfig, float], EngineConfig]
    edit_yaml: Callable[[dict, float], None]       # the same change on a parsed configuration file


def _replace_connections(config: EngineConfig, names: Iterable[str], **change: Callable[[object], float]
                         ) -> EngineConfig:
    """A copy with the named connections' fields set by ``change[field](connection)``."""
    names = set(names)
    conns = tuple(replace(c, **{k: f(c) for k, f in change.items()}) if c.name in names else c
                  for c in config.connections)
    return replace(config, connections=conns)


def _yaml_connections(doc: dict, names: Iterable[str]) -> list[dict]:
    """The named connection entries of a parsed configuration file (unnamed: 'from-to')."""
    names = set(names)
    return [c for c in doc.get('connections', []) if c.get('name', f"{c.get('from')}-{c.get('to')}") in names]


def _set_absolute_damping(doc: dict, v: float) -> None:
    doc['absolute_damping']['damping_Nms_per_rad'] = float(v)


def parameters(config: EngineConfig) -> dict[str, Parameter]:
    """Every parameter this configuration can fit, by name (see the module doc)."""
    out = {ABSOLUTE_DAMPING: Parameter(
        ABSOLUTE_DAMPING, 'Nms/rad', 'absolute damping at each crank throw (piston rings, oil film)',
        config.absolute_damping_Nms_per_rad, 1e-3, 1e3,
        lambda cfg, v: replace(cfg, absolute_damping_Nms_per_rad=float(v)), _set_absolute_damping)}
    rings = config.rubber_elements
    if rings:
        names = [r.name for r in rings]

        def set_loss(doc: dict, v: float, names=names) -> None:
            for c in _yaml_connections(doc, names):
                c['loss_factor'] = float(v)
        out[RUBBER_LOSS_FACTOR] = Parameter(
            RUBBER_LOSS_FACTOR, '-', 'loss factor of every rubber ring of the damper',
            float(np.mean([r.loss_factor for r in rings])), 1e-3, 5.0,
            lambda cfg, v, names=names: _replace_connections(cfg, names, loss_factor=lambda c: float(v)), set_loss)
    for r in rings:
        out[f'{r.name}.stiffness_rel'] = Parameter(
            f'{r.name}.stiffness_rel', '-', f'stiffness of rubber ring {r.name} relative to the configuration',
            1.0, 0.05, 20.0,
            lambda cfg, v, n=r.name, k=r.stiffness_Nm_per_rad: _replace_connections(
                cfg, [n], stiffness_Nm_per_rad=lambda c: k * float(v)),
            lambda doc, v, n=r.name, k=r.stiffness_Nm_per_rad: [
                c.__setitem__('stiffness_Nm_per_rad', k * float(v)) for c in _yaml_connections(doc, [n])])
        out[f'{r.name}.loss_factor_rel'] = Parameter(
            f'{r.name}.loss_factor_rel', '-', f'loss factor of rubber ring {r.name} relative to the configuration',
            1.0, 0.01, 50.0,
            lambda cfg, v, n=r.name, d=r.loss_factor: _replace_connections(
                cfg, [n], loss_factor=lambda c: d * float(v)),
            lambda doc, v, n=r.name, d=r.loss_factor: [
                c.__setitem__('loss_factor', d * float(v)) for c in _yaml_connections(doc, [n])])
    for f in config.viscous_elements:
        # both silicone moduli scale with the clearance factor S (k = G_s S, c = G_v S / omega):
        # a thinner silicone (aged, overheated) is modelled as both moduli falling together
        out[f'{f.name}.viscosity_rel'] = Parameter(
            f'{f.name}.viscosity_rel', '-', f'silicone viscosity of {f.name} relative to new '
            '(scales the film stiffness and damping together)', 1.0, 0.01, 20.0,
            lambda cfg, v, n=f.name, s=f.clearance_factor_m3: _replace_connections(
                cfg, [n], clearance_factor_m3=lambda c: s * float(v)),
            lambda doc, v, n=f.name, s=f.clearance_factor_m3: [
                c.__setitem__('clearance_factor_m3', s * float(v)) for c in _yaml_connections(doc, [n])])
    return out


def apply_parameters(config: EngineConfig, values: Mapping[str, float]) -> EngineConfig:
    """``config`` with every named parameter set (relative ones relative to ``config``)."""
    known = parameters(config)
    for name in values:
        if name not in known:
            raise CalibrationError(f'unknown parameter {name!r} for this configuration '
                                   f'(available: {", ".join(known)})')
    out = config
    for name, v in values.items():
        v = float(v)
        p = known[name]
        if not (math.isfinite(v) and p.lower <= v <= p.upper):
            raise CalibrationError(f'{name} = {v:g} is outside {p.lower:g} .. {p.upper:g} {p.unit}')
        out = p.apply(out, v)
    return out


def calibrated_config_yaml(config_path: str | Path, values: Mapping[str, float]) -> str:
    """The configuration file at ``config_path`` with the fitted values written in, as YAML text.

    Relative parameters are relative to that file's values. The result loads (``load_config``)
    to ``apply_parameters(load_config(config_path), values)``; comments are not kept.
    """
    import yaml

    from tva_ros.core.config import (
        VARIANTS,
        ConfigError,
        load_config,
        read_yaml,
        shipped_config_path,
    )
    path = shipped_config_path(str(config_path)) if str(config_path) in VARIANTS else Path(config_path)
    config = load_config(config_path)
    apply_parameters(config, values)                       # names and bounds checked
    doc = read_yaml(path, ConfigError)
    known = parameters(config)
    for name, v in values.items():
        known[name].edit_yaml(doc, float(v))
    header = '# calibrated by tva_ros: ' + ', '.join(f'{n} = {float(v):.6g}' for n, v in values.items()) + \
        f'\n# from {path}\n'
    return header + yaml.safe_dump(doc, sort_keys=False)


def _resolve(config: EngineConfig, names: Sequence[str]) -> list[Parameter]:
    if isinstance(names, str):
        names = [names]
    if not names:
        raise CalibrationError('no parameter to fit')
    known = parameters(config)
    bad = [n for n in names if n not in known]
    if bad:
        raise CalibrationError(f'unknown parameter(s) {", ".join(map(repr, bad))} for this configuration '
                               f'(available: {", ".join(known)})')
    if len(set(names)) != len(names):
        raise CalibrationError(f'parameter listed twice: {list(names)}')
    return [known[n] for n in names]


# --------------------------------------------------------------------------- result

@dataclass(frozen=True)
class Calibration:
    """A fitted parameter set: values, standard deviations, fit quality and the calibrated configuration."""
    names: tuple[str, ...]
    units: tuple[str, ...]
    initial: NDArray
    value: NDArray
    std: NDArray
    covariance: NDArray
    rms_residual_deg: float          # rms of model - measured over the residuals used
    rms_weighted: float              # rms of the weighted residuals (about 1 when the noise model fits)
    n_residuals: int
    n_cycles_used: int               # cycles (or bins, or peaks) that carry at least one residual
    n_independent: float             # the residual count the covariance is scaled to (bins x orders)
    success: bool
    message: str
    config: EngineConfig = field(repr=False)

    def __getitem__(self, name: str) -> tuple[float, float]:
        """(value, std) of a parameter."""
        i = self.names.index(name)
        return float(self.value[i]), float(self.std[i])

    def as_dict(self) -> dict:
        """Plain data for YAML: each parameter {value, std, initial, unit}, then the fit quality."""
        out: dict = {n: {'value': float(v), 'std': float(s), 'initial': float(i), 'unit': u}
                     for n, u, i, v, s in zip(self.names, self.units, self.initial, self.value, self.std)}
        out['fit'] = {'rms_residual_deg': self.rms_residual_deg, 'rms_weighted': self.rms_weighted,
                      'residuals': self.n_residuals, 'cycles_used': self.n_cycles_used,
                      'independent_residuals': self.n_independent, 'converged': self.success,
                      'message': self.message}
        return out

    def summary(self) -> str:
        lines = [f'{n} = {v:.4g} +- {s:.2g} {u} (configured {i:.4g})'
                 for n, u, i, v, s in zip(self.names, self.units, self.initial, self.value, self.std)]
        lines.append(f'rms residual {self.rms_residual_deg:.4f} deg over {self.n_residuals} order values '
                     f'of {self.n_cycles_used} cycles/bins/peaks ({"converged" if self.success else self.message})')
        return '\n'.join(lines)


@dataclass(frozen=True)
class Weights:
    """Residual selection and weighting (module doc)."""
    window: float = 0.10              # fraction of the critical speed either side
    min_amplitude_deg: float = 0.01   # measured amplitude needed for a value to count
    floor_deg: float = 0.004          # sigma = floor + rel x measured
    rel: float = 0.02
    bin_rpm: float = 10.0             # speed bin of one independent measurement (covariance scaling)


def _least_squares(params: list[Parameter], residual_fn: Callable[[EngineConfig], tuple[NDArray, NDArray]],
                   base: EngineConfig, n_independent: float, n_used: int, prior_floor: bool = False,
                   groups: NDArray | None = None) -> Calibration:
    """Fit in log(parameter); ``residual_fn(config)`` -> (weighted residuals, residuals in deg).

    ``prior_floor``: the variance factor is at least 1, the a-priori sigma (few data: a peak table).
    """
    x0 = np.log([p.initial for p in params])
    lo = np.log([p.lower for p in params])
    hi = np.log([p.upper for p in params])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)

    def config_of(x: NDArray) -> EngineConfig:
        cfg = base
        for p, v in zip(params, np.exp(x)):
            cfg = p.apply(cfg, float(v))
        return cfg

    def fun(x: NDArray) -> NDArray:
        return residual_fn(config_of(x))[0]

    res = scipy.optimize.least_squares(fun, x0, bounds=(lo, hi), jac='3-point', diff_step=1e-4,
                                       x_scale=1.0, xtol=1e-10, ftol=1e-12, gtol=1e-12)
    r_w, r_deg = residual_fn(config_of(res.x))
    m, n_par = r_w.size, len(params)
    dof = max(m - n_par, 1)
    s2 = float(r_w @ r_w) / dof if m > n_par else 1.0
    if prior_floor:
        s2 = max(s2, 1.0)
    jtj = res.jac.T @ res.jac
    try:
        cov_log = np.linalg.inv(jtj) * s2
    except np.linalg.LinAlgError:
        cov_log = np.full((n_par, n_par), np.inf)
    # residuals per independent measurement: the information is that of n_independent values
    cov_log = cov_log * max(m / max(n_independent, 1.0), 1.0)
    if groups is not None:
        # cluster-robust (sandwich) covariance, one cluster per order: an error shared by all
        # values of an order (tooth-pitch floor, model error) counts once, not once per value.
        # Each variance is at least the binned one above (few clusters make the sandwich noisy).
        ids = np.unique(groups, return_inverse=True)[1]
        n_g = int(ids.max()) + 1
        score = np.zeros((n_g, n_par))
        np.add.at(score, ids, res.jac * r_w[:, None])
        try:
            bread = np.linalg.inv(jtj)
        except np.linalg.LinAlgError:
            bread = None
        if bread is not None and n_g > 1:
            sandwich = bread @ (score.T @ score) @ bread * (n_g / (n_g - 1))
            d_s, d_c = np.diag(sandwich), np.diag(cov_log)
            scale = np.sqrt(np.maximum(1.0, np.divide(d_c, d_s, out=np.full(n_par, np.inf), where=d_s > 0)))
            if np.all(np.isfinite(scale)):
                cov_log = sandwich * np.outer(scale, scale)
    value = np.exp(res.x)
    cov = cov_log * np.outer(value, value)                        # delta method
    return Calibration(tuple(p.name for p in params), tuple(p.unit for p in params),
                       np.array([p.initial for p in params]), value, np.sqrt(np.diag(cov)), cov,
                       float(np.sqrt(np.mean(r_deg ** 2))), float(np.sqrt(np.mean(r_w ** 2))), m, n_used,
                       float(min(n_independent, m)), bool(res.success), str(res.message), config_of(res.x))


# --------------------------------------------------------------------------- fit from cycles

def _check_cycles(config: EngineConfig, speed: NDArray, pressure: NDArray, amplitude: NDArray) -> None:
    n = speed.shape[0] if speed.ndim == 1 else -1
    if speed.ndim != 1 or n == 0:
        raise CalibrationError(f'speeds must be a non-empty 1-D array, got shape {speed.shape}')
    if pressure.ndim != 3 or pressure.shape[0] != n or pressure.shape[1] != config.engine.cylinders:
        raise CalibrationError(f'pressure must be (cycles, {config.engine.cylinders} cylinders, samples) for '
                               f'{n} cycles, got {pressure.shape}')
    if amplitude.shape != (n, N_ORDERS):
        raise CalibrationError(f'measured amplitudes must be (cycles, {N_ORDERS} orders) for {n} cycles, '
                               f'got {amplitude.shape}')
    if not np.all(np.isfinite(amplitude)) or np.any(amplitude < 0):
        raise CalibrationError('measured amplitudes must be finite and not negative')


def _selection(solver: Solver, speed: NDArray, amplitude: NDArray, weights: Weights,
               orders: Sequence[float] | None) -> NDArray:
    """(cycles, 24) mask of the order values near a resonance of that order (module doc)."""
    mask = np.zeros(amplitude.shape, dtype=bool)
    use_order = np.ones(N_ORDERS, dtype=bool) if orders is None else np.isin(ORDERS, np.asarray(orders, float))
    for cs in solver.model.critical_speeds(ORDERS, solver.modes, (0.0, math.inf)):
        j = int(round(cs.order * 2)) - 1
        if use_order[j]:
            mask[:, j] |= np.abs(speed - cs.speed_rpm) <= weights.window * cs.speed_rpm
    return mask & (amplitude >= weights.min_amplitude_deg)


def fit_cycles(config: EngineConfig, speed_rpm: ArrayLike, pressure_bar: ArrayLike, amplitude_deg: ArrayLike,
               fit: Sequence[str] = (ABSOLUTE_DAMPING,), *, station: str | None = None,
               weights: Weights = Weights(), orders: Sequence[float] | None = None) -> Calibration:
    """Fit ``fit`` (parameter names) to measured order amplitudes of cycles.

    ``speed_rpm`` (B,), ``pressure_bar`` (B, cylinders, N) absolute, ``amplitude_deg`` (B, 24)
    measured at ``station`` (default the configuration's measurement station). Each parameter
    evaluation is one ``Solver.solve`` of the cycles that carry a residual.
    """
    speed = np.asarray(speed_rpm, dtype=float)
    pressure = np.asarray(pressure_bar, dtype=float)
    amplitude = np.asarray(amplitude_deg, dtype=float)
    _check_cycles(config, speed, pressure, amplitude)
    params = _resolve(config, fit)
    station = station or config.measurement_station
    if station not in config.station_names:
        raise CalibrationError(f'unknown station {station!r} (stations: {", ".join(config.station_names)})')
    j_station = config.index(station)
    solver = Solver(config)
    solver.validate(speed, pressure)
    mask = _selection(solver, speed, amplitude, weights, orders)
    used = mask.any(axis=1)
    if mask.sum() < len(params) + 1:
        raise CalibrationError(f'only {int(mask.sum())} measured order value(s) lie near a resonance (within '
                               f'{weights.window:.0%} of a critical speed, at least '
                               f'{weights.min_amplitude_deg:g} deg): '
                               f'{len(params)} parameter(s) cannot be fitted; run through a resonance')
    speed_u, pressure_u, mask_u = speed[used], pressure[used], mask[used]
    measured = amplitude[used][mask_u]
    sigma = weights.floor_deg + weights.rel * measured
    bins = np.floor(speed_u / weights.bin_rpm)
    n_independent = float(sum(len(np.unique(bins[mask_u[:, j]])) for j in range(N_ORDERS)))

    # the parameters change the shaft's damping and stiffness, not its excitation: transformed once
    # (a refit 0.28 -> 0.09 s, the same residuals to the last bit: test_measurement_calibration)
    excitation = solver.excite(speed_u, pressure_u)

    def residual_fn(cfg: EngineConfig) -> tuple[NDArray, NDArray]:
        theta = Solver(cfg).response(excitation)
        model = np.degrees(np.abs(theta[:, :, j_station]))[mask_u]
        return (model - measured) / sigma, model - measured

    groups = np.broadcast_to(np.arange(N_ORDERS), mask_u.shape)[mask_u]
    return _least_squares(params, residual_fn, config, n_independent, int(used.sum()), groups=groups)


class CalibrationAccumulator:
    """Cycles accumulated in speed bins (bounded memory), refitted on demand: the live calibration.

    Each bin keeps the count and the sums of speed, cylinder pressure and measured amplitudes;
    a fit uses the bin means as cycles (each bin counts once: the calibration is about the
    shape over speed, not about how long the engine ran at one speed). Memory: bins x
    cylinders x samples floats, fixed by the configuration's speed range and ``bin_rpm``.
    """

    def __init__(self, config: EngineConfig, bin_rpm: float = 10.0,
                 speed_range_rpm: tuple[float, float] | None = None):
        if not (bin_rpm > 0 and math.isfinite(bin_rpm)):
            raise CalibrationError(f'bin_rpm must be positive, got {bin_rpm}')
        self.config = config
        self.bin_rpm = float(bin_rpm)
        lo, hi = speed_range_rpm or (config.engine.speed_min_rpm, config.engine.speed_max_rpm)
        self.lo = float(lo)
        self.n_bins = int(math.ceil((hi - lo) / bin_rpm)) + 1
        self.count = np.zeros(self.n_bins, dtype=np.int64)
        self.speed_sum = np.zeros(self.n_bins)
        self.amplitude_sum = np.zeros((self.n_bins, N_ORDERS))
        self.pressure_sum: NDArray | None = None
        self.rejected = 0                      # cycles outside the speed range

    @property
    def n_cycles(self) -> int:
        return int(self.count.sum())

    def add(self, speed_rpm: ArrayLike, pressure_bar: ArrayLike, amplitude_deg: ArrayLike) -> None:
        """One cycle (scalar, (cyl, N), (24,)) or a batch ((B,), (B, cyl, N), (B, 24))."""
        speed = np.atleast_1d(np.asarray(speed_rpm, dtype=float))
        pressure = np.asarray(pressure_bar, dtype=float)
        amplitude = np.asarray(amplitude_deg, dtype=float)
        if pressure.ndim == 2:
            pressure, amplitude = pressure[None], amplitude[None]
        _check_cycles(self.config, speed, pressure, amplitude)
        if not np.all(np.isfinite(speed)) or not np.all(np.isfinite(pressure)):
            raise CalibrationError('speed and pressure must be finite')
        if self.pressure_sum is None:
            self.pressure_sum = np.zeros((self.n_bins,) + pressure.shape[1:])
        elif pressure.shape[1:] != self.pressure_sum.shape[1:]:
            raise CalibrationError(f'pressure has {pressure.shape[2]} samples per cycle, the accumulated cycles '
                                   f'{self.pressure_sum.shape[2]}')
        idx = np.floor((speed - self.lo) / self.bin_rpm).astype(int)
        ok = (idx >= 0) & (idx < self.n_bins)
        self.rejected += int((~ok).sum())
        idx = idx[ok]
        np.add.at(self.count, idx, 1)
        np.add.at(self.speed_sum, idx, speed[ok])
        np.add.at(self.amplitude_sum, idx, amplitude[ok])
        np.add.at(self.pressure_sum, idx, pressure[ok])

    def binned(self) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """(speed (K,), pressure (K, cyl, N), amplitude (K, 24), count (K,)) of the K occupied bins."""
        occ = self.count > 0
        n = self.count[occ].astype(float)
        if self.pressure_sum is None or not occ.any():
            raise CalibrationError('no cycle accumulated yet')
        return (self.speed_sum[occ] / n, self.pressure_sum[occ] / n[:, None, None],
                self.amplitude_sum[occ] / n[:, None], self.count[occ])

    def fit(self, fit: Sequence[str] = (ABSOLUTE_DAMPING,), **kwargs) -> Calibration:
        """``fit_cycles`` on the bin means."""
        speed, pressure, amplitude, _ = self.binned()
        return fit_cycles(self.config, speed, pressure, amplitude, fit, **kwargs)


# --------------------------------------------------------------------------- fit from peaks

@dataclass(frozen=True)
class Peak:
    """A measured resonance maximum: order, the speed it occurs near, zero-to-peak amplitude."""
    order: float
    speed_rpm: float
    amplitude_deg: float
    label: str = ''


def read_peaks(path: str | Path) -> list[Peak]:
    """A CSV with a header ``order,speed_rpm,amplitude_deg`` (optional ``label``); '#' lines are comments."""
    path = Path(path)
    try:
        lines = [ln for ln in path.read_text(encoding='utf-8').splitlines() if ln.strip() and not ln.startswith('#')]
    except OSError as exc:
        raise CalibrationError(f'{path}: cannot read: {exc.strerror or exc}') from None
    rows = list(csv.DictReader(lines))
    need = {'order', 'speed_rpm', 'amplitude_deg'}
    if not rows or not need <= set(rows[0]):
        raise CalibrationError(f'{path}: expected a header with {", ".join(sorted(need))}')
    out = []
    for i, r in enumerate(rows, start=2):
        try:
            out.append(Peak(float(r['order']), float(r['speed_rpm']), float(r['amplitude_deg']), r.get('label') or ''))
        except (TypeError, ValueError):
            raise CalibrationError(f'{path}: row {i}: order, speed_rpm and amplitude_deg must be numbers') from None
    return out


def model_peaks(solver: Solver, peaks: Sequence[Peak], pressure: PressureModel, *, load: float = 1.0,
                window: float = 0.10, step_rpm: float = 2.0, station: str | None = None,
                n_samples: int = 720) -> tuple[NDArray, NDArray]:
    """The model's maximum amplitude (deg) of each peak's order within +-``window`` of its speed,
    and where (r/min): one sweep over the union of the windows, parabolic refinement."""
    cfg = solver.config
    j = cfg.index(station or cfg.measurement_station)
    grids = [np.arange(p.speed_rpm * (1 - window), p.speed_rpm * (1 + window) + step_rpm, step_rpm) for p in peaks]
    speeds = np.concatenate(grids)
    amp = np.degrees(np.abs(solver.sweep(speeds, pressure, load, n_samples).theta[:, :, j]))
    out, where = np.empty(len(peaks)), np.empty(len(peaks))
    start = 0
    for i, (p, g) in enumerate(zip(peaks, grids)):
        a = amp[start:start + g.size, int(round(p.order * 2)) - 1]
        start += g.size
        k = int(np.argmax(a))
        if 0 < k < a.size - 1:
            ym, y0, yp = a[k - 1], a[k], a[k + 1]
            curv = ym - 2 * y0 + yp
            shift = 0.5 * (ym - yp) / curv if curv < 0 else 0.0
            out[i], where[i] = y0 - 0.25 * (ym - yp) * shift, g[k] + shift * step_rpm
        else:
            out[i], where[i] = a[k], g[k]
    return out, where


def fit_peaks(config: EngineConfig, peaks: Sequence[Peak], fit: Sequence[str] = (ABSOLUTE_DAMPING,), *,
              pressure: PressureModel | None = None, load: float = 1.0, window: float = 0.10,
              step_rpm: float = 2.0, floor_deg: float = 0.01, rel: float = 0.05,
              station: str | None = None) -> Calibration:
    """Fit ``fit`` to a table of measured resonance peaks (``Peak``), e.g. the paper's no-damper table.

    The model's peak is the maximum of that order within +-``window`` of the listed speed, at
    ``load`` with ``pressure`` (default the paper's digitised curve). sigma = ``floor_deg`` +
    ``rel`` x measured: the reading of a published figure (0.01 deg + 5 %).
    """
    peaks = list(peaks)
    if not peaks:
        raise CalibrationError('no resonance peak given')
    for p in peaks:
        if not (p.order in ORDERS and p.speed_rpm > 0 and p.amplitude_deg > 0):
            raise CalibrationError(f'peak {p}: order must be one of 0.5 .. 12, speed and amplitude positive')
    params = _resolve(config, fit)
    if len(peaks) < len(params):
        raise CalibrationError(f'{len(peaks)} peak(s) cannot fit {len(params)} parameter(s)')
    pressure = pressure or DigitisedPressure(config.engine.crankcase_pressure_bar)
    measured = np.array([p.amplitude_deg for p in peaks])
    sigma = floor_deg + rel * measured

    def residual_fn(cfg: EngineConfig) -> tuple[NDArray, NDArray]:
        model, _ = model_peaks(Solver(cfg), peaks, pressure, load=load, window=window, step_rpm=step_rpm,
                               station=station)
        return (model - measured) / sigma, model - measured

    return _least_squares(params, residual_fn, config, float(len(peaks)), len(peaks), prior_floor=True)
