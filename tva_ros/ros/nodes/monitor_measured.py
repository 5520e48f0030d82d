"""The monitor's measured channel (issue 11): model against measurement and damper health.

Inputs: ``/tva/order_residual`` (per cycle, the model beside the measurement at the encoder
stations) and the latched ``/tva/calibration``. Thin: the rule (band, debounce, damper verdict,
the statuses) is ``monitoring.measured.MeasuredMonitor``, which ``tva analyze`` replays offline;
it feeds the one alarm state machine (``monitoring.alarms.AlarmState``: kinds ``model_mismatch``
and ``damper_health``).
"""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticStatus
from std_msgs.msg import Float64MultiArray

from tva_ros.condition.health import HealthThresholds
from tva_ros.measurement.channel import DEFAULT_MISMATCH_ABS_DEG, DEFAULT_MISMATCH_REL, MismatchBand
from tva_ros.monitoring.measured import MeasuredMonitor, MeasuredSettings
from tva_ros.ros import topics as T
from tva_ros.ros.diagnostics import diagnostic_status
from tva_ros.ros.messages import decode_calibration, decode_labelled
from tva_ros.ros.nodes._run import Param

_H = HealthThresholds()
PARAMETERS = (
    Param('mismatch_abs_deg', DEFAULT_MISMATCH_ABS_DEG, 'model mismatch band: |measured - model| order amplitude '
          'beyond mismatch_abs_deg + mismatch_rel x model raises a WARN (debounced)', range=(1e-4, 10.0)),
    Param('mismatch_rel', DEFAULT_MISMATCH_REL, 'relative part of the model mismatch band', range=(0.0, 10.0)),
    Param('viscosity_service', _H.viscosity_service, 'damper health WARN below this silicone viscosity relative '
          'to new (overhaul below viscosity_overhaul)', range=(0.02, 0.99), read_only=True),
    Param('viscosity_overhaul', _H.viscosity_overhaul, 'damper overhaul criterion: viscosity relative to new '
          '(the damper makers\' 50 %)', range=(0.01, 0.98), read_only=True),
    Param('stiffness_service', _H.stiffness_service, 'rubber ring stiffness off by more than this fraction: WARN',
          range=(0.01, 0.9), read_only=True),
)


class MonitorMeasured:
    """Subscriptions of the monitor's measured channel; the rule is ``monitoring.measured.MeasuredMonitor``
    (shared with ``tva analyze``); calls back ``on_change`` when a measured level changed."""

    def __init__(self, node, alarms, lock, on_change):
        self.node, self.lock, self.on_change = node, lock, on_change
        get = lambda n: node.get_parameter(n).value          # noqa: E731
        thresholds = HealthThresholds(viscosity_service=get('viscosity_service'),
                                      viscosity_overhaul=get('viscosity_overhaul'),
                                      stiffness_service=get('stiffness_service'),
                                      stiffness_overhaul=max(_H.stiffness_overhaul, get('stiffness_service') + 0.01))
        self.monitor = MeasuredMonitor(alarms, MeasuredSettings(get('mismatch_abs_deg'), get('mismatch_rel'),
                                                                thresholds))
        self.problem = ''
        node.create_subscription(Float64MultiArray, T.ORDER_RESIDUAL.name, self._on_residual,
                                 T.qos_profile(T.ORDER_RESIDUAL.qos, depth=200))
        node.create_subscription(Float64MultiArray, T.CALIBRATION.name, self._on_calibration,
                                 T.qos_profile(T.CALIBRATION.qos))

    def _band(self) -> MismatchBand:
        return MismatchBand(self.node.get_parameter('mismatch_abs_deg').value,
                            self.node.get_parameter('mismatch_rel').value)

    def _on_residual(self, msg: Float64MultiArray) -> None:
        try:
            axes, data = decode_labelled(msg)             # (24, S, 4)
            stations = axes[1][1]
            with self.lock:
                self.monitor.band = self._band()          # the band parameters may be set at run time
                changed = self.monitor.residual(stations, data[..., 0], data[..., 2])
        except (ValueError, IndexError) as exc:
            self.problem = f'malformed {T.ORDER_RESIDUAL.name}: {exc}'
            return
        if changed:
            self.on_change()

    def _on_calibration(self, msg: Float64MultiArray) -> None:
        try:
            cal = decode_calibration(msg)
            with self.lock:
                changed = self.monitor.calibrated(cal)
        except Exception as exc:              # noqa: BLE001 - a bad estimate must not stop the monitor
            self.problem = f'{T.CALIBRATION.name}: {exc}'
            return
        if changed:
            self.on_change()

    def statuses(self) -> list[DiagnosticStatus]:
        """'tva_monitor: model_mismatch[<station>]' and 'tva_monitor: damper_health'."""
        return [diagnostic_status(s) for s in self.monitor.statuses()]
