"""The README's tables are written from the code: they must match it."""
import re
from pathlib import Path

from tva_ros.ros import topics
from tva_ros.ros.nodes.source import PARAMETERS as SOURCE_PARAMETERS

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / 'README.md').read_text()


def test_readme_topic_table_is_the_one_the_code_writes():
    assert topics.markdown_table() in README, 'README topic table is stale: paste the output of `tva topics`'


def test_every_topic_has_type_units_layout_and_qos():
    for t in topics.ALL:
        assert t.name.startswith('/') and t.type.count('/') == 2 and t.units and t.layout
        assert t.qos in topics.QOS_TEXT


def _declared(path: str) -> set[str]:
    text = (ROOT / path).read_text()
    return set(re.findall(r"(?:declare_parameter|\bP)\('([a-z_]+)'", text))


def test_every_node_parameter_is_documented():
    from tva_ros.ros.nodes import monitor, solver
    names = set()
    for table in (SOURCE_PARAMETERS, solver.PARAMETERS, monitor.PARAMETERS):     # the declarative tables
        assert table
        names |= {p.name for p in table}
    found = _declared('tva_ros/ros/nodes/recorder.py')
    assert found, 'recorder'
    names |= found
    missing = sorted(n for n in names if f'`{n}`' not in README)
    assert not missing, f'parameters missing from the README: {missing}'
