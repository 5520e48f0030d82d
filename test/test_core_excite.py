"""``Solver.excite`` / ``Solver.response``: the excitation transformed once, solved by any solver
of the same engine (the calibration's residuals), equal to the plain solve to the last bit."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tva_ros.core.config import VARIANTS, load_config
from tva_ros.core.pipeline import InputError, Solver
from tva_ros.core.pressure import SyntheticPressure
from tva_ros.core.response import solve_orders


def cycles(cfg, n: int = 7):
    e = cfg.engine
    speed = np.linspace(e.speed_min_rpm, e.speed_max_rpm, n)
    p = np.stack([SyntheticPressure(e).traces_bar(np.full(e.cylinders, s), np.linspace(0.8, 1.0, e.cylinders))
                  for s in speed])
    return speed, p


@pytest.mark.parametrize('variant', VARIANTS + ('viscous, several-films path',))
def test_response_equals_solve(variant):
    cfg = load_config(variant.split(',')[0])
    speed, p = cycles(cfg)
    s = Solver(cfg)
    if variant.endswith('several-films path'):
        s.modal = None                   # the direct solve per order of several viscous films
    theta = s.response(s.excite(speed, p))
    np.testing.assert_array_equal(theta, s.solve(speed, p).theta)


@pytest.mark.parametrize('variant', VARIANTS)
def test_another_damping_solves_the_same_excitation(variant):
    """A solver of other damping (what a calibration varies) takes the first one's excitation and
    gives its own solve's angles, and they differ from the first solver's (the test can fail)."""
    cfg = load_config(variant)
    other = replace(cfg, absolute_damping_Nms_per_rad=cfg.absolute_damping_Nms_per_rad * 3.0)
    speed, p = cycles(cfg)
    ex = Solver(cfg).excite(speed, p)
    theta = Solver(other).response(ex)
    np.testing.assert_array_equal(theta, Solver(other).solve(speed, p).theta)
    assert not np.allclose(theta, Solver(cfg).response(ex), rtol=1e-3)
    # and against the textbook direct solve of the other model (independent of the modal path)
    s = Solver(other)
    omega = ex.omega
    _, exc = s.excitation(p, omega)
    np.testing.assert_allclose(theta, solve_orders(s.model, omega, exc), rtol=1e-8, atol=1e-14)


def test_excitation_of_another_engine_is_refused():
    cfg = load_config('none')
    speed, p = cycles(cfg)
    ex = Solver(cfg).excite(speed, p)
    bigger = replace(cfg, engine=replace(cfg.engine, stroke_m=cfg.engine.stroke_m * 1.1))
    with pytest.raises(ValueError, match='another engine or shaft layout'):
        Solver(bigger).response(ex)


def test_excite_validates():
    cfg = load_config('none')
    speed, p = cycles(cfg)
    bad = p.copy()
    bad[2, 0, 5] = np.nan
    with pytest.raises(InputError):
        Solver(cfg).excite(speed, bad)
