"""Helpers of the bag-writing tests: an input bag written by a function, two bags compared."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from tva_ros.bags import BagWriter
from tva_ros.ros import topics as T


def input_bag(path: Path, feed: Callable[[BagWriter], None]) -> Path:
    """A ``BagWriter`` bag at ``path`` with the input topics; ``feed(writer)`` writes its records."""
    with BagWriter(path, flush_period_s=None) as w:
        for t in T.INPUTS:
            w.add_topic(t.name, t.type, t.qos)
        feed(w)
    return path


def assert_same_bag_files(a: Path, b: Path) -> None:
    """One MCAP file each, byte for byte equal, and equal metadata."""
    files = [sorted(p.glob('*.mcap')) for p in (a, b)]
    assert len(files[0]) == len(files[1]) == 1
    assert files[0][0].read_bytes() == files[1][0].read_bytes(), 'the MCAP files differ'
    assert (a / 'metadata.yaml').read_text() == (b / 'metadata.yaml').read_text()
