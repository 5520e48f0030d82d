"""``tva``: every bad-input error (a ``TvaError``) is printed once as ``tva <verb>: <message>``
with exit code 2 and no traceback; a real bug keeps its traceback; ``--debug`` shows it for both.

The expected message is the one the failing function raises when called directly (the CLI must
pass it on unchanged), and it must name the file and key at fault.
"""
from __future__ import annotations

import contextlib
import io
from pathlib import Path

import pytest
import yaml

from tva_ros.apps import cli
from tva_ros.bags import BagError, open_bag
from tva_ros.core.config import ConfigError, load_config, shipped_config_path
from tva_ros.core.errors import ParameterError, TvaError
from tva_ros.core.pipeline import InputError
from tva_ros.sim.schedule import ScheduleError, load_schedule


def run_cli(argv: list) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def raised(fn, *args) -> Exception:
    """The error ``fn(*args)`` raises (the test fails if it raises none)."""
    with pytest.raises(TvaError) as info:
        fn(*args)
    return info.value


@pytest.fixture
def broken_config(tmp_path) -> Path:
    """The shipped rubber configuration with an impossible cylinder count."""
    data = yaml.safe_load(shipped_config_path('rubber').read_text())
    data['engine']['cylinders'] = 0
    path = tmp_path / 'broken_engine.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture
def no_nodes(monkeypatch):
    """tva launch / demo must fail before starting any node."""
    from tva_ros.apps import live

    def refuse(*_a, **_k):
        raise AssertionError('nodes were started despite the bad input')
    monkeypatch.setattr(live, 'run_live', refuse)


def params_file(tmp_path: Path, common: dict, source: dict) -> Path:
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': common},
                                    'tva_source': {'ros__parameters': source}}))
    return path


@pytest.mark.parametrize('cls', [ConfigError, InputError, ScheduleError, BagError, ParameterError])
def test_bad_input_errors_share_the_base_class(cls):
    assert issubclass(cls, TvaError) and issubclass(cls, ValueError)   # `except ValueError` still works


def test_broken_config(broken_config):
    exc = raised(load_config, broken_config)
    assert isinstance(exc, ConfigError) and str(broken_config) in str(exc) and 'engine.cylinders' in str(exc)
    for argv in (['modes', broken_config], ['sweep', broken_config, '--out', broken_config.parent / 'o'],
                 ['dashboard', '--layout-out', broken_config.parent / 'l.json', '--config', broken_config]):
        code, out, err = run_cli(argv)
        assert (code, err) == (2, f'tva {argv[0]}: {exc}\n'), (argv, code, err)
        assert out == ''
    assert not (broken_config.parent / 'o').exists() and not (broken_config.parent / 'l.json').exists()


def test_missing_bag(tmp_path):
    missing = tmp_path / 'no_such_bag'
    exc = raised(open_bag, missing)
    assert isinstance(exc, BagError) and str(missing) in str(exc)
    for verb in ('analyze', 'recover'):
        argv = [verb, missing, '--out', tmp_path / f'out_{verb}']
        code, out, err = run_cli(argv)
        assert (code, err) == (2, f'tva {verb}: {exc}\n'), (verb, code, err)
        assert 'Traceback' not in out + err


def test_bad_schedule(tmp_path, no_nodes):
    schedule = tmp_path / 'bad_schedule.yaml'
    schedule.write_text('segments:\n  - steady: {speed_rpm: 1500.0, duration_s: 10.0}\n'
                        '  - ramp: {from_rpm: 1500.0, to_rpm: 2000.0, rate_rpm_per_s: -5.0}\n')
    exc = raised(load_schedule, schedule)
    assert isinstance(exc, ScheduleError)
    assert str(schedule) in str(exc) and 'segments[1]' in str(exc) and 'rate_rpm_per_s' in str(exc)
    params = params_file(tmp_path, {'config': 'rubber'}, {'profile': 'schedule', 'schedule_file': str(schedule)})
    code, out, err = run_cli(['launch', '--params', params])
    assert (code, err) == (2, f'tva launch: {exc}\n'), (code, err)
    assert out == ''


def test_broken_config_in_a_parameter_file(tmp_path, broken_config, no_nodes):
    exc = raised(load_config, broken_config)
    params = params_file(tmp_path, {'config': str(broken_config)}, {'profile': 'steady'})
    code, _, err = run_cli(['demo', '--params', params, '--out', tmp_path / 'out'])
    assert (code, err) == (2, f'tva demo: {exc}\n'), (code, err)


def test_bad_option(tmp_path):
    code, out, err = run_cli(['sweep', 'none', '--out', tmp_path, '--rpm-min', '2000', '--rpm-max', '1500'])
    assert (code, err) == (2, 'tva sweep: --rpm-max (1500) must exceed --rpm-min (2000)\n')
    code, _, err = run_cli(['sweep', 'none', '--out', tmp_path, '--samples', '10', '--no-plots'])
    assert code == 2 and err.startswith('tva sweep: pressure has 10 samples per cycle'), err


def test_debug_shows_the_traceback(broken_config):
    with pytest.raises(ConfigError, match='engine.cylinders'):
        cli.main(['--debug', 'modes', str(broken_config)])
    assert cli.main(['--debug', 'modes', 'none', '--json']) == 0      # --debug alone changes nothing else


def test_a_bug_is_not_hidden(monkeypatch):
    """An exception that is not a TvaError propagates (its traceback is printed by Python)."""
    from tva_ros.core import pipeline

    def broken(*_a, **_k):
        raise ZeroDivisionError('a bug')
    monkeypatch.setattr(pipeline, 'Solver', broken)
    with pytest.raises(ZeroDivisionError):
        cli.main(['modes', 'none'])
