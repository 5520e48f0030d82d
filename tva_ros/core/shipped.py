"""Files shipped inside the package (``tva_ros/data/``): the one lookup.

``shipped_path('config', 'engine_rubber.yaml')`` is the same file in a source checkout, a pip
install and a colcon workspace (``importlib.resources``: no ament index needed). The
repository's ``config/`` directory links to ``data/config`` for ``ros2 launch`` users.
"""
from __future__ import annotations

import importlib.resources
from pathlib import Path

from tva_ros.core.errors import ParameterError

#: kind -> directory under tva_ros/data/
KINDS = {
    'config': 'config',            # engine configurations, parameter files, schedules, the Foxglove layout
    'mendes2008': 'mendes2008',    # the paper's digitised data
}


def shipped_path(kind: str, name: str) -> Path:
    """Path of the shipped file ``name`` of ``kind``; it need not exist (the reader reports that)."""
    if kind not in KINDS:
        raise ParameterError(f'unknown kind of shipped file {kind!r}: expected one of {", ".join(KINDS)}')
    return Path(str(importlib.resources.files('tva_ros') / 'data' / KINDS[kind] / name))
