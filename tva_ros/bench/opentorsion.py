"""Cross-check and timing of the no-damper forced response against openTorsion.

``tva bench`` computes the same steady-state forced response with openTorsion
(Aalto-Arotor/openTorsion, MIT licence, on PyPI as ``opentorsion``) in the same run, reports the
ratio of run times and checks that the two answers agree. openTorsion is *not* a dependency of
this package: :func:`ensure_opentorsion` installs it with pip into a cache directory of its own
(``~/.cache/tva_ros/opentorsion`` by default) and imports it from there only while it is needed.

The models are the same by construction:

* every station is an ``opentorsion.Disk`` (inertia, and the absolute damping ``c`` at the crank
  throws); every shaft (and rubber element) an ``opentorsion.Shaft`` given by its stiffness,
  without shaft inertia;
* the hysteretic shaft damping, complex stiffness k (1 + i d), is matched exactly with
  openTorsion's frequency-dependent damping hook: ``Assembly.ss_response(..., C_func=...)``
  takes the damping matrix as a function of the excitation frequency, and
  ``C(Omega) = C_abs + K_loss / Omega`` gives ``i Omega C(Omega) = i K_loss + i Omega C_abs``,
  the tva_ros dynamic stiffness Z(Omega) = K + i K_loss - Omega^2 M + i Omega C_abs exactly.
  K_loss is assembled by openTorsion too (an assembly of the same shafts with stiffness d k).

The forced response is openTorsion's own ``Assembly.ss_response``: one receptance
(K - Omega^2 M + i Omega C)^-1 per frequency, applied to the station torque phasors. All
24 orders x S speeds go into one call, one column per (speed, order).

The viscous damper's film *stiffness* depends on frequency, which ``ss_response`` cannot take
(only C may vary), so the comparison is for configurations without a viscous damper ('none',
and also 'rubber').
"""
from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
import importlib.util
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tva_ros.core.config import EngineConfig, RubberElement, Shaft, load_config
from tva_ros.core.excitation import ORDERS
from tva_ros.core.model import TorsionalModel
from tva_ros.core.response import ModalSolver, solve_orders
from tva_ros.core.units import rpm_to_rad_s

#: What pip installs when openTorsion is missing (pinned, so the benchmark is reproducible).
OPENTORSION_REQUIREMENT = 'opentorsion==0.3.2'
#: openTorsion's runtime dependencies (its package __init__ imports matplotlib for its plots).
OPENTORSION_DEPENDENCIES = ('numpy', 'scipy', 'matplotlib')
PIP_TIMEOUT_S = 300.0
#: Agreement required between the two answers (relative, per speed and order).
RTOL = 1e-6
BENCH_SPEEDS_RPM = np.linspace(1000.0, 2550.0, 300)


