"""The wheel calibration file: a toothed wheel's (or zebra tape's) learned tooth-pitch errors.

Fixed pitch errors (about 0.01 deg rms on a machined wheel) land on the integer orders, about
2 sigma / sqrt(teeth) each (0.0026 deg on a 60-2 wheel), where one run cannot tell them from
the engine's own vibration (``measurement.encoder.PitchCompensation``). They are learned once,
from a calibration run (``learn_wheel``; ``tva calibrate-wheel``), kept in this file, and
applied by ``MeasuredChannel`` to every cycle of that wheel, live (solver parameter
``encoder_pitch_files``) and offline (``tva analyze --pitch-file``).

The file (YAML, ``kind: tva_ros wheel calibration``, ``version: 1``) says which wheel it was
learned on (edges per revolution, encoder topic, station), how (cycles averaged, source bags,
speed range, configuration whose model vibration was subtracted, the largest such vibration at
an integer order) and, per edge, ``angle_mod360_deg`` (nominal angle modulo 360),
``error_deg`` (true angle - nominal, zero mean) and ``std_error_deg`` (standard error of the
mean). ``load_wheel_calibration`` refuses a file of another kind, a missing key, a NaN, a
table that contradicts its own edge count; ``PitchCompensation.wheel_problem`` refuses it
against a wheel it was not learned on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.errors import TvaError
from tva_ros.core.excitation import ORDERS
from tva_ros.measurement.encoder import PITCH_KEY_DEG, PitchCompensation

KIND = 'tva_ros wheel calibration'
VERSION = 1
#: warn when the model's integer orders at the calibration run move by more than this fraction
#: of the rms pitch error under a plausible model error (``model_sensitivity_deg``)
SENSITIVITY_WARN_FRACTION = 0.5


class WheelFileError(TvaError, ValueError):
    """A wheel calibration file that cannot be used (or learned); the message names the problem."""


@dataclass(frozen=True)
class WheelCalibration:
    """A wheel's learned pitch errors (``pitch``) and where they were learned."""
    pitch: PitchCompensation
    encoder_topic: str = ''
    station: str = ''
    bags: tuple[str, ...] = ()
    speed_min_rpm: float = math.nan
    speed_max_rpm: float = math.nan
    config: str = ''
    max_model_vibration_deg: float = math.nan     # largest model amplitude at an integer order in the run
    model_sensitivity_deg: float = math.nan       # how far a plausible model error moves those orders
    source: str = field(default='', compare=False)   # the file it was loaded from

    @property
    def edges_per_revolution(self) -> int:
        return self.pitch.edges_per_revolution

    @property
    def rms_error_deg(self) -> float:
        return float(np.sqrt(np.mean(self.pitch.error_deg ** 2)))

    @property
    def max_std_error_deg(self) -> float:
        s = self.pitch.std_error_deg
        return float(np.nanmax(s)) if s is not None and np.isfinite(s).any() else math.nan

    @property
    def warning(self) -> str:
        """Why the calibration run is doubtful ('' if it is not, or not known)."""
        limit = SENSITIVITY_WARN_FRACTION * self.rms_error_deg
        if self.model_sensitivity_deg > limit:
            return (f'a plausible model error (absolute damping x/ 1.5) moves the model\'s integer orders by '
                    f'{self.model_sensitivity_deg:.4f} deg during this run, more than {SENSITIVITY_WARN_FRACTION:g} x '
                    f'the rms pitch error ({limit:.4f} deg): near a resonance the model\'s error enters the file; not '
                    f'a good calibration run (calibrate motored or at low speed, far from resonances)')
        return ''

    def summary(self) -> str:
        p = self.pitch
        median_std = float(np.nanmedian(p.std_error_deg)) if math.isfinite(self.max_std_error_deg) else math.nan
        lines = [f'wheel calibration: {self.edges_per_revolution} edges per revolution'
                 + (f' ({self.encoder_topic} at the {self.station})' if self.encoder_topic else ''),
                 f'learned from {p.cycles} cycles at {self.speed_min_rpm:.0f} .. {self.speed_max_rpm:.0f} r/min'
                 + (f' ({len(self.bags)} bag(s))' if self.bags else ''),
                 f'rms pitch error {self.rms_error_deg:.5f} deg, largest {np.max(np.abs(p.error_deg)):.5f} deg',
                 f'per-edge standard error: median {median_std:.6f} deg, largest {self.max_std_error_deg:.6f} deg',
                 f'model vibration subtracted ({self.config or "no model"}): largest at an integer order '
                 f'{self.max_model_vibration_deg:.5f} deg; moved {self.model_sensitivity_deg:.5f} deg by the absolute '
                 f'damping x/ 1.5']
        if self.warning:
            lines.append(f'WARNING: {self.warning}')
        return '\n'.join(lines)

    # ------------------------------------------------------------------ file
    def to_dict(self) -> dict:
        p = self.pitch
        std = p.std_error_deg if p.std_error_deg is not None else np.full(p.error_deg.shape, math.nan)
        return {
            'kind': KIND, 'version': VERSION,
            'wheel': {'edges_per_revolution': self.edges_per_revolution, 'encoder_topic': self.encoder_topic,
                      'station': self.station},
            'learned': {'cycles': int(p.cycles), 'bags': list(self.bags),
                        'speed_min_rpm': _opt(self.speed_min_rpm), 'speed_max_rpm': _opt(self.speed_max_rpm),
                        'config': self.config,
                        'max_model_vibration_deg': _opt(self.max_model_vibration_deg),
                        'model_sensitivity_deg': _opt(self.model_sensitivity_deg),
                        'rms_error_deg': _opt(self.rms_error_deg)},
            'edges': [{'angle_mod360_deg': round(float(a), 6), 'error_deg': float(f'{e:.6g}'),
                       'std_error_deg': float(f'{s:.4g}') if math.isfinite(s) else None}
                      for a, e, s in zip(p.angle_mod360_deg, p.error_deg, std)],
        }

    def save(self, path: Path) -> Path:
        path = Path(path)
        text = ('# Tooth-pitch errors of an encoder wheel (tva calibrate-wheel); error = true - nominal angle.\n'
                + yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=120))
        path.write_text(text)
        return path


