"""End-to-end ``tva analyze`` as a user waits for it: time per stage and peak memory.

A foreign recording (written with rosbags, not by tva_ros: speed then a 6 x 720 pressure per
cycle, as a test bed's logger would) is analysed in a fresh interpreter per measurement, so
that the peak resident memory (``ru_maxrss``) is that of one analysis and the interpreter
start-up is measured apart (it is not the command's work). Prints, never asserts.

    .venv/bin/python -m tva_ros.bench.end_to_end --cycles 2000 20000
"""
from __future__ import annotations

import json
import os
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


def _child(bag: str, out: str, plots: bool, results_bag: bool) -> None:
    """In a fresh interpreter: import, then one ``run_analyze``; prints JSON on the last line."""
    import resource
    t0 = time.perf_counter()
    from tva_ros.apps.analyze import run_analyze
    t_import = time.perf_counter() - t0
    t1 = time.perf_counter()
    a = run_analyze(Path(bag), Path(out), load_config('rubber'), plots=plots, results_bag=results_bag)
    wall = time.perf_counter() - t1
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({'cycles': len(a.time_s), 'wall_s': wall, 'import_s': t_import,
                      'stages_s': a.timings, 'peak_rss_mb': peak_mb}))


def measure(bag: Path, out: Path, plots: bool = True, results_bag: bool = True) -> dict:
    """One ``run_analyze`` in a fresh interpreter: wall time (imports excluded), stages, peak RSS."""
    code = ('import sys; from tva_ros.bench.end_to_end import _child; '
            f'_child({str(bag)!r}, {str(out)!r}, {plots}, {results_bag})')
    res = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def end_to_end(cycles: int, tmp: Path) -> tuple[dict, dict]:
    """(the whole command, the analysis alone with --no-plots --no-bag) on one recording."""
    bag = write_foreign_recording(tmp / f'foreign_{cycles}', cycles)
    whole = measure(bag, tmp / f'out_{cycles}')
    alone = measure(bag, tmp / f'out_{cycles}_bare', plots=False, results_bag=False)
    return whole, alone


def print_report(cycles: int, whole: dict, alone: dict) -> None:
    load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    n = whole['cycles']
    print(f'\n{cycles} cycles (load average {load}):')
    print(f'  whole tva analyze : {whole["wall_s"]:6.2f} s = {n / whole["wall_s"]:6.0f} cycles/s, '
          f'peak RSS {whole["peak_rss_mb"]:.0f} MB (imports {whole["import_s"]:.2f} s, not counted)')
    print(f'  analysis alone    : {alone["wall_s"]:6.2f} s = {n / alone["wall_s"]:6.0f} cycles/s, '
          f'peak RSS {alone["peak_rss_mb"]:.0f} MB   (--no-plots --no-bag)')
    print(f'  ratio whole / analysis alone: {whole["wall_s"] / alone["wall_s"]:.2f}')
    print('  stages (s): ' + ', '.join(f'{k} {v:.2f}' for k, v in whole['stages_s'].items()))


def main(argv: list[str] | None = None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog='python -m tva_ros.bench.end_to_end', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--cycles', type=int, nargs='+', default=[5000])
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        for cycles in args.cycles:
            whole, alone = end_to_end(cycles, Path(tmp))
            print_report(cycles, whole, alone)
    return 0


if __name__ == '__main__':
    sys.exit(main())