class OpenTorsionUnavailable(RuntimeError):
    """openTorsion is not installed and pip could not get it (no network, no index ...)."""


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/tva_ros/opentorsion``, by default ``~/.cache/tva_ros/opentorsion``."""
    base = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(base) / 'tva_ros' / 'opentorsion'


# ---------------------------------------------------------------------------- install / import
def _installed(target_dir: Path) -> bool:
    return (target_dir / 'opentorsion' / '__init__.py').is_file()


def _pip_install(target_dir: Path, requirements: list[str]) -> None:
    """``python -m pip install --no-deps --target target_dir requirements``; raises on failure."""
    cmd = [sys.executable, '-m', 'pip', 'install', '--disable-pip-version-check', '--no-input',
           '--no-deps', '--upgrade', '--target', str(target_dir), '--retries', '1', '--timeout', '15',
           *requirements]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=PIP_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise OpenTorsionUnavailable(
            f'cannot install {" ".join(requirements)} into {target_dir}: {exc}') from None
    if proc.returncode != 0:
        tail = '\n'.join((proc.stderr or proc.stdout or '').strip().splitlines()[-6:])
        raise OpenTorsionUnavailable(
            f'pip could not install {" ".join(requirements)} into {target_dir} '
            f'(exit {proc.returncode}; no network or no package index?):\n{tail}')


@contextlib.contextmanager
def _install_lock(target_dir: Path):
    """Serialise concurrent installs into the same directory (parallel test runs)."""
    target_dir.parent.mkdir(parents=True, exist_ok=True)
    lock_path = target_dir.parent / f'.{target_dir.name}.lock'
    with open(lock_path, 'w') as fh:
        try:
            import fcntl
            fcntl.flock(fh, fcntl.LOCK_EX)
        except ImportError:       # not POSIX: no lock, pip --target is still all-or-nothing enough
            pass
        yield


def _missing_dependencies() -> list[str]:
    return [d for d in OPENTORSION_DEPENDENCIES if importlib.util.find_spec(d) is None]


def ensure_opentorsion(target_dir: Path | str | None = None,
                       requirement: str = OPENTORSION_REQUIREMENT) -> ModuleType:
    """The ``opentorsion`` module, installed into ``target_dir`` first if it is not there.

    Installs with ``pip install --no-deps --target`` (plus any of numpy/scipy/matplotlib the
    running interpreter lacks), imports with ``target_dir`` prepended to ``sys.path`` and removes
    it again afterwards, so nothing else in the process resolves packages from there.
    Raises :class:`OpenTorsionUnavailable` with pip's message if it cannot be installed.
    """
    loaded = sys.modules.get('opentorsion')
    if loaded is not None:
        return loaded
    if target_dir is None and importlib.util.find_spec('opentorsion') is not None:
        return importlib.import_module('opentorsion')     # the pinned test dependency (requirements.txt)
    target = Path(target_dir).expanduser() if target_dir is not None else default_cache_dir()
    if not _installed(target):
        with _install_lock(target):
            if not _installed(target):
                _pip_install(target, [requirement] + _missing_dependencies())
    if not _installed(target):
        raise OpenTorsionUnavailable(f'pip reported success but {target}/opentorsion is missing')
    entry = str(target)
    sys.path.insert(0, entry)
    try:
        importlib.invalidate_caches()
        module = importlib.import_module('opentorsion')
    except ImportError as exc:
        raise OpenTorsionUnavailable(f'openTorsion in {target} does not import: {exc}') from exc
    finally:
        with contextlib.suppress(ValueError):
            sys.path.remove(entry)
    return module


def opentorsion_version(ot: ModuleType) -> str:
    """Installed distribution version of the imported openTorsion module."""
    here = str(Path(ot.__file__).resolve().parents[1])
    for dist in importlib.metadata.distributions(path=[here]):
        if (dist.metadata['Name'] or '').lower() == 'opentorsion':
            return dist.version
    return getattr(ot, '__version__', 'unknown')


# ---------------------------------------------------------------------------- the openTorsion model
def build_assembly(cfg: EngineConfig, ot: ModuleType) -> tuple[Any, Callable[[float], NDArray]]:
    """openTorsion Assembly of ``cfg`` and the damping function C(Omega) for ``ss_response``.

    Node i is tva_ros station i (``cfg.stations`` order). C(Omega) = C_disks + K_loss / Omega,
    with K_loss the assembly of the same shafts with stiffness d k: i Omega C(Omega) is then
    exactly the hysteretic i d k of the shafts plus the viscous absolute damping.
    """
    if cfg.viscous_elements:
        raise ValueError('the openTorsion comparison needs frequency-independent stiffness: '
                         f'configuration {cfg.variant!r} has a viscous damper')
    idx = {s.name: i for i, s in enumerate(cfg.stations)}
    c_abs = np.zeros(len(cfg.stations))
    for s in cfg.absolute_damping_stations:
        c_abs[idx[s]] += cfg.absolute_damping_Nms_per_rad
    disks = [ot.Disk(i, st.inertia_kgm2, c=float(c_abs[i])) for i, st in enumerate(cfg.stations)]
    springs = [c for c in cfg.connections if isinstance(c, (Shaft, RubberElement))]
    shafts = [ot.Shaft(idx[c.front], idx[c.rear], k=c.stiffness_Nm_per_rad, I=0.0, c=0.0)
              for c in springs]
    assembly = ot.Assembly(shafts, disk_elements=disks)
    loss = ot.Assembly([ot.Shaft(idx[c.front], idx[c.rear], k=c.loss_factor * c.stiffness_Nm_per_rad,
                                 I=0.0, c=0.0) for c in springs],
                       disk_elements=[ot.Disk(i, 0.0) for i in range(len(disks))]).K
    c_const = assembly.C

    def c_func(omega: float) -> NDArray:
        return c_const + loss / omega

    return assembly, c_func


def _ot_solve(assembly: Any, c_func: Callable[[float], NDArray], omega: NDArray,
              excitation: NDArray) -> NDArray:
    """openTorsion ``ss_response`` for all (speed, order) pairs in one call: (S, 24, n)."""
    s, n_ord, n = excitation.shape
    freqs = (omega[:, None] * ORDERS[None, :]).ravel()             # (S*24,)
    u = excitation.reshape(s * n_ord, n).T                         # (n, S*24): one column each
    q, _ = assembly.ss_response(u, freqs, C_func=c_func)
    return q.T.reshape(s, n_ord, n)


def relative_difference(a: NDArray, b: NDArray) -> NDArray:
    """max_j |a_j - b_j| / max_j |b_j| over the stations: (S, 24), one per speed and order."""
    scale = np.abs(b).max(axis=-1)
    return np.abs(a - b).max(axis=-1) / np.where(scale > 0, scale, 1.0)


def dominant_orders(theta: NDArray, fraction: float = 0.01) -> NDArray:
    """(S, 24) mask: orders whose largest station amplitude is >= ``fraction`` of the speed's largest."""
    amp = np.abs(theta).max(axis=-1)
    return amp >= fraction * amp.max(axis=-1, keepdims=True)


