"""Shaft sections of the model: the stiffness of a section and the stations ahead of it.

A section torque is k (theta_front - theta_rear); its mean is the torque of the cylinders
ahead of the section. The damper loads are in ``tva_ros.core.dampers``.
"""
from __future__ import annotations

from tva_ros.core.config import EngineConfig, Section, Shaft


def section_stiffness(config: EngineConfig, section: Section) -> float:
    for c in config.connections:
        if isinstance(c, Shaft) and {c.front, c.rear} == {section.front, section.rear}:
            return c.stiffness_Nm_per_rad
    raise KeyError(section.name)


def stations_ahead(config: EngineConfig, section: Section) -> list[int]:
    """Indices of the stations on the front side of a section (the tree cut at the section)."""
    adjacency: dict[str, set[str]] = {n: set() for n in config.station_names}
    for c in config.connections:
        if {c.front, c.rear} != {section.front, section.rear}:
            adjacency[c.front].add(c.rear)
            adjacency[c.rear].add(c.front)
    seen, todo = {section.front}, [section.front]
    while todo:
        for nxt in adjacency[todo.pop()] - seen:
            seen.add(nxt)
            todo.append(nxt)
    return [config.index(n) for n in seen]