def _opt(value: float) -> float | None:
    """A figure for the file: 6 significant digits, None (null) where not known."""
    return float(f'{value:.6g}') if math.isfinite(value) else None


def _number(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise WheelFileError(f'{what} must be a number, got {value!r}')
    if not math.isfinite(value):
        raise WheelFileError(f'{what} is not finite ({value})')
    return float(value)


def load_wheel_calibration(path: Path | str) -> WheelCalibration:
    """Read and check a wheel calibration file (``WheelFileError`` naming the problem)."""
    path = Path(path)
    where = str(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise WheelFileError(f'wheel calibration file {where} not found') from None
    except (OSError, UnicodeDecodeError) as exc:
        raise WheelFileError(f'wheel calibration file {where}: cannot be read ({exc})') from None
    except yaml.YAMLError as exc:
        raise WheelFileError(f'{where} is not YAML: {str(exc).splitlines()[0]}') from None
    if not isinstance(data, dict) or data.get('kind') != KIND:
        got = data.get('kind') if isinstance(data, dict) else type(data).__name__
        raise WheelFileError(f'{where} is not a wheel calibration file (kind {got!r}, expected {KIND!r}; '
                             f'tva calibrate-wheel writes one)')
    if data.get('version') != VERSION:
        raise WheelFileError(f'{where}: wheel calibration version {data.get("version")!r}, this tva_ros reads '
                             f'version {VERSION}')
    for key in ('wheel', 'learned', 'edges'):
        if key not in data:
            raise WheelFileError(f'{where}: missing key {key!r}')
    wheel, learned, edges = data['wheel'], data['learned'], data['edges']
    if not isinstance(wheel, dict) or 'edges_per_revolution' not in wheel:
        raise WheelFileError(f'{where}: missing key wheel.edges_per_revolution')
    if not isinstance(learned, dict) or 'cycles' not in learned:
        raise WheelFileError(f'{where}: missing key learned.cycles')
    n = wheel['edges_per_revolution']
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise WheelFileError(f'{where}: wheel.edges_per_revolution must be an integer >= 2, got {n!r}')
    if not isinstance(edges, list) or len(edges) != n:
        raise WheelFileError(f'{where}: {len(edges) if isinstance(edges, list) else "no"} edges listed, '
                             f'wheel.edges_per_revolution says {n}')
    angle, error, std = np.empty(n), np.empty(n), np.empty(n)
    for j, e in enumerate(edges):
        if not isinstance(e, dict):
            raise WheelFileError(f'{where}: edges[{j}] must be a mapping with angle_mod360_deg and error_deg')
        for key in ('angle_mod360_deg', 'error_deg'):
            if key not in e:
                raise WheelFileError(f'{where}: edges[{j}] is missing key {key!r}')
        angle[j] = _number(e['angle_mod360_deg'], f'{where}: edges[{j}].angle_mod360_deg')
        error[j] = _number(e['error_deg'], f'{where}: edges[{j}].error_deg')
        s = e.get('std_error_deg')
        std[j] = math.nan if s is None else _number(s, f'{where}: edges[{j}].std_error_deg')
        if std[j] < 0:
            raise WheelFileError(f'{where}: edges[{j}].std_error_deg is negative ({std[j]:g})')
    if (angle < 0).any() or (angle >= 360.0).any():
        raise WheelFileError(f'{where}: angle_mod360_deg must lie in [0, 360); got {angle.min():g} .. {angle.max():g}')
    if (np.diff(angle) <= PITCH_KEY_DEG).any():
        j = int(np.flatnonzero(np.diff(angle) <= PITCH_KEY_DEG)[0])
        raise WheelFileError(f'{where}: angle_mod360_deg must increase: edges[{j + 1}] ({angle[j + 1]:g}) follows '
                             f'edges[{j}] ({angle[j]:g})')
    if np.abs(error).max() > 1.0:
        raise WheelFileError(f'{where}: a pitch error of {np.abs(error).max():g} deg is not a tooth-pitch error '
                             f'(above 1 deg)')
    cycles = learned['cycles']
    if isinstance(cycles, bool) or not isinstance(cycles, int) or cycles < 1:
        raise WheelFileError(f'{where}: learned.cycles must be a positive integer, got {cycles!r}')
    speeds = [_number(learned[k], f'{where}: learned.{k}') if learned.get(k) is not None else math.nan
              for k in ('speed_min_rpm', 'speed_max_rpm')]
    vib = learned.get('max_model_vibration_deg')
    sens = learned.get('model_sensitivity_deg')
    bags = learned.get('bags') or []
    if not isinstance(bags, list):
        raise WheelFileError(f'{where}: learned.bags must be a list of bag paths')
    return WheelCalibration(PitchCompensation(angle, error, cycles, std), str(wheel.get('encoder_topic') or ''),
                            str(wheel.get('station') or ''), tuple(str(b) for b in bags), speeds[0], speeds[1],
                            str(learned.get('config') or ''),
                            math.nan if vib is None else _number(vib, f'{where}: learned.max_model_vibration_deg'),
                            math.nan if sens is None else _number(sens, f'{where}: learned.model_sensitivity_deg'),
                            where)


def learn_wheel(nominal_angle_deg: ArrayLike, time_s: ArrayLike, speed_rate_rpm_per_s: ArrayLike,
                model_phasor_rad: ArrayLike | None, *, encoder_topic: str = '', station: str = '',
                bags: Sequence[str] = (), config: str = '') -> WheelCalibration:
    """Learn a wheel's pitch errors from B calibration cycles of one wheel, (B, E) angles and times.

    ``model_phasor_rad`` (B, 24): the model's predicted vibration at the encoder's station for
    each cycle, subtracted before averaging (``PitchCompensation.learn``'s ``known_phasor_rad``).
    Why that is sound on a low-vibration run (motored, or low speed far from resonance): what
    is left in the file is the model's *error* at the integer orders, which is the model's
    relative error times the small vibration of that run (10 % of 0.003 deg = 0.0003 deg),
    while the jitter averages down by sqrt(cycles). At a resonance the same relative error
    times a large vibration would go into the file: ``WheelCalibration.warning`` says so (with
    ``model_sensitivity_deg`` set, as ``tva calibrate-wheel`` does).
    """
    t = np.atleast_2d(np.asarray(time_s, dtype=float))
    a = np.broadcast_to(np.asarray(nominal_angle_deg, dtype=float), t.shape)
    if t.shape[0] < 2:
        raise WheelFileError(f'{t.shape[0]} calibration cycle(s): at least 2 are needed (tens, for a standard error '
                             f'well below the pitch errors)')
    keys = np.mod(a[:, :-1], 360.0)
    if not np.allclose(np.sort(keys, axis=1), np.sort(keys[0])[None], atol=PITCH_KEY_DEG, rtol=0):
        raise WheelFileError('the calibration cycles do not all have the same edges (several wheels, or an angle '
                             'offset that changed): one wheel per calibration')
    pitch = PitchCompensation.learn(a, t, speed_rate_rpm_per_s, model_phasor_rad)
    if pitch.edges_per_revolution * 2 != t.shape[1] - 1:
        raise WheelFileError(f'{t.shape[1] - 1} edges per cycle but {pitch.edges_per_revolution} distinct edges per '
                             f'revolution: the two revolutions of a cycle must see the same edges')
    speed = 120.0 / t[:, -1]
    if model_phasor_rad is None:
        vib = 0.0
    else:
        x = np.broadcast_to(np.asarray(model_phasor_rad, dtype=complex), (t.shape[0], len(ORDERS)))
        integer = np.isclose(np.asarray(ORDERS) % 1.0, 0.0)
        vib = float(np.degrees(np.abs(x[:, integer])).max())
    return WheelCalibration(pitch, encoder_topic, station, tuple(str(b) for b in bags), float(speed.min()),
                            float(speed.max()), config, vib)


def parse_pitch_files(items: Sequence[str] | str, topics: Sequence[str]) -> dict[str, WheelCalibration]:
    """``[TOPIC=]FILE`` items (a list, or one comma-separated text) -> topic -> WheelCalibration.

    Without TOPIC a file applies to the encoder topic it was learned on, or, where there is a
    single encoder, to that one. A topic that is no encoder here, or given twice: WheelFileError.
    """
    if isinstance(items, str):
        items = [s for s in (x.strip() for x in items.split(',')) if s]
    out: dict[str, WheelCalibration] = {}
    for item in items:
        topic, sep, file = str(item).partition('=')
        if not sep:
            topic, file = '', item
        topic, file = topic.strip(), file.strip()
        cal = load_wheel_calibration(file)
        if not topic:
            if cal.encoder_topic in topics:
                topic = cal.encoder_topic
            elif len(topics) == 1:
                topic = topics[0]
            else:
                raise WheelFileError(f'{file}: learned on {cal.encoder_topic or "an unnamed topic"}, which is none of '
                                     f'the encoders ({", ".join(topics)}); give TOPIC=FILE')
        if topic not in topics:
            raise WheelFileError(f'{file}: {topic} is not an encoder topic here ({", ".join(topics) or "none"})')
        if topic in out:
            raise WheelFileError(f'two wheel calibration files for {topic}')
        out[topic] = cal
    return out
