"""Configuration errors: each names the file, the key and the problem (tva_ros.core.config).

Broken configurations are written to tmp_path by loading a shipped YAML with yaml.safe_load,
mutating the dict and dumping it again.
"""
from __future__ import annotations

import math
import re
import sys
from pathlib import Path
from typing import Callable

if str(Path(__file__).resolve().parents[1]) not in sys.path:  # source checkout, not installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pytest  # noqa: E402
import yaml  # noqa: E402

from tva_ros.core.config import ConfigError, load_config, shipped_config_path  # noqa: E402


def raw(variant: str) -> dict:
    return yaml.safe_load(shipped_config_path(variant).read_text(encoding='utf-8'))


def write(tmp_path: Path, data, name: str = 'engine.yaml') -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding='utf-8')
    return path


def station(d: dict, name: str) -> dict:
    return next(s for s in d['stations'] if s['name'] == name)


def shaft(d: dict, front: str, rear: str) -> dict:
    return next(c for c in d['connections'] if c['from'] == front and c['to'] == rear)


def expect_error(path: Path, key: str, problem: str) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert str(path) in msg, msg
    assert key in msg, (key, msg)
    assert re.search(problem, msg, re.IGNORECASE), (problem, msg)
    return msg


def _del(*keys: str) -> Callable[[dict], None]:
    def mutate(d: dict) -> None:
        node = d
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]
    return mutate


def _set(value, *keys) -> Callable[[dict], None]:
    def mutate(d: dict) -> None:
        node = d
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
    return mutate


def _inertia(name: str, value: float):
    return lambda d: station(d, name).__setitem__('inertia_kgm2', value)


def _stiffness(front: str, rear: str, value: float):
    return lambda d: shaft(d, front, rear).__setitem__('stiffness_Nm_per_rad', value)


def _unlink_flywheel(d: dict) -> None:
    d['connections'].remove(shaft(d, 'crank6', 'flywheel'))


def _duplicate_station(d: dict) -> None:
    d['stations'].insert(3, {'name': 'crank1', 'inertia_kgm2': 0.01})


def _rename_conn_to(d: dict) -> None:
    shaft(d, 'crank3', 'crank4')['to'] = 'crank44'


def _rename_conn_from(d: dict) -> None:
    shaft(d, 'crank3', 'crank4')['from'] = 'crnk3'


