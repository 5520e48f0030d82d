"""The one base class of the errors tva_ros raises on bad input.

A ``TvaError`` is a problem the user can fix (a broken configuration, a missing bag, a bad
schedule, an argument out of range): its message names the file, key or value and what is
wrong, so ``tva`` prints it as ``tva <verb>: <message>`` (exit code 2) without a traceback.
Anything else escaping a verb is a bug and keeps its traceback.

The subclasses live with what they guard (``ConfigError`` in ``core.config``, ``InputError`` in
``core.pipeline``, ``ScheduleError`` in ``sim.schedule``, ``BagError`` in ``bags.common``); each
is also a ``ValueError``, as before the base class existed.
"""
from __future__ import annotations


class TvaError(Exception):
    """Bad input: the message names what and why (printed without a traceback)."""


class ParameterError(TvaError, ValueError):
    """A command-line option, node parameter or function argument outside its allowed values."""
