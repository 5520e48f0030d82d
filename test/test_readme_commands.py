"""The README's commands table lists every `tva` verb and every option of each, and no other."""
from __future__ import annotations

import argparse
import contextlib
import io
import re
from pathlib import Path

import pytest

from tva_ros.apps import cli

README = Path(__file__).resolve().parents[1] / 'README.md'
OPTION = re.compile(r'(?<![\w-])(--[a-z][a-z0-9-]*)')


def verbs() -> list[str]:
    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return list(sub.choices)


def parser_options(verb: str) -> set[str]:
    """Long options of a verb, from its own --help (the verbs that parse their own arguments too)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as done:
        cli.main([verb, '--help'])
    assert done.value.code == 0
    text = out.getvalue()
    assert text.startswith('usage:'), text
    return set(OPTION.findall(text)) - {'--help'}


def table_rows() -> dict[str, str]:
    """verb -> the command cell of its row in the commands table."""
    text = README.read_text(encoding='utf-8')
    table = text[text.index('| command | what it does |'):]
    table = table[:table.index('\n\n')]
    rows = {}
    for line in table.splitlines()[2:]:
        cell = line.replace('\\|', '/').split('|')[1].strip().strip('`')     # \| inside a cell
        assert cell.startswith('tva '), line
        rows[cell.split()[1]] = cell
    return rows


def test_every_verb_has_a_row():
    assert sorted(table_rows()) == sorted(verbs())


@pytest.mark.parametrize('verb', verbs())
def test_row_lists_exactly_the_options_of_the_parser(verb):
    row = table_rows()[verb]
    assert set(OPTION.findall(row)) == parser_options(verb), row


def test_debug_option_is_documented():
    assert '`tva --debug VERB ...`' in README.read_text(encoding='utf-8')
    assert any(a.option_strings == ['--debug'] for a in cli.build_parser()._actions)


def test_demo_paragraph_names_the_ranges_the_demo_predicts():
    """The barred ranges the README gives for the demo are those the monitor predicts on its run-up."""
    import numpy as np
    from tva_ros.core.config import load_config
    from tva_ros.core.pipeline import Solver
    from tva_ros.core.pressure import SyntheticPressure
    from tva_ros.monitoring.alarms import predict_barred_ranges
    text = ' '.join(README.read_text(encoding='utf-8').split())
    m = re.search(r'on the way up about (\d+) \.\.\. (\d+) r/min, and then (\d+) \.\.\. (\d+) r/min', text)
    assert m, 'the demo paragraph gives no barred ranges'
    first, second = (int(m[1]), int(m[2])), (int(m[3]), int(m[4]))
    cfg = load_config('rubber')                       # config/demo_params.yaml: rubber, synthetic, full load
    solver = Solver(cfg)
    speeds = np.arange(cfg.engine.speed_min_rpm, cfg.engine.speed_max_rpm + 1e-9, 10.0)

    def predicted(n: float):
        p = np.tile(SyntheticPressure(cfg.engine).traces_bar(n, 1.0), (cfg.engine.cylinders, 1))
        return [(r.low_rpm, r.high_rpm) for r in predict_barred_ranges(solver, p, speeds)
                if r.check == 'damper_power[ring1]']
    for n in (1100.0, 1200.0, 1300.0):               # approaching the first range
        lo, hi = predicted(n)[0]
        assert abs(lo - first[0]) <= 20 and abs(hi - first[1]) <= 20, (n, lo, hi)
    for n in (1450.0, 1550.0, 1650.0):               # past it, approaching the second
        lo, hi = predicted(n)[-1]
        assert abs(lo - second[0]) <= 20 and abs(hi - second[1]) <= 20, (n, lo, hi)
    top = re.search(r'narrows to about (\d+) \.\.\. (\d+) r/min', text)
    lo, hi = predicted(2500.0)[-1]
    assert abs(lo - int(top[1])) <= 20 and abs(hi - int(top[2])) <= 20, (lo, hi)
