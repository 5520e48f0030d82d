"""``tva calibrate-wheel BAG [BAG ...] --config C --out wheel.yaml``: learn an encoder wheel's
tooth-pitch errors from a calibration run (issue 11).

Each bag is read and paired exactly as ``tva analyze`` does (``apps.analyze.analyze``: the
same pairing, plausibility limits and speed rate as the live solver node). For every cycle with
a usable encoder cycle, the deviation of each edge from the mean rotation is averaged per edge
after subtracting the model's predicted vibration of that cycle at the encoder's station
(``measurement.wheel.learn_wheel``). That is sound on a low-vibration run (motored, or low
speed far from resonances): what the model gets wrong enters the file times the small
vibration. The verb prints what it learned and how far the run is from that ideal: the largest
model vibration at an integer order, and how much the model's integer orders move when the
least known parameter, the absolute damping, is taken 1.5 x larger or smaller (large near a
resonance, small far from one); a warning when that is not small against the pitch errors.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Sequence

import numpy as np

from tva_ros.bags import BagError
from tva_ros.core.config import EngineConfig
from tva_ros.core.excitation import ORDERS
from tva_ros.core.pipeline import Solver
from tva_ros.measurement.channel import EncoderSpec, default_encoders
from tva_ros.measurement.encoder import rates_across_gaps
from tva_ros.measurement.wheel import WheelCalibration, WheelFileError, learn_wheel

#: the absolute damping is taken this factor larger and smaller for the model's sensitivity
DAMPING_FACTOR = 1.5


def calibration_cycles(bag: Path, config: EngineConfig, spec: EncoderSpec):
    """(angles (B, E), times (B, E), rates (B,), model phasors (B, 24), pressures (B, cyl, N), speeds (B,))
    of the usable encoder cycles of one bag."""
    from tva_ros.apps.analyze import analyze
    a = analyze(Path(bag), config, encoders=[spec], keep_pressure=True)
    m = a.measured
    if m is None or not m.present[:, 0].any():
        raise BagError(f'{bag}: no usable encoder cycle on {spec.topic}: nothing to learn the wheel from')
    idx = np.array([b for b, e in enumerate(a.inputs.encoders) if spec.topic in e], dtype=int)
    cycles = [a.inputs.encoders[b][spec.topic] for b in idx]
    usable = m.present[idx, 0]
    # the rates the measured channel analysed these cycles with (the same rule)
    rates = rates_across_gaps(idx, [c.duration_s for c in cycles], usable, a.inputs.gaps)
    keep = np.flatnonzero(usable)
    sizes = {cycles[k].time_s.size for k in keep}
    if len(sizes) > 1:
        raise WheelFileError(f'{bag}: {spec.topic} has cycles of {sorted(s - 1 for s in sizes)} edges: one wheel '
                             f'per calibration (a damaged message?)')
    j = config.index(spec.station)
    b = idx[keep]
    return (np.stack([cycles[k].nominal_angle_deg for k in keep]), np.stack([cycles[k].time_s for k in keep]),
            rates[keep], a.results.theta[b, :, j], np.stack([a.inputs.pressure_bar[i] for i in b]),
            a.results.speed_rpm[b])


def damping_sensitivity_deg(config: EngineConfig, station: str, speed_rpm: np.ndarray, pressure_bar: np.ndarray
                            ) -> float:
    """Half the largest change of the model's integer orders at ``station`` between the absolute
    damping x 1.5 and / 1.5 over the cycles (deg): what a model error of that size would put
    into the wheel file."""
    from tva_ros.measurement.calibration import ABSOLUTE_DAMPING, apply_parameters
    d = config.absolute_damping_Nms_per_rad
    j = config.index(station)
    x = [Solver(apply_parameters(config, {ABSOLUTE_DAMPING: d * f})).solve(speed_rpm, pressure_bar).theta[:, :, j]
         for f in (DAMPING_FACTOR, 1.0 / DAMPING_FACTOR)]
    integer = np.isclose(np.asarray(ORDERS) % 1.0, 0.0)
    return float(np.degrees(np.abs(x[0] - x[1])[:, integer]).max() / 2.0)


def calibrate_wheel(bags: Sequence[Path], config: EngineConfig, spec: EncoderSpec | None = None,
                    config_name: str = '') -> WheelCalibration:
    """The wheel calibration learned from every usable encoder cycle of ``bags``, with the model's
    damping sensitivity at integer orders over those cycles (``model_sensitivity_deg``)."""
    if not bags:
        raise WheelFileError('no calibration bag given')
    spec = spec or default_encoders(config)[0]
    parts = [calibration_cycles(Path(b), config, spec) for b in bags]
    sizes = {p[0].shape[1] for p in parts}
    if len(sizes) > 1:
        raise WheelFileError(f'the bags have encoder cycles of {sorted(s - 1 for s in sizes)} edges: one wheel per '
                             f'calibration')
    angles, times, rates, model, speed = (np.concatenate([p[i] for p in parts]) for i in (0, 1, 2, 3, 5))
    cal = learn_wheel(angles, times, rates, model, encoder_topic=spec.topic, station=spec.station,
                      bags=[str(b) for b in bags], config=config_name or str(config.source))
    if len({p[4].shape[-1] for p in parts}) == 1:
        sens = damping_sensitivity_deg(config, spec.station, speed, np.concatenate([p[4] for p in parts]))
    else:                          # pressure grids differ between bags: per bag, the largest
        sens = max(damping_sensitivity_deg(config, spec.station, p[5], p[4]) for p in parts)
    return replace(cal, model_sensitivity_deg=sens)
