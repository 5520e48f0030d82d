"""A bag of engine inputs as a dyno records them: speed, encoder, pressure per cycle, in that order.

Log times follow engine time (cycle k logged at the end of cycle k, speed and encoder a few
microseconds before its pressure), so ``tva analyze`` pairs them as the recorder's bags.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tva_ros.ros import topics as T
from tva_ros.sim.measured_run import MeasuredRun

T0_NS = 1_700_000_000_000_000_000


def write_input_bag(path: Path, run: MeasuredRun, *, encoder: bool = True, encoder_topic: str = T.ENCODER.name,
                    t0_ns: int = T0_NS, extra_encoders: dict[str, np.ndarray] | None = None) -> Path:
    """Write ``run`` as a bag at ``path`` (a new directory); ``encoder`` False: pressure and speed only.
    ``extra_encoders``: more encoder topics, each (B, 2, E) edges of the same cycles (e.g. a flywheel one)."""
    extra = dict(extra_encoders or {})
    from std_msgs.msg import Float64

    from tva_ros.bags import BagWriter
    from tva_ros.ros.messages import cdr_bytes, encoder_message, pressure_message
    ends = np.cumsum(run.duration_s)
    with BagWriter(Path(path)) as w:
        w.add_topic(T.SPEED.name, T.SPEED.type, T.SPEED.qos)
        if encoder:
            w.add_topic(encoder_topic, T.ENCODER.type, T.ENCODER.qos)
        for topic in extra:
            w.add_topic(topic, T.ENCODER.type, T.ENCODER.qos)
        w.add_topic(T.PRESSURE.name, T.PRESSURE.type, T.PRESSURE.qos)
        for k, t_end in enumerate(ends):
            t_ns = t0_ns + int(round(t_end * 1e9))
            w.write(T.SPEED.name, t_ns - 20_000, cdr_bytes(Float64(data=float(run.speed_rpm[k]))))
            if encoder:
                w.write(encoder_topic, t_ns - 10_000, cdr_bytes(encoder_message(run.edges[k])))
            for j, (topic, edges) in enumerate(extra.items()):
                w.write(topic, t_ns - 9_000 + j, cdr_bytes(encoder_message(edges[k])))
            w.write(T.PRESSURE.name, t_ns, cdr_bytes(pressure_message(run.pressure_bar[k])))
    return Path(path)
