"""``tva bench``: measured speed and memory of the core, the offline analysis and the live graph.

Every figure is the median and spread (min .. max) over repeated runs, printed as a table
with the machine's core count. Nothing here asserts a target: the numbers are for the reader.
"""
from __future__ import annotations

import math
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tva_ros.ros import topics as T
from tva_ros.core.pipeline import Solver
from tva_ros.core.config import VARIANTS, load_config
from tva_ros.core.pressure import SyntheticPressure
from tva_ros.sim.clock import cycle_period_s

NOMINAL_RPM = 2550.0


@dataclass
class Row:
    what: str
    values: list[float]
    unit: str
    note: str = ''

    def cells(self) -> tuple[str, str, str]:
        v = sorted(self.values)
        med = statistics.median(v)
        return (f'{med:.4g} {self.unit}', f'{v[0]:.4g} .. {v[-1]:.4g}', self.note)


def _timeit(fn, repeat: int, number: int) -> list[float]:
    """Seconds per call, one value per repeat (each the mean over ``number`` calls)."""
    fn()
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        out.append((time.perf_counter() - t0) / number)
    return out


def bench_core(repeat: int = 7) -> list[Row]:
    rows = []
    for variant in VARIANTS:
        cfg = load_config(variant)
        solver = Solver(cfg)
        model = SyntheticPressure(cfg.engine)
        for n_samples, label in ((720, '1 deg'), (7200, '0.1 deg')):
            p = np.tile(model.traces_bar(2000.0, 1.0, n_samples), (cfg.engine.cylinders, 1))
            t = _timeit(lambda: solver.solve(2000.0, p), repeat, 200)
            rows.append(Row(f'one-cycle solve, {variant}, {label}', [x * 1e6 for x in t], 'us',
                            'pressure trace in; orders, stations, loads, checks out'))
    speeds = np.linspace(1000.0, NOMINAL_RPM, 300)
    solvers = {v: Solver(load_config(v)) for v in VARIANTS}
    models = {v: SyntheticPressure(s.config.engine) for v, s in solvers.items()}
    total = np.zeros(repeat)
    for v, s in solvers.items():
        t = np.array(_timeit(lambda: s.sweep(speeds, models[v]), repeat, 3))
        total += t
        rows.append(Row(f'300-speed sweep, {v}', list(t * 1e3), 'ms', 'synthetic pressure model included, all outputs'))
    rows.append(Row('300-speed sweep, all three variants', list(total * 1e3), 'ms'))
    return rows


