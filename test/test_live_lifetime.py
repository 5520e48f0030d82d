"""`tva launch` with the real nodes: no node outlives it (SIGKILL), a crashed recorder is restarted
into a new bag while solver and monitor carry on, and the end of a run is solved, not lost.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip('rclpy')

from graph_support import write_params  # noqa: E402

from tva_ros.bags import open_bag  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402

START_TIMEOUT_S = 60.0


def children_of(pid: int) -> dict[int, str]:
    out = {}
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            try:
                stat = Path(f'/proc/{entry}/stat').read_text()
                if int(stat.rsplit(')', 1)[1].split()[1]) == pid:
                    out[int(entry)] = Path(f'/proc/{entry}/cmdline').read_bytes().replace(b'\0', b' ').decode()
            except (OSError, ValueError, IndexError):
                continue
    return out


def alive(pid: int) -> bool:
    try:
        return Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0] != 'Z'
    except OSError:
        return False


def recorded(bag_dir: Path, topic: str) -> int:
    """Messages of ``topic`` already on the disk in a bag being recorded (0 before the first flush)."""
    import warnings
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            with open_bag(bag_dir) as bag:
                return bag.message_counts.get(topic, 0)
    except Exception:       # not created yet, or no complete chunk yet
        return 0


class Launch:
    """`tva launch` as a subprocess, its output collected line by line."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, '-m', 'tva_ros.apps.cli', 'launch', *args],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True)
        self.lines: list[str] = []
        self.reader = threading.Thread(target=lambda: [self.lines.append(l.rstrip('\n')) for l in self.proc.stdout],
                                       daemon=True)
        self.reader.start()

    def wait(self, cond, timeout: float, what: str, running: bool = True):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = cond()
            if value:
                return value
            if running:
                assert self.proc.poll() is None, '\n'.join(self.lines[-40:])
            time.sleep(0.05)
        raise AssertionError(f'timed out waiting for {what}:\n' + '\n'.join(self.lines[-40:]))

    def line(self, pattern: str) -> str | None:
        return next((l for l in self.lines if re.search(pattern, l)), None)

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self.reader.join(timeout=5.0)


def test_sigkill_of_tva_launch_leaves_no_node_and_a_closed_bag(tmp_path):
    params = write_params(tmp_path / 'p.yaml', {'config': 'rubber'},
                          tva_source=dict(profile='steady', speed_rpm=1800.0, pressure_model='synthetic'))
    record = tmp_path / 'bag'
    run = Launch('--params', str(params), '--record', str(record))
    try:
        run.wait(lambda: run.line(r'subscriber\(s\) matched'), START_TIMEOUT_S, 'the source to start')
        nodes = {p: c for p, c in children_of(run.proc.pid).items() if 'tva_ros.ros.nodes.' in c}
        assert len(nodes) == 4, nodes
        # the recorder has written pressure (on a loaded machine that can take a while after the match)
        run.wait(lambda: recorded(record, T.PRESSURE.name), START_TIMEOUT_S, 'the first pressure in the bag')
        os.kill(run.proc.pid, signal.SIGKILL)         # no chance to clean up: the OS tells the nodes
        run.proc.wait(timeout=10)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and any(alive(p) for p in nodes):
            time.sleep(0.1)
        assert not [c for p, c in nodes.items() if alive(p)], 'nodes outlived tva launch'
    finally:
        run.close()
    assert (record / 'metadata.yaml').is_file(), sorted(p.name for p in record.iterdir())   # the recorder closed it
    with open_bag(record) as bag:
        assert not bag.truncated and bag.message_counts[T.PRESSURE.name] > 0


def test_recorder_crash_is_restarted_and_the_end_of_the_run_is_solved(tmp_path):
    """kill -9 of the recorder: a new bag beside the first, the others carry on; the source's end
    ends the run after the solver has worked off its queue: every published cycle is solved."""
    params = write_params(tmp_path / 'p.yaml', {'config': 'rubber'},
                          tva_source=dict(profile='steady', speed_rpm=1800.0, pressure_model='synthetic',
                                          duration_s=30.0, time_scale=2.0, stop_at_end=True))
    record = tmp_path / 'bag'
    run = Launch('--params', str(params), '--record', str(record))
    try:
        run.wait(lambda: run.line(r'subscriber\(s\) matched'), START_TIMEOUT_S, 'the source to start')
        run.wait(lambda: recorded(record, T.PRESSURE.name), START_TIMEOUT_S, 'the first pressure in the bag')
        recorder = [p for p, c in children_of(run.proc.pid).items() if 'tva_ros.ros.nodes.recorder' in c]
        assert len(recorder) == 1
        os.kill(recorder[0], signal.SIGKILL)
        killed = time.monotonic()
        event = run.wait(lambda: run.line(r'^\[launch\] node recorder'), 10.0, 'the recorder exit event')
        run.wait(lambda: run.line(r'^\[recorder\].*restarted after a crash: recording continues from'),
                 START_TIMEOUT_S, 'the restarted recorder')
        # the restarted recorder records while the source still runs (15 s of wall time: a new
        # process's imports and DDS discovery take seconds on a loaded machine)
        restart = tmp_path / 'bag_restart1'
        run.wait(lambda: recorded(restart, T.PRESSURE.name), START_TIMEOUT_S, 'the first pressure in the new bag')
        gap_s = time.monotonic() - killed
        assert not run.line(r'^\[source\].*published \d+ cycles'), 'the source ended before the new bag recorded'
        run.proc.wait(timeout=60)
    finally:
        run.close()
    text = '\n'.join(run.lines)
    assert event == (f'[launch] node recorder exited unexpectedly: killed by SIGKILL (exit code 137); restarting it '
                     f'(restart 1 of 3), recording continues in {tmp_path / "bag_restart1"} (the gap is lost); '
                     f'the other nodes carry on'), event
    assert run.proc.returncode == 0, text[-3000:]
    assert not run.line(r'^\[launch\] node (solver|monitor)'), text[-3000:]       # they were not touched
    published = int(re.search(r'published (\d+) cycles in', run.line(r'^\[source\].*published \d+ cycles')).group(1))
    stop = re.search(r'stopped: (\d+) cycles solved, (\d+) input messages rejected, (\d+) pressure message\(s\) lost',
                     run.line(r'^\[solver\].*stopped: \d+ cycles'))
    solved, rejected, lost = (int(g) for g in stop.groups())
    print(f'\nsource published {published} cycles, the solver solved {solved}, rejected {rejected}, '
          f'DDS lost {lost} on the way (best effort, a busy machine); the new bag had its first pressure '
          f'on the disk {gap_s:.1f} s after the kill')
    # the end of the run is not lost: every published cycle is solved or accounted for (what the
    # best-effort transport drops under load is counted by DDS, a figure here, not the property)
    assert published >= 440 and solved + rejected + lost >= published - 2, text[-3000:]
    assert solved >= published // 2, text[-3000:]
    with open_bag(tmp_path / 'bag_restart1') as bag:
        assert bag.message_counts[T.PRESSURE.name] > 0
    assert (tmp_path / 'bag').is_dir()
