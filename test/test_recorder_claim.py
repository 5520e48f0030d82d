"""Two recorders started at once on one new directory: exactly one records, the other fails loudly."""
from __future__ import annotations

import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tva_ros.bags import BagClaimError, BagError, BagWriter
from tva_ros.bags.writer import CLAIM_FILE


def _race(out: str, go, results) -> None:
    go.wait()
    try:
        with BagWriter(out) as bag:
            bag.add_topic('/x', 'std_msgs/msg/Float64', 'reliable')
            bag.write('/x', 1, b'\x00\x01\x00\x00' + b'\x00' * 8)
            time.sleep(0.05)
        results.put('ok')
    except BagClaimError as exc:
        results.put(f'claim: {exc}')
    except BagError as exc:
        results.put(f'other: {exc}')


@pytest.mark.parametrize('trial', range(10))
def test_two_writers_on_one_new_directory(tmp_path, trial):
    ctx = mp.get_context('fork')
    go, results = ctx.Event(), ctx.Queue()
    out = tmp_path / 'bag'
    procs = [ctx.Process(target=_race, args=(str(out), go, results)) for _ in range(2)]
    for p in procs:
        p.start()
    go.set()
    for p in procs:
        p.join(timeout=30)
    got = [results.get(timeout=5) for _ in procs]
    assert got.count('ok') == 1, got
    loser = next(g for g in got if g != 'ok')
    # the loser either lost the claim, or came late enough to see the winner's files
    assert (loser.startswith(f'claim: {out}: another recorder is writing this bag already')
            or loser == f'other: {out}: exists already and is not an empty directory'), got
    assert not (out / CLAIM_FILE).exists()                 # released at close
    assert (out / 'metadata.yaml').is_file()


def test_claim_of_a_crashed_recorder_blocks_the_directory(tmp_path):
    out = tmp_path / 'bag'
    out.mkdir()
    (out / CLAIM_FILE).write_text('12345\n')
    with pytest.raises(BagError, match='exists already and is not an empty directory'):
        BagWriter(out)


def test_second_recorder_node_exits_2(tmp_path):
    """Two tva_recorder processes on one new directory: one runs, the other exits with code 2."""
    out = tmp_path / 'rec'
    cmd = [sys.executable, '-m', 'tva_ros.ros.nodes.recorder', '--ros-args', '-p', f'record_dir:={out}']
    procs = [subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, env={**os.environ, 'PYTHONUNBUFFERED': '1'}) for _ in range(2)]
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and all(p.poll() is None for p in procs):
            time.sleep(0.1)
        failed = [p for p in procs if p.poll() is not None]
        assert len(failed) == 1, 'both recorders are running'
        out_text = failed[0].communicate(timeout=10)[0]
        assert failed[0].returncode == 2, out_text
        assert f'tva_recorder: {out}: another recorder is writing this bag already' in out_text \
            or f'tva_recorder: record_dir {out} exists already: give a new directory' in out_text, out_text
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(2)
                p.wait(timeout=30)
    assert [p.returncode for p in procs].count(0) == 1


@pytest.mark.parametrize('other', ['a bag file', 'a claim'])
def test_directory_filled_after_the_node_checked_it_is_refused(rclpy_context, tmp_path, monkeypatch, other):
    """The race CI hit: the second recorder checks record_dir while it does not exist yet, the first
    one then creates it and writes; the second must exit as for an existing directory, not record
    nothing and run on with an ERROR."""
    pytest.importorskip('rclpy')
    from rclpy.parameter import Parameter
    from tva_ros.ros.nodes import recorder
    out = tmp_path / 'rec'
    checked = recorder.check_record_dir(str(out))         # the check passes: it does not exist yet
    out.mkdir()                                            # ... then the first recorder starts writing
    (out / ('rec_0.mcap' if other == 'a bag file' else CLAIM_FILE)).write_bytes(b'x')
    monkeypatch.setattr(recorder, 'check_record_dir', lambda text: checked)
    with pytest.raises(SystemExit) as exc:
        recorder.RecorderNode(context=rclpy_context, parameter_overrides=[Parameter('record_dir', value=str(out))])
    assert str(exc.value) == f'tva_recorder: record_dir {out} exists already: give a new directory'
    assert sorted(p.name for p in out.iterdir()) == [('rec_0.mcap' if other == 'a bag file' else CLAIM_FILE)]
