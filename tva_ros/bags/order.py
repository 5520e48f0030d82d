"""Publication order: a bag's messages of several topics put back in the order they were published.

Why: a recorder stamps each message with its arrival (the log time). Each topic has its own DDS
reader, so across topics the arrival order is not the publication order: the encoder of cycle
n+1 sometimes arrives before the pressure of cycle n. The live solver pairs its inputs by the
publishers' source timestamps (``ros.nodes._run.BatchedInputs``), and ``tva analyze`` must
pair as live does (``monitoring.pairing``), so it reads the inputs in publish-time order.

How: a heap keyed by publish time (the log time for a message without one), over a window of
log time: a message is passed on once ``window_s`` of log time has been read after it (the
newest log time read is at least its log time + ``window_s``), so any message published before
it but arriving up to ``window_s`` later is passed on first. A message that arrives later than
that, published before one already passed on, is *late*: passed on as read (the pairing then
handles it as live would a late message) and counted (``late``, ``problems()``), never waited
for. A log time set back by more than the window (a replay loop) passes on what is held. The
heap also never holds more than ``max_pending_bytes`` (a log time that stops advancing, e.g. a
sim-time recorder without /clock, would otherwise hold the whole bag): memory stays flat.

A bag without publish times (rosbags-written, sqlite3: ``publish_time_ns`` None) is passed on
exactly as read until the first message with a publish time. Pure Python, no ROS.
"""
from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator

from tva_ros.bags.reader import Stamped
from tva_ros.core.errors import ParameterError

#: Log time (s) a message is held for messages published before it to arrive. Across two DDS
#: readers on one host the arrival order inverts by well under 10 ms (delivery latency median
#: about 0.16 ms, ros-notes.md); a recorder on another host or one stalled by a disk flush
#: adds up to some hundreds of ms. 1 s covers that, and it is the pairing's default speed
#: timeout (``monitoring.pairing.DEFAULT_SPEED_TIMEOUT_S``): a speed later than that is stale anyway.
REORDER_WINDOW_S = 1.0
#: Bytes held at most (about 900 pressure cycles of 6 x 1440 float64): far beyond the window of
#: any recording whose log time advances; reached only when it does not.
MAX_PENDING_BYTES = 64 * 2 ** 20


class PublicationOrder:
    """Re-sort a stream of ``Stamped`` records (``BagReader.stamped_messages``) into publication
    order, bounded (see the module doc). Counters after the stream is consumed: ``inverted``
    (records that arrived after a record published later: put back in order), ``late`` (too late
    for the window: passed on as read), ``forced`` (passed on early by the byte bound) and
    ``max_pending`` (most records held at once)."""

    def __init__(self, window_s: float = REORDER_WINDOW_S, max_pending_bytes: int = MAX_PENDING_BYTES):
        if not window_s >= 0:
            raise ParameterError(f'reorder window_s must be >= 0 s, got {window_s!r}')
        if not max_pending_bytes > 0:
            raise ParameterError(f'max_pending_bytes must be > 0, got {max_pending_bytes!r}')
        self.window_ns = int(round(window_s * 1e9))
        self.max_pending_bytes = int(max_pending_bytes)
        self.inverted = 0
        self.late = 0
        self.forced = 0
        self.max_pending = 0
        self.first_late: str | None = None      # the first late record in words

    def __call__(self, records: Iterable[Stamped]) -> Iterator[Stamped]:
        """The records of ``records`` in publication order (a generator: the counters fill as it runs)."""
        heap: list[tuple[int, int, Stamped]] = []
        pending_bytes = 0
        started = False           # a publish time was seen: from now on everything goes through the heap
        passed: int | None = None  # key of the last record passed on from the heap
        last_key: int | None = None
        newest_log: int | None = None
        seq = 0
        for rec in records:
            _, log_ns, publish_ns, _, raw = rec
            if publish_ns is None and not started:
                yield rec                        # a bag without publish times: as read
                continue
            started = True
            key = log_ns if publish_ns is None else publish_ns
            if newest_log is not None and log_ns < newest_log - self.window_ns:
                # the log clock was set back (a replay loop, a sim-time restart): what is held
                # was published before this, and the window starts again from here
                while heap:
                    yield heapq.heappop(heap)[2]
                pending_bytes = 0
                newest_log = passed = last_key = None
            if last_key is not None and key < last_key:
                self.inverted += 1
            last_key = key if last_key is None else max(last_key, key)
            newest_log = log_ns if newest_log is None else max(newest_log, log_ns)
            if passed is not None and key < passed:
                self._late(rec, passed - key)
                yield rec                        # too late to be put in order: as read
                continue
            heapq.heappush(heap, (key, seq, rec))
            seq += 1
            pending_bytes += len(raw)
            self.max_pending = max(self.max_pending, len(heap))
            while heap and (heap[0][2][1] <= newest_log - self.window_ns or pending_bytes > self.max_pending_bytes):
                if heap[0][2][1] > newest_log - self.window_ns:
                    self.forced += 1
                passed, _, out = heapq.heappop(heap)
                pending_bytes -= len(out[4])
                yield out
        while heap:
            yield heapq.heappop(heap)[2]

    def _late(self, rec: Stamped, behind_ns: int) -> None:
        self.late += 1
        if self.first_late is None:
            self.first_late = (f'{rec[0]} at log time t={rec[1] * 1e-9:.3f} s, published {behind_ns * 1e-6:.1f} ms '
                               f'before a message already passed on')

    def problems(self) -> list[str]:
        """Notes for an analysis summary: what could not be put in publication order."""
        out = []
        if self.late:
            out.append(f'{self.late} message(s) arrived more than {self.window_ns * 1e-9:g} s (log time) after '
                       f'messages published later: paired in the order read, not in publication order '
                       f'(first: {self.first_late})')
        if self.forced:
            out.append(f'{self.forced} message(s) passed on before their {self.window_ns * 1e-9:g} s reorder window '
                       f'(more than {self.max_pending_bytes / 2 ** 20:g} MiB held: the log time did not advance)')
        return out
