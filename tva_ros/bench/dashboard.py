"""The web dashboard measured in a real browser: update rate, latency, CPU, and its screenshot.

``python -m tva_ros.bench.dashboard`` runs source, solver and monitor at ten times the nominal
cycle rate (steady 2550 r/min, ``time_scale`` 10: 212.5 cycles/s), ``tva dashboard`` (the web
page only) as a process of its own, opens the page in headless Chromium (Debian's
``/usr/bin/chromium`` driven by Playwright) and prints, over the measuring window:

- how often the page rendered a new cycle (updates/s),
- the latency from the solver's publication of a cycle (the DDS source timestamp of its
  ``/tva/summary``) to the end of the page's render of it (the browser paints right after),
  median / p95 / max,
- the CPU share of the dashboard process and of the solver (a subscriber must not slow the graph).

``--screenshot PATH`` instead runs the shipped demo run-up (1000 -> 2550 r/min, x5) and saves a
screenshot of the page near its end (``docs/dashboard.png`` in the README). Nothing here asserts
a target: the numbers are for the reader. The browser helpers are shared with the tests.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator

NOMINAL_RPM = 2550.0
CHROMIUM_FLAGS = ('--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
                  '--disable-background-networking', '--disable-component-update', '--disable-sync')
VIEWPORT = {'width': 1400, 'height': 1150}


# ----------------------------------------------------------------------------- browser helpers

def chromium_path() -> str | None:
    """Debian's Chromium (``apt-get install chromium``), if installed."""
    return shutil.which('chromium') or (('/usr/bin/chromium') if Path('/usr/bin/chromium').exists() else None)


def browser_missing() -> str | None:
    """Why the browser cannot run here (None if it can)."""
    if chromium_path() is None:
        return 'chromium is not installed (Debian package chromium)'
    import importlib.util
    if importlib.util.find_spec('playwright') is None:
        return 'the playwright Python package is not installed'
    return None


@contextlib.contextmanager
def browser(playwright=None, viewport: dict | None = None) -> Iterator:
    """A headless Chromium with a fresh profile (``--user-data-dir``): a Playwright BrowserContext."""
    from playwright.sync_api import sync_playwright
    manager = None
    if playwright is None:
        manager = sync_playwright()
        playwright = manager.start()
    profile = tempfile.mkdtemp(prefix='tva_chromium_')
    context = None
    try:
        context = playwright.chromium.launch_persistent_context(
            profile, executable_path=chromium_path(), args=list(CHROMIUM_FLAGS), headless=True,
            viewport=viewport or VIEWPORT)
        yield context
    finally:
        if context is not None:
            context.close()
        if manager is not None:
            playwright.stop()
        shutil.rmtree(profile, ignore_errors=True)


VALUES_JS = """() => Object.fromEntries([...document.querySelectorAll('[data-tva]')]
    .filter((e) => !['diagnostic', 'barred_range', 'critical_speed'].includes(e.dataset.tva))
    .map((e) => [e.dataset.tva, {text: e.textContent.trim(), value: e.dataset.value === undefined ? null : e.dataset.value}]))"""


def page_values(page) -> dict[str, dict]:
    """Every single-valued ``data-tva`` element: {name: {'text', 'value'}} (value the exact number)."""
    return page.evaluate(VALUES_JS)


def measure(page, seconds: float) -> dict[str, float]:
    """Rendered cycles per second and publication -> render latency over the next ``seconds``."""
    start = page.evaluate('() => ({n: tvaStats.cycleRenderTimes.length, l: tvaStats.latencyMs.length,'
                          ' t: performance.timeOrigin + performance.now()})')
    time.sleep(seconds)
    end = page.evaluate('(s) => ({times: tvaStats.cycleRenderTimes.slice(s.n), lat: tvaStats.latencyMs.slice(s.l),'
                        ' t: performance.timeOrigin + performance.now(), frames: tvaStats.frames})', start)
    times, lat = end['times'], sorted(end['lat'])
    span_s = (end['t'] - start['t']) / 1000.0
    if not lat:
        return {'updates_per_s': 0.0, 'renders': 0, 'window_s': span_s, 'latency_p50_ms': math.nan,
                'latency_p95_ms': math.nan, 'latency_max_ms': math.nan, 'max_gap_ms': math.nan}
    gaps = [b - a for a, b in zip(times, times[1:])]
    return {'updates_per_s': len(times) / span_s, 'renders': len(times), 'window_s': span_s,
            'latency_p50_ms': statistics.median(lat), 'latency_p95_ms': lat[min(len(lat) - 1, int(0.95 * len(lat)))],
            'latency_max_ms': lat[-1], 'max_gap_ms': max(gaps) if gaps else math.nan}


# ----------------------------------------------------------------------------- the graph

def _proc_cpu_s(pid: int) -> float:
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def start_dashboard_process(port: int = 0, extra: list[str] | None = None) -> tuple[subprocess.Popen, str]:
    """``tva dashboard --no-foxglove --http-port PORT`` as a process; (process, page URL)."""
    proc = subprocess.Popen([sys.executable, '-m', 'tva_ros.apps.dashboard', '--no-foxglove', '--http-port',
                             str(port)] + list(extra or []), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=dict(os.environ, PYTHONUNBUFFERED='1'))
    deadline = time.monotonic() + 30.0
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        lines.append(line)
        m = re.search(r'web dashboard on (http://\S+)', line)
        if m:
            return proc, m.group(1)
    proc.kill()
    raise RuntimeError('tva dashboard did not start:\n' + ''.join(lines))


