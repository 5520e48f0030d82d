"""End-to-end ``tva analyze`` as a user waits for it: time per stage and peak memory.

A foreign recording (written with rosbags, not by tva_ros: speed then a 6 x 720 pressure per
cycle, as a test bed's logger would) is analysed in a fresh interpreter per measurement, as
``tva analyze`` runs: the process's wall time with the interpreter start-up (what a user waits
for) and net of it (the start-up of a bare ``python -c pass`` measured apart: it is the same for
every command), its CPU time and peak resident memory (``os.wait4``: that process alone), and the
time per stage. The whole command beside the analysis alone (``--no-plots --no-bag``) on the
same bag. Prints, never asserts; a shared machine's load shows in the figures (printed), and
so does its parallel capacity before and after (``parallel_capacity``: on a virtual machine
whose host is busy, its two cores may give one core's worth). ``--rounds N`` alternates the
two N times on the same bag and prints each round and the medians.

    .venv/bin/python -m tva_ros.bench.end_to_end --cycles 2000 20000
    .venv/bin/python -m tva_ros.bench.end_to_end --cycles 5000 --rounds 5
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tva_ros.core.config import load_config
from tva_ros.core.pressure import SyntheticPressure
from tva_ros.sim.clock import cycle_period_s


def write_foreign_recording(path: Path, cycles: int, rpm: tuple[float, float] = (1000.0, 2550.0),
                            n_samples: int = 720, seed: int = 0) -> Path:
    """A run-up of ``cycles`` cycles written with rosbags' own writer and typestore (MCAP)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    f64 = store.types['std_msgs/msg/Float64']
    dim = store.types['std_msgs/msg/MultiArrayDimension']
    layout = store.types['std_msgs/msg/MultiArrayLayout']
    arr = store.types['std_msgs/msg/Float64MultiArray']
    engine = load_config('rubber').engine
    n_cyl = engine.cylinders
    model = SyntheticPressure(engine)
    spread = 1.0 + 0.02 * np.random.default_rng(seed).uniform(-1, 1, n_cyl)
    lay = layout(dim=[dim(label='cylinder', size=n_cyl, stride=n_cyl * n_samples),
                      dim(label='crank_angle', size=n_samples, stride=n_samples)], data_offset=0)
    speeds = np.linspace(rpm[0], rpm[1], cycles)
    t = 1_000_000_000
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_speed = w.add_connection('/engine/speed', 'std_msgs/msg/Float64', typestore=store)
        c_p = w.add_connection('/engine/cylinder_pressure', 'std_msgs/msg/Float64MultiArray', typestore=store)
        for start in range(0, cycles, 500):             # the traces in blocks: bounded memory
            block = speeds[start:start + 500]
            traces = model.traces_bar(block, 1.0, n_samples)
            for n, trace in zip(block, traces):
                p = 1.0 + (trace[None, :] - 1.0) * spread[:, None]
                w.write(c_speed, t, store.serialize_cdr(f64(data=float(n)), 'std_msgs/msg/Float64'))
                w.write(c_p, t + 1_000_000, store.serialize_cdr(arr(layout=lay, data=p.ravel()),
                                                                'std_msgs/msg/Float64MultiArray'))
                t += int(cycle_period_s(n) * 1e9)
    return path


def _child(bag: str, out: str, plots: bool, results_bag: bool, result: str) -> None:
    """In a fresh interpreter: import, then what ``tva analyze`` does (``run_analyze``, the summary
    printed); writes its figures as JSON to ``result``."""
    t0 = time.perf_counter()
    from tva_ros.apps.analyze import run_analyze, summary_text
    t_import = time.perf_counter() - t0
    t1 = time.perf_counter()
    a = run_analyze(Path(bag), Path(out), load_config('rubber'), plots=plots, results_bag=results_bag, progress=False)
    summary_text(a, Path(bag))
    wall = time.perf_counter() - t1
    helper_cpu = {k.removeprefix('helper: '): v for k, v in a.cpu_timings.items() if k.startswith('helper: ')}
    main_cpu = {k: v for k, v in a.cpu_timings.items() if not k.startswith('helper: ')}
    Path(result).write_text(json.dumps({'cycles': a.summary.cycles, 'wall_s': wall, 'import_s': t_import,
                                        'stages_s': a.timings, 'helper_cpu_s': helper_cpu, 'main_cpu_s': main_cpu,
                                        'helper_peak_rss_mb': a.helper_peak_rss_mb}))


