"""tva_recorder: record the tva topics, raw CDR as received, to a rosbag2 MCAP bag.

A process of its own (started by ``tva launch --record DIR``), so that recording never waits
for the solver or the monitor. Each message is stamped with the node clock when it arrives (log
time; sim time during replay) and with its publisher's source timestamp (publish time, as
rosbag2 does): ``tva analyze`` pairs and ``tva replay`` publishes in publication order. On Ctrl-C
or SIGTERM it drains what DDS still holds, then closes the bag (index, summary, metadata.yaml).
It reports its state on /diagnostics as "tva_recorder: bag": ERROR when writing fails (full
disk, unwritable path) while the rest of the graph goes on (the node stays up, its
subscriptions count write errors); the status goes out at 1 Hz and at once when an error appears.

Crash safety: the pending MCAP chunk is flushed to the file at least every ``flush_period_s``
(wall seconds, default 0.5), also when nothing arrives, and (``fsync``, default true) synced to
the disk, so after kill -9 or a power cut at most about that much is lost; ``tva recover BAG``
(or ``open_bag``, which streams it) reads what was written.
"""
from __future__ import annotations

from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from tva_ros.ros import topics as T
from tva_ros.bags import FLUSH_PERIOD_S, BagClaimError, BagExistsError
from tva_ros.ros.diagnostics import HARDWARE_ID, key_values
from tva_ros.ros.recording import TopicRecorder
from tva_ros.ros.nodes._run import run_node


def check_record_dir(text: str) -> Path:
    """The bag directory from a parameter: new, absolute or relative, with an existing parent.

    A parent that exists but cannot hold the bag (a file, /proc, read-only) is not refused
    here: the node starts, reports ERROR on /diagnostics and the graph goes on.
    """
    if not text:
        raise SystemExit('tva_recorder: parameter record_dir is empty: give a new directory for the bag')
    if '\x00' in text:
        raise SystemExit('tva_recorder: parameter record_dir contains a NUL character')
    out = Path(text).expanduser()
    if out.exists():
        raise SystemExit(f'tva_recorder: record_dir {out} exists already: give a new directory')
    if not out.parent.is_dir() and not _exists_as_non_dir(out.parent):
        raise SystemExit(f'tva_recorder: record_dir {out}: parent directory {out.parent} does not exist')
    return out


def _exists_as_non_dir(path: Path) -> bool:
    """True if some ancestor of ``path`` exists and is not a directory (the path is unwritable)."""
    for p in (path, *path.parents):
        if p.exists():
            return not p.is_dir()
    return False


class RecorderNode(Node):
    def __init__(self, **kwargs):
        super().__init__('tva_recorder', **kwargs)
        self.declare_parameter('record_dir', '', ParameterDescriptor(
            description='new bag directory to record into', read_only=True))
        self.declare_parameter('max_size_mb', 0.0, ParameterDescriptor(
            description='split the bag at this size (0 = never)', read_only=True,
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1e6)]))
        self.declare_parameter('max_duration_s', 0.0, ParameterDescriptor(
            description='split the bag after this long (0 = never)', read_only=True,
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1e7)]))
        self.declare_parameter('flush_period_s', FLUSH_PERIOD_S, ParameterDescriptor(
            description='flush the bag to disk at least this often (wall s; bounds the loss on a crash; '
                        '0 = only every 1 MiB)', read_only=True,
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=3600.0)]))
        self.declare_parameter('fsync', True, ParameterDescriptor(
            description='wait at every flush until the data is on the disk (survives a power cut)',
            read_only=True))
        self.declare_parameter('continues', '', ParameterDescriptor(
            description='bag directory this recording continues (set by the launcher after a recorder crash)',
            read_only=True))
        out = check_record_dir(self.get_parameter('record_dir').value)
        size_mb = self.get_parameter('max_size_mb').value
        duration = self.get_parameter('max_duration_s').value
        flush_period = self.get_parameter('flush_period_s').value
        topics = {t.name: (T.message_class(t.type), t.qos) for t in T.ALL}
        self.pub_diag = self.create_publisher(DiagnosticArray, T.DIAGNOSTICS.name, T.qos_profile('reliable'))
        try:
            self.recorder = TopicRecorder(self, out, topics, flush_period_s=flush_period or None,
                                          fsync=self.get_parameter('fsync').value,
                                          max_bag_size_bytes=int(size_mb * 1e6) if size_mb > 0 else None,
                                          max_bag_duration_s=duration if duration > 0 else None)
        except BagClaimError as exc:       # two recorders on one new directory: the second one fails
            raise SystemExit(f'tva_recorder: {exc}') from None
        except BagExistsError:             # created since check_record_dir (another recorder): the same refusal
            raise SystemExit(f'tva_recorder: record_dir {out} exists already: give a new directory') from None
        # restarted by the launcher after a crash: this bag continues that one (the gap between
        # the two is the time between the last message there and the first one here)
        self.continues = self.get_parameter('continues').value
        if self.continues:
            self.get_logger().warning(f'restarted after a crash: recording continues from {self.continues} in {out}')
        self._reported_error: str | None = None
        self.readable: int | None = None
        self.create_timer(1.0, self.publish_diagnostics)
        # an error is reported at once (wall clock: also with use_sim_time and no /clock)
        self.create_timer(0.2, self._report_new_error, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f'recording {len(topics)} topics to {out}')

    def _report_new_error(self) -> None:
        if self.recorder.error != self._reported_error:
            self.publish_diagnostics()

    def publish_diagnostics(self) -> None:
        rec = self.recorder
        self._reported_error = rec.error
        st = DiagnosticStatus(name='tva_recorder: bag', hardware_id=HARDWARE_ID)
        if rec.error:
            st.level, st.message = DiagnosticStatus.ERROR, f'recording failed: {rec.error}'
        else:
            st.level, st.message = DiagnosticStatus.OK, f'recording to {rec.out_dir}'
        writer = rec.writer
        values = dict(messages=str(sum(rec.message_counts.values())), write_errors=str(rec.write_errors),
                      files=str(len(rec.paths)), flush_mode=writer.flush_mode if writer else 'none')
        if rec.error and writer is not None:
            # what a reader gets back, not what was taken: while running, the complete files
            # (metadata.yaml); at the close, counted by reading the bag back
            values['readable_messages'] = str(self.readable if self.readable is not None else rec.readable_messages)
        if self.continues:
            values['continues_from'] = self.continues
        st.values = key_values(**values)
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)

    def progress(self) -> int:
        """Messages taken so far (written or counted as write errors): what the drain watches."""
        return sum(self.recorder.message_counts.values()) + self.recorder.write_errors

    def close(self) -> None:
        rec = self.recorder
        rec.close()
        taken = sum(rec.message_counts.values())
        files = ", ".join(str(p) for p in rec.paths)
        if rec.error:
            self.readable = rec.count_readable()        # read back: what a reader really gets
            self.get_logger().error(f'bag closed after an error: {self.readable} of {taken + rec.write_errors} '
                                    f'messages readable in {files} ({rec.write_errors} write errors; {rec.error})')
        else:
            self.get_logger().info(f'bag closed: {rec.readable_messages} messages in {files}')
        self.publish_diagnostics()


def main(args: list[str] | None = None) -> int:
    return run_node(RecorderNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
