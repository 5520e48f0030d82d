"""Soak: hours of engine time, accelerated, with flat memory and no unexplained drops.

Source (a looping full-load run-up 1000 -> 2550 r/min with cycle-to-cycle variation and noise,
``time_scale`` x faster than real time), solver and monitor (optionally the recorder) run as
processes over real Fast DDS for ``engine_s`` seconds of engine time. Every second the resident
memory (VmRSS in /proc/<pid>/status) of each node is sampled; after the warm-up (the first
``WARMUP_FRACTION`` of the run) it must grow by less than ``MAX_GROWTH_MB``. The cycles the
source published (its own count, logged at exit) are compared with what the solver took in
(processed + rejected, from its 'tva_solver: input' diagnostics), what the monitor received
(results_received of 'tva_monitor: inputs') and the /tva/summary messages a test subscriber
received: every difference is a drop, and must be 0 unless explained by a counted rejection.

CI runs a short soak (``TVA_SOAK_ENGINE_S``, default 360 s of engine time at
``TVA_SOAK_TIME_SCALE`` 10: 36 s wall, about 45 s in all); the full hour is
``bash scripts/soak.sh`` (3600 s of engine time at x10, about 6 min wall), which runs this file
as a script and prints the figures. Why x10: x10 is at most 212 cycles/s (2550 r/min), which the
graph takes on 2 cores without loss (the hour of 2026-12-15: solver 21 %, monitor 22 %, source 7 %
of one core at 148 cycles/s on average, 0 drops in 53 283 cycles), while at x20 (425 cycles/s at
2550 r/min) the solver was seen to fall behind and DDS to lose best-effort input (counted in its
``lost[...]`` diagnostics, reported here as drops).
"""
from __future__ import annotations

import argparse
import math
import os
import random
import re
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MAX_GROWTH_MB = 5.0
WARMUP_FRACTION = 0.2
START_TIMEOUT_S = 30.0
SOURCE = dict(profile='schedule', loop=True, pressure_model='synthetic', cycle_variation_pct=1.0, noise_bar=0.2,
              seed=1)
# up and down, no speed jump at the loop's wrap: 35 s of engine time per loop
SCHEDULE = """name: soak
description: full-load run-up 1000 -> 2550 r/min, part-load run-down, looped by the source
segments:
  - steady: {speed_rpm: 1000.0, duration_s: 2.0, load: 1.0}
  - ramp: {from_rpm: 1000.0, to_rpm: 2550.0, rate_rpm_per_s: 100.0, load: 1.0}
  - steady: {speed_rpm: 2550.0, duration_s: 2.0, load: 0.6}
  - ramp: {from_rpm: 2550.0, to_rpm: 1000.0, rate_rpm_per_s: 100.0, load: 0.6}
"""


def rss_kb(pid: int) -> int | None:
    """Resident memory of process ``pid`` in kB (VmRSS), None if it is gone."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def cpu_s(pid: int) -> float | None:
    """User + system CPU time of process ``pid`` (s), None if it is gone."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError):
        return None


def _yaml(v: Any) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    return f"'{v}'"


