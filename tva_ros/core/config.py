"""Engine configuration: load a YAML file into validated, typed dataclasses.

Every error names the file, the key and the problem (``ConfigError``), so that a broken
configuration is found before a node starts, not in the middle of a dyno run. Only safe YAML is
parsed; nothing in a configuration is executed.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import yaml

from tva_ros.core.errors import TvaError
from tva_ros.core.shipped import shipped_path

VARIANTS = ('none', 'viscous', 'rubber')
#: What each shipped variant is, for titles and summaries.
VARIANT_TEXT = {'none': 'no damper', 'viscous': 'viscous damper', 'rubber': 'rubber damper'}


class ConfigError(TvaError, ValueError):
    """A configuration file is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class Engine:
    name: str
    cylinders: int
    firing_order: tuple[int, ...]
    strokes: int
    bore_m: float
    stroke_m: float
    conrod_length_m: float
    oscillating_mass_kg: float
    speed_min_rpm: float
    speed_max_rpm: float
    gear_train_torque_Nm: float
    crankcase_pressure_bar: float
    full_load_speed_rpm: tuple[float, ...]
    full_load_torque_Nm: tuple[float, ...]

    @property
    def crank_radius_m(self) -> float:
        return self.stroke_m / 2.0

    @property
    def piston_area_m2(self) -> float:
        return math.pi * self.bore_m ** 2 / 4.0

    @property
    def displacement_m3(self) -> float:
        return self.piston_area_m2 * self.stroke_m * self.cylinders

    @property
    def firing_angles_rad(self) -> dict[int, float]:
        """Crankshaft angle of each cylinder's firing TDC (cylinder number -> rad)."""
        interval = 4.0 * math.pi / self.cylinders
        return {cyl: pos * interval for pos, cyl in enumerate(self.firing_order)}


@dataclass(frozen=True)
class Station:
    name: str
    inertia_kgm2: float
    cylinder: int | None = None


@dataclass(frozen=True)
class Shaft:
    """Crankshaft section: elastic with hysteretic (loss factor) damping."""
    name: str
    front: str
    rear: str
    stiffness_Nm_per_rad: float
    loss_factor: float


@dataclass(frozen=True)
class DamperThermal:
    """Lumped thermal model of one damper element (``condition.thermal``).

    The element is one body of heat capacity C cooled by forced convection from its faces,
    h = 7.56 (pi D n / 60)^0.8 W/m^2K (method doc, section 6), times the cooling factor of fins;
    the film (or rubber) runs ``internal_resistance_K_per_W`` x P above that body. Values and
    their sources (or the assumptions) are stated in the YAML.
    """
    heat_capacity_J_per_K: float
    cooling_area_m2: float
    diameter_m: float
    max_temperature_C: float
    ambient_temperature_C: float
    cooling_factor: float = 1.0
    internal_resistance_K_per_W: float = 0.0
    initial_temperature_C: float | None = None     # None: the ambient temperature

    @property
    def start_temperature_C(self) -> float:
        return self.ambient_temperature_C if self.initial_temperature_C is None else self.initial_temperature_C


@dataclass(frozen=True)
class RubberElement:
    """Rubber ring of a rubber damper: hysteretic stiffness plus its strength data."""
    name: str
    front: str
    rear: str
    stiffness_Nm_per_rad: float
    loss_factor: float
    volume_m3: float
    shear_section_modulus_m3: float
    permissible_power_W: float
    outer_radius_m: float | None = None
    thickness_m: float | None = None
    thermal: DamperThermal | None = None


@dataclass(frozen=True)
class Silicone:
    """Coefficients of the silicone film's stiffness and damping law (method doc, section 3)."""
    viscosity_m2_per_s: float
    G01: float
    B01: float
    A01: float
    a11: float
    G02: float
    B02: float
    a02: float
    a12: float


@dataclass(frozen=True)
class ViscousElement:
    """Silicone film of a viscous damper: frequency- and temperature-dependent k and c."""
    name: str
    front: str
    rear: str
    clearance_factor_m3: float
    film_temperature_C: float
    silicone: Silicone
    size_factor: float
    reference_area_m2: float
    surface_temperature_C: float
    ambient_temperature_C: float
    cooling_factor: float
    thermal: DamperThermal | None = None


Connection = Shaft | RubberElement | ViscousElement