def make_recording(path: Path, cycles: int, *, variant: str = 'rubber', n_samples: int = 720,
                   rpm: tuple[float, float] = (1000.0, NOMINAL_RPM), seed: int = 0) -> Path:
    """A long input-only recording (speed + pressure per cycle), written like the recorder does."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64

    from tva_ros.bags import BagWriter
    from tva_ros.ros.messages import pressure_message
    cfg = load_config(variant)
    speeds = np.linspace(rpm[0], rpm[1], cycles)
    traces = SyntheticPressure(cfg.engine).traces_bar(speeds, 1.0, n_samples)
    spread = 1.0 + 0.02 * np.random.default_rng(seed).uniform(-1, 1, cfg.engine.cylinders)
    t_ns = 0
    with BagWriter(path) as w:
        w.add_topic(T.SPEED.name, T.SPEED.type, T.SPEED.qos)
        w.add_topic(T.PRESSURE.name, T.PRESSURE.type, T.PRESSURE.qos)
        for n, trace in zip(speeds, traces):
            p = 1.0 + (trace[None, :] - 1.0) * spread[:, None]
            w.write(T.SPEED.name, t_ns, bytes(serialize_message(Float64(data=float(n)))))
            w.write(T.PRESSURE.name, t_ns + 1000, bytes(serialize_message(pressure_message(p))))
            t_ns += int(cycle_period_s(n) * 1e9)
    return path


def bench_analyze(cycles: int = 5000, repeat: int = 3) -> list[Row]:
    """``tva analyze`` of a foreign recording (rosbags-written, 6 x 720 pressure per cycle) as a
    user waits for it: the whole command (results bag, tables, plots, summary) beside the
    analysis alone (``--no-plots --no-bag``), each in a fresh interpreter, net of the interpreter
    start-up (printed too), with the peak resident memory (``tva_ros.bench.end_to_end``)."""
    from tva_ros.bench.end_to_end import measure, startup_s, write_foreign_recording
    start = startup_s()
    with tempfile.TemporaryDirectory() as tmp:
        bag = write_foreign_recording(Path(tmp) / 'foreign', cycles)
        whole, alone = [], []
        for i in range(repeat):
            whole.append(measure(bag, Path(tmp) / f'whole{i}'))
            alone.append(measure(bag, Path(tmp) / f'alone{i}', plots=False, results_bag=False))
    real_time = 1.0 / cycle_period_s(NOMINAL_RPM)          # cycles per second
    net_w = [m['total_s'] - start for m in whole]
    net_a = [m['total_s'] - start for m in alone]
    rate_w = [m['cycles'] / t for m, t in zip(whole, net_w)]
    rate_a = [m['cycles'] / t for m, t in zip(alone, net_a)]
    ratio = statistics.median(net_w) / statistics.median(net_a)
    stages = ', '.join(f'{k} {statistics.median(m["stages_s"].get(k, 0.0) for m in whole):.2f}'
                       for k in whole[0]['stages_s'])
    total = statistics.median(m['total_s'] for m in whole)
    return [Row(f'tva analyze {cycles} cycles, whole command (results bag, tables, plots)', rate_w, 'cycles/s',
                f'end to end, what a user waits for: {total:.2f} s with the interpreter start-up ({start:.2f} s), '
                f'the rate net of it; {ratio:.2f}x the analysis alone; stages (s): {stages}'),
            Row(f'tva analyze {cycles} cycles, analysis alone (--no-plots --no-bag)', rate_a, 'cycles/s',
                f'read, pair, solve, condition, monitor levels and predictions, tables, net of start-up; '
                f'{statistics.median(rate_a) / real_time:.0f}x real time at {NOMINAL_RPM:.0f} r/min'),
            Row(f'tva analyze {cycles} cycles, peak resident memory, whole command', [m['peak_rss_mb'] for m in whole],
                'MB', 'the bag is streamed; no per-cycle array is kept'),
            Row(f'tva analyze {cycles} cycles, peak resident memory, analysis alone', [m['peak_rss_mb'] for m in alone],
                'MB')]


def bench_analyze_memory(lengths: tuple[int, ...] = (2000, 20_000)) -> list[Row]:
    """Peak resident memory of the whole ``tva analyze`` for bags of these lengths (issue 13:
    flat in the length of the bag; the 20 000-cycle bag is 0.7 GB and takes about a minute)."""
    from tva_ros.bench.end_to_end import measure, write_foreign_recording
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in lengths:
            bag = write_foreign_recording(Path(tmp) / f'foreign{n}', n)
            m = measure(bag, Path(tmp) / f'whole{n}')
            rows.append(Row(f'tva analyze {n} cycles, peak resident memory, whole command', [m['peak_rss_mb']], 'MB',
                            f'{m["cycles"] / (m["total_s"]):.0f} cycles/s with start-up'))
            import shutil
            shutil.rmtree(bag, ignore_errors=True)
    return rows


def _proc_cpu_s(pid: int) -> float:
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def _proc_peak_rss_mb(pid: int) -> float:
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmHWM:'):
            return int(line.split()[1]) / 1024.0
    return math.nan


HEADROOM = (20, 30, 40, 60, 80, 100, 120)     # multiples of nominal tried, rising, until cycles drop


def bench_live(cycles_nominal: int = 120, factor: int = 10, repeat: int = 3, executor: str = 'batched',
               headroom: tuple[int, ...] = HEADROOM, headroom_s: float = 2.0, suffix: str = '',
               min_wake_interval_ms: float | None = None) -> list[Row]:
    """Latency from publishing a cycle's pressure to receiving the solver's summary, across processes.

    The solver runs as its own process (rubber configuration; ``executor`` 'batched', the nodes'
    default ``BatchedInputs``, 'single', rclpy's SingleThreadedExecutor, or 'events', rclpy's
    EventsExecutor: ``TVA_EXECUTOR``); this process publishes speed and pressure at the cycle rate of
    2550 r/min (and ``factor`` times it) and receives /tva/summary. Each cycle has a unique
    speed, which identifies its result. The solver's CPU per cycle is set beside the one-cycle
    solve of the same cycle in this process. Headroom: ``headroom_s`` of cycles at each rate of
    ``headroom`` (multiples of nominal, rising, until cycles are dropped): the highest rate
    sustained without a drop, as achieved (the publisher here may fall short of the target).
    ``suffix`` is appended to the latency, share and memory rows (several executors in one run).
    ``min_wake_interval_ms``: the solver's coalescing parameter (None: the node's default).
    """
    import threading

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray

    from tva_ros.apps.launcher import NodeSpec, Supervisor
    from tva_ros.ros.messages import pressure_message
    os.environ.setdefault('ROS_DOMAIN_ID', str(int(np.random.default_rng().integers(101, 200))))
    cfg = load_config('rubber')
    trace = np.tile(SyntheticPressure(cfg.engine).traces_bar(NOMINAL_RPM), (cfg.engine.cylinders, 1))
    period = cycle_period_s(NOMINAL_RPM)
    from tva_ros.ros.nodes._run import EXECUTOR_ENV
    wake = [] if min_wake_interval_ms is None else ['-p', f'min_wake_interval_ms:={float(min_wake_interval_ms)}']
    sup = Supervisor([NodeSpec('solver', [sys.executable, '-m', 'tva_ros.ros.nodes.solver', '--ros-args',
                                          '-p', 'config:=rubber', *wake], env={EXECUTOR_ENV: executor})], output=None)
    spin = f'{executor} executor' + ('' if min_wake_interval_ms is None
                                     else f', min_wake_interval_ms {min_wake_interval_ms:g}')
    core = Solver(cfg)
    # the one-cycle solve, timed here before the solver starts and again after the 10x runs (the
    # solver idle): the median of both, so that a busy moment of a shared machine weighs less
    solve_times = _timeit(lambda: core.solve(NOMINAL_RPM - 1.0, trace), 5, 100)
    ctx = rclpy.Context()
    rclpy.init(args=[], context=ctx)
    node = Node('tva_bench', context=ctx)
    received: dict[float, float] = {}
    node.create_subscription(JointState, T.SUMMARY.name,
                             lambda m: received.setdefault(m.position[0], time.perf_counter()),
                             T.qos_profile(T.SUMMARY.qos, depth=1000))
    pub_speed = node.create_publisher(Float64, T.SPEED.name, T.qos_profile(T.SPEED.qos))
    pub_p = node.create_publisher(Float64MultiArray, T.PRESSURE.name, T.qos_profile(T.PRESSURE.qos))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    spinning = threading.Event()
    spinner = threading.Thread(target=lambda: [ex.spin_once(0.05) for _ in iter(spinning.is_set, True)], daemon=True)
    rows = []
    try:
        sup.start()
        spinner.start()
        deadline = time.monotonic() + 30.0
        while pub_p.get_subscription_count() < 1 or node.count_subscribers(T.SPEED.name) < 1:
            if time.monotonic() > deadline:
                raise RuntimeError('solver did not come up within 30 s')
            time.sleep(0.05)
        msg = pressure_message(trace)
        # warm-up
        for i in range(20):                  # near the measured speeds: no speed step to reject
            pub_speed.publish(Float64(data=NOMINAL_RPM - 40.0 + i))
            pub_p.publish(msg)
            time.sleep(period)
        time.sleep(0.5)
        pid = sup.pids['solver']
        peak_mb = {}
        per_cycle_cpu: list[float] = []

        def drive(k: float, n: int, base_rpm: float) -> tuple[NDArray, int, float, float, float]:
            """n cycles at k x nominal: latencies (ms), dropped, CPU % of a core, CPU s, achieved rate."""
            sent: dict[float, float] = {}
            cpu0, wall0 = _proc_cpu_s(pid), time.perf_counter()
            t_next = time.perf_counter()
            for i in range(n):
                speed = base_rpm - 1e-3 * (i + 1)
                pub_speed.publish(Float64(data=speed))
                sent[speed] = time.perf_counter()
                pub_p.publish(msg)
                t_next += period / k
                delay = t_next - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            sent_wall = time.perf_counter() - wall0
            time.sleep(0.5)
            wall = time.perf_counter() - wall0 - 0.5
            cpu = _proc_cpu_s(pid) - cpu0
            lat = np.array([received[s] - t for s, t in sent.items() if s in received]) * 1e3
            return lat, len(sent) - len(lat), 100 * cpu / wall, cpu, n / sent_wall

        for label, k, n in (('nominal', 1, cycles_nominal), (f'{factor}x nominal', factor, cycles_nominal * factor)):
            for rep in range(repeat):
                lat, dropped, share, cpu, _ = drive(k, n, NOMINAL_RPM - 10.0 * rep - 100.0 * (k > 1))
                if k > 1:
                    per_cycle_cpu.append(cpu / n)
                rows.append((label, rep, np.percentile(lat, 50) if lat.size else math.nan,
                             np.percentile(lat, 99) if lat.size else math.nan, dropped, share))
            peak_mb[label] = _proc_peak_rss_mb(pid)       # VmHWM: the peak since the start, so far
        solve_times += _timeit(lambda: core.solve(NOMINAL_RPM - 1.0, trace), 5, 100)
        # the same solve after a sleep of one cycle at factor x nominal, as the node runs it: a
        # wake-up on this kind of machine leaves the code after it running cold (thread CPU time)
        cold_s = []
        for _ in range(100):
            time.sleep(period / factor)
            c0 = time.thread_time()
            core.solve(NOMINAL_RPM - 1.0, trace)
            cold_s.append(time.thread_time() - c0)
        sustained, tried = 0.0, []
        for j, k in enumerate(headroom):
            n = max(50, int(headroom_s * k / period))
            _, dropped, share, _, achieved = drive(k, n, NOMINAL_RPM - 300.0 - 20.0 * j)
            tried.append(f'{k}x: {achieved * period:.0f}x achieved, {dropped} dropped, {share:.0f} % CPU')
            if dropped:
                break
            sustained = max(sustained, achieved * period)
    finally:
        spinning.set()
        spinner.join(timeout=2)
        sup.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    solve_s = statistics.median(solve_times)
    out = []
    for rate in dict.fromkeys(r[0] for r in rows):
        rs = [r for r in rows if r[0] == rate]
        out.append(Row(f'live latency p50, {rate}{suffix}', [r[2] for r in rs], 'ms',
                       'pressure published -> summary received'))
        out.append(Row(f'live latency p99, {rate}{suffix}', [r[3] for r in rs], 'ms',
                       f'dropped cycles per run: {", ".join(str(r[4]) for r in rs)}'))
        out.append(Row(f'solver CPU share, {rate}{suffix}', [r[5] for r in rs], '% of one core'))
    for rate, mb in peak_mb.items():
        out.append(Row(f'solver peak resident memory (VmHWM), after the {rate} runs{suffix}', [mb], 'MB'))
    if per_cycle_cpu:
        out.append(Row(f'one-cycle solve after a {period / factor * 1e3:.1f} ms sleep{suffix}',
                       [statistics.median(cold_s) * 1e6], 'us',
                       f'thread CPU, this process: what a wake-up costs the code after it '
                       f'({statistics.median(cold_s) / solve_s:.1f}x the solve in a loop)'))
        out.append(Row(f'solver CPU per cycle at {factor}x nominal ({spin})',
                       [c * 1e6 for c in per_cycle_cpu], 'us',
                       f'{statistics.median(per_cycle_cpu) / solve_s:.1f}x the one-cycle solve of this run '
                       f'({solve_s * 1e6:.0f} us, same cycle, this process; goal <= 3x)'))
    if headroom:
        out.append(Row(f'highest sustained rate without drops ({spin})', [sustained],
                       'x nominal', f'at {NOMINAL_RPM:.0f} r/min, goal >= 30x; ' + '; '.join(tried)))
    return out


def busy_processes(sample_s: float = 1.0, threshold_pct: float = 10.0) -> list[tuple[int, str, float]]:
    """Other processes that used more than ``threshold_pct`` of one core over ``sample_s``.

    A benchmark on 2 shared cores is only as good as the idle machine under it: a leftover node
    graph or a test run beside it doubles the figures. (pid, command, % of one core), busiest first.
    """
    def sample() -> dict[int, float]:
        out = {}
        for d in Path('/proc').iterdir():
            if d.name.isdigit() and int(d.name) != os.getpid():
                try:
                    out[int(d.name)] = _proc_cpu_s(int(d.name))
                except (OSError, IndexError, ValueError):
                    pass
        return out
    before = sample()
    time.sleep(sample_s)
    after = sample()
    busy = []
    for pid, cpu in after.items():
        pct = 100.0 * (cpu - before.get(pid, cpu)) / sample_s
        if pct > threshold_pct:
            try:
                cmd = Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode(errors='replace').strip()
            except OSError:
                cmd = '?'
            busy.append((pid, cmd[:80], pct))
    return sorted(busy, key=lambda b: -b[2])


def print_machine_state(when: str) -> None:
    """Load average and any other busy process, so that a figure taken on a busy machine shows it."""
    busy = busy_processes()
    load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    print(f'machine {when}: load average {load}; '
          + ('no other busy process' if not busy else
             'WARNING, other busy processes (the figures are not those of an idle machine): '
             + '; '.join(f'pid {pid} {pct:.0f} % {cmd}' for pid, cmd, pct in busy)))


def print_table(rows: list[Row], title: str) -> None:
    cells = [(r.what,) + r.cells() for r in rows]
    widths = [max(len(c[i]) for c in cells + [('what', 'median', 'spread (min .. max)', 'note')]) for i in range(4)]
    head = ('what', 'median', 'spread (min .. max)', 'note')
    print(f'\n{title}')
    print('| ' + ' | '.join(h.ljust(w) for h, w in zip(head, widths)) + ' |')
    print('|' + '|'.join('-' * (w + 2) for w in widths) + '|')
    for c in cells:
        print('| ' + ' | '.join(x.ljust(w) for x, w in zip(c, widths)) + ' |')


def main(argv: list[str] | None = None) -> int:
    import argparse
    import platform
    p = argparse.ArgumentParser(prog='tva bench', description=__doc__)
    p.add_argument('--quick', action='store_true', help='fewer repeats and cycles (a smoke run)')
    p.add_argument('--skip', nargs='*', default=[], choices=['core', 'analyze', 'live', 'opentorsion', 'encoder'])
    p.add_argument('--hog', type=int, default=0, metavar='N',
                   help='run the live part again with N cores kept busy (dropped cycles under load)')
    p.add_argument('--executor', choices=['batched', 'single', 'events', 'compare'], default='batched',
                   help="how the live solver spins (TVA_EXECUTOR): batched (the default: inputs taken in "
                        "batches), single (rclpy's SingleThreadedExecutor), events (rclpy's experimental "
                        "EventsExecutor, which fails in the solver with rclpy 7.1.6), compare (batched and "
                        "single in the same run, with the ratio of their CPU per cycle)")
    p.add_argument('--wake-interval-ms', type=float, nargs='+', default=None, metavar='MS',
                   help="the live solver's min_wake_interval_ms (coalesced wake-ups), one live run per value in "
                        "the same run (e.g. 0 20: today's default against no coalescing); default: the node's")
    p.add_argument('--live-only', action='store_true', help='only the live part (as --skip core analyze '
                                                            'opentorsion encoder)')
    args = p.parse_args(argv)
    if args.live_only:
        args.skip = ['core', 'analyze', 'opentorsion', 'encoder']
    repeat = 3 if args.quick else 7
    print(f'tva bench: {os.cpu_count()} cores, {platform.processor() or platform.machine()}, '
          f'Python {platform.python_version()}, numpy {np.__version__}')
    print_machine_state('before')
    rows: list[Row] = []
    if 'core' not in args.skip:
        rows += bench_core(repeat)
    if 'analyze' not in args.skip:
        rows += bench_analyze(1000 if args.quick else 5000, 1 if args.quick else 3)
        if not args.quick:
            rows += bench_analyze_memory()
    if 'live' not in args.skip:
        per_cycle = {}
        wakes = args.wake_interval_ms or [None]
        for ex in (['batched', 'single'] if args.executor == 'compare' else [args.executor]):
            for wake in wakes:
                suffix = '' if ex == 'batched' or args.executor != 'compare' else f', {ex} executor'
                if len(wakes) > 1:
                    suffix += f', min_wake_interval_ms {wake:g}'
                live = bench_live(40 if args.quick else 120, 10, 2 if args.quick else 3, executor=ex,
                                  headroom=(20, 40) if args.quick else HEADROOM, suffix=suffix,
                                  min_wake_interval_ms=wake)
                per_cycle.update({ex: statistics.median(r.values) for r in live
                                  if r.what.startswith('solver CPU per cycle')})
                rows += live
        if len(per_cycle) == 2:
            rows.append(Row("solver CPU per cycle, batched over rclpy's single-threaded executor",
                            [per_cycle['batched'] / per_cycle['single']], 'x', 'the same run, 10x nominal'))
        if args.hog:          # the same with cores busy with other work (the tests' busy machine)
            import subprocess
            hogs = [subprocess.Popen([sys.executable, '-c', 'while 1: pass']) for _ in range(args.hog)]
            try:
                loaded = bench_live(40 if args.quick else 120, 10, 2 if args.quick else 3)
            finally:
                for h in hogs:
                    h.kill()
                    h.wait()
            rows += [Row(f'{r.what}, {args.hog} core(s) busy', r.values, r.unit, r.note) for r in loaded]
    if 'encoder' not in args.skip:         # the measured channel beside the solve (tva_ros.bench.encoder)
        from tva_ros.bench.encoder import bench_encoder, bench_measured_wiring
        rows += bench_encoder(repeat, 200 if args.quick else 500, calibration=not args.quick)
        rows += bench_measured_wiring(repeat, 1600.0 if args.quick else 2550.0)
    if 'opentorsion' not in args.skip:
        rows += bench_opentorsion(repeat)
    print_machine_state('after')
    print_table(rows, 'results')
    return 0


def bench_opentorsion(repeat: int) -> list[Row]:
    """The same no-damper forced response computed with openTorsion (installed for this only)."""
    try:
        from tva_ros.bench.opentorsion import compare
    except ImportError as exc:
        return [Row('openTorsion comparison', [math.nan], '', f'not available: {exc}')]
    try:
        res = compare('none', repeat=repeat)
    except Exception as exc:      # no network for the install, API change ...
        return [Row('openTorsion comparison', [math.nan], '', f'not run: {exc}')]
    return [Row('no-damper forced response, 300 speeds x 24 orders, tva_ros', [x * 1e3 for x in res['tva_times_s']], 'ms'),
            Row('the same with openTorsion', [x * 1e3 for x in res['opentorsion_times_s']], 'ms',
                f'ratio {res["ratio"]:.0f}x, max relative difference {res["max_rel_diff"]:.1e}')]
