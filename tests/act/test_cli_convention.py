"""One command-line convention across ``probe``, ``segment`` and ``affprobe``: every
sub-command's ``--help`` is walked and checked against the rules a newcomer relies on.

References outside the code under test: argparse's own parser objects (what each flag really
defaults to and parses), and the help text the commands print.
"""

from __future__ import annotations

import argparse

import pytest

import probing.cli
import segmentation.cli
from affprobe.cli_util import build_parser
from affprobe.config import DEVICE_METAVAR
from affprobe.device import DTYPES

CLIS = {"probe": probing.cli.COMMAND_MODULES, "segment": segmentation.cli.COMMAND_MODULES,
        "affprobe": ["act.cli"]}


def _subcommands() -> list[tuple[str, str, argparse.ArgumentParser]]:
    out = []
    for prog, modules in CLIS.items():
        parser = build_parser(prog, "", modules)
        (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        out += [(prog, name, p) for name, p in sub.choices.items()]
    return out


SUBCOMMANDS = _subcommands()
IDS = [f"{prog} {name}" for prog, name, _ in SUBCOMMANDS]


def _options(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions
            if a.option_strings and not isinstance(a, argparse._HelpAction)]


def test_every_command_line_has_its_sub_commands():
    names = {f"{prog} {name}" for prog, name, _ in SUBCOMMANDS}
    assert {"probe extract", "probe sweep", "probe router", "segment predict", "segment train",
            "affprobe act", "affprobe act-eval"} <= names


@pytest.mark.parametrize(("prog", "name", "parser"), SUBCOMMANDS, ids=IDS)
def test_the_help_of_every_sub_command_follows_the_convention(prog, name, parser):
    where = f"{prog} {name}"
    assert parser.description and len(parser.description) > 20, f"{where}: no description"
    help_text = parser.format_help()
    assert "(default: )" not in help_text, where
    for action in _options(parser):
        flag = "/".join(action.option_strings)
        text = action.help or ""
        assert text, f"{where} {flag}: no help"
        if isinstance(action, (argparse.BooleanOptionalAction, argparse._StoreTrueAction)):
            assert "(default:" in text or "default:" in text, f"{where} {flag}: no default shown"
        elif action.nargs != 0:
            # argparse's own metavar for a flag without one is its dest in capitals:
            # BATCH_SIZE-style names are the sign of a flag nobody named.
            unnamed = action.metavar is None and not action.choices
            assert not (unnamed and "_" in action.dest), f"{where} {flag}: no metavar"
        if "--device" in action.option_strings:
            assert action.default == "auto", f"{where} --device defaults to {action.default!r}"
            assert action.metavar == DEVICE_METAVAR, where
        if "--dtype" in action.option_strings:
            assert action.default == "auto" and tuple(action.choices) == DTYPES, where


@pytest.mark.parametrize(("prog", "name", "parser"), SUBCOMMANDS, ids=IDS)
def test_a_usage_error_is_one_line_naming_the_command_and_its_help(prog, name, parser, capsys):
    with pytest.raises(SystemExit) as stop:
        parser.parse_args(["--no-such-flag"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith(f"{prog} {name}: error: ") and err.endswith(f"(see {prog} {name} --help)")


@pytest.mark.parametrize(("prog", "name", "parser"), SUBCOMMANDS, ids=IDS)
def test_help_exits_zero_and_prints_the_description(prog, name, parser, capsys):
    with pytest.raises(SystemExit) as stop:
        parser.parse_args(["--help"])
    assert stop.value.code == 0
    out = "".join(capsys.readouterr().out.split())  # argparse rewraps (and splits at hyphens)
    assert parser.description and "".join(parser.description.split()) in out