@dataclass(frozen=True)
class Section:
    name: str
    front: str
    rear: str


@dataclass(frozen=True)
class SectionFatigue:
    """Torque-to-stress factor and fatigue strength of one crankshaft section (``condition.fatigue``)."""
    section: str
    section_modulus_m3: float          # polar (torsional) section modulus W_p
    stress_concentration: float        # fillet stress / nominal stress T / W_p
    endurance_limit_MPa: float         # fully reversed shear stress amplitude at the knee

    @property
    def stress_per_torque_Pa_per_Nm(self) -> float:
        return self.stress_concentration / self.section_modulus_m3


@dataclass(frozen=True)
class Fatigue:
    """S-N curve and mean-stress correction for the crankshaft sections (``condition.fatigue``).

    tau_a = tau_e (N_knee / N)^(1 / m) above the endurance limit; below it no damage, or the
    slope ``slope_below_knee`` (Haibach) if given. Goodman: tau_eq = tau_a / (1 - |tau_m| / tau_u).
    """
    sn_slope: float
    knee_cycles: float
    ultimate_shear_strength_MPa: float
    sections: tuple[SectionFatigue, ...]
    slope_below_knee: float | None = None


@dataclass(frozen=True)
class Band:
    """A warn .. error band of one check (same unit as the checked value)."""
    warn: float
    error: float


@dataclass(frozen=True)
class Limits:
    front_end_torque_Nm: Band
    rear_end_torque_Nm: Band
    order_amplitude_deg: Band
    damper_power_warn_fraction: float = 0.9
    rubber_shear_stress_MPa: Band | None = None
    rubber_deformation_pct: Band | None = None


@dataclass(frozen=True)
class EngineConfig:
    source: str
    engine: Engine
    stations: tuple[Station, ...]
    connections: tuple[Connection, ...]
    absolute_damping_Nms_per_rad: float
    absolute_damping_stations: tuple[str, ...]
    sections: dict[str, Section]
    measurement_station: str
    gear_train_station: str | None
    limits: Limits
    variant: str = field(default='custom')
    fatigue: Fatigue | None = None

    @cached_property
    def station_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.stations)

    @cached_property
    def _station_index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.station_names)}

    def index(self, station: str) -> int:
        return self._station_index[station]

    @property
    def rubber_elements(self) -> tuple[RubberElement, ...]:
        return tuple(c for c in self.connections if isinstance(c, RubberElement))

    @property
    def viscous_elements(self) -> tuple[ViscousElement, ...]:
        return tuple(c for c in self.connections if isinstance(c, ViscousElement))

    @property
    def dampers(self) -> tuple[RubberElement | ViscousElement, ...]:
        return tuple(c for c in self.connections if not isinstance(c, Shaft))

    def with_film_temperature(self, temperature_C: float) -> 'EngineConfig':
        """A copy with every viscous film at ``temperature_C`` (run-time parameter)."""
        if not math.isfinite(temperature_C) or temperature_C <= -273.15:
            raise ConfigError(f'film temperature {temperature_C} C is not a physical temperature')
        conns = tuple(replace(c, film_temperature_C=float(temperature_C))
                      if isinstance(c, ViscousElement) else c for c in self.connections)
        return replace(self, connections=conns)


# --------------------------------------------------------------------------- loading

def shipped_config_path(variant: str) -> Path:
    """Path of a configuration shipped with the package: 'none', 'viscous' or 'rubber'."""
    if variant not in VARIANTS:
        raise ConfigError(f'unknown damper variant {variant!r}: expected one of {", ".join(VARIANTS)}')
    return shipped_path('config', f'engine_{variant}.yaml')


def load_config(path_or_variant: str | Path) -> EngineConfig:
    """Load and validate a configuration file, or a shipped variant by name."""
    text_path = str(path_or_variant)
    if text_path in VARIANTS:
        path = shipped_config_path(text_path)
    else:
        path = Path(text_path)
    cfg = parse_config(read_yaml(path, ConfigError), source=str(path))
    if text_path in VARIANTS:
        cfg = replace(cfg, variant=text_path)
    return cfg


