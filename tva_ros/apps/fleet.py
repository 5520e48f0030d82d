"""Many recorded runs at once: one analysis per bag, a table of all runs, trend plots across them.

``tva analyze BAG [BAG ...] --out DIR`` (two bags or more) analyses each run into its own
subfolder of DIR and writes ``DIR/fleet.csv`` (one row per run) and ``DIR/fleet_trends.png``.
The runs are independent, so they are spread over workers:

- a local process pool (``workers``, the default: one per core), or
- a Dask distributed cluster (``scheduler``: the address of a running ``dask scheduler``); its
  workers must see the bags and DIR at the same paths (a shared file system) and have tva_ros
  installed (``pip install tva_ros[fleet]``).

Each run is a call of a per-run function (``task``, by default ``analyze_run``: the whole
``tva analyze`` of one bag) that returns the run's row; any picklable top-level function with the
same signature can take its place (a calibration over the runs, for instance). The rows do not
depend on where a run was computed (tested: pool, Dask and in-process give the same table).
"""
from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from tva_ros.core.errors import ParameterError

#: Per-run function: (bag, output subfolder, configuration name or file, plots, results bag) -> row.
RunTask = Callable[[str, str, str, bool, bool], dict]

FIXED_COLUMNS = ('run', 'bag', 'start_time_utc', 'duration_s', 'cycles', 'speed_min_rpm', 'speed_max_rpm',
                 'first_error', 'failure')


def run_row(a, bag: Path) -> dict:
    """The fleet.csv row of one finished analysis (``apps.analyze.Analysis``), from its
    ``RunSummary`` (a streamed analysis keeps no per-cycle arrays)."""
    sm = a.summary
    t0_ns = a.inputs.first_ns
    row = {'bag': str(bag),
           'start_time_utc': datetime.fromtimestamp(t0_ns * 1e-9, tz=timezone.utc).isoformat(timespec='milliseconds'),
           'duration_s': float(sm.duration_s), 'cycles': int(sm.cycles),
           'speed_min_rpm': float(sm.speed_min_rpm), 'speed_max_rpm': float(sm.speed_max_rpm)}
    for w in sm.worst.table():
        row[f'worst[{w["name"]}]'] = w['value']
        row[f'unit[{w["name"]}]'] = w['unit']
        row[f'limit[{w["name"]}]'] = w['limit']
        row[f'at_rpm[{w["name"]}]'] = w['speed_rpm']
        row[f'verdict[{w["name"]}]'] = 'FAIL' if w['level'] == 'ERROR' else 'pass'
    for name, power in damper_power_at_critical(a).items():
        row[f'damper_power_at_critical_W[{name}]'] = power
    e = sm.first_error
    row['first_error'] = '' if e is None else f't={e.time_s:.2f} s, {e.speed_rpm:.0f} r/min: {", ".join(e.checks)}'
    row['failure'] = ''
    return row


def damper_power_at_critical(a) -> dict[str, float]:
    """Per damper element: its largest dissipated power within +-1.5 % of the critical speed
    of the first main order on mode I (the damper's mode) inside the engine's range
    (``apps.analyze.damper_critical_speed``); NaN when the run has no cycle there. Run after
    run, the early sign of a failing damper."""
    if a.summary.near_speed_rpm is None:
        return {}
    return a.summary.near_power()


def analyze_run(bag: str, out_dir: str, config: str, plots: bool = True, results_bag: bool = True,
                pitch_files: Sequence[str] = ()) -> dict:
    """The whole ``tva analyze`` of one bag into ``out_dir``; its fleet.csv row (``failure`` set on error).
    ``pitch_files``: ``--pitch-file`` items ([TOPIC=]FILE) for the default encoder."""
    from tva_ros.apps.analyze import run_analyze
    from tva_ros.core.config import load_config
    from tva_ros.core.errors import TvaError
    try:
        pitch = None
        if pitch_files:
            from tva_ros.measurement.channel import DEFAULT_TOPIC
            from tva_ros.measurement.wheel import parse_pitch_files
            pitch = parse_pitch_files(list(pitch_files), [DEFAULT_TOPIC])
        # one process per run: the fleet's workers use the cores already (no helper process)
        a = run_analyze(Path(bag), Path(out_dir), load_config(config), plots=plots, results_bag=results_bag,
                        progress=False, pitch=pitch, processes=1)
    except (TvaError, OSError) as exc:          # a bad run is a row, not the end of the fleet
        return {'bag': str(bag), 'failure': f'{type(exc).__name__}: {exc}'}
    return run_row(a, Path(bag))


def _absolute_pitch(item: str) -> str:
    """[TOPIC=]FILE with FILE made absolute (workers may run elsewhere)."""
    topic, sep, file = str(item).partition('=')
    return f'{topic}={Path(file).resolve()}' if sep else str(Path(item).resolve())


def run_names(bags: Sequence[Path]) -> list[str]:
    """One subfolder name per bag: its name, made unique by a suffix (two runs named 'run')."""
    names: list[str] = []
    for b in bags:
        base = Path(b).name.removesuffix('.mcap').removesuffix('.db3') or 'run'
        name, k = base, 2
        while name in names:
            name, k = f'{base}_{k}', k + 1
        names.append(name)
    return names


