"""Import boundaries of the package layout (issue 10), from the source text (``ast``, every
import statement, also those inside functions and ``if TYPE_CHECKING:`` blocks):

* the pure packages (core/, monitoring/, sim/, and measurement/, condition/ when they exist)
  and bags/ import no ROS: no rclpy, no ``*_msgs`` / ``*_interfaces`` message packages, no
  ament, no launch;
* core/ imports nothing from the other tva_ros subpackages;
* nothing in core/, monitoring/, sim/ or bags/ imports from apps/ or ros/.

A failure lists every offending import as ``file:line imports module (rule)``.
"""
from __future__ import annotations

import ast
from pathlib import Path
from typing import Iterator, NamedTuple

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / 'tva_ros'
PURE = ('core', 'monitoring', 'sim', 'measurement', 'condition')
ROS_FREE = PURE + ('bags',)
EDGE = ('apps', 'ros')
SUBPACKAGES = sorted(p.name for p in PACKAGE.iterdir() if (p / '__init__.py').is_file())


class Import(NamedTuple):
    path: str          # relative to the repository, e.g. tva_ros/core/config.py
    line: int
    module: str        # absolute dotted name, e.g. tva_ros.core.errors


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix('').parts
    return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def imports_of(source: str, module: str, is_package: bool = False, path: str = '<string>') -> Iterator[Import]:
    """Every module ``source`` imports; relative imports resolved against ``module``."""
    base = module.split('.') if is_package else module.split('.')[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Import(path, node.lineno, alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parent = base[:len(base) - node.level + 1]
                name = '.'.join(parent + ([node.module] if node.module else []))
            else:
                name = node.module or ''
            yield Import(path, node.lineno, name)
            for alias in node.names:       # `from tva_ros import apps` imports the subpackage apps
                if name == 'tva_ros' or (node.level and not node.module):
                    yield Import(path, node.lineno, f'{name}.{alias.name}')


def package_imports() -> list[tuple[str, Import]]:
    """(subpackage, import) for every module of tva_ros; subpackage '' for top-level modules."""
    out = []
    for path in sorted(PACKAGE.rglob('*.py')):
        rel = path.relative_to(PACKAGE)
        sub = rel.parts[0] if len(rel.parts) > 1 else ''
        shown = str(path.relative_to(PACKAGE.parent))
        for imp in imports_of(path.read_text(encoding='utf-8'), module_name(path), path.name == '__init__.py', shown):
            out.append((sub, imp))
    return out


def is_ros(module: str) -> bool:
    top = module.split('.')[0]
    return (top in ('rclpy', 'rosidl_runtime_py', 'rosgraph_msgs', 'launch', 'launch_ros')
            or top.startswith('ament') or top.endswith('_msgs') or top.endswith('_interfaces'))


def subpackage_of(module: str) -> str | None:
    """'core' for tva_ros.core.x; '' for a top-level tva_ros module; None outside tva_ros."""
    parts = module.split('.')
    if parts[0] != 'tva_ros':
        return None
    return parts[1] if len(parts) > 1 and parts[1] in SUBPACKAGES else ''


def violations(imports: list[tuple[str, Import]]) -> list[str]:
    found = []
    for sub, imp in imports:
        target = subpackage_of(imp.module)
        where = f'{imp.path}:{imp.line} imports {imp.module}'
        if sub in ROS_FREE and is_ros(imp.module):
            found.append(f'{where} ({sub}/ imports no ROS: rclpy, *_msgs, ament, launch)')
        if sub == 'core' and target not in (None, '', 'core'):
            found.append(f'{where} (core/ imports nothing from the other tva_ros subpackages)')
        if sub in ROS_FREE and target in EDGE:
            found.append(f'{where} ({sub}/ imports nothing from apps/ or ros/)')
    return found


IMPORTS = package_imports()


def test_the_scan_sees_the_package():
    """The scan is not vacuous: it finds the layout and imports inside functions."""
    assert {'core', 'monitoring', 'sim', 'bags', 'ros', 'apps'} <= set(SUBPACKAGES)
    seen = {(imp.path, imp.module) for _, imp in IMPORTS}
    assert ('tva_ros/ros/nodes/solver.py', 'rclpy.node') in seen
    # ros/topics.py imports rclpy inside qos_profile() only
    assert ('tva_ros/ros/topics.py', 'rclpy.qos') in seen
    assert sum(sub == 'core' for sub, _ in IMPORTS) > 20


@pytest.mark.parametrize('source, module, expected', [
    ('def f():\n    import rclpy\n', 'tva_ros.core.x', ['rclpy']),
    ('from . import errors\n', 'tva_ros.core.x', ['tva_ros.core', 'tva_ros.core.errors']),
    ('from ..ros import topics\n', 'tva_ros.core.x', ['tva_ros.ros']),
    ('from .errors import TvaError\n', 'tva_ros.core', ['tva_ros.core.errors']),
    ('from tva_ros import apps\n', 'tva_ros.core.x', ['tva_ros', 'tva_ros.apps']),
    ('if TYPE_CHECKING:\n    from diagnostic_msgs.msg import KeyValue\n', 'tva_ros.sim.x', ['diagnostic_msgs.msg']),
])
def test_imports_are_resolved(source, module, expected):
    is_package = module == 'tva_ros.core'
    assert [i.module for i in imports_of(source, module, is_package)] == expected


def test_the_rules_catch_what_they_forbid():
    fake = [('core', Import('tva_ros/core/x.py', 3, 'tva_ros.sim.clock')),
            ('sim', Import('tva_ros/sim/x.py', 4, 'ament_index_python.packages')),
            ('bags', Import('tva_ros/bags/x.py', 5, 'tva_ros.ros.topics')),
            ('monitoring', Import('tva_ros/monitoring/x.py', 6, 'diagnostic_msgs.msg')),
            ('ros', Import('tva_ros/ros/x.py', 7, 'rclpy'))]                  # allowed
    assert violations(fake) == [
        'tva_ros/core/x.py:3 imports tva_ros.sim.clock (core/ imports nothing from the other tva_ros subpackages)',
        'tva_ros/sim/x.py:4 imports ament_index_python.packages (sim/ imports no ROS: rclpy, *_msgs, ament, launch)',
        'tva_ros/bags/x.py:5 imports tva_ros.ros.topics (bags/ imports nothing from apps/ or ros/)',
        'tva_ros/monitoring/x.py:6 imports diagnostic_msgs.msg '
        '(monitoring/ imports no ROS: rclpy, *_msgs, ament, launch)',
    ]


def test_import_boundaries():
    found = violations(IMPORTS)
    assert not found, 'imports that break the layout:\n' + '\n'.join(found)
