"""The monitor's measured channel (issue 11): model against measurement and damper health.

Inputs: ``/tva/order_residual`` (per cycle, the model beside the measurement at the encoder
stations) and the latched ``/tva/calibration``. The band rule is ``measurement.channel.MismatchBand``,
the verdict on the damper ``condition.health.assess_damper``; both feed the one alarm state
machine (``monitoring.alarms.AlarmState``: kinds ``model_mismatch`` and ``damper_health``).
"""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from std_msgs.msg import Float64MultiArray

from tva_ros.condition.health import HealthThresholds, assess_damper, worst
from tva_ros.core.excitation import ORDERS
from tva_ros.core.limits import Level
from tva_ros.measurement.channel import DEFAULT_MISMATCH_ABS_DEG, DEFAULT_MISMATCH_REL, MismatchBand, health_estimates
from tva_ros.ros import topics as T
from tva_ros.ros.diagnostics import DIAG_LEVEL, HARDWARE_ID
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
    """Subscriptions and state of the monitor's measured channel; calls back ``on_change``."""

    def __init__(self, node, alarms, lock, on_change):
        self.node, self.alarms, self.lock, self.on_change = node, alarms, lock, on_change
        get = lambda n: node.get_parameter(n).value          # noqa: E731
        self.thresholds = HealthThresholds(viscosity_service=get('viscosity_service'),
                                           viscosity_overhaul=get('viscosity_overhaul'),
                                           stiffness_service=get('stiffness_service'),
                                           stiffness_overhaul=max(_H.stiffness_overhaul, get('stiffness_service') + 0.01))
        self.residuals_received = 0
        self.conditions: list = []
        self.calibration: dict = {}
        self.problem = ''
        node.create_subscription(Float64MultiArray, T.ORDER_RESIDUAL.name, self._on_residual,
                                 T.qos_profile(T.ORDER_RESIDUAL.qos, depth=200))
        node.create_subscription(Float64MultiArray, T.CALIBRATION.name, self._on_calibration,
                                 T.qos_profile(T.CALIBRATION.qos))

    def band(self) -> MismatchBand:
        return MismatchBand(self.node.get_parameter('mismatch_abs_deg').value,
                            self.node.get_parameter('mismatch_rel').value)

    def _on_residual(self, msg: Float64MultiArray) -> None:
        try:
            axes, data = decode_labelled(msg)             # (24, S, 4)
            stations = axes[1][1]
            model, resid = data[..., 0], data[..., 2]
            ratio = self.band().ratio(model + resid, model)  # (24, S)
        except (ValueError, IndexError) as exc:
            self.problem = f'malformed {T.ORDER_RESIDUAL.name}: {exc}'
            return
        changed = False
        with self.lock:
            self.residuals_received += 1
            for j, station in enumerate(stations):
                r = ratio[:, j]
                if r.size and not (r != r).all():
                    k = int(max(range(r.size), key=lambda i: -1.0 if r[i] != r[i] else r[i]))
                    changed |= self.alarms.update_mismatch(station, float(r[k]), float(ORDERS[k]))
        if changed:
            self.on_change()

    def _on_calibration(self, msg: Float64MultiArray) -> None:
        try:
            cal = decode_calibration(msg)
            self.conditions = assess_damper(health_estimates(cal), self.thresholds)
        except Exception as exc:              # noqa: BLE001 - a bad estimate must not stop the monitor
            self.problem = f'{T.CALIBRATION.name}: {exc}'
            return
        self.calibration = cal
        w = worst(self.conditions)
        with self.lock:
            changed = self.alarms.set_damper_health(w.level if w else Level.OK,
                                                    f'{w.element}.{w.quantity}' if w else '', w.text if w else '')
        if changed:
            self.on_change()

    def statuses(self) -> list[DiagnosticStatus]:
        """'tva_monitor: model_mismatch[<station>]' and 'tva_monitor: damper_health'."""
        out = []
        for station, state in sorted(self.alarms.mismatch.items()):
            ratio, order = self.alarms.mismatch_latest[station]
            st = DiagnosticStatus(name=f'tva_monitor: model_mismatch[{station}]', hardware_id=HARDWARE_ID)
            st.level = DIAG_LEVEL[state.level]
            st.message = f'worst residual {ratio:.2g} x the band at {order}'
            st.values = [KeyValue(key='ratio', value=f'{ratio:.6g}'), KeyValue(key='order', value=order),
                         KeyValue(key='residuals_received', value=str(self.residuals_received))]
            out.append(st)
        if self.calibration:
            st = DiagnosticStatus(name='tva_monitor: damper_health', hardware_id=HARDWARE_ID)
            w = worst(self.conditions)
            st.level = DIAG_LEVEL[Level.WARN if w and w.level > Level.OK else Level.OK]
            st.message = w.text if w else 'no damper parameter calibrated'
            st.values = [KeyValue(key=f'{n}.{q}', value=f'{v:.6g}') for n, d in self.calibration.items()
                         for q, v in d.items()]
            out.append(st)
        return out