CASES = [
    # (id, variant, mutation, key in message, problem regex)
    ('missing engine.bore_m', 'none', _del('engine', 'bore_m'), 'engine.bore_m', 'missing'),
    ('missing engine', 'none', _del('engine'), 'engine', 'missing'),
    ('missing stations', 'none', _del('stations'), 'stations', 'missing'),
    ('missing connections', 'none', _del('connections'), 'connections', 'missing'),
    ('missing limits.front_end_torque_Nm', 'none', _del('limits', 'front_end_torque_Nm'),
     'limits.front_end_torque_Nm', 'missing'),
    ('missing limits', 'none', _del('limits'), 'limits', 'missing'),
    ('missing rubber shear limit', 'rubber', _del('limits', 'rubber_shear_stress_MPa'),
     'limits.rubber_shear_stress_MPa', 'missing'),
    ('missing damper power limit', 'viscous', _del('limits', 'damper_power_W'),
     'limits.damper_power_W', 'missing'),
    ('missing sections.rear_end', 'none', _del('sections', 'rear_end'), 'sections.rear_end', 'missing'),
    ('missing measurement_station', 'none', _del('measurement_station'), 'measurement_station', 'missing'),
    ('missing gear_train_station', 'none', _del('gear_train_station'), 'gear_train_station', 'missing'),
    ('missing silicone coefficient', 'viscous', _del('connections', 0, 'silicone', 'B01'),
     'connections[0].silicone.B01', 'missing'),
    ('missing station inertia', 'none', _del('stations', 2, 'inertia_kgm2'),
     'stations[2].inertia_kgm2', 'missing'),
    ('zero inertia', 'none', _inertia('crank3', 0.0), 'stations[4].inertia_kgm2', r'positive.*0'),
    ('negative inertia', 'rubber', _inertia('ring2', -0.0273), 'stations[1].inertia_kgm2',
     r'positive.*-0\.0273'),
    ('nan inertia', 'none', _inertia('pulley', math.nan), 'stations[0].inertia_kgm2', 'finite'),
    ('text inertia', 'none', _inertia('pulley', 'heavy'), 'stations[0].inertia_kgm2', 'number'),
    ('zero stiffness', 'none', _stiffness('crank3', 'crank4', 0.0), 'connections[4].stiffness_Nm_per_rad',
     'positive'),
    ('negative stiffness', 'none', _stiffness('crank6', 'flywheel', -1.976e6),
     'connections[7].stiffness_Nm_per_rad', 'positive'),
    ('negative rubber stiffness', 'rubber', _set(-7.0e4, 'connections', 0, 'stiffness_Nm_per_rad'),
     'connections[0].stiffness_Nm_per_rad', 'positive'),
    ('negative loss factor', 'none', _set(-0.035, 'connections', 1, 'loss_factor'),
     'connections[1].loss_factor', 'negative'),
    ('unknown connection to', 'none', _rename_conn_to, 'connections[4].to', r"unknown station 'crank44'"),
    ('unknown connection from', 'none', _rename_conn_from, 'connections[4].from', r"unknown station 'crnk3'"),
    ('unknown section station', 'none', _set('fly_wheel', 'sections', 'rear_end', 'to'),
     'sections.rear_end.to', r"unknown station 'fly_wheel'"),
    ('section without shaft', 'none', _set('crank2', 'sections', 'rear_end', 'from'),
     'sections.rear_end', 'no shaft connects'),
    ('unknown absolute damping station', 'none', _set(['crank1', 'crank7'], 'absolute_damping', 'stations'),
     'absolute_damping.stations[1]', r"unknown station 'crank7'"),
    ('unknown measurement station', 'none', _set('front_pulley', 'measurement_station'),
     'measurement_station', r"unknown station 'front_pulley'"),
    ('unknown gear train station', 'none', _set('gears', 'gear_train_station'),
     'gear_train_station', r"unknown station 'gears'"),
    ('not connected', 'none', _unlink_flywheel, 'connections', r'not connected.*flywheel'),
    ('rubber ring not connected', 'rubber', lambda d: d['connections'].pop(1), 'connections',
     r'not connected.*ring2'),
    ('firing order repeated cylinder', 'none', _set([1, 5, 3, 6, 2, 2], 'engine', 'firing_order'),
     'engine.firing_order', 'permutation'),
    ('firing order too short', 'none', _set([1, 5, 3, 6, 2], 'engine', 'firing_order'),
     'engine.firing_order', 'permutation'),
    ('firing order out of range', 'none', _set([1, 5, 3, 7, 2, 4], 'engine', 'firing_order'),
     'engine.firing_order', 'permutation'),
    ('firing order not a list', 'none', _set('153624', 'engine', 'firing_order'),
     'engine.firing_order', 'permutation'),
    ('firing order of floats', 'none', _set([1.0, 5.0, 3.0, 6.0, 2.0, 4.0], 'engine', 'firing_order'),
     'engine.firing_order', 'permutation'),
    ('strokes as a float', 'none', _set(4.0, 'engine', 'strokes'), 'engine.strokes', r'expected 2 or 4.*4\.0'),
    ('two-stroke', 'none', _set(2, 'engine', 'strokes'), 'engine.strokes', 'four-stroke'),
    ('three strokes', 'none', _set(3, 'engine', 'strokes'), 'engine.strokes', r'expected 2 or 4.*3'),
    ('strokes true', 'none', _set(True, 'engine', 'strokes'), 'engine.strokes', r'expected 2 or 4'),
    ('duplicate station', 'none', _duplicate_station, 'stations[3].name', r"duplicate station name 'crank1'"),
    ('cylinder at two stations', 'none', _set(1, 'stations', 3, 'cylinder'), 'stations[3].cylinder',
     'already at station'),
    ('cylinder missing', 'none', lambda d: station(d, 'crank6').pop('cylinder'), 'stations',
     r'no crank throw station for cylinder\(s\) \[6\]'),
    ('speed range reversed', 'none', _set(3000.0, 'engine', 'speed_min_rpm'), 'engine.speed_max_rpm',
     'must exceed'),
    ('warn above error', 'none', _set({'warn': 3000.0, 'error': 2012.0}, 'limits', 'front_end_torque_Nm'),
     'limits.front_end_torque_Nm', 'must not exceed'),
    ('unknown connection type', 'none', _set('spring', 'connections', 0, 'type'), 'connections[0].type',
     "unknown connection type 'spring'"),
    ('stations not a list', 'none', _set({'pulley': 0.017}, 'stations'), 'stations', 'list'),
]


@pytest.mark.parametrize('variant, mutate, key, problem', [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_config_error_names_file_key_and_problem(tmp_path, variant, mutate, key, problem):
    data = raw(variant)
    mutate(data)
    expect_error(write(tmp_path, data), key, problem)


def test_unmodified_dump_loads(tmp_path):
    for variant in ('none', 'viscous', 'rubber'):
        cfg = load_config(write(tmp_path, raw(variant), f'{variant}.yaml'))
        assert cfg.station_names == load_config(variant).station_names


def test_missing_file(tmp_path):
    path = tmp_path / 'nowhere' / 'engine.yaml'
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value) and 'not found' in str(info.value)


def test_directory_instead_of_file(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_config(tmp_path)
    assert str(tmp_path) in str(info.value) and 'cannot read' in str(info.value)


def test_not_yaml_text(tmp_path):
    path = tmp_path / 'broken.yaml'
    path.write_text('engine: {name: x, cylinders: [6\nstations: :\n  - ]]\n', encoding='utf-8')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value) and 'not valid YAML' in str(info.value)


def test_not_yaml_binary_file(tmp_path):
    """A binary file (e.g. a bag or a picture passed by mistake) is a ConfigError too."""
    path = tmp_path / 'engine.yaml'
    path.write_bytes(b'\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe\xfd')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize('text, problem', [('', 'mapping'), ('- a\n- b\n', 'mapping'),
                                           ('just a string\n', 'mapping')])
def test_yaml_that_is_not_a_mapping(tmp_path, text, problem):
    path = tmp_path / 'engine.yaml'
    path.write_text(text, encoding='utf-8')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value) and '<top level>' in str(info.value)
    assert problem in str(info.value)


def test_unknown_variant_name():
    with pytest.raises(ConfigError, match='unknown damper variant'):
        from tva_ros.core.config import shipped_config_path as scp
        scp('hydraulic')


def test_yaml_tags_are_not_executed(tmp_path):
    path = tmp_path / 'engine.yaml'
    path.write_text("engine: !!python/object/apply:os.system ['echo pwned']\n", encoding='utf-8')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert 'not valid YAML' in str(info.value)
