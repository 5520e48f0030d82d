"""Packaging checks: colcon build, a plain (non-editable) pip install, package.xml metadata."""
from __future__ import annotations

import ast
import importlib.util
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

PACKAGE = 'tva_ros'
EXECUTABLES = ('tva', 'source', 'solver', 'monitor')
# Not needed to build or install the package (and possibly large).
SKIP_TOP = {'.git', '.venv', '.ci', 'bags', 'test', 'scripts', 'build', 'install', 'log', 'out'}
SKIP_ANY = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info', '.pytest_cache')


def copy_source(repo: Path, dest: Path) -> Path:
    """Copy what a clone of ``repo`` would hold (tracked or not ignored) into ``dest``."""
    try:
        listed = subprocess.run(
            ['git', 'ls-files', '-z', '--cached', '--others', '--exclude-standard'],
            cwd=repo, check=True, capture_output=True).stdout.decode().split('\0')
    except (OSError, subprocess.CalledProcessError):
        listed = None
    if listed is None:  # not a git checkout: copy the tree minus build products
        dest.mkdir(parents=True)
        for item in repo.iterdir():
            if item.name not in SKIP_TOP:
                copy = shutil.copytree if item.is_dir() else shutil.copy2
                copy(item, dest / item.name, **({'ignore': SKIP_ANY} if item.is_dir() else {}))
        return dest
    for rel in filter(None, listed):
        src = repo / rel
        if Path(rel).parts[0] in SKIP_TOP or not src.is_file() or '__pycache__' in rel:
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest / rel)
    return dest


def run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> None:
    """Run ``cmd``; on failure show its output."""
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=120,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, f'{cmd} failed:\n{proc.stdout}\n{proc.stderr}'


def test_colcon_build_installs_executables_and_index(repo_root: Path, tmp_path: Path) -> None:
    ws = tmp_path / 'ws'
    copy_source(repo_root, ws / 'src' / PACKAGE)
    colcon = Path(sys.executable).parent / 'colcon'
    assert colcon.exists(), f'colcon not found beside {sys.executable}'
    env = {**os.environ, 'COLCON_HOME': str(tmp_path / 'colcon_home'),
           'COLCON_LOG_PATH': str(ws / 'log')}
    env.pop('AMENT_PREFIX_PATH', None)
    env.pop('COLCON_PREFIX_PATH', None)
    run([str(colcon), 'build', '--base-paths', 'src', '--build-base', 'build',
         '--install-base', 'install', '--event-handlers', 'console_direct-'], ws, env)
    prefix = ws / 'install' / PACKAGE
    for exe in EXECUTABLES:
        path = prefix / 'lib' / PACKAGE / exe
        assert path.is_file() and os.access(path, os.X_OK), f'missing executable {path}'
    assert (prefix / 'share' / PACKAGE / 'package.xml').is_file()
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()
    if (repo_root / 'launch' / 'tva.launch.py').exists():
        assert (prefix / 'share' / PACKAGE / 'launch' / 'tva.launch.py').is_file()


def can_build_wheel_offline() -> bool:
    """Whether this environment's setuptools can build a wheel (needs `wheel` below 70.1)."""
    return any(importlib.util.find_spec(m) is not None
               for m in ('wheel', 'setuptools.command.bdist_wheel'))


