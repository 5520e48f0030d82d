"""The one input rule: which speed a pressure cycle is solved with, and what is rejected why.

Used by the live solver node (stamps = the publishers' source timestamps) and by ``tva analyze``
(stamps = the bag's publish times, the same source timestamps as the recorder keeps them, read
in publication order by ``tva_ros.bags.order``; the log times for a bag without them), so live
and offline accept and reject the same cycles for the same reasons. Pure Python, no ROS.

Every input message is either accepted or rejected with one of these reasons:

- ``speed``: speed NaN / inf / <= 0 / above speed_max x (1 + speed_margin);
- ``speed_jump``: more than ``max_step_rpm`` from the last accepted speed (within the timeout);
  accepted when the next speed confirms the new level (a real step costs one cycle, a
  one-message glitch is dropped);
- ``no_speed``: a pressure without a usable speed before it (none yet, or the speed published
  just before it was rejected);
- ``stale_speed``: the last speed before the pressure is older than ``speed_timeout_s``;
- ``pressure``: layout or values unusable (the decoder's or ``Solver.validate``'s message);
- ``duplicate``: the same pressure (layout and data) as the last accepted one, paired with the
  same speed message: a re-sent cycle, not solved twice;
- ``out_of_order``: a message stamped before one already handled on the same input: results go
  out in cycle order, a late one is dropped;
- ``several_sources``: the messages of an input come from more than one publisher at once (two
  engines on one domain, a forgotten source): a pressure could be paired with another engine's
  speed, so nothing is solved until one publisher is left (:class:`PublisherStreams`);
- ``undecodable``: offline, a message whose bytes cannot be deserialized (a damaged bag): that
  message only is left out (live, DDS never delivers such a message);
- ``encoder``: an encoder cycle (``/engine/crank_encoder``, issue 11) whose layout or values are
  unusable (the decoder's ``EncoderError``, or edges that do not follow the nominal angles);
- ``encoder_cycle``: an encoder message from another cycle: published after the pressure of its
  cycle was handled, followed by a second encoder message before that pressure came, left
  when its pressure was rejected, or with a mean speed that is not its cycle's;
- ``internal``: an unexpected exception while handling an input (counted by the caller).

More than one publisher: rclpy (Jazzy, 7.1) gives a subscription callback the publisher's
sequence number but not its GID, so the live solver tells publishers apart by their sequence
numbers (each publisher counts 1, 2, 3 ...: two publishers interleaved are two runs) and names
them from the graph (node names, GIDs, types). A bag keeps neither GIDs nor sequence numbers:
offline (``tva analyze``) every message of a topic counts as one source; what it can tell is
what the live solver reported (its ``tva_solver: input`` diagnostics are in the bag) and a
speed that alternates between two levels (rejected by the ``speed_jump`` rule above 500 r/min).

Encoders: an encoder message belongs to the cycle of the pressure that follows it (it is
published before that cycle's pressure, as the speed is): ``encoder`` keeps it pending, and
the next accepted ``Cycle`` carries it in ``encoders`` (by topic): the latest encoder stamped
before the pressure, as a pressure takes the latest speed stamped before it, so that the next
cycle's encoder received before this cycle's pressure waits for its own (live: separate DDS
readers; offline: a bag recorded without publish times). A ``Cycle`` after rejected
pressures has ``gap`` True and ``skipped`` the cycles lost (the encoders' speed rate is
differenced across them).
"""
from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from tva_ros.core.errors import ParameterError
from tva_ros.core.pipeline import InputError

#: encoder messages of one topic kept waiting for their pressure: the next cycle's encoder may be
#: received before this cycle's pressure (separate DDS readers, a recorder without publish times),
#: so two are normal; more means pressures stopped coming, and the oldest is dropped
MAX_PENDING_ENCODERS = 3

MAX_SPEED_STEP_RPM = 500.0   # largest credible change between two consecutive speed messages
SPEED_HISTORY = 200          # speeds kept for pairing (a backlog of this many is still paired right)
DEFAULT_SPEED_MARGIN = 0.1   # accepted speeds: 0 < n <= speed_max x (1 + margin)
DEFAULT_SPEED_TIMEOUT_S = 1.0