def read_yaml(path: Path, error: type[Exception]) -> Any:
    """Safe-load a YAML file; ``error`` names the file and the problem (missing, unreadable, not YAML)."""
    try:
        text = path.read_text(encoding='utf-8')
    except FileNotFoundError:
        raise error(f'{path}: file not found') from None
    except OSError as exc:
        raise error(f'{path}: cannot read: {exc.strerror}') from None
    except UnicodeDecodeError as exc:
        raise error(f'{path}: not a UTF-8 text file, so not YAML: {exc.reason} at byte {exc.start}') from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise error(f'{path}: not valid YAML: {exc}') from None


class _Keys(dict):
    """A YAML mapping that remembers which keys the parser asked for (present or not).

    The keys the parser reads are the declared ones: a key of the file that no code asked for
    is unknown (a typo of an optional key would otherwise switch its check off silently). A
    mapping whose keys are names (iterated: sections, fatigue sections) counts as all read.
    """

    def __init__(self, data: dict, path: str):
        super().__init__(data)
        self.path = path
        self.asked: set = set()

    def __contains__(self, key: object) -> bool:
        self.asked.add(key)
        return super().__contains__(key)

    def __getitem__(self, key: Any) -> Any:
        self.asked.add(key)
        return super().__getitem__(key)

    def get(self, key: Any, default: Any = None) -> Any:
        self.asked.add(key)
        return super().get(key, default)

    def _all(self) -> None:
        self.asked.update(super().keys())

    def items(self):  # noqa: ANN201 - dict's
        self._all()
        return super().items()

    def keys(self):  # noqa: ANN201 - dict's
        self._all()
        return super().keys()

    def values(self):  # noqa: ANN201 - dict's
        self._all()
        return super().values()

    def __iter__(self):  # noqa: ANN204 - dict's
        self._all()
        return super().__iter__()

    def unknown(self) -> list:
        return [k for k in dict.keys(self) if k not in self.asked]


class _Reader:
    """Typed access to a YAML mapping that reports errors with the file and full key path."""

    def __init__(self, source: str):
        self.source = source
        self._mappings: list[_Keys] = []

    def fail(self, key: str, problem: str) -> ConfigError:
        return ConfigError(f'{self.source}: {key}: {problem}')

    def mapping(self, data: Any, key: str) -> dict:
        if not isinstance(data, dict):
            raise self.fail(key, f'expected a mapping, got {type(data).__name__}')
        if isinstance(data, _Keys):
            return data
        tracked = _Keys(data, key)
        self._mappings.append(tracked)
        return tracked

    def check_unknown_keys(self) -> None:
        """ConfigError for the first key of the file that the parser never asked for."""
        for m in self._mappings:
            for key in m.unknown():
                known = sorted(str(k) for k in m.asked if k in dict.keys(m) or isinstance(k, str))
                close = difflib.get_close_matches(str(key), known, n=1, cutoff=0.6)
                hint = f"; did you mean {close[0]!r}?" if close else f' (known keys: {", ".join(known)})'
                raise self.fail(m.path, f'unknown key {key!r}{hint}')

    def get(self, data: dict, key: str, path: str, default: Any = ...) -> Any:
        if key not in data or data[key] is None:
            if default is ...:
                raise self.fail(f'{path}.{key}' if path else key, 'missing')
            return default
        return data[key]

    def number(self, data: dict, key: str, path: str, *, positive: bool = False,
               non_negative: bool = False, default: Any = ...) -> float:
        value = self.get(data, key, path, default)
        full = f'{path}.{key}' if path else key
        if value is None:
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(full, f'expected a number, got {value!r}')
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(full, f'must be finite, got {value}')
        if positive and value <= 0:
            raise self.fail(full, f'must be positive, got {value}')
        if non_negative and value < 0:
            raise self.fail(full, f'must not be negative, got {value}')
        return value

    def text(self, data: dict, key: str, path: str, default: Any = ...) -> str:
        value = self.get(data, key, path, default)
        if not isinstance(value, str) or not value:
            raise self.fail(f'{path}.{key}' if path else key, f'expected a non-empty string, got {value!r}')
        return value

    def band(self, data: dict, key: str, path: str) -> Band:
        full = f'{path}.{key}'
        sub = self.mapping(self.get(data, key, path), full)
        warn = self.number(sub, 'warn', full, positive=True)
        error = self.number(sub, 'error', full, positive=True)
        if warn > error:
            raise self.fail(full, f'warn ({warn}) must not exceed error ({error})')
        return Band(warn, error)