@dataclass
class SoakResult:
    engine_s_target: float
    time_scale: float
    wall_s: float = 0.0                    # from the source's first cycle to its stop
    total_wall_s: float = 0.0              # the whole run, start-up and shut-down included
    engine_s: float = 0.0                  # engine time the source reached
    overruns: int = -1
    published: int = -1                    # cycles the source published
    solver_processed: int = -1
    solver_rejected: int = -1
    rejected_by_reason: dict[str, int] = field(default_factory=dict)
    lost: dict[str, int] = field(default_factory=dict)                 # DDS-reported losses at the solver
    loss_times: list[tuple[float, int]] = field(default_factory=list)   # (wall s into the run, lost so far)
    monitor_received: int = -1
    summary_received: int = 0              # /tva/summary at the test subscriber
    gaps: int = -1
    rss: dict[str, list[tuple[float, int]]] = field(default_factory=dict)   # node -> (wall s, kB)
    cpu: dict[str, list[tuple[float, float]]] = field(default_factory=dict)  # node -> (wall s, CPU s)
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)   # WARN / ERROR lines of the nodes

    def rss_figures(self) -> dict[str, dict[str, float]]:
        """Per node, in MB: at the start, at the end of the warm-up, at the end, growth after warm-up."""
        out = {}
        for name, samples in self.rss.items():
            if len(samples) < 5:
                continue
            t_end = samples[-1][0]
            warm = [kb for t, kb in samples if t >= WARMUP_FRACTION * t_end]
            base = statistics.median(warm[:3])
            end = statistics.median(warm[-3:])
            out[name] = dict(start=samples[0][1] / 1024, warm=base / 1024, end=end / 1024,
                             max=max(warm) / 1024, growth=(end - base) / 1024, peak_growth=(max(warm) - base) / 1024)
        return out

    def cpu_percent(self) -> dict[str, float]:
        """Mean CPU load of each node while the source ran (100 % = one core)."""
        out = {}
        for name, samples in self.cpu.items():
            if len(samples) >= 2 and samples[-1][0] > samples[0][0]:
                out[name] = 100 * (samples[-1][1] - samples[0][1]) / (samples[-1][0] - samples[0][0])
        return out

    def drops(self) -> dict[str, int]:
        return {'source -> solver': self.published - self.solver_processed - self.solver_rejected,
                'solver -> monitor': self.solver_processed - self.monitor_received,
                'solver -> test subscriber': self.solver_processed - self.summary_received}

    def report(self) -> str:
        lines = [f'soak: {self.engine_s:.0f} s of engine time (target {self.engine_s_target:.0f} s) at x{self.time_scale:g} '
                 f'in {self.wall_s:.1f} s wall ({self.total_wall_s:.1f} s with start and stop), source overruns '
                 f'{self.overruns}',
                 f'cycles: published {self.published}, solver processed {self.solver_processed} + rejected '
                 f'{self.solver_rejected} {self.rejected_by_reason or ""}, lost (DDS-reported) '
                 f'{self.lost or 0}, monitor received {self.monitor_received} '
                 f'(gaps {self.gaps}), /tva/summary received {self.summary_received}',
                 'drops: ' + ', '.join(f'{k} {v}' for k, v in self.drops().items())
                 + (' (losses at the solver, wall s into the run: lost so far: '
                    + ', '.join(f'{t:.0f}: {n}' for t, n in self.loss_times[:12]) + ')' if self.loss_times else ''),
                 f'resident memory (MB; warm-up = first {WARMUP_FRACTION:.0%} of the run; limit {MAX_GROWTH_MB:g} MB):',
                 '  node        start   warm-up end   end     max    growth  (peak growth)']
        for name, f in self.rss_figures().items():
            lines.append(f"  {name:10s} {f['start']:7.1f} {f['warm']:9.1f}   {f['end']:7.1f} {f['max']:7.1f} "
                         f"{f['growth']:+7.2f}  ({f['peak_growth']:+.2f})")
        lines.append('CPU (100 % = one core): ' + ', '.join(f'{k} {v:.0f} %' for k, v in self.cpu_percent().items()))
        lines.append(f'exit codes: {self.exit_codes}')
        if self.warnings:
            lines.append(f'node warnings ({len(self.warnings)}; the first 10):')
            lines += ['  ' + w[:300] for w in self.warnings[:10]]
        return '\n'.join(lines)

    def problems(self, count_dds_losses: bool = True) -> list[str]:
        """What fails the soak. ``count_dds_losses=False`` (the test in the suite, on a machine busy
        with other work): best-effort input that DDS reports lost is a figure of the report, not a
        failure; a cycle neither solved, rejected nor reported lost still fails (nothing unaccounted)."""
        out = []
        for name, f in self.rss_figures().items():
            if f['growth'] >= MAX_GROWTH_MB:
                out.append(f"{name}: resident memory grew {f['growth']:.2f} MB after the warm-up")
        if len(self.rss_figures()) != len(self.rss) or not self.rss:
            out.append(f'too few memory samples: { {k: len(v) for k, v in self.rss.items()} }')
        if self.published <= 0 or self.solver_processed < 0 or self.monitor_received < 0:
            out.append('counts missing')
        for what, n in self.drops().items():
            if what == 'source -> solver' and not count_dds_losses:
                n -= self.lost.get('pressure', 0)        # a lost pressure is a lost cycle (a lost speed: rejected)
                what += ' without a DDS loss report'
            if n != 0:
                out.append(f'{n} cycles dropped {what}')
        if self.solver_rejected:          # nothing in this profile is invalid: a rejection is a fault too
            out.append(f'{self.solver_rejected} cycles rejected: {self.rejected_by_reason}')
        if any(c != 0 for c in self.exit_codes.values()):
            out.append(f'exit codes {self.exit_codes}')
        if self.engine_s < 0.97 * self.engine_s_target:
            out.append(f'only {self.engine_s:.0f} s of engine time of {self.engine_s_target:.0f} s')
        return out


