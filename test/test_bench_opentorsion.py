"""The no-damper forced response agrees with openTorsion's.

openTorsion is a pinned test dependency (requirements.txt, installed with the rest by
scripts/env.sh): this cross-check, the suite's only third-party numerical reference, always
runs; it fails (never skips) when openTorsion is missing.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tva_ros.bench import opentorsion as bo
from tva_ros.core.pipeline import Solver
from tva_ros.core.config import load_config
from tva_ros.core.excitation import ORDERS
from tva_ros.core.model import TorsionalModel
from tva_ros.core.response import ModalSolver, solve_orders

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def ot():
    """openTorsion as installed with the test requirements, at the pinned version."""
    import opentorsion
    pinned = next(line.strip() for line in (REPO / 'requirements.txt').read_text().splitlines()
                  if line.strip().startswith('opentorsion=='))
    assert pinned == bo.OPENTORSION_REQUIREMENT
    return opentorsion


@pytest.fixture(scope='module')
def cfg():
    return load_config('none')


@pytest.fixture(scope='module')
def speeds(cfg):
    """A few speeds, including the 6/I and 7.5/I resonances (where the solve is least forgiving)."""
    crit = {c.label: c.speed_rpm for c in Solver(cfg).critical_speeds}
    return np.array([1000.0, crit['6/I'], crit['7.5/I'], 2000.0, 2550.0])


def test_same_amplitudes_as_opentorsion(ot, cfg, speeds):
    omega, exc = bo.bench_inputs(cfg, speeds)
    theta_ot = bo._ot_solve(*bo.build_assembly(cfg, ot), omega, exc)
    theta_tva = ModalSolver(TorsionalModel(cfg)).solve(omega, exc)       # what Solver uses
    theta_direct = solve_orders(TorsionalModel(cfg), omega, exc)
    assert theta_ot.shape == theta_tva.shape == (speeds.size, ORDERS.size, 9)
    dom = bo.dominant_orders(theta_ot)
    major = np.isin(ORDERS, (3.0, 6.0))
    assert dom[:, major].all()
    for theta in (theta_tva, theta_direct):
        rel = bo.relative_difference(theta, theta_ot)
        assert rel[dom].max() < 1e-6
        assert rel.max() < 1e-6


def test_damping_is_matched_not_vacuous(ot, cfg, speeds):
    """Without the loss-factor term the answers differ: the comparison does see the damping."""
    _, exc = bo.bench_inputs(cfg, speeds[1:2])                          # at 6/I
    assembly, c_func = bo.build_assembly(cfg, ot)
    model = TorsionalModel(cfg)
    np.testing.assert_allclose(assembly.M, model.M, rtol=0, atol=0)
    np.testing.assert_allclose(assembly.K, model.K, rtol=1e-15)
    np.testing.assert_allclose(c_func(100.0) * 100.0, model.K_loss + 100.0 * model.C_abs, rtol=1e-12)
    omega = speeds[1:2] * 2 * np.pi / 60
    full = bo._ot_solve(assembly, c_func, omega, exc)
    viscous_only = bo._ot_solve(assembly, lambda w: assembly.C, omega, exc)
    assert bo.relative_difference(viscous_only, full)[0, ORDERS == 6.0].item() > 0.1


def test_compare_reports_times_and_ratio(ot):
    r = bo.compare('none', np.linspace(1000.0, 2550.0, 12), repeat=1, ot=ot)
    assert r['same'] and r['max_rel_diff'] < 1e-6
    assert r['tva_s'] > 0 and r['opentorsion_s'] > 0
    assert r['ratio'] == pytest.approx(r['opentorsion_s'] / r['tva_s'])
    assert r['opentorsion_version'] == bo.OPENTORSION_REQUIREMENT.split('==')[1]
    assert 'same answer' in bo.format_report(r)


def test_viscous_damper_is_refused(ot):
    with pytest.raises(ValueError, match='viscous damper'):
        bo.build_assembly(load_config('viscous'), ot)


def test_pip_failure_is_a_clear_error(tmp_path, monkeypatch):
    def failing_run(cmd, **kw):
        assert '--target' in cmd and str(tmp_path / 'ot') in cmd
        return subprocess.CompletedProcess(cmd, 1, '', 'ERROR: Could not find a version that satisfies '
                                                       'the requirement opentorsion')
    monkeypatch.delitem(sys.modules, 'opentorsion', raising=False)
    monkeypatch.setattr(bo.subprocess, 'run', failing_run)
    with pytest.raises(bo.OpenTorsionUnavailable, match='pip could not install opentorsion'):
        bo.ensure_opentorsion(tmp_path / 'ot')


def test_not_a_dependency_of_the_package():
    """Importing the module imports no openTorsion, and the install dir is not left on sys.path."""
    code = ('import sys, tva_ros.bench.opentorsion as b; assert "opentorsion" not in sys.modules; '
            'd = str(b.default_cache_dir()); assert d not in sys.path')
    subprocess.run([sys.executable, '-c', code], check=True, timeout=60)
    assert str(bo.default_cache_dir()) not in sys.path