REASONS = ('speed', 'speed_jump', 'no_speed', 'stale_speed', 'pressure', 'duplicate', 'out_of_order',
           'several_sources', 'undecodable', 'encoder', 'encoder_cycle', 'internal')
STREAM_TIMEOUT_S = 2.0      # a publisher whose messages stopped this long ago is gone (a restarted source)
MAX_SEQUENCE_GAP = 1000     # messages lost between two of one publisher, at most


@dataclass(frozen=True)
class Rejection:
    """Why one input message was not used."""
    reason: str       # one of REASONS
    detail: str       # the problem in words, without the message time


@dataclass(frozen=True)
class Cycle:
    """A pressure cycle paired with its speed, decoded and validated: ready to solve."""
    stamp_ns: int
    speed_rpm: float
    speed_stamp_ns: int
    pressure_bar: NDArray     # (cylinders, N)
    encoders: dict = field(default_factory=dict)   # topic -> encoder cycle published before this pressure
    gap: bool = False         # pressure messages were rejected since the previous Cycle
    skipped: int = 0          # of those, the cycles lost (not out of order, not duplicates): the speed rate spans them


@dataclass
class Rejections:
    """Counts per reason, the last problem, and the first problem of each reason."""
    counts: Counter = field(default_factory=Counter)
    first: dict[str, str] = field(default_factory=dict)
    last: str = ''

    def add(self, rejection: Rejection, detail: str | None = None) -> None:
        text = rejection.detail if detail is None else detail
        self.counts[rejection.reason] += 1
        self.first.setdefault(rejection.reason, text)
        self.last = text

    @property
    def total(self) -> int:
        return sum(self.counts.values())