def _run(argv: list[str], log: Path, env: dict | None = None) -> tuple[float, dict]:
    """Run a command to completion: (wall s, its own rusage: cpu_s, peak_rss_mb; the CPU of
    the children it waited for, its helper process, is included, not their memory)."""
    with open(log, 'w') as f:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT,
                                env=None if env is None else {**os.environ, **env})
        _, status, ru = os.wait4(proc.pid, 0)          # this child's own rusage (RUSAGE_CHILDREN is a max over all)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise RuntimeError(f'{" ".join(argv[:3])} ... failed ({proc.returncode}): {log.read_text()[-2000:]}')
    return wall, {'cpu_s': ru.ru_utime + ru.ru_stime, 'peak_rss_mb': ru.ru_maxrss / 1024.0}


def startup_s(repeat: int = 3) -> float:
    """Interpreter start-up of this environment (``python -c pass``: the ROS wheels' .pth re-executes
    it), the median of ``repeat``: what the end-to-end figure is net of."""
    with tempfile.TemporaryDirectory() as tmp:
        return statistics.median(_run([sys.executable, '-c', 'pass'], Path(tmp) / 'log')[0] for _ in range(repeat))


def measure(bag: Path, out: Path, plots: bool = True, results_bag: bool = True, processes: int | None = None) -> dict:
    """One ``tva analyze`` in a fresh interpreter: ``total_s`` (the process, start-up included),
    ``wall_s`` (the command's work: imports and analysis, start-up excluded), ``import_s`` of
    tva_ros' analyze module, stages, cpu and peak RSS of that process."""
    out.mkdir(parents=True, exist_ok=True)
    result = out / 'bench.json'
    code = ('from tva_ros.bench.end_to_end import _child; '
            f'_child({str(bag)!r}, {str(out)!r}, {plots}, {results_bag}, {str(result)!r})')
    env = None if processes is None else {'TVA_ANALYZE_PROCESSES': str(processes)}
    total, usage = _run([sys.executable, '-c', code], out / 'bench.log', env)
    m = json.loads(result.read_text())
    m['wall_s'] += m['import_s']                 # the imports are the command's (matplotlib among them)
    m.update(usage, total_s=total)
    return m


def print_report(cycles: int, whole: dict, alone: dict, startup: float, single: dict | None = None) -> None:
    load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    n = whole['cycles']
    print(f'\n{cycles} cycles (load average {load}; interpreter start-up {startup:.2f} s):')
    rows = [('whole tva analyze', whole), ('analysis alone', alone)] + ([('whole, one process', single)] if single else [])
    for name, m in rows:
        net = m['total_s'] - startup
        print(f'  {name:18s}: {m["total_s"]:6.2f} s with start-up, {net:6.2f} s net = {n / net:6.0f} cycles/s '
              f'(cpu {m["cpu_s"]:.2f} s), peak RSS {m["peak_rss_mb"]:.0f} MB'
              + ('   (--no-plots --no-bag)' if m is alone else ''))
    print(f'  ratio whole / analysis alone (net): {(whole["total_s"] - startup) / (alone["total_s"] - startup):.2f}')
    print('  stages of the whole command (s): ' + ', '.join(f'{k} {v:.2f}' for k, v in whole['stages_s'].items())
          + f'; imports {whole["import_s"]:.2f}')
    if whole.get('main_cpu_s'):
        print('  CPU of its main thread (s): ' + ', '.join(f'{k} {v:.2f}' for k, v in whole['main_cpu_s'].items())
              + f'; total {sum(whole["main_cpu_s"].values()):.2f}')
    if whole.get('helper_cpu_s'):
        print('  its helper process (CPU s): ' + ', '.join(f'{k} {v:.2f}' for k, v in whole['helper_cpu_s'].items())
              + f'; peak RSS {whole["helper_peak_rss_mb"]:.0f} MB')