def test_pip_install_ships_package_data(repo_root: Path, tmp_path: Path) -> None:
    src = copy_source(repo_root, tmp_path / 'src')
    target = tmp_path / 'target'
    cmd = [sys.executable, '-m', 'pip', 'install', '-q', '--no-deps',
           '--disable-pip-version-check', '--target', str(target), str(src)]
    if can_build_wheel_offline():
        cmd[4:4] = ['--no-build-isolation', '--no-index']
    run(cmd, tmp_path)
    # no generic executable names (source, solver, ...) on the PATH of a pip install: only tva*
    on_path = sorted(p.name for p in (target / 'bin').iterdir())
    assert on_path and all(name.startswith('tva') for name in on_path), on_path
    assert {'tva', 'tva-solver', 'tva-source', 'tva-monitor', 'tva-recorder'} <= set(on_path), on_path
    data = target / PACKAGE / 'data' / 'mendes2008'
    csvs = sorted(p.name for p in data.glob('*.csv'))
    assert {'pressure_2200rpm_digitised.csv', 'peak_pressure_vs_speed_digitised.csv'} <= set(
        csvs), csvs
    readme = (data / 'README.md').read_text(encoding='utf-8')
    for credit in ('Mendes', '10.1243/14644193JMBD126', 'openTorsion', 'MIT License',
                   'Sampo Laine', 'keep this attribution'):
        assert credit in readme, f'attribution lost: {credit!r}'
    # what the package looks up with tva_ros.core.shipped (no ament index after a pip install)
    shipped = sorted(p.name for p in (target / PACKAGE / 'data' / 'config').iterdir())
    assert {'engine_rubber.yaml', 'tva_params.yaml', 'schedule_runup.yaml', 'schedule_test.yaml',
            'foxglove_layout.json'} <= set(shipped), shipped


def setup_kwargs(setup_py: Path) -> dict[str, object]:
    """Literal keyword arguments of the ``setup()`` call in setup.py (without running it)."""
    tree = ast.parse(setup_py.read_text(encoding='utf-8'))
    consts = {t.id: n.value.value for n in tree.body if isinstance(n, ast.Assign)
              and isinstance(n.value, ast.Constant) for t in n.targets if isinstance(t, ast.Name)}
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == 'setup':
            out: dict[str, object] = {}
            for kw in node.keywords:
                if isinstance(kw.value, ast.Constant):
                    out[str(kw.arg)] = kw.value.value
                elif isinstance(kw.value, ast.Name) and kw.value.id in consts:
                    out[str(kw.arg)] = consts[kw.value.id]
            return out
    raise AssertionError('no setup() call in setup.py')


def test_package_xml_matches_setup_py(repo_root: Path) -> None:
    root = ET.parse(repo_root / 'package.xml').getroot()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == PACKAGE
    assert root.findtext('export/build_type') == 'ament_python'
    kwargs = setup_kwargs(repo_root / 'setup.py')
    assert kwargs.get('name') == PACKAGE
    assert root.findtext('version') == kwargs.get('version'), 'package.xml vs setup.py version'


def test_launch_file_compiles(repo_root: Path) -> None:
    path = repo_root / 'launch' / 'tva.launch.py'
    if not path.exists():
        pytest.skip('no launch file')
    compile(path.read_text(encoding='utf-8'), str(path), 'exec')


