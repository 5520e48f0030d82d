"""``tva calibrate``: the model's parameters fitted to measured order amplitudes (the paper's step).

From bags (``tva calibrate BAG [BAG ...] --config CONFIG --out DIR``): every bag is read and
paired as ``tva analyze`` does (the same pairing rule and measured channel), the measured
orders at the first encoder's station of all bags are pooled, and one fit
(``measurement.calibration.fit_cycles``) gives one estimate from all of them. From a table
of measured resonance peaks (``--peaks FILE``): ``measurement.calibration.fit_peaks``.
The damper's condition (``condition.health.assess_damper``) is judged on the fitted damper
parameters. Writes ``DIR/calibration.yaml`` and, on request, a calibrated configuration.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from tva_ros.bags import BagError
from tva_ros.core.config import EngineConfig
from tva_ros.measurement.calibration import ABSOLUTE_DAMPING, Calibration, fit_cycles, fit_peaks, read_peaks
from tva_ros.measurement.channel import calibration_parameters, health_estimates


@dataclass
class CalibrationRun:
    calibration: Calibration
    conditions: list                   # condition.health.DamperCondition of the fitted damper parameters
    sources: list[str]                 # bags (cycles each) or the peak table
    station: str

    def as_dict(self, config: EngineConfig, config_arg: str) -> dict:
        cal = self.calibration
        doc: dict = {'configuration': config_arg, 'station': self.station, 'sources': self.sources}
        fitted = cal.as_dict()
        if ABSOLUTE_DAMPING not in fitted:            # always stated: held at the configured value
            doc[ABSOLUTE_DAMPING] = {'value': float(config.absolute_damping_Nms_per_rad), 'std': None,
                                     'fitted': False, 'unit': 'Nms/rad'}
        doc.update(fitted)
        doc['damper_condition'] = [{'element': c.element, 'quantity': c.quantity, 'value': c.value, 'std': c.std,
                                    'verdict': c.verdict, 'text': c.text} for c in self.conditions]
        return doc

    def summary(self) -> str:
        lines = [f'calibration at the {self.station} from {", ".join(self.sources)}', self.calibration.summary()]
        lines += [f'damper: {c.text}' for c in self.conditions]
        return '\n'.join(lines)


def _conditions(cal: Calibration) -> list:
    from tva_ros.condition.health import assess_damper
    return assess_damper(health_estimates(cal))


def calibrate_bags(bags: Sequence[Path], config: EngineConfig, fit: Sequence[str] | None = None,
                   encoders: list | None = None, pitch: dict | None = None) -> CalibrationRun:
    """One fit from the measured cycles of every bag (``fit`` None: ``calibration_parameters`` 'auto')."""
    from tva_ros.apps.analyze import analyze
    from tva_ros.measurement.channel import CalibrationSettings
    names = list(fit) if fit else calibration_parameters(config)
    speeds, pressures, amps, sources = [], [], [], []
    station = None
    for bag in bags:
        # the live calibration's progression (the alarms' refits) is not needed here: the fit is below
        a = analyze(Path(bag), config, encoders=encoders, keep_pressure=True, pitch=pitch,
                    calibration=CalibrationSettings(parameters=''))
        m = a.measured
        if m is None or not m.present[:, 0].any():
            raise BagError(f'{bag}: no usable encoder cycle (topic {", ".join(s.topic for s in (encoders or [])) or "/engine/crank_encoder"}): '
                           'nothing to calibrate from')
        if station is not None and m.stations[0] != station:
            raise BagError(f'{bag}: encoder at the {m.stations[0]}, the other bags at the {station}')
        station = m.stations[0]
        have = m.present[:, 0]
        speeds.append(a.results.speed_rpm[have])
        # every paired cycle is solved, in input order: inputs.pressure_bar[i] is result i
        pressures.append(np.stack([a.inputs.pressure_bar[k] for k in np.flatnonzero(have)]))
        amps.append(m.amplitude_deg[have, 0])
        sources.append(f'{bag} ({int(have.sum())} cycles)')
    sizes = {p.shape[2] for p in pressures}
    if len(sizes) > 1:
        raise BagError(f'the bags have pressure traces of {sorted(sizes)} samples per cycle: calibrate them separately')
    cal = fit_cycles(config, np.concatenate(speeds), np.concatenate(pressures), np.concatenate(amps), names,
                     station=station)
    return CalibrationRun(cal, _conditions(cal), sources, station)


def calibrate_peaks(path: Path, config: EngineConfig, fit: Sequence[str] | None = None,
                    orders: Sequence[float] | None = None) -> CalibrationRun:
    """The fit to a peak table (default: the absolute damping alone, as the paper); ``orders``:
    only the peaks of these orders (e.g. 6: the main resonance, where the excitation is best known)."""
    from tva_ros.measurement.calibration import CalibrationError
    peaks = read_peaks(path)
    if orders:
        peaks = [p for p in peaks if p.order in set(map(float, orders))]
        if not peaks:
            raise CalibrationError(f'{path}: no peak of order(s) {", ".join(map(str, orders))}')
    cal = fit_peaks(config, peaks, list(fit) if fit else [ABSOLUTE_DAMPING])
    label = str(path) + (f' (orders {", ".join(f"{float(k):g}" for k in orders)})' if orders else '')
    return CalibrationRun(cal, _conditions(cal), [label], config.measurement_station)


def write_calibration(run: CalibrationRun, config: EngineConfig, config_arg: str, out_dir: Path | None,
                      write_config: Path | None = None) -> list[Path]:
    import yaml

    from tva_ros.measurement.calibration import calibrated_config_yaml
    written = []
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / 'calibration.yaml'
        path.write_text(yaml.safe_dump(run.as_dict(config, config_arg), sort_keys=False))
        written.append(path)
    if write_config is not None:
        values = dict(zip(run.calibration.names, map(float, run.calibration.value)))
        write_config.write_text(calibrated_config_yaml(config_arg, values))
        written.append(write_config)
    return written
