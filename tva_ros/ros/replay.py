"""``tva replay``: play a rosbag2 bag into the live graph with its timing, and publish /clock.

Messages are published as the raw CDR bytes from the bag (no re-encoding), each topic with the
QoS of the tva topic contract (reliable for topics it does not know). /clock carries the bag
time, so nodes started with ``use_sim_time`` compute exactly what they computed live. In a
terminal, the space bar pauses and resumes.

Order and timing: the messages go out in the order they were published (the bag's publish
times, ``tva_ros.bags.order``; log-time order for a bag without them), paced by their log times
(the recording's node clock, which /clock replays), never set back. The bag's log order is the
arrival order at the recorder, which across topics is not the publication order: replayed as
it is, the live solver would see the inversion (an encoder before the previous pressure).
"""
from __future__ import annotations

import os
import select
import sys
import termios
import threading
import time
import tty
from contextlib import contextmanager
from pathlib import Path

from tva_ros.bags import BagError, BagReader, PublicationOrder, open_bag
from tva_ros.core.errors import ParameterError
from tva_ros.ros import topics as T

CONTRACT = {t.name: t for t in T.ALL}


def parse_remaps(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        old, sep, new = item.partition(':=')
        if not sep or not old.startswith('/') or not new.startswith('/'):
            raise ParameterError(f'--remap {item!r}: expected /old/topic:=/new/topic')
        out[old] = new
    return out


class Pause:
    """Space bar toggles pause when stdin is a terminal; otherwise never paused."""

    def __init__(self) -> None:
        self.paused = False
        self.changed = threading.Event()

    def toggle(self) -> None:
        self.paused = not self.paused
        self.changed.set()
        print('\n[paused: space to resume]' if self.paused else '\n[resumed]', file=sys.stderr, flush=True)


@contextmanager
def keyboard(pause: Pause, stop: threading.Event):
    """Read single keys from a terminal in a thread (space: pause/resume, q: quit)."""
    if not sys.stdin.isatty():
        yield
        return
    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd)
    tty.setcbreak(fd)

    def reader() -> None:
        while not stop.is_set():
            if select.select([fd], [], [], 0.1)[0]:
                key = os.read(fd, 1)
                if key == b' ':
                    pause.toggle()
                elif key in (b'q', b'\x03'):
                    stop.set()
    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=1.0)
        termios.tcsetattr(fd, termios.TCSADRAIN, old)


def replay(bag_path: Path, *, rate: float = 1.0, start_s: float = 0.0, loop: bool = False,
           remap: dict[str, str] | None = None, topics: list[str] | None = None, clock: bool = True,
           stop: threading.Event | None = None, quiet: bool = False,
           wait_s: float | None = None) -> dict[str, int]:
    """Publish the bag; returns the number of messages published per topic.

    ``wait_s``: wait at most this long for the subscribers to match before playing
    (default DISCOVERY_TIMEOUT_S; 0 = start at once).
    """
    import rclpy
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    if rate <= 0:
        raise ParameterError(f'--rate must be positive, got {rate}')
    wait_s = DISCOVERY_TIMEOUT_S if wait_s is None else wait_s
    if not wait_s >= 0:
        raise ParameterError(f'--wait must be >= 0 s, got {wait_s}')
    stop = stop or threading.Event()
    remap = remap or {}
    pause = Pause()
    context = rclpy.Context()
    rclpy.init(args=[], context=context)
    node = Node('tva_replay', context=context)
    counts: dict[str, int] = {}
    try:
        with open_bag(bag_path) as bag:
            selected = _select_topics(bag, topics, remap)
            if not sum(bag.message_counts.get(t, 0) for t in selected) and not bag.truncated:
                raise BagError(f'{bag_path}: no messages to replay (topics: '
                               + (', '.join(sorted(selected)) or 'none') + ')')
            for old in selected:        # played as recorded, but said: the nodes will not take it
                new = remap.get(old, old)
                if new in CONTRACT and bag.topics[old] != CONTRACT[new].type and not quiet:
                    print(f'note: {new} is {bag.topics[old]} in the bag, the topic contract says '
                          f'{CONTRACT[new].type}: subscribers of the contract type will not receive it',
                          file=sys.stderr)
            pubs = {}
            for old in selected:
                new = remap.get(old, old)
                kind = CONTRACT[new].qos if new in CONTRACT else 'reliable'
                pubs[new] = node.create_publisher(T.message_class(bag.topics[old]), new, T.qos_profile(kind))
            clock_pub = node.create_publisher(Clock, T.CLOCK.name, T.qos_profile(T.CLOCK.qos)) if clock else None
            if not quiet:
                print(f'replaying {bag_path} ({sum(bag.message_counts.get(t, 0) for t in selected)} messages on '
                      f'{len(selected)} topics) at rate {rate:g}' + (' (space: pause, q: quit)' if sys.stdin.isatty() else ''),
                      file=sys.stderr)
            if wait_s > 0:
                matched = _wait_for_subscribers(node, list(pubs.values()) + ([clock_pub] if clock_pub else []),
                                                stop, wait_s)
                if not matched and not quiet:
                    print(f'not every topic has a matched subscriber after {wait_s:g} s: playing anyway '
                          '(best-effort messages before a subscriber matches are not received)', file=sys.stderr)
            with keyboard(pause, stop):
                while not stop.is_set():
                    _play_once(bag, selected, remap, pubs, clock_pub, rate, start_s, pause, stop, counts)
                    if not loop:
                        break
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return counts


