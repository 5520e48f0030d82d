"""`tva replay` on a truncated, empty or wrong-type bag and `tva recover` as commands: exit codes
and messages asserted exactly (2 for bad input, `tva <verb>: <problem>` on stderr).
"""
from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip('rclpy')

from rclpy.serialization import serialize_message  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from tva_ros.apps import cli  # noqa: E402
from tva_ros.bags import BagWriter, open_bag  # noqa: E402
from tva_ros.ros import topics as T  # noqa: E402

from test_analyze_damaged import CYCLE_NS, T0, write_run  # noqa: E402

N = 10


def run_cli(argv: list) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def replay_args(bag: Path) -> list:
    return ['replay', bag, '--rate', '100', '--wait', '0', '--no-clock']


@pytest.fixture
def truncated(tmp_path) -> Path:
    return write_run(tmp_path / 'cut', np.full(N, 1800.0), [T0 + i * CYCLE_NS for i in range(N)], crash=True)


def test_recover_command(truncated, tmp_path):
    """A bag cut short (no summary, no metadata.yaml): `tva recover` gets every flushed message back."""
    code, out, err = run_cli(['recover', truncated])
    assert (code, err) == (0, '')
    recovered = tmp_path / 'cut_recovered'
    assert out == f'recovered {2 * N} messages into {recovered}\n'
    with open_bag(recovered) as bag:
        assert not bag.truncated
        assert bag.message_counts == {T.SPEED.name: N, T.PRESSURE.name: N}
        speeds = [bag.deserialize(raw, mt).data for _, _, mt, raw in bag.messages([T.SPEED.name])]
    assert speeds == [1800.0] * N
    code, out, err = run_cli(['recover', tmp_path / 'nothing_here'])
    assert (code, out) == (2, '')
    assert err == f'tva recover: {tmp_path / "nothing_here"}: no such bag file or directory\n'
    (tmp_path / 'empty_dir').mkdir()
    code, out, err = run_cli(['recover', tmp_path / 'empty_dir'])
    assert (code, out) == (2, '')
    assert err == f'tva recover: {tmp_path / "empty_dir"}: no .mcap file to recover\n'


def test_replay_truncated_bag_plays_what_is_readable(truncated):
    with pytest.warns(UserWarning, match='truncated MCAP: read by streaming the complete records only'):
        code, out, err = run_cli(replay_args(truncated))
    assert code == 0
    assert err.splitlines() == [f'replaying {truncated} ({2 * N} messages on 2 topics) at rate 100',
                                f'published {2 * N} messages on 2 topics']


def test_replay_empty_bag_is_an_error(tmp_path):
    with BagWriter(tmp_path / 'empty') as bag:
        bag.add_topic(T.SPEED.name, T.SPEED.type, T.SPEED.qos)
    code, out, err = run_cli(replay_args(tmp_path / 'empty'))
    assert (code, out) == (2, '')
    assert err == f'tva replay: {tmp_path / "empty"}: no messages to replay (topics: /engine/speed)\n'
    (tmp_path / 'not_a_bag').mkdir()
    code, _, err = run_cli(replay_args(tmp_path / 'not_a_bag'))
    assert code == 2
    assert err == f'tva replay: {tmp_path / "not_a_bag"}: not a bag (no metadata.yaml, .mcap or .db3 file)\n'


def test_replay_wrong_type_bag_says_so(tmp_path):
    """A String recorded on /engine/speed is played as recorded, with a note that the nodes will not take it."""
    with BagWriter(tmp_path / 'wrong') as bag:
        bag.add_topic(T.SPEED.name, 'std_msgs/msg/String', T.SPEED.qos)
        bag.write(T.SPEED.name, T0, serialize_message(String(data='1800 rpm')))
    code, out, err = run_cli(replay_args(tmp_path / 'wrong'))
    assert code == 0
    assert err.splitlines() == [
        f'note: /engine/speed is std_msgs/msg/String in the bag, the topic contract says std_msgs/msg/Float64: '
        f'subscribers of the contract type will not receive it',
        f'replaying {tmp_path / "wrong"} (1 messages on 1 topics) at rate 100',
        'published 1 messages on 1 topics']
    code, out, err = run_cli(['analyze', tmp_path / 'wrong', '--out', tmp_path / 'out', '--no-plots'])
    assert code == 2
    assert err.startswith(f'tva analyze: {tmp_path / "wrong"}: no usable cycle: ')
    assert err.endswith("topic(s) ['/engine/cylinder_pressure'] not in bag; topics present: "
                        "/engine/speed [std_msgs/msg/String]\n")
