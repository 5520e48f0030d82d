"""Messages of the condition pipeline (``tva_ros.condition.pipeline``): the ROS edge.

Shared by the solver node and ``tva analyze`` (its results bag), so live and offline condition
outputs are the same messages; layouts are those of ``tva_ros.ros.topics`` (CYLINDER_IMEP,
DAMPER_TEMPERATURE, FATIGUE, ENVELOPE).
"""
from __future__ import annotations

from collections.abc import Container

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from std_msgs.msg import Float64MultiArray

from tva_ros.condition.envelope import Envelope
from tva_ros.condition.fatigue import FatigueReport
from tva_ros.condition.pipeline import ConditionCycles, ConditionMonitor
from tva_ros.ros import topics as T
from tva_ros.ros.messages import filled, labelled_layout

IMEP_QUANTITIES = ('net_imep_bar', 'gross_imep_bar', 'relative', 'misfire', 'misfire_rate_per_1000',
                   'imbalance_loss', 'imbalanced')
TEMPERATURE_QUANTITIES = ('film_C', 'body_C', 'power_W', 'max_C', 'model_C')
FATIGUE_QUANTITIES = ('damage', 'cycles', 'max_equivalent_MPa', 'safety_factor')
ENVELOPE_QUANTITIES = ('speed_rpm', 'safe_load')


class ConditionMessages:
    """Builds the per-cycle condition messages of one configuration (layouts built once)."""

    def __init__(self, monitor: ConditionMonitor):
        cfg = monitor.config
        self.monitor = monitor
        self.elements = list(monitor.temperature.models)
        self.sections = list(monitor.fatigue.sections) if monitor.fatigue is not None else []
        self._imep = labelled_layout([('cylinder', [str(q) for q in range(1, cfg.engine.cylinders + 1)]),
                                      ('quantity', IMEP_QUANTITIES)])
        self._temp = labelled_layout([('element', self.elements), ('quantity', TEMPERATURE_QUANTITIES)])
        self._fatigue = labelled_layout([('section', self.sections), ('quantity', FATIGUE_QUANTITIES)])
        self._max_C = np.array([monitor.temperature.models[e].params.max_temperature_C for e in self.elements])

    def cylinder_imep(self, c: ConditionCycles, i: int) -> Float64MultiArray:
        data = np.stack([c.net_imep_bar[i], c.gross_imep_bar[i], c.relative_imep[i], c.misfire[i].astype(float),
                         c.misfire_rate_per_1000[i], c.imbalance_loss[i], c.imbalanced[i].astype(float)], axis=-1)
        return filled(self._imep, data)

    def damper_temperature(self, c: ConditionCycles, i: int, power_W: dict[str, float]) -> Float64MultiArray:
        rows = [[c.film_C[e][i], c.body_C[e][i], power_W[e], m, c.model_film_C[i]]
                for e, m in zip(self.elements, self._max_C)]
        return filled(self._temp, np.array(rows, dtype=float).reshape(len(self.elements), 5))

    def fatigue(self, report: FatigueReport) -> Float64MultiArray:
        rows = [[s.damage, s.cycles, s.max_equivalent_MPa, s.safety_factor]
                for s in (report.sections[name] for name in self.sections)]
        return filled(self._fatigue, np.array(rows, dtype=float).reshape(len(self.sections), 4))

    def cycle_messages(self, c: ConditionCycles, i: int, results,
                       topics: Container[str] | None = None) -> list[tuple[str, object]]:
        """The condition messages of cycle i of ``c`` ((topic, message), publishing order);
        ``results`` the solved cycles of ``c`` (the damper power). ``topics``: build only these
        (the solver skips topics that no one subscribes to)."""
        out = []
        if topics is None or T.CYLINDER_IMEP.name in topics:
            out.append((T.CYLINDER_IMEP.name, self.cylinder_imep(c, i)))
        if topics is None or T.DAMPER_TEMPERATURE.name in topics:
            power = {e: float(results.damper_power_W[e][i]) for e in self.elements}
            out.append((T.DAMPER_TEMPERATURE.name, self.damper_temperature(c, i, power)))
        if topics is None or T.FATIGUE.name in topics:
            out += [(T.FATIGUE.name, self.fatigue(rep)) for k, rep in c.fatigue if k == i]
        return out


def envelope_message(envelopes: list[Envelope]) -> Float64MultiArray:
    """/tva/envelope: the speeds and safe loads of the advised ranges, one after the other."""
    speeds = np.concatenate([e.speed_rpm for e in envelopes]) if envelopes else np.zeros(0)
    safe = np.concatenate([e.safe_load for e in envelopes]) if envelopes else np.zeros(0)
    layout = labelled_layout([('speed', int(speeds.size)), ('quantity', ENVELOPE_QUANTITIES)])
    return filled(layout, np.stack([speeds, safe], axis=-1).reshape(speeds.size, 2))


def condition_status(monitor: ConditionMonitor, c: ConditionCycles | None) -> DiagnosticStatus:
    """'tva_solver: condition': misfire counts per cylinder, rates, damper temperatures, fatigue."""
    from tva_ros.monitoring.alarms import misfire_alarm
    st = DiagnosticStatus(name='tva_solver: condition', hardware_id='tva_ros')
    d = monitor.misfire
    st.level, st.message = DiagnosticStatus.OK, 'no misfire, no imbalance'
    if c is not None:
        mis, imb = misfire_alarm(c.misfire_rate_per_1000[-1], c.imbalanced[-1], c.imbalance_loss[-1])
        shown = mis or imb
        if shown is not None:
            st.level, st.message = DiagnosticStatus.WARN, shown.message
    st.values = [KeyValue(key='cycles', value=str(d.cycles)), KeyValue(key='evaluated_cycles', value=str(d.evaluated_cycles)),
                 KeyValue(key='misfire_events', value=str(int(d.misfires.sum())))]
    rate = d.rate_per_1000
    for q in range(d.engine.cylinders):
        st.values.append(KeyValue(key=f'misfires[cylinder {q + 1}]', value=str(int(d.misfires[q]))))
        st.values.append(KeyValue(key=f'misfire_rate_per_1000[cylinder {q + 1}]', value=f'{rate[q]:.6g}'))
    for name, t in monitor.film_temperatures_C().items():
        st.values.append(KeyValue(key=f'damper_temperature_C[{name}]', value=f'{t:.6g}'))
    return st
