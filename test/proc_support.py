"""Processes seen from /proc in the tests of ``tva analyze``'s helper and plot workers: whether one
has exited, its children and all its descendants, and a wait on a condition."""
from __future__ import annotations

import os
import time


def gone(pid: int) -> bool:
    """The process has exited (no such process, or a zombie waiting for its reaper)."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] in ('Z', 'X')
    except FileNotFoundError:
        return True


def wait_until(condition, what: str, deadline_s: float) -> None:
    """Poll ``condition`` until it is true; AssertionError naming ``what`` after ``deadline_s``."""
    end = time.monotonic() + deadline_s
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f'timed out waiting for {what}')
        time.sleep(0.05)


def _parents() -> dict[int, int]:
    out = {}
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            try:
                with open(f'/proc/{entry}/stat') as f:
                    out[int(entry)] = int(f.read().rsplit(')', 1)[1].split()[1])
            except OSError:
                continue
    return out


def children(pid: int) -> list[int]:
    """The process's children."""
    return [c for c, p in _parents().items() if p == pid]


def descendants(pid: int) -> list[int]:
    """The process's children, grandchildren, ..."""
    parents = _parents()
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parents.items() if pp == p]
        out += kids
        todo += kids
    return out
