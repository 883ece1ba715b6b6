"""Every numeric argument of the CLI reads negative numbers in exponent form (``-5e-3``):
one parser class for the whole command tree (app/cli/parser.py)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from app.cli import build_parser, main
from app.cli.parser import Parser


def _parsers(p: argparse.ArgumentParser):
    yield p
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                yield from _parsers(child)


def test_every_command_s_parser_is_the_shared_one() -> None:
    parsers = list(_parsers(build_parser()))
    assert len(parsers) > 10
    assert all(isinstance(p, Parser) for p in parsers), [p.prog for p in parsers if not isinstance(p, Parser)]


@pytest.mark.parametrize("text", ["-5e-3", "-5E-3", "-1.5e+2", "-.5", "-5", "-5.", "-2e3"])
def test_a_negative_number_is_a_value_in_every_form(text: str) -> None:
    p = Parser()
    p.add_argument("--v", type=float, nargs=2)
    assert p.parse_args(["--v", "1", text]).v == [1.0, float(text)]


def test_a_negative_exponent_reaches_the_ik_command(capsys) -> None:
    assert main(["ik", "--xyz-mm", "1e-3", "-5e-3", "140", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert np.allclose(out["platform_position_m"], [1e-6, -5e-6, 0.140], atol=1e-9)


def test_an_option_is_still_an_option() -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["ik", "--xyz-mm", "1", "-x", "140"])


def test_the_command_table_names_what_each_module_registers() -> None:
    """A run builds only its command's module (app.cli.COMMANDS): the table must say which
    module registers which command."""
    from app.cli import COMMANDS

    registered = {}
    for module, names in COMMANDS:
        tree = build_parser(names[0])
        sub = next(a for a in tree._actions if isinstance(a, argparse._SubParsersAction))
        registered[module] = tuple(sub.choices)
        assert registered[module] == names, (module, registered[module], names)
    everything = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert list(everything.choices) == [n for _, names in COMMANDS for n in names]