class InputPairing:
    """Pairs each pressure with the last speed stamped at or before it, under the rules above.

    ``speed`` and ``pressure`` return a ``Rejection`` for a message that is not used; the caller
    counts it (``Rejections``) and logs it. Stamps are integers in ns on one clock per input pair.
    """

    def __init__(self, max_speed_rpm: float, speed_timeout_s: float = DEFAULT_SPEED_TIMEOUT_S,
                 max_step_rpm: float = MAX_SPEED_STEP_RPM, history: int = SPEED_HISTORY):
        if not max_speed_rpm > 0:
            raise ParameterError(f'max_speed_rpm must be positive, got {max_speed_rpm!r}')
        self.max_speed_rpm = float(max_speed_rpm)
        self.speed_timeout_s = float(speed_timeout_s)
        self.max_step_rpm = float(max_step_rpm)
        # (stamp ns, r/min or None for a rejected speed, why it was rejected)
        self._speeds: deque[tuple[int, float | None, str]] = deque(maxlen=history)
        self._accepted: tuple[int, float] | None = None    # last accepted speed, for the step rule
        self._step_candidate: float | None = None           # a speed step not yet confirmed
        self._newest = {'speed': -1, 'pressure': -1}        # newest stamp handled per input
        self._last_cycle: tuple[int, Hashable, NDArray] | None = None   # (speed stamp, layout, data)
        self.confirmed_step: tuple[float, float] | None = None  # set when the last speed confirmed a step
        #: topic -> pending (stamp, decoded cycle), oldest first (at most ``MAX_PENDING_ENCODERS``)
        self._encoders: dict[str, list[tuple[int, object]]] = {}
        self._last_pressure_ns = -1                          # stamp of the last pressure handled
        self._gap = False                                   # a pressure was rejected since the last Cycle
        self._skipped = 0                                   # cycles lost since the last Cycle
        #: encoder messages rejected while handling the last pressure (drained by the caller)
        self.encoder_rejections: list[tuple[str, Rejection]] = []

    def _in_order(self, which: str, stamp_ns: int) -> Rejection | None:
        if stamp_ns < self._newest.setdefault(which, -1):
            return Rejection('out_of_order', f'{which} published {(self._newest[which] - stamp_ns) * 1e-6:.1f} ms '
                                             f'before the last {which} already handled: dropped')
        self._newest[which] = stamp_ns
        return None

    def speed(self, stamp_ns: int, speed_rpm: float) -> Rejection | None:
        """Take one speed message; None if it was accepted."""
        self.confirmed_step = None
        late = self._in_order('speed', stamp_ns)
        if late is not None:
            return late
        n = float(speed_rpm)
        if not math.isfinite(n) or n <= 0 or n > self.max_speed_rpm:
            return self._reject_speed(stamp_ns, Rejection(
                'speed', f'speed {n!r} r/min outside 0 .. {self.max_speed_rpm:.0f}'))
        ref = self._accepted
        if (ref is not None and stamp_ns - ref[0] <= self.speed_timeout_s * 1e9
                and abs(n - ref[1]) > self.max_step_rpm):
            if self._step_candidate is None or abs(n - self._step_candidate) > self.max_step_rpm:
                self._step_candidate = n
                return self._reject_speed(stamp_ns, Rejection(
                    'speed_jump', f'speed jumped {ref[1]:.0f} -> {n:.0f} r/min from one message to the next '
                                  f'(more than {self.max_step_rpm:.0f}): accepted only when the next speed confirms it'))
            self.confirmed_step = (ref[1], n)
        self._step_candidate = None
        self._accepted = (stamp_ns, n)
        self._speeds.append((stamp_ns, n, ''))
        return None

    def reject_speed(self, stamp_ns: int, rejection: Rejection) -> Rejection:
        """Record a speed rejected by the caller (e.g. ``several_sources``): no pressure pairs with it."""
        self._in_order('speed', stamp_ns)
        return self._reject_speed(stamp_ns, rejection)

    def _reject_speed(self, stamp_ns: int, rejection: Rejection) -> Rejection:
        self._speeds.append((stamp_ns, None, rejection.detail))
        return rejection

    def paired_speed(self, stamp_ns: int) -> tuple[int, float] | Rejection:
        """(stamp, r/min) of the last speed stamped at or before ``stamp_ns``, if usable."""
        for t, n, why in reversed(self._speeds):
            if t <= stamp_ns:
                if stamp_ns - t > self.speed_timeout_s * 1e9:
                    return Rejection('stale_speed', f'last speed before the pressure is {(stamp_ns - t) * 1e-9:.2f} s '
                                                    f'old (speed_timeout_s {self.speed_timeout_s:g} s)')
                if n is None:
                    return Rejection('no_speed', f'the speed published before the pressure was rejected ({why})')
                return t, n
        return Rejection('no_speed', 'pressure arrived without a speed published before it')

    def pressure(self, stamp_ns: int, decode: Callable[[], tuple[NDArray, Hashable]],
                 validate: Callable[[float, NDArray], None] | None = None) -> Cycle | Rejection:
        """Take one pressure message: paired, decoded, validated and not a duplicate -> a Cycle.

        ``decode()`` returns (pressure_bar, layout key) or raises InputError; ``validate(speed,
        pressure)`` (the solver's) raises InputError for a cycle that cannot be solved.
        """
        self.encoder_rejections = []
        result = self._pressure(stamp_ns, decode, validate)
        if isinstance(result, Rejection) and result.reason == 'out_of_order':
            return result                           # a late pressure does not take the next cycle's encoder
        pending = self._take_encoders(stamp_ns)
        if isinstance(result, Rejection):
            self._gap = True
            self._skipped += result.reason != 'duplicate'
            self.encoder_rejections += [(topic, Rejection(
                'encoder_cycle', f'the pressure of its cycle was rejected ({result.reason})')) for topic in pending]
            return result
        result = replace(result, encoders={topic: cyc for topic, (_, cyc) in pending.items()}, gap=self._gap,
                         skipped=self._skipped)
        self._gap = False
        self._skipped = 0
        return result

    def encoder(self, topic: str, stamp_ns: int, decode: Callable[[], object]) -> Rejection | None:
        """Take one encoder message of ``topic``: decoded (``decode()`` returns the cycle or raises
        an ``InputError`` / ``ValueError`` naming the problem) and kept for the next pressure.

        Returns the rejection of this message, or of the oldest pending one when more than
        ``MAX_PENDING_ENCODERS`` wait (both ``encoder_cycle``), or None. A pending encoder that a
        later one before the same pressure supersedes is rejected by ``pressure`` (into
        ``encoder_rejections``).
        """
        late = self._in_order(topic, stamp_ns)
        if late is not None:
            return late
        if stamp_ns <= self._last_pressure_ns:
            return Rejection('encoder_cycle', f'{topic} published {(self._last_pressure_ns - stamp_ns) * 1e-6:.1f} ms '
                                              f'before the pressure already handled: it belongs to another cycle')
        try:
            cycle = decode()
        except ValueError as exc:            # InputError, EncoderError: the decoder's message
            return Rejection('encoder', str(exc))
        queue = self._encoders.setdefault(topic, [])
        queue.append((stamp_ns, cycle))
        if len(queue) > MAX_PENDING_ENCODERS:
            dropped = queue.pop(0)
            return self._superseded(topic, dropped[0], queue[0][0])
        return None

    def _take_encoders(self, stamp_ns: int) -> dict[str, tuple[int, object]]:
        """Per topic the pending encoder of the pressure stamped ``stamp_ns``: the latest published
        before it. Earlier ones (their cycle's pressure never came) are rejected into
        ``encoder_rejections``; later ones (the next cycle's, received first) stay pending."""
        taken = {}
        for topic, queue in self._encoders.items():
            before = [item for item in queue if item[0] <= stamp_ns]
            if not before:
                continue
            queue[:] = [item for item in queue if item[0] > stamp_ns]
            for dropped in before[:-1]:
                self.encoder_rejections.append((topic, self._superseded(topic, dropped[0], before[-1][0])))
            taken[topic] = before[-1]
        return taken

    @staticmethod
    def _superseded(topic: str, stamp_ns: int, later_ns: int) -> Rejection:
        return Rejection('encoder_cycle', f'{topic}: two encoder messages before one pressure; the earlier one '
                                          f'({(later_ns - stamp_ns) * 1e-6:.1f} ms before) belongs to a cycle '
                                          f'without pressure: dropped')

    def _pressure(self, stamp_ns: int, decode: Callable[[], tuple[NDArray, Hashable]],
                  validate: Callable[[float, NDArray], None] | None) -> Cycle | Rejection:
        late = self._in_order('pressure', stamp_ns)
        if late is not None:
            return late
        self._last_pressure_ns = stamp_ns
        paired = self.paired_speed(stamp_ns)
        if isinstance(paired, Rejection):
            return paired
        speed_stamp, speed = paired
        try:
            pressure, layout = decode()
            if validate is not None:
                validate(speed, pressure)
        except InputError as exc:
            return Rejection('pressure', str(exc))
        last = self._last_cycle
        if last is not None and last[0] == speed_stamp and last[1] == layout and np.array_equal(last[2], pressure):
            return Rejection('duplicate', f'pressure identical to the last solved cycle and paired with the same '
                                          f'speed message ({speed:.0f} r/min): not solved twice')
        self._last_cycle = (speed_stamp, layout, pressure.copy())
        return Cycle(stamp_ns, speed, speed_stamp, pressure)


