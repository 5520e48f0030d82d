"""Shared pytest set-up: an isolated ROS graph per session, headless plots, common fixtures."""
from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any, Iterator

import pytest

# Runs at collection, before any test module imports rclpy: every node started by this
# session (in-process or child process) joins its own domain on localhost only.
os.environ['ROS_DOMAIN_ID'] = os.environ.get('TVA_TEST_DOMAIN_ID') or str(
    random.SystemRandom().randint(1, 100))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ['MPLBACKEND'] = 'Agg'


@pytest.fixture(scope='session')
def repo_root() -> Path:
    """Root of the repository checkout under test."""
    return Path(__file__).resolve().parents[1]


@pytest.fixture(scope='module')
def rclpy_context() -> Iterator[Any]:
    """A fresh, initialised rclpy Context for one test module, shut down afterwards."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)
