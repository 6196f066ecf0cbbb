"""The command line as a whole: help for every subcommand, one-line errors."""

import argparse
import subprocess
import sys

import pytest

import cli


def _subcommands(parser: argparse.ArgumentParser, prefix=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, child in action.choices.items():
                yield prefix + (name,), helps.get(name), child
                yield from _subcommands(child, prefix + (name,))


SUBCOMMANDS = list(_subcommands(cli.build_parser()))


def test_every_subcommand_has_one_line_help():
    assert SUBCOMMANDS, "no subcommands registered"
    for path, help_text, _ in SUBCOMMANDS:
        assert help_text and "\n" not in help_text, f"{' '.join(path)} lacks a one-line help"


@pytest.mark.parametrize("path", [p for p, _, _ in SUBCOMMANDS], ids=lambda p: " ".join(p))
def test_subcommand_help_exits_zero(path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([*path, "--help"])
    assert exc.value.code == 0
    assert "usage: cellmap" in capsys.readouterr().out


def test_unknown_subcommand_is_one_line_usage_error():
    proc = subprocess.run([sys.executable, "-m", "cli", "no-such-command"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "invalid choice" in proc.stderr