def parse_config(data: Any, source: str = '<config>') -> EngineConfig:
    """Validate a parsed YAML document and build the configuration."""
    r = _Reader(source)
    root = r.mapping(data, '<top level>')

    e = r.mapping(r.get(root, 'engine', ''), 'engine')
    cylinders = r.get(e, 'cylinders', 'engine')
    if isinstance(cylinders, bool) or not isinstance(cylinders, int) or cylinders < 1:
        raise r.fail('engine.cylinders', f'expected a positive integer, got {cylinders!r}')
    firing = r.get(e, 'firing_order', 'engine')
    if (not isinstance(firing, list) or any(isinstance(c, bool) or not isinstance(c, int) for c in firing)
            or sorted(firing) != list(range(1, cylinders + 1))):
        raise r.fail('engine.firing_order',
                     f'must be a permutation of the cylinders 1..{cylinders}, got {firing!r}')
    strokes = r.get(e, 'strokes', 'engine')
    if isinstance(strokes, bool) or not isinstance(strokes, int) or strokes not in (2, 4):
        raise r.fail('engine.strokes', f'expected 2 or 4, got {strokes!r}')
    if strokes != 4:
        raise r.fail('engine.strokes', 'only four-stroke engines (orders in steps of 0.5) are supported')
    flt = r.mapping(r.get(e, 'full_load_torque', 'engine'), 'engine.full_load_torque')
    fl_speed = r.get(flt, 'speed_rpm', 'engine.full_load_torque')
    fl_torque = r.get(flt, 'torque_Nm', 'engine.full_load_torque')
    if (not isinstance(fl_speed, list) or not isinstance(fl_torque, list) or len(fl_speed) < 2
            or len(fl_speed) != len(fl_torque)):
        raise r.fail('engine.full_load_torque', 'speed_rpm and torque_Nm must be lists of equal length >= 2')
    try:
        fl_speed_f = tuple(float(v) for v in fl_speed)
        fl_torque_f = tuple(float(v) for v in fl_torque)
    except (TypeError, ValueError):
        raise r.fail('engine.full_load_torque', 'entries must be numbers') from None
    if any(b <= a for a, b in zip(fl_speed_f, fl_speed_f[1:])):
        raise r.fail('engine.full_load_torque.speed_rpm', 'must be strictly increasing')
    if any(not math.isfinite(t) or t <= 0 for t in fl_torque_f):
        raise r.fail('engine.full_load_torque.torque_Nm', 'must be positive and finite')
    engine = Engine(
        name=r.text(e, 'name', 'engine'),
        cylinders=cylinders,
        firing_order=tuple(int(c) for c in firing),
        strokes=strokes,
        bore_m=r.number(e, 'bore_m', 'engine', positive=True),
        stroke_m=r.number(e, 'stroke_m', 'engine', positive=True),
        conrod_length_m=r.number(e, 'conrod_length_m', 'engine', positive=True),
        oscillating_mass_kg=r.number(e, 'oscillating_mass_kg', 'engine', non_negative=True),
        speed_min_rpm=r.number(e, 'speed_min_rpm', 'engine', positive=True),
        speed_max_rpm=r.number(e, 'speed_max_rpm', 'engine', positive=True),
        gear_train_torque_Nm=r.number(e, 'gear_train_torque_Nm', 'engine', non_negative=True),
        crankcase_pressure_bar=r.number(e, 'crankcase_pressure_bar', 'engine', non_negative=True),
        full_load_speed_rpm=fl_speed_f,
        full_load_torque_Nm=fl_torque_f,
    )
    if engine.speed_max_rpm <= engine.speed_min_rpm:
        raise r.fail('engine.speed_max_rpm', f'must exceed speed_min_rpm ({engine.speed_min_rpm})')
    if engine.stroke_m / 2.0 >= engine.conrod_length_m:
        raise r.fail('engine.conrod_length_m', 'must exceed the crank radius (stroke / 2)')

    raw_stations = r.get(root, 'stations', '')
    if not isinstance(raw_stations, list) or len(raw_stations) < 2:
        raise r.fail('stations', 'expected a list of at least two stations')
    stations: list[Station] = []
    cyl_seen: dict[int, str] = {}
    for i, s in enumerate(raw_stations):
        path = f'stations[{i}]'
        s = r.mapping(s, path)
        name = r.text(s, 'name', path)
        if name in (st.name for st in stations):
            raise r.fail(f'{path}.name', f'duplicate station name {name!r}')
        cyl = s.get('cylinder')
        if cyl is not None:
            if isinstance(cyl, bool) or not isinstance(cyl, int) or not 1 <= cyl <= cylinders:
                raise r.fail(f'{path}.cylinder', f'expected a cylinder number 1..{cylinders}, got {cyl!r}')
            if cyl in cyl_seen:
                raise r.fail(f'{path}.cylinder', f'cylinder {cyl} is already at station {cyl_seen[cyl]!r}')
            cyl_seen[cyl] = name
        stations.append(Station(name, r.number(s, 'inertia_kgm2', path, positive=True), cyl))
    missing_cyl = sorted(set(range(1, cylinders + 1)) - set(cyl_seen))
    if missing_cyl:
        raise r.fail('stations', f'no crank throw station for cylinder(s) {missing_cyl}')
    names = [s.name for s in stations]

    def station_ref(value: Any, key: str) -> str:
        if value not in names:
            raise r.fail(key, f'unknown station {value!r} (stations: {", ".join(names)})')
        return value

    raw_conns = r.get(root, 'connections', '')
    if not isinstance(raw_conns, list) or not raw_conns:
        raise r.fail('connections', 'expected a non-empty list')
    conns: list[Connection] = []
    for i, c in enumerate(raw_conns):
        path = f'connections[{i}]'
        c = r.mapping(c, path)
        kind = r.text(c, 'type', path)
        front = station_ref(r.get(c, 'from', path), f'{path}.from')
        rear = station_ref(r.get(c, 'to', path), f'{path}.to')
        if front == rear:
            raise r.fail(path, f'connects station {front!r} to itself')
        name = c.get('name', f'{front}-{rear}')
        if kind == 'shaft':
            conns.append(Shaft(name, front, rear,
                               r.number(c, 'stiffness_Nm_per_rad', path, positive=True),
                               r.number(c, 'loss_factor', path, non_negative=True)))
        elif kind == 'rubber':
            conns.append(RubberElement(
                name, front, rear,
                r.number(c, 'stiffness_Nm_per_rad', path, positive=True),
                r.number(c, 'loss_factor', path, non_negative=True),
                r.number(c, 'volume_m3', path, positive=True),
                r.number(c, 'shear_section_modulus_m3', path, positive=True),
                r.number(c, 'permissible_power_W', path, positive=True),
                r.number(c, 'outer_radius_m', path, positive=True, default=None),
                r.number(c, 'thickness_m', path, positive=True, default=None),
                _thermal(r, c, path, None, None)))
        elif kind == 'viscous':
            sp = f'{path}.silicone'
            sil = r.mapping(r.get(c, 'silicone', path), sp)
            silicone = Silicone(
                r.number(sil, 'viscosity_m2_per_s', sp, positive=True),
                *(r.number(sil, k, sp, positive=True) for k in ('G01', 'B01', 'A01', 'a11',
                                                                'G02', 'B02', 'a02', 'a12')))
            elem = ViscousElement(
                name, front, rear,
                r.number(c, 'clearance_factor_m3', path, positive=True),
                r.number(c, 'film_temperature_C', path),
                silicone,
                r.number(c, 'size_factor', path, positive=True),
                r.number(c, 'reference_area_m2', path, positive=True),
                r.number(c, 'surface_temperature_C', path),
                r.number(c, 'ambient_temperature_C', path),
                r.number(c, 'cooling_factor', path, positive=True))
            elem = replace(elem, thermal=_thermal(r, c, path, elem.ambient_temperature_C, elem.cooling_factor))
            if elem.film_temperature_C <= -273.15:
                raise r.fail(f'{path}.film_temperature_C', 'below absolute zero')
            if elem.surface_temperature_C <= elem.ambient_temperature_C:
                raise r.fail(f'{path}.surface_temperature_C', 'must exceed ambient_temperature_C')
            conns.append(elem)
        else:
            raise r.fail(f'{path}.type', f'unknown connection type {kind!r} (shaft, rubber, viscous)')
        if name in (x.name for x in conns[:-1]):
            raise r.fail(f'{path}.name', f'duplicate connection name {name!r}')

    _check_connected(names, conns, r)

    ad = r.mapping(r.get(root, 'absolute_damping', ''), 'absolute_damping')
    ad_c = r.number(ad, 'damping_Nms_per_rad', 'absolute_damping', non_negative=True)
    ad_st = r.get(ad, 'stations', 'absolute_damping')
    if not isinstance(ad_st, list):
        raise r.fail('absolute_damping.stations', 'expected a list of station names')
    ad_st = tuple(station_ref(s, f'absolute_damping.stations[{i}]') for i, s in enumerate(ad_st))

    sec_raw = r.mapping(r.get(root, 'sections', ''), 'sections')
    sections: dict[str, Section] = {}
    for required in ('front_end', 'rear_end'):
        if required not in sec_raw:
            raise r.fail(f'sections.{required}', 'missing')
    for sname, sdef in sec_raw.items():
        path = f'sections.{sname}'
        sdef = r.mapping(sdef, path)
        front = station_ref(r.get(sdef, 'from', path), f'{path}.from')
        rear = station_ref(r.get(sdef, 'to', path), f'{path}.to')
        if not any(isinstance(c, Shaft) and {c.front, c.rear} == {front, rear} for c in conns):
            raise r.fail(path, f'no shaft connects {front!r} and {rear!r}')
        sections[sname] = Section(sname, front, rear)

    meas = station_ref(r.get(root, 'measurement_station', ''), 'measurement_station')
    gear = root.get('gear_train_station')
    if gear is not None:
        gear = station_ref(gear, 'gear_train_station')
    elif engine.gear_train_torque_Nm > 0:
        raise r.fail('gear_train_station', 'missing (needed for engine.gear_train_torque_Nm > 0)')

    lim = r.mapping(r.get(root, 'limits', ''), 'limits')
    has_rubber = any(isinstance(c, RubberElement) for c in conns)
    has_damper = any(not isinstance(c, Shaft) for c in conns)
    warn_fraction = 0.9
    if has_damper:
        dp = r.mapping(r.get(lim, 'damper_power_W', 'limits'), 'limits.damper_power_W')
        warn_fraction = r.number(dp, 'warn_fraction', 'limits.damper_power_W', positive=True)
        if warn_fraction > 1.0:
            raise r.fail('limits.damper_power_W.warn_fraction', f'must be at most 1, got {warn_fraction}')
    limits = Limits(
        front_end_torque_Nm=r.band(lim, 'front_end_torque_Nm', 'limits'),
        rear_end_torque_Nm=r.band(lim, 'rear_end_torque_Nm', 'limits'),
        order_amplitude_deg=r.band(lim, 'order_amplitude_deg', 'limits'),
        damper_power_warn_fraction=warn_fraction,
        rubber_shear_stress_MPa=r.band(lim, 'rubber_shear_stress_MPa', 'limits') if has_rubber else None,
        rubber_deformation_pct=r.band(lim, 'rubber_deformation_pct', 'limits') if has_rubber else None,
    )
    # limits of a damper kind the configuration lacks are declared (a shared limits block), not used
    for key in ('damper_power_W', 'rubber_shear_stress_MPa', 'rubber_deformation_pct'):
        _ = key in lim
    cfg = EngineConfig(source, engine, tuple(stations), tuple(conns), ad_c, ad_st, sections, meas,
                       gear, limits, fatigue=_fatigue(r, root, sections))
    r.check_unknown_keys()
    return cfg