# ------------------------------------------------------------------ runtime dependencies
def third_party_imports(package_dir: Path) -> set[str]:
    """Top-level modules imported anywhere in the package that are neither stdlib nor the package."""
    found: set[str] = set()
    for path in package_dir.rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            if isinstance(node, ast.Import):
                found.update(a.name.split('.')[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split('.')[0])
    return {m for m in found if m not in sys.stdlib_module_names and m not in (PACKAGE, '__future__')}


# imported (lazily) only by optional tools, declared as extras in setup.py: the browser benchmark, Dask
OPTIONAL_MODULES = {'playwright': 'playwright', 'dask': 'dask', 'distributed': 'dask'}   # module -> extra


def requirement_name(req: str) -> str:
    import re
    return re.split(r'[<>=!~\[; ]', req, maxsplit=1)[0].lower().replace('_', '-')


def test_install_requires_declares_every_runtime_import(repo_root: Path) -> None:
    """Every third-party module tva_ros imports comes from a distribution in install_requires."""
    import importlib.metadata as md
    tree = ast.parse((repo_root / 'setup.py').read_text(encoding='utf-8'))
    lists: dict = {}
    for n in tree.body:      # the requirement lists of setup.py (ROS, RUNTIME = [...] + ROS, TEST)
        if isinstance(n, ast.Assign) and all(isinstance(t, ast.Name) and t.id.isupper() for t in n.targets):
            exec(compile(ast.Module([n], []), 'setup.py', 'exec'), {}, lists)
    declared = {requirement_name(r) for r in lists['RUNTIME'] + lists['ROS'] + lists['BROWSER'] + lists['FLEET']}
    dists = md.packages_distributions()
    missing = {}
    extras = {requirement_name(r) for r in lists['BROWSER'] + lists['FLEET']}
    assert set(OPTIONAL_MODULES.values()) <= extras, 'an optional module without its extra in setup.py'
    for module in sorted(third_party_imports(repo_root / PACKAGE) - set(OPTIONAL_MODULES)):
        owners = {d.lower().replace('_', '-') for d in dists.get(module, [])}
        assert owners, f'{module} is imported by tva_ros but no installed distribution provides it'
        # the ROS wheels: one distribution per ROS package (ros-std-msgs ...), pulled in by the ros-jazzy-* ones
        if not owners & declared and not any(o.startswith('ros-') for o in owners):
            missing[module] = sorted(owners)
    assert not missing, f'imported by tva_ros but not in install_requires: {missing}'
    reqs = {requirement_name(l) for l in (repo_root / 'requirements.txt').read_text().splitlines()
            if l.strip() and not l.startswith('#')}
    browser = {requirement_name(r) for r in lists['BROWSER']}     # installed by scripts/install_test_deps.sh
    assert declared - {'setuptools'} - browser <= reqs, 'requirements.txt must hold the runtime dependencies too'
    test_extra = {requirement_name(r) for r in lists['TEST']}
    assert test_extra <= reqs and 'opentorsion' in test_extra


def test_pip_install_into_a_fresh_venv_gives_a_working_tva(repo_root: Path, tmp_path: Path) -> None:
    """`pip install .` (with its dependencies) into an empty venv: `tva` on the venv's PATH works.

    Uses pip's configured indexes / wheel cache (about a minute); the same interpreter version as
    the test environment.
    """
    src = copy_source(repo_root, tmp_path / 'src')
    venv = tmp_path / 'venv'
    run([sys.executable, '-m', 'venv', str(venv)], tmp_path)
    py = venv / 'bin' / 'python'
    proc = subprocess.run([str(py), '-m', 'pip', 'install', '-q', '--disable-pip-version-check', str(src)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=900, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    tva = venv / 'bin' / 'tva'
    assert tva.is_file(), sorted(p.name for p in (venv / 'bin').iterdir())
    env = {k: v for k, v in os.environ.items() if k not in ('PYTHONPATH', 'VIRTUAL_ENV')}
    env['PATH'] = f'{venv / "bin"}:{env.get("PATH", "")}'
    out = subprocess.run(['tva', 'modes', 'rubber', '--json'], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and '"natural_frequencies_hz"' in out.stdout, out
    sweep = subprocess.run(['tva', 'sweep', 'none', '--out', str(tmp_path / 'sweep'), '--rpm-step', '250',
                            '--no-plots'], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert sweep.returncode == 0, sweep.stderr                # tqdm, PyYAML, numpy from install_requires
    assert (tmp_path / 'sweep' / 'amplitudes.csv').is_file()
    modules = sorted(third_party_imports(repo_root / PACKAGE) - set(OPTIONAL_MODULES))
    check = subprocess.run([str(py), '-c', 'import importlib, sys; [importlib.import_module(m) for m in sys.argv[1:]]; '
                            'import tva_ros.apps.live, tva_ros.ros.nodes.solver, tva_ros.apps.dashboard', *modules],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert check.returncode == 0, check.stderr[-2000:]       # rclpy & co. for tva launch, foxglove for dashboard