def write_params(path: Path, source: dict, solver_sim_time: bool) -> Path:
    lines = ['/**:', '  ros__parameters:', '    config: rubber', 'tva_source:', '  ros__parameters:']
    for k, v in source.items():
        lines.append(f'    {k}: {repr(v) if isinstance(v, float) else (str(v).lower() if isinstance(v, bool) else v)}')
    for node in ('tva_solver', 'tva_monitor'):
        lines += [f'{node}:', '  ros__parameters:', f'    use_sim_time: {str(solver_sim_time).lower()}']
    path.write_text('\n'.join(lines) + '\n')
    return path


def run_rate(seconds: float = 10.0, factor: float = 10.0, playwright=None) -> dict[str, float]:
    """The page at ``factor`` x the nominal cycle rate: its numbers (``playwright``: a running one to use)."""
    from tva_ros.apps.launcher import Supervisor
    from tva_ros.apps.live import node_specs
    os.environ.setdefault('ROS_DOMAIN_ID', str(101 + os.getpid() % 99))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    tmp = Path(tempfile.mkdtemp(prefix='tva_bench_dashboard_'))
    params = write_params(tmp / 'params.yaml', dict(profile='steady', speed_rpm=NOMINAL_RPM, pressure_model='synthetic',
                                                     load=1.0, time_scale=float(factor)), solver_sim_time=False)
    dash, url = start_dashboard_process()
    sup = Supervisor(node_specs(params, observer=False), output=None)
    try:
        with browser(playwright) as context:
            page = context.new_page()
            page.goto(url)
            sup.start()
            page.wait_for_function("() => tvaStats.cycleRenderTimes.length > 50", timeout=60_000)
            time.sleep(1.0)
            pids = sup.pids
            cpu0 = {'dashboard': _proc_cpu_s(dash.pid), 'solver': _proc_cpu_s(pids['solver'])}
            t0 = time.monotonic()
            result = measure(page, seconds)
            wall = time.monotonic() - t0
            result['dashboard_cpu_pct'] = 100 * (_proc_cpu_s(dash.pid) - cpu0['dashboard']) / wall
            result['solver_cpu_pct'] = 100 * (_proc_cpu_s(pids['solver']) - cpu0['solver']) / wall
            result['cycles_per_s'] = factor * NOMINAL_RPM / 120.0
    finally:
        sup.stop()
        dash.terminate()
        dash.communicate(timeout=20)
        shutil.rmtree(tmp, ignore_errors=True)
    return result


def run_screenshot(path: Path, at_rpm: float = 2350.0) -> Path:
    """The shipped demo run-up with the page open; a screenshot once it shows ``at_rpm`` (or at the end)."""
    from tva_ros.apps.launcher import Supervisor
    from tva_ros.apps.live import node_specs, shipped_params
    os.environ.setdefault('ROS_DOMAIN_ID', str(101 + os.getpid() % 99))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    dash, url = start_dashboard_process()
    specs = node_specs(shipped_params('demo_params.yaml'), observer=False)
    nodes = Supervisor([s for s in specs if s.name != 'source'], output=None)
    source = Supervisor([s for s in specs if s.name == 'source'], output=None)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with browser() as context:
            page = context.new_page()
            page.goto(url)
            nodes.start()
            # the source once the page has the solver's and the monitor's latched topics: the
            # dashboard's readers are matched, the run is on the page from its first cycle
            page.wait_for_function("() => tvaState.topics['/tva/critical_speeds'] && tvaState.topics['/tva/alarm']",
                                   timeout=60_000)
            time.sleep(1.0)
            source.start()
            page.wait_for_function(f"() => Number(document.querySelector('[data-tva=speed_rpm]').dataset.value) >= {at_rpm}",
                                   timeout=120_000)
            time.sleep(0.3)
            page.screenshot(path=str(path), full_page=True)
    finally:
        source.stop()
        nodes.stop()
        dash.terminate()
        dash.communicate(timeout=20)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog='python -m tva_ros.bench.dashboard', description=__doc__.split('\n\n')[0])
    p.add_argument('--seconds', type=float, default=10.0, help='measuring window (default 10 s)')
    p.add_argument('--factor', type=float, default=10.0, help='times the nominal cycle rate of 2550 r/min (default 10)')
    p.add_argument('--screenshot', metavar='PATH', help='run the demo run-up and save a screenshot instead')
    args = p.parse_args(argv)
    missing = browser_missing()
    if missing:
        print(f'tva_ros.bench.dashboard: {missing} (bash scripts/install_test_deps.sh)', file=sys.stderr)
        return 2
    if args.screenshot:
        print(f'screenshot of the demo run-up: {run_screenshot(Path(args.screenshot))}')
        return 0
    r = run_rate(args.seconds, args.factor)
    print(f'web dashboard in headless Chromium, {args.factor:g}x nominal ({r["cycles_per_s"]:.1f} cycles/s published), '
          f'{r["window_s"]:.1f} s window, {os.cpu_count()} cores:')
    print(f'  page updates (new cycle rendered): {r["updates_per_s"]:.1f} /s ({r["renders"]} renders, '
          f'longest gap {r["max_gap_ms"]:.0f} ms)')
    print(f'  publication -> rendered latency: median {r["latency_p50_ms"]:.0f} ms, p95 {r["latency_p95_ms"]:.0f} ms, '
          f'max {r["latency_max_ms"]:.0f} ms')
    print(f'  CPU: tva dashboard {r["dashboard_cpu_pct"]:.1f} % of one core, solver {r["solver_cpu_pct"]:.1f} %')
    return 0


if __name__ == '__main__':
    sys.exit(main())