# ---------------------------------------------------------------------------- benchmark
def bench_inputs(cfg: EngineConfig, speeds_rpm: ArrayLike = BENCH_SPEEDS_RPM, n_samples: int = 720,
                 load: float = 1.0) -> tuple[NDArray, NDArray]:
    """(omega (S,), station torque phasors (S, 24, n)) from the synthetic pressure at each speed."""
    from tva_ros.core.pipeline import Solver
    from tva_ros.core.pressure import SyntheticPressure
    speeds = np.asarray(speeds_rpm, dtype=float)
    trace = SyntheticPressure(cfg.engine).traces_bar(speeds, load, n_samples)       # (S, N)
    p = np.broadcast_to(trace[:, None, :], (speeds.size, cfg.engine.cylinders, n_samples))
    omega = rpm_to_rad_s(speeds)
    _, exc = Solver(cfg).excitation(p, omega)
    return omega, exc


def _median_time(fn: Callable[[], Any], repeat: int) -> tuple[float, list[float]]:
    fn()                                                            # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def compare(cfg: EngineConfig | str = 'none', speeds_rpm: ArrayLike = BENCH_SPEEDS_RPM,
            excitation: NDArray | None = None, *, repeat: int = 5,
            target_dir: Path | str | None = None, ot: ModuleType | None = None,
            rtol: float = RTOL) -> dict[str, Any]:
    """Time and compare the forced response of tva_ros and openTorsion on the same inputs.

    Both models are built once outside the timing; the times are the medians over ``repeat``
    runs (after one warm-up) of the solve alone: tva_ros ``ModalSolver.solve`` (what
    ``Solver.solve`` uses without a viscous damper), tva_ros ``solve_orders`` (direct batched
    solve), and openTorsion ``Assembly.ss_response``. ``ratio`` = opentorsion_s / tva_s.
    ``max_rel_diff`` is the largest :func:`relative_difference` over all speeds and orders,
    ``max_rel_diff_dominant`` the same on the :func:`dominant_orders`; ``same`` is whether
    both are below ``rtol``.
    """
    cfg = load_config(cfg) if isinstance(cfg, str) else cfg
    ot = ensure_opentorsion(target_dir) if ot is None else ot
    speeds = np.asarray(speeds_rpm, dtype=float)
    if excitation is None:
        omega, excitation = bench_inputs(cfg, speeds)
    else:
        omega = rpm_to_rad_s(speeds)
        excitation = np.asarray(excitation, dtype=complex)
    model = TorsionalModel(cfg)
    modal = ModalSolver(model)
    assembly, c_func = build_assembly(cfg, ot)

    tva_s, tva_all = _median_time(lambda: modal.solve(omega, excitation), repeat)
    direct_s, _ = _median_time(lambda: solve_orders(model, omega, excitation), repeat)
    ot_s, ot_all = _median_time(lambda: _ot_solve(assembly, c_func, omega, excitation), repeat)

    theta_tva = modal.solve(omega, excitation)
    theta_direct = solve_orders(model, omega, excitation)
    theta_ot = _ot_solve(assembly, c_func, omega, excitation)
    rel = relative_difference(theta_tva, theta_ot)
    dom = dominant_orders(theta_ot)
    max_rel = float(rel.max())
    max_rel_dom = float(rel[dom].max())
    return dict(
        variant=cfg.variant, n_speeds=int(speeds.size), n_orders=int(ORDERS.size),
        n_stations=int(model.n_stations), repeat=repeat,
        opentorsion_version=opentorsion_version(ot),
        tva_s=tva_s, tva_direct_s=direct_s, opentorsion_s=ot_s, ratio=ot_s / tva_s,
        tva_times_s=tva_all, opentorsion_times_s=ot_all,
        max_rel_diff=max_rel, max_rel_diff_dominant=max_rel_dom,
        max_rel_diff_direct=float(relative_difference(theta_direct, theta_ot).max()),
        same=bool(max_rel < rtol and max_rel_dom < rtol), rtol=rtol,
    )


