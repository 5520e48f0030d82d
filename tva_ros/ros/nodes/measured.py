"""The solver node's measured channel (issue 11): encoder inputs in, measured orders, residuals and
the calibration out, with the encoder input's diagnostics ("tva_solver: encoder").

Thin: the pairing is ``monitoring.pairing`` (the one input rule), the numerics are
``measurement.channel`` (shared with ``tva analyze``). The calibration refit (0.2 .. 1 s) runs in
a worker thread, so the solver keeps solving meanwhile; its result is published latched.
"""
from __future__ import annotations

import threading
import time

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.event_handler import PublisherEventCallbacks
from std_msgs.msg import Float64MultiArray

from tva_ros.measurement.channel import (
    AUTO,
    DEFAULT_CALIBRATION_BIN_RPM,
    DEFAULT_CALIBRATION_PERIOD_CYCLES,
    DEFAULT_SPEED_TOLERANCE_RPM,
    DEFAULT_TOPIC,
    ChannelError,
    LiveCalibration,
    MeasuredChannel,
    calibration_parameters,
    parse_encoders,
)
from tva_ros.measurement.wheel import WheelFileError, parse_pitch_files
from tva_ros.monitoring.pairing import Cycle, Rejection
from tva_ros.ros import topics as T
from tva_ros.ros.messages import MeasuredMessages, encoder_decoder
from tva_ros.ros.nodes._run import Param

PARAMETERS = (
    Param('encoders', DEFAULT_TOPIC, "encoder topics, 'topic[=station],...' (no station: the configuration's "
          "measurement_station; '' = none), e.g. /engine/crank_encoder,/engine/flywheel_encoder=flywheel",
          read_only=True),
    Param('encoder_pitch_files', '', "wheel calibrations (tva calibrate-wheel), '[topic=]file,...': each applied "
          "to its encoder's nominal angles (no topic: the topic it was learned on, or the only encoder); '' = none",
          read_only=True),
    Param('encoder_speed_tolerance_rpm', DEFAULT_SPEED_TOLERANCE_RPM,
          "an encoder cycle whose mean speed differs more from its cycle's speed message is another cycle's",
          range=(0.1, 1000.0), read_only=True),
    Param('calibrate', AUTO, "parameters fitted live to the first encoder's orders: 'auto' (no damper: the "
          "absolute damping; a damper: its condition), '' (none) or names, comma-separated", read_only=True),
    Param('calibration_period_cycles', DEFAULT_CALIBRATION_PERIOD_CYCLES,
          'measured cycles between refits of the live calibration',
          range=(1, 100000), read_only=True),
    Param('calibration_bin_rpm', DEFAULT_CALIBRATION_BIN_RPM,
          'speed bin of the live calibration (each bin counts once)',
          range=(1.0, 500.0), read_only=True),
)


