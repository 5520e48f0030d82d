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