def run_soak(engine_s: float, time_scale: float, workdir: Path, record: bool = False,
             progress=None) -> SoakResult:
    """Run the graph for ``engine_s`` s of engine time at ``time_scale``; the figures."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from tva_ros.ros import topics as T
    from tva_ros.apps.launcher import Supervisor
    from tva_ros.apps.live import node_specs

    res = SoakResult(engine_s, time_scale)
    t_begin = time.monotonic()
    params = workdir / 'soak_params.yaml'
    (workdir / 'soak_schedule.yaml').write_text(SCHEDULE)
    src = dict(SOURCE, time_scale=float(time_scale), schedule_file=str(workdir / 'soak_schedule.yaml'))
    params.write_text('/**:\n  ros__parameters:\n    config: rubber\ntva_source:\n  ros__parameters:\n'
                      + ''.join(f'    {k}: {_yaml(v)}\n' for k, v in src.items()))
    specs = node_specs(params, record_dir=workdir / 'soak_bag' if record else None, observer=False)

    lines: list[str] = []
    lock = threading.Lock()

    def out(name: str, line: str) -> None:
        with lock:
            lines.append(f'[{name}] {line}')
        if progress and name == 'source' and 'cycles published' in line:
            progress(f'[source] {line.split("]: ", 1)[-1]}')

    context = Context()
    rclpy.init(args=[], context=context)
    node = Node('tva_soak_probe', context=context)
    latest: dict[str, dict[str, str]] = {}
    counts = {'summary': 0, 'modes': 0, 'alarm': 0}

    t_run = math.inf

    def on_diag(arr) -> None:
        for st in arr.status:
            if st.name in ('tva_solver: input', 'tva_monitor: inputs'):
                values = latest[st.name] = {v.key: v.value for v in st.values}
                lost = sum(int(v) for k, v in values.items() if k.startswith('lost['))
                if lost and (not res.loss_times or lost > res.loss_times[-1][1]):
                    res.loss_times.append((time.monotonic() - t_run, lost))

    def count(key: str):
        def cb(_raw) -> None:
            counts[key] += 1
        return cb
    node.create_subscription(DiagnosticArray, T.DIAGNOSTICS.name, on_diag, T.qos_profile('reliable', depth=50))
    node.create_subscription(T.message_class(T.SUMMARY.type), T.SUMMARY.name, count('summary'),
                             T.qos_profile(T.SUMMARY.qos, depth=1000), raw=True)
    node.create_subscription(T.message_class(T.MODES.type), T.MODES.name, count('modes'),
                             T.qos_profile(T.MODES.qos), raw=True)
    node.create_subscription(T.message_class(T.ALARM.type), T.ALARM.name, count('alarm'),
                             T.qos_profile(T.ALARM.qos), raw=True)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)

    def spin() -> None:
        try:
            while context.ok():
                executor.spin_once(timeout_sec=0.05)
        except Exception:
            pass
    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()

    def wait(cond, timeout: float, what: str, sups=()) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return
            for sup in sups:
                if not sup.poll():
                    break
            time.sleep(0.02)
        with lock:
            tail = '\n'.join(lines[-40:])
        raise AssertionError(f'soak: timed out after {timeout:.0f} s waiting for {what}\n{tail}')

    stop_sampling = threading.Event()
    sups: list[Supervisor] = []

    def sample() -> None:
        t0 = time.monotonic()
        while not stop_sampling.is_set():
            now = time.monotonic() - t0
            for sup in sups:
                for name, pid in sup.pids.items():
                    if name == 'source' and source_stopping.is_set():
                        continue
                    kb, cpu = rss_kb(pid), cpu_s(pid)
                    if kb is not None:
                        res.rss.setdefault(name, []).append((now, kb))
                    if cpu is not None:
                        res.cpu.setdefault(name, []).append((now, cpu))
            stop_sampling.wait(1.0)
    source_stopping = threading.Event()

    try:
        others = Supervisor([s for s in specs if s.name != 'source'], output=out, stop_timeout=15.0)
        sups.append(others)
        others.start()
        wait(lambda: counts['modes'] and counts['alarm'], START_TIMEOUT_S, 'solver and monitor up', [others])
        source = Supervisor([s for s in specs if s.name == 'source'], output=out, stop_timeout=15.0)
        sups.insert(0, source)
        source.start()
        wait(lambda: any('subscriber(s) matched' in l for l in lines), START_TIMEOUT_S, 'the source to start',
             sups)
        t_run = time.monotonic()
        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        deadline = t_run + engine_s / time_scale
        while time.monotonic() < deadline:
            for sup in sups:
                assert sup.poll(), 'a node exited during the soak:\n' + '\n'.join(lines[-40:])
            time.sleep(0.1)
        source_stopping.set()
        res.wall_s = time.monotonic() - t_run
        res.exit_codes['source'] = source.stop()
        # the solver and the monitor catch up; their counts are final when they stop changing
        # (both publish diagnostics once a second: unchanged for 2.5 s)
        seen: list[tuple[Any, float]] = [(None, time.monotonic())]

        def settled() -> bool:
            now = (latest.get('tva_solver: input', {}).get('processed_cycles'),
                   latest.get('tva_monitor: inputs', {}).get('results_received'), counts['summary'])
            if now != seen[-1][0]:
                seen.append((now, time.monotonic()))
            return None not in now and time.monotonic() - seen[-1][1] > 2.5
        wait(settled, 30.0, 'the solver and monitor counts to settle', [others])
        stop_sampling.set()
        sampler.join(timeout=5.0)
        for name, sup in (('others', others),):
            sup.stop()
        res.exit_codes.update({c.spec.name: c.proc.returncode for c in others._children})
    finally:
        stop_sampling.set()
        for sup in sups:
            sup.stop()
        rclpy.try_shutdown(context=context)
        spinner.join(timeout=5.0)

    with lock:
        text = '\n'.join(lines)
    m = re.search(r'published (\d+) cycles in [\d.]+ s \([\d.]+/s; engine time ([\d.]+) s, overruns (\d+)\)', text)
    assert m, 'the source did not report its count:\n' + text[-3000:]
    res.published, res.engine_s, res.overruns = int(m.group(1)), float(m.group(2)), int(m.group(3))
    solver, monitor = latest['tva_solver: input'], latest['tva_monitor: inputs']
    res.solver_processed = int(solver['processed_cycles'])
    res.solver_rejected = int(solver['rejected_cycles'])
    res.rejected_by_reason = {k[9:-1]: int(v) for k, v in solver.items() if k.startswith('rejected[')}
    res.lost = {k[5:-1]: int(v) for k, v in solver.items() if k.startswith('lost[')}
    res.monitor_received = int(monitor['results_received'])
    res.gaps = int(monitor['gaps'])
    res.summary_received = counts['summary']
    res.total_wall_s = time.monotonic() - t_begin
    # WARN / ERROR lines but the monitor's alarms (the run-up passes the barred ranges on purpose)
    res.warnings = [l for l in text.splitlines() if ('[WARN]' in l or '[ERROR]' in l) and ': ALARM ' not in l]
    return res


def test_soak(tmp_path):
    """A short soak in CI: flat memory after the warm-up, every published cycle solved and monitored."""
    import pytest
    pytest.importorskip('rclpy')
    engine_s = float(os.environ.get('TVA_SOAK_ENGINE_S', '360'))
    time_scale = float(os.environ.get('TVA_SOAK_TIME_SCALE', '10'))
    record = os.environ.get('TVA_SOAK_RECORD', '') not in ('', '0')
    res = run_soak(engine_s, time_scale, tmp_path, record=record)
    print('\n' + res.report())
    problems = res.problems(count_dds_losses=False)      # losses under load: a figure (scripts/soak.sh counts them)
    assert not problems, '\n'.join(problems) + '\n' + res.report()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--engine-s', type=float, default=3600.0, help='engine time to run (s)')
    ap.add_argument('--time-scale', type=float, default=10.0,
                    help='engine time / wall time (x10: about 210 cycles/s at most, within what 2 cores solve)')
    ap.add_argument('--record', action='store_true', help='also run the recorder (a bag in a temporary directory)')
    args = ap.parse_args(argv)
    # as conftest.py: an own domain on localhost, so that nothing else on the machine joins in
    os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(101, 200)))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    print(f'soak: {args.engine_s:g} s of engine time at x{args.time_scale:g} (about '
          f'{args.engine_s / args.time_scale:.0f} s wall), ROS_DOMAIN_ID {os.environ["ROS_DOMAIN_ID"]}', flush=True)
    with tempfile.TemporaryDirectory(prefix='tva_soak_') as tmp:
        res = run_soak(args.engine_s, args.time_scale, Path(tmp), record=args.record,
                       progress=lambda line: print(line, flush=True))
    print(res.report())
    problems = res.problems()
    print('PASS' if not problems else 'FAIL:\n  ' + '\n  '.join(problems))
    return 0 if not problems else 1


if __name__ == '__main__':
    sys.exit(main())
