"""Unknown keys in an engine configuration are errors: ``file: path: unknown key 'x'; did you mean 'y'?``.

Every key of every shipped configuration, misspelt, must give a ConfigError (an optional key
misspelt used to be ignored, and the check it enables silently disappeared from the results).
"""
from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from tva_ros.core.config import ConfigError, load_config, parse_config

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted([*REPO.glob('config/engine_*.yaml'), *REPO.glob('tva_ros/data/config/engine_*.yaml')])


def key_paths(node, path=()):
    """Every (path, key) of the mappings in a YAML document, lists indexed."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield path, k
            yield from key_paths(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from key_paths(v, path + (i,))


def at(doc, path):
    for p in path:
        doc = doc[p]
    return doc


@pytest.mark.parametrize('path', SHIPPED, ids=lambda p: str(p.relative_to(REPO)))
def test_every_shipped_configuration_loads(path):
    assert load_config(path).stations


def test_misspelt_optional_key_named_with_suggestion():
    doc = yaml.safe_load((REPO / 'config/engine_rubber.yaml').read_text())
    i, conn = next((i, c) for i, c in enumerate(doc['connections']) if 'outer_radius_m' in c)
    conn['outer_radius_mm'] = conn.pop('outer_radius_m')
    with pytest.raises(ConfigError) as err:
        parse_config(doc, 'cell3.yaml')
    assert str(err.value) == (f"cell3.yaml: connections[{i}]: unknown key 'outer_radius_mm'; "
                              f"did you mean 'outer_radius_m'?")


def test_unknown_key_without_a_close_match_lists_the_known_ones():
    doc = yaml.safe_load((REPO / 'config/engine_none.yaml').read_text())
    doc['engine']['colour'] = 'red'
    with pytest.raises(ConfigError) as err:
        parse_config(doc, 'e.yaml')
    text = str(err.value)
    assert text.startswith("e.yaml: engine: unknown key 'colour' (known keys: ")
    assert 'bore_m' in text and 'cylinders' in text


@pytest.mark.parametrize('variant', ['none', 'rubber', 'viscous'])
def test_every_key_misspelt_is_an_error(variant):
    """Each key of the shipped file with one letter appended: a ConfigError, never ignored."""
    base = yaml.safe_load((REPO / f'config/engine_{variant}.yaml').read_text())
    parse_config(copy.deepcopy(base), 'ok.yaml')
    named_maps = {('sections',), ('fatigue', 'sections')}     # keys are names there, not settings
    tried = unknown = 0
    for path, key in key_paths(base):
        if tuple(p for p in path if not isinstance(p, int)) in named_maps:
            continue
        doc = copy.deepcopy(base)
        parent = at(doc, path)
        parent[f'{key}x'] = parent.pop(key)
        with pytest.raises(ConfigError) as err:
            parse_config(doc, 'typo.yaml')
        assert str(err.value).startswith('typo.yaml: ')
        unknown += f"unknown key '{key}x'" in str(err.value)
        tried += 1
    assert tried > 30 and unknown > 0