def run_fleet(bags: Sequence[Path | str], out_dir: Path | str, config: str = 'rubber', *,
              workers: int | None = None, scheduler: str | None = None, plots: bool = True,
              results_bag: bool = True, task: RunTask = analyze_run, pitch_files: Sequence[str] = ()) -> list[dict]:
    """Analyse every bag into ``out_dir/<run>/``; write fleet.csv and the trend plots; the rows.

    ``workers``: local processes (default: the cores; 1 = in this process). ``scheduler``: a
    Dask distributed scheduler address (tcp://host:8786) instead of the local pool.
    ``pitch_files``: wheel calibrations ([TOPIC=]FILE) applied to every run (one wheel).
    """
    if not bags:
        raise ParameterError('no bag given')
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = run_names([Path(b) for b in bags])
    pitch = tuple(_absolute_pitch(p) for p in pitch_files)
    extra = (pitch,) if pitch else ()
    args = [(str(Path(b).resolve()), str((out / n).resolve()), str(config), plots, results_bag) + extra
            for b, n in zip(bags, names)]
    if scheduler is not None:
        rows = _on_dask(scheduler, task, args)
    else:
        n = (os.cpu_count() or 1) if workers is None else workers
        if n < 1:
            raise ParameterError(f'--workers must be at least 1, got {n}')
        rows = _on_pool(min(n, len(args)), task, args)
    for name, row in zip(names, rows):
        row['run'] = name
    write_fleet_csv(rows, out / 'fleet.csv')
    if plots:
        plot_trends(rows, out / 'fleet_trends.png')
    return rows


def _on_pool(workers: int, task: RunTask, args: list[tuple]) -> list[dict]:
    if workers == 1:
        return [task(*a) for a in args]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    # spawn: a fresh interpreter per worker, as on a cluster (no forked rclpy or matplotlib state)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context('spawn')) as pool:
        return list(pool.map(task, *zip(*args)))


def _on_dask(address: str, task: RunTask, args: list[tuple]) -> list[dict]:
    try:
        from distributed import Client
    except ImportError as exc:
        raise ParameterError('--scheduler needs Dask distributed: pip install "tva_ros[fleet]" '
                             '(or: pip install "dask[distributed]")') from exc
    try:
        client = Client(address, timeout='10s')
    except (OSError, TimeoutError) as exc:
        raise ParameterError(f'cannot reach the Dask scheduler at {address}: {exc}') from exc
    with client:
        futures = client.map(task, *zip(*args), pure=False)
        return client.gather(futures)


def columns(rows: list[dict]) -> list[str]:
    """The fleet.csv header: the fixed columns, then every per-check column in first-seen order."""
    extra: dict[str, None] = {}
    for r in rows:
        for k in r:
            if k not in FIXED_COLUMNS:
                extra[k] = None
    return list(FIXED_COLUMNS[:7]) + list(extra) + list(FIXED_COLUMNS[7:])


def write_fleet_csv(rows: list[dict], path: Path) -> Path:
    def cell(v) -> str:
        if isinstance(v, float):
            return '' if math.isnan(v) else f'{v:.6g}'
        return str(v)
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        head = columns(rows)
        w.writerow(head)
        for r in rows:
            w.writerow([cell(r.get(k, '')) for k in head])
    return path


def plot_trends(rows: list[dict], path: Path) -> Path | None:
    """Run after run: the worst utilisation of every check (% of its limit) and the damper power
    at the critical speed. None if no run was analysed."""
    from tva_ros.apps import plots
    plt = plots.plt
    ok = [r for r in rows if not r.get('failure')]
    if not ok:
        return None
    x = np.arange(len(ok))
    checks = [k[6:-1] for k in ok[0] if k.startswith('worst[')]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 7.5), sharex=True, constrained_layout=True)
    for i, name in enumerate(checks):
        util = [100.0 * r[f'worst[{name}]'] / r[f'limit[{name}]'] if f'limit[{name}]' in r else math.nan for r in ok]
        ax1.plot(x, util, marker='o', color=plots.PALETTE[i % len(plots.PALETTE)], label=name)
    ax1.axhline(100.0, color='red', ls='--', lw=1.4, label='permissible (100 %)')
    ax1.set_ylabel('worst value, % of its limit')
    ax1.set_title('Worst load of each check, run after run', fontsize=10, loc='left')
    ax1.grid(True, alpha=0.4)
    ax1.legend(loc='upper left', bbox_to_anchor=(1.01, 1.0), fontsize=8)
    damper = [k for k in ok[0] if k.startswith('damper_power_at_critical_W[')]
    for i, key in enumerate(damper):
        ax2.plot(x, [r.get(key, math.nan) for r in ok], marker='s', color=plots.PALETTE[i % len(plots.PALETTE)],
                 label=key.replace('damper_power_at_critical_W', 'damper power at critical speed, W '))
    ax2.set_ylabel('power, W')
    ax2.set_title('Damper power at the critical speed (rising: a failing damper)', fontsize=10, loc='left')
    ax2.grid(True, alpha=0.4)
    if damper:
        ax2.legend(loc='upper left', bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax2.set_xticks(x)
    ax2.set_xticklabels([f'{r["run"]}\n{r["start_time_utc"][:16]}' for r in ok], fontsize=7, rotation=30, ha='right')
    ax2.set_xlabel('run (start time, UTC)')
    return plots._save(fig, path)