_THERMAL_KEYS = ('heat_capacity_J_per_K', 'cooling_area_m2', 'diameter_m', 'max_temperature_C',
                 'ambient_temperature_C', 'cooling_factor', 'internal_resistance_K_per_W',
                 'initial_temperature_C')


def _thermal(r: _Reader, conn: dict, path: str, ambient_C: float | None,
             cooling_factor: float | None) -> DamperThermal | None:
    """The optional ``thermal`` block of a damper element; a viscous element lends its ambient
    temperature and cooling factor as defaults."""
    if conn.get('thermal') is None:
        return None
    tp = f'{path}.thermal'
    t = r.mapping(conn['thermal'], tp)
    unknown = sorted(set(t) - set(_THERMAL_KEYS))
    if unknown:
        raise r.fail(f'{tp}.{unknown[0]}', f'unknown key (expected {", ".join(_THERMAL_KEYS)})')
    ambient = r.number(t, 'ambient_temperature_C', tp, default=ambient_C)
    if ambient is None:
        raise r.fail(f'{tp}.ambient_temperature_C', 'missing')
    out = DamperThermal(
        heat_capacity_J_per_K=r.number(t, 'heat_capacity_J_per_K', tp, positive=True),
        cooling_area_m2=r.number(t, 'cooling_area_m2', tp, positive=True),
        diameter_m=r.number(t, 'diameter_m', tp, positive=True),
        max_temperature_C=r.number(t, 'max_temperature_C', tp),
        ambient_temperature_C=ambient,
        cooling_factor=r.number(t, 'cooling_factor', tp, positive=True,
                                default=1.0 if cooling_factor is None else cooling_factor),
        internal_resistance_K_per_W=r.number(t, 'internal_resistance_K_per_W', tp, non_negative=True,
                                             default=0.0),
        initial_temperature_C=r.number(t, 'initial_temperature_C', tp, default=None))
    for key in ('max_temperature_C', 'ambient_temperature_C', 'initial_temperature_C'):
        v = getattr(out, key)
        if v is not None and v <= -273.15:
            raise r.fail(f'{tp}.{key}', f'below absolute zero ({v} C)')
    if out.max_temperature_C <= out.ambient_temperature_C:
        raise r.fail(f'{tp}.max_temperature_C', f'must exceed the ambient temperature ({out.ambient_temperature_C} C)')
    return out


