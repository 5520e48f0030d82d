"""The cycle clock (no ROS): steps engine cycles through a schedule.

A four-stroke cycle (720 deg) at n r/min lasts 120 / n s. The speed is evaluated at the start
of each cycle (a ramp of 50 r/min/s changes the speed by about 3 r/min within one cycle at
1000 r/min).
"""
from __future__ import annotations

import math
from typing import Iterator, NamedTuple

from tva_ros.sim.schedule import Schedule


def cycle_period_s(speed_rpm: float) -> float:
    """Duration of one four-stroke cycle (720 deg) at ``speed_rpm``: 120 / n seconds."""
    return 120.0 / speed_rpm


class Cycle(NamedTuple):
    t_start_s: float
    speed_rpm: float
    load: float

    @property
    def period_s(self) -> float:
        return cycle_period_s(self.speed_rpm)

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + self.period_s


class CycleClock:
    """Steps engine cycles through a schedule; engine time keeps increasing when looping.

    ``next_cycle()`` returns (t_start_s, speed_rpm, load) of the next cycle, the speed taken at
    the cycle start, and advances engine time by 120 / speed. Without ``loop`` it raises
    ``StopIteration`` once engine time reaches the end of the schedule; with ``loop`` the
    schedule restarts (its time is engine time modulo its duration).
    """

    def __init__(self, schedule: Schedule, loop: bool = False, t0: float = 0.0):
        self.schedule = schedule
        self.loop = loop
        self.t = float(t0)           # engine time of the next cycle start
        self._offset = float(t0)     # engine time at which the schedule started
        self.cycles = 0

    def set_schedule(self, schedule: Schedule) -> None:
        """Switch to another schedule, starting it at the current engine time."""
        self.schedule = schedule
        self._offset = self.t

    def schedule_time(self, t: float | None = None) -> float:
        tau = (self.t if t is None else t) - self._offset
        d = self.schedule.duration_s
        if self.loop and math.isfinite(d) and tau >= d:
            tau = math.fmod(tau, d)
        return tau

    @property
    def finished(self) -> bool:
        return not self.loop and self.t - self._offset >= self.schedule.duration_s - 1e-12

    def next_cycle(self) -> Cycle:
        if self.finished:
            raise StopIteration
        speed, load = self.schedule.speed_load_at(self.schedule_time())
        cycle = Cycle(self.t, speed, load)
        self.t += cycle_period_s(speed)
        self.cycles += 1
        return cycle

    __next__ = next_cycle

    def __iter__(self) -> Iterator[Cycle]:
        return self