class PublisherStreams:
    """How many publishers an input's messages come from now, from their sequence numbers.

    Each publisher numbers its messages 1, 2, 3 ...; a message continues the stream whose last
    number is the largest one below its own (at most ``max_gap`` below: lost messages), else it
    starts a new stream. A stream without a message for ``timeout_s`` (receive time, s) is gone:
    a restarted publisher starting again at 1 is one stream, not two. ``active`` > 1 means two
    publishers are sending at the same time. Pure Python: the caller passes the times.
    """

    def __init__(self, timeout_s: float = STREAM_TIMEOUT_S, max_gap: int = MAX_SEQUENCE_GAP):
        self.timeout_s = float(timeout_s)
        self.max_gap = int(max_gap)
        self._streams: list[list[float]] = []       # [last sequence number, last receive time]

    def add(self, sequence: int | None, now_s: float) -> int:
        """Take one message (its publication sequence number, None if unknown); the active count."""
        self._streams = [st for st in self._streams if now_s - st[1] <= self.timeout_s]
        if sequence is None:
            return self.active
        below = [st for st in self._streams if st[0] < sequence <= st[0] + self.max_gap]
        if below:
            stream = max(below, key=lambda st: st[0])
            stream[0], stream[1] = sequence, now_s
        else:
            self._streams.append([sequence, now_s])
        return self.active

    @property
    def active(self) -> int:
        return len(self._streams)