class MeasuredIO:
    """Encoder subscriptions, the per-cycle measured outputs and the calibration of one solver node."""

    def __init__(self, node, config, queue_depth: int, lost_events):
        p = {q.name: node.get_parameter(q.name).value for q in PARAMETERS}
        try:
            specs = parse_encoders(p['encoders'], config)
            pitch = parse_pitch_files(p['encoder_pitch_files'], [s.topic for s in specs])
            self.channel = MeasuredChannel(config, specs, speed_tolerance_rpm=p['encoder_speed_tolerance_rpm'],
                                           pitch=pitch)
            names = calibration_parameters(config, p['calibrate']) if specs else []
        except (ChannelError, WheelFileError) as exc:
            raise SystemExit(f'tva_solver: {exc}') from None
        if specs:                      # scipy's LAPACK now, not at the first encoder cycle
            from tva_ros.measurement.encoder import load_scipy
            load_scipy()
        self.node = node
        self.messages = MeasuredMessages([s.station for s in specs])
        self.calibration = (LiveCalibration(config, names, specs[0].station, bin_rpm=p['calibration_bin_rpm'],
                                            period_cycles=p['calibration_period_cycles']) if names else None)
        self.measured_cycles = 0
        self.edges: dict[str, int] = {}               # topic -> distinct edges of the last cycle
        self.received = {t: 0 for t in self.channel.topics}
        self.cycles_without: dict[str, int] = {t: 0 for t in self.channel.topics}
        self.encoder_ms = 0.0                          # processing time of the last cycle
        self._fitting = threading.Event()
        self._lock = threading.Lock()
        self.pubs = {}
        if specs:
            quiet = PublisherEventCallbacks(use_default_callbacks=False)   # as the solver's outputs
            self.pubs = {t.name: node.create_publisher(T.message_class(t.type), t.name, T.qos_profile(t.qos),
                                                       event_callbacks=quiet)
                         for t in T.MEASURED_OUTPUTS}
        self.subscriptions = [            # the encoder inputs, in topic order (the solver's input_subscriptions)
            node.create_subscription(Float64MultiArray, spec.topic,
                                     lambda msg, info, topic=spec.topic: self._on_encoder(topic, msg, info),
                                     T.qos_profile(T.ENCODER.qos, depth=queue_depth),
                                     event_callbacks=lost_events(spec.topic))
            for spec in specs]

    # ------------------------------------------------------------------ inputs
    def _on_encoder(self, topic: str, msg: Float64MultiArray, info: dict) -> None:
        try:
            self.received[topic] += 1
            rejection = self.node.pairing.encoder(topic, info['source_timestamp'], encoder_decoder(msg))
            if rejection is not None:
                self.node._reject(rejection)
        except Exception as exc:                # noqa: BLE001 - the node must go on
            self.node._reject(Rejection('internal', f'encoder message: {type(exc).__name__}: {exc}'))

    def after_pressure(self) -> None:
        """Count the encoders the pairing dropped while handling the last pressure."""
        for topic, rejection in self.node.pairing.encoder_rejections:
            self.node._reject(Rejection(rejection.reason, f'{topic}: {rejection.detail}'))
        self.node.pairing.encoder_rejections = []

    def on_cycle(self, cycle: Cycle, results) -> None:
        """The measured outputs of one solved cycle (nothing without an encoder configured)."""
        if not self.pubs:
            return
        if not cycle.encoders:           # none came with this cycle: nothing to measure or publish
            self.channel.skip(cycle.skipped)
            for topic in self.channel.topics:
                self.cycles_without[topic] += 1
            return
        t0 = time.perf_counter()
        m, rejected = self.channel.process(cycle.encoders, results, cycle.skipped)
        for topic, why in rejected.items():
            self.node._reject(Rejection('encoder' if 'another cycle' not in why else 'encoder_cycle', f'{topic}: {why}'))
        for topic in self.channel.topics:
            if topic not in cycle.encoders:
                self.cycles_without[topic] += 1
        if not m.present.any():
            return
        for topic, i in self.channel.index.items():
            if m.present[0, i]:
                self.edges[topic] = int(m.edges[0, i])
        for topic, msg in self.messages.messages(m):
            self.pubs[topic].publish(msg)
        self.measured_cycles += 1
        self.encoder_ms = (time.perf_counter() - t0) * 1e3
        cal = self.calibration
        if cal is not None and m.present[0, 0]:
            with self._lock:
                due = cal.add(cycle.speed_rpm, cycle.pressure_bar, m.amplitude_deg[0, 0])
            if due and not self._fitting.is_set():
                self._fitting.set()
                threading.Thread(target=self._fit, name='tva_calibration', daemon=True).start()

    def _fit(self) -> None:
        try:
            with self._lock:                   # the bins only: the fit itself runs unlocked
                snap = self.calibration.snapshot()
            cal = self.calibration.fit(snap) if snap is not None else None
            if cal is not None:
                self.pubs[T.CALIBRATION.name].publish(self.messages.calibration(cal))
        except Exception as exc:                # noqa: BLE001 - a failed fit must not kill the thread silently
            self.calibration.problem = f'{type(exc).__name__}: {exc}'
            self.node.get_logger().error(f'calibration failed: {self.calibration.problem}')
        finally:
            self._fitting.clear()

    # ------------------------------------------------------------------ diagnostics
    def status(self, rejected: dict, first: dict | None = None) -> DiagnosticStatus | None:
        """'tva_solver: encoder': cycles measured, edges per cycle, rejected and why, the calibration."""
        if not self.channel.specs:
            return None
        st = DiagnosticStatus(name='tva_solver: encoder', hardware_id='tva_ros')
        bad = {k: v for k, v in rejected.items() if k in ('encoder', 'encoder_cycle')}
        if not self.measured_cycles:
            st.level, st.message = DiagnosticStatus.OK, f'no encoder cycle measured yet ({", ".join(self.channel.topics)})'
        elif bad:
            st.level = DiagnosticStatus.WARN
            st.message = f'{self.measured_cycles} cycles measured; rejected ' + ', '.join(
                f'{k} {v}' for k, v in sorted(bad.items()))
        else:
            st.level, st.message = DiagnosticStatus.OK, f'{self.measured_cycles} cycles measured'
        values = {'measured_cycles': self.measured_cycles, 'encoder_ms': f'{self.encoder_ms:.3f}'}
        for spec in self.channel.specs:
            values[f'station[{spec.topic}]'] = spec.station
            wheel = self.channel.wheel_files.get(spec.topic)
            values[f'wheel_calibration[{spec.topic}]'] = getattr(wheel, 'source', '') or 'none'
            values[f'received[{spec.topic}]'] = self.received[spec.topic]
            values[f'edges_per_cycle[{spec.topic}]'] = self.edges.get(spec.topic, 0)
            values[f'cycles_without_encoder[{spec.topic}]'] = self.cycles_without[spec.topic]
        for k in ('encoder', 'encoder_cycle'):
            values[f'rejected[{k}]'] = rejected.get(k, 0)
            if first and k in first:
                values[f'first_rejected[{k}]'] = first[k]          # why, in words
        cal = self.calibration
        if cal is not None:
            values['calibration'] = (cal.latest.summary().replace('\n', '; ') if cal.latest is not None
                                     else f'not yet: {cal.problem}')
        st.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        return st