def _spin(n: int) -> None:
    s = 0
    for i in range(n):
        s += i * i


def parallel_capacity(n: int = 3_000_000) -> float:
    """Cores' worth of CPU this machine gives two processes at once right now: 2 x the time of a
    fixed pure-Python loop alone over the time of two copies of it at the same time (forked).
    About 2 on two free cores; about 1 when the virtual machine's two cores share one's worth
    (a busy host): then no split over two processes can shorten a command, and the ratio of the
    whole command to the analysis alone says so."""
    t0 = time.perf_counter()
    _spin(n)
    one = time.perf_counter() - t0
    t0 = time.perf_counter()
    pid = os.fork()
    if pid == 0:
        try:
            _spin(n)
        finally:
            os._exit(0)
    _spin(n)
    os.waitpid(pid, 0)
    two = time.perf_counter() - t0
    return capacity_of(one, two)


def capacity_of(one_s: float, two_s: float) -> float:
    """Two processes' work over the time they took together, in units of one alone's: 2 x one / two."""
    return 2.0 * one_s / two_s


def print_rounds(rounds: list[tuple[dict, dict]], startup: float) -> None:
    """Each round's net figures and their medians (whole, alone, ratio), when several rounds alternated."""
    nets = [(w['total_s'] - startup, a['total_s'] - startup) for w, a in rounds]
    for i, (w, a) in enumerate(nets, 1):
        print(f'  round {i}: whole {w:.2f} s, alone {a:.2f} s net, ratio {w / a:.2f}')
    w = statistics.median(x for x, _ in nets)
    a = statistics.median(y for _, y in nets)
    n = rounds[0][0]['cycles']
    print(f'  median of {len(nets)} rounds: whole {w:.2f} s net = {n / w:.0f} cycles/s, alone {a:.2f} s net = '
          f'{n / a:.0f} cycles/s, ratio {w / a:.2f}')


def main(argv: list[str] | None = None) -> int:
    import argparse
    import shutil
    p = argparse.ArgumentParser(prog='python -m tva_ros.bench.end_to_end', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--cycles', type=int, nargs='+', default=[5000])
    p.add_argument('--one-process', action='store_true',
                   help='also the whole command in one process (TVA_ANALYZE_PROCESSES=1)')
    p.add_argument('--rounds', type=int, default=1,
                   help='whole command and analysis alone alternated this many times on the same bag: the '
                        'medians beside each round (a shared machine varies by more than most changes)')
    args = p.parse_args(argv)
    if args.rounds < 1:
        p.error('--rounds must be at least 1')
    startup = startup_s()
    print(f'parallel capacity before: {parallel_capacity():.2f} cores (2 x one process alone / two at once)')
    with tempfile.TemporaryDirectory() as tmp:
        for cycles in args.cycles:
            bag = write_foreign_recording(Path(tmp) / f'foreign_{cycles}', cycles)
            rounds = []
            for r in range(args.rounds):
                whole = measure(bag, Path(tmp) / f'out_{cycles}')
                alone = measure(bag, Path(tmp) / f'out_{cycles}_bare', plots=False, results_bag=False)
                rounds.append((whole, alone))
            single = measure(bag, Path(tmp) / f'out_{cycles}_one', processes=1) if args.one_process else None
            shutil.rmtree(bag, ignore_errors=True)          # a 20 000-cycle bag is 0.7 GB
            print_report(cycles, *rounds[-1], startup, single)
            if args.rounds > 1:
                print_rounds(rounds, startup)
    print(f'parallel capacity after: {parallel_capacity():.2f} cores')
    return 0


if __name__ == '__main__':
    sys.exit(main())