# Default at most, then play whether or not every topic has a subscriber. Fast DDS announces a
# participant 5 times at startup, then every 3 s: when the first announcements are missed (a busy
# machine), the next comes up to 3 s later, so the wait covers one periodic announcement.
DISCOVERY_TIMEOUT_S = 5.0


def _wait_for_subscribers(node, pubs, stop: threading.Event, timeout_s: float = DISCOVERY_TIMEOUT_S) -> bool:
    """Wait until every publisher has matched its subscribers (at most ``timeout_s``), then
    topics.DISCOVERY_SETTLE_S more.

    Best-effort topics (the inputs) lose what is published before a subscriber matched, and
    under load discovering another process takes more than a second: a fixed 0.5 s pause lost
    the start of a run. A writer counts a reader as matched before that reader has matched the
    writer, hence the settling time. Returns False on timeout (a topic nobody subscribes to).
    """
    t_end = time.monotonic() + timeout_s
    while not stop.is_set():
        if all(0 < p.get_subscription_count() >= node.count_subscribers(p.topic_name) for p in pubs):
            stop.wait(T.DISCOVERY_SETTLE_S)    # each matched, and no subscriber seen in the graph left out
            return True
        if time.monotonic() >= t_end:
            return False
        stop.wait(0.05)
    return False


def _select_topics(bag: BagReader, topics: list[str] | None, remap: dict[str, str]) -> list[str]:
    if not topics:
        return [t for t in bag.topics if t != T.CLOCK.name]
    inverse = {new: old for old, new in remap.items()}
    chosen = [t if t in bag.topics else inverse.get(t, t) for t in topics]
    bag.require(chosen)
    return chosen


def _play_once(bag, selected, remap, pubs, clock_pub, rate, start_s, pause, stop, counts) -> None:
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock
    t_first = None
    wall0 = time.monotonic()
    played = None                 # the bag time played so far: never set back
    for topic, t_ns, _, _, raw in PublicationOrder()(bag.stamped_messages(selected, remap)):
        if stop.is_set():
            return
        if t_first is None:
            t_first = t_ns + int(start_s * 1e9)
        if t_ns < t_first:
            continue
        # in publication order a message can have been logged a little before the last one
        # played: it goes out now, and /clock does not step back
        t_ns = played = t_ns if played is None else max(played, t_ns)
        if pause.paused:
            paused_at = time.monotonic()
            while pause.paused and not stop.is_set():
                pause.changed.wait(0.1)
                pause.changed.clear()
            wall0 += time.monotonic() - paused_at
        delay = wall0 + (t_ns - t_first) * 1e-9 / rate - time.monotonic()
        if delay > 0:
            stop.wait(delay)
        if clock_pub is not None:
            clock_pub.publish(Clock(clock=Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)))
        pubs[topic].publish(bytes(raw))
        counts[topic] = counts.get(topic, 0) + 1