_FATIGUE_KEYS = ('sn_slope', 'knee_cycles', 'ultimate_shear_strength_MPa', 'slope_below_knee', 'sections')
_SECTION_FATIGUE_KEYS = ('section_modulus_m3', 'stress_concentration', 'endurance_limit_MPa')


def _fatigue(r: _Reader, root: dict, sections: dict[str, Section]) -> Fatigue | None:
    """The optional top-level ``fatigue`` block (S-N curve of the crankshaft sections)."""
    if root.get('fatigue') is None:
        return None
    f = r.mapping(root['fatigue'], 'fatigue')
    unknown = sorted(set(f) - set(_FATIGUE_KEYS))
    if unknown:
        raise r.fail(f'fatigue.{unknown[0]}', f'unknown key (expected {", ".join(_FATIGUE_KEYS)})')
    raw = r.mapping(r.get(f, 'sections', 'fatigue'), 'fatigue.sections')
    if not raw:
        raise r.fail('fatigue.sections', 'expected at least one section')
    out = []
    for name, sdef in raw.items():
        sp = f'fatigue.sections.{name}'
        if name not in sections:
            raise r.fail(sp, f'unknown section {name!r} (sections: {", ".join(sections)})')
        sdef = r.mapping(sdef, sp)
        unknown = sorted(set(sdef) - set(_SECTION_FATIGUE_KEYS))
        if unknown:
            raise r.fail(f'{sp}.{unknown[0]}', f'unknown key (expected {", ".join(_SECTION_FATIGUE_KEYS)})')
        out.append(SectionFatigue(name, *(r.number(sdef, k, sp, positive=True) for k in _SECTION_FATIGUE_KEYS)))
    fat = Fatigue(sn_slope=r.number(f, 'sn_slope', 'fatigue', positive=True),
                  knee_cycles=r.number(f, 'knee_cycles', 'fatigue', positive=True),
                  ultimate_shear_strength_MPa=r.number(f, 'ultimate_shear_strength_MPa', 'fatigue', positive=True),
                  sections=tuple(out),
                  slope_below_knee=r.number(f, 'slope_below_knee', 'fatigue', positive=True, default=None))
    for s in out:
        if s.endurance_limit_MPa >= fat.ultimate_shear_strength_MPa:
            raise r.fail(f'fatigue.sections.{s.section}.endurance_limit_MPa',
                         f'must be below ultimate_shear_strength_MPa ({fat.ultimate_shear_strength_MPa})')
    return fat


def _check_connected(names: list[str], conns: list[Connection], r: _Reader) -> None:
    """All stations must form one connected shaft line (else the model has free bodies)."""
    adjacency = {n: set() for n in names}
    for c in conns:
        adjacency[c.front].add(c.rear)
        adjacency[c.rear].add(c.front)
    seen, todo = {names[0]}, [names[0]]
    while todo:
        for nxt in adjacency[todo.pop()] - seen:
            seen.add(nxt)
            todo.append(nxt)
    loose = [n for n in names if n not in seen]
    if loose:
        raise r.fail('connections', f'model is not connected: station(s) {", ".join(loose)} '
                                    f'not linked to {names[0]!r}')