def format_report(r: dict[str, Any]) -> str:
    """A few lines for ``tva bench``."""
    return (f'forced response, {r["variant"]}, {r["n_speeds"]} speeds x {r["n_orders"]} orders '
            f'(median of {r["repeat"]}):\n'
            f'  tva_ros modal solve      {r["tva_s"] * 1e3:10.3f} ms\n'
            f'  tva_ros direct solve     {r["tva_direct_s"] * 1e3:10.3f} ms\n'
            f'  openTorsion ss_response  {r["opentorsion_s"] * 1e3:10.3f} ms  (openTorsion {r["opentorsion_version"]})\n'
            f'  ratio openTorsion / tva_ros: {r["ratio"]:.1f}\n'
            f'  max relative difference {r["max_rel_diff"]:.2e} (dominant orders '
            f'{r["max_rel_diff_dominant"]:.2e}): {"same answer" if r["same"] else "DIFFERENT"}')


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog='python -m tva_ros.bench.opentorsion', description=__doc__.splitlines()[0])
    ap.add_argument('--variant', default='none', choices=('none', 'rubber'))
    ap.add_argument('--speeds', type=int, default=300)
    ap.add_argument('--repeat', type=int, default=5)
    ap.add_argument('--cache-dir', type=Path, default=None,
                    help=f'where openTorsion is installed (default {default_cache_dir()})')
    a = ap.parse_args(argv)
    try:
        r = compare(a.variant, np.linspace(1000.0, 2550.0, a.speeds), repeat=a.repeat, target_dir=a.cache_dir)
    except OpenTorsionUnavailable as exc:
        print(f'openTorsion comparison skipped: {exc}', file=sys.stderr)
        return 2
    print(format_report(r))
    return 0 if r['same'] else 1


if __name__ == '__main__':
    raise SystemExit(main())
