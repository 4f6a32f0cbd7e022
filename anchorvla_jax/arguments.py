"""The one flag style of every command of the project (eval.py, the server, sim.collect, data.convert, the
benchmarks): long options are spelt with hyphens (`--batch-size`), as argparse and most command-line tools spell
them. The underscore spelling (`--batch_size`) is accepted too, so that older commands and notes keep working, but
`--help` shows only the hyphenated one. (train.py's `--config.a.b=value` keys are config keys, not flags.)

Abbreviated options (`--batch` for `--batch-size`) are refused: with two spellings of every option they would be
ambiguous, and an abbreviation that works today breaks when an option is added.
"""

from __future__ import annotations

import argparse
import sys


def _hyphenated(option: str) -> str:
    return "--" + option[2:].replace("_", "-") if option.startswith("--") else option


class ArgumentParser(argparse.ArgumentParser):
    """`argparse.ArgumentParser` in the project's flag style (see the module doc). The spellings are settled when
    the parser is used (parsing, help), so options added through argument groups are covered too."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def _restyle(self) -> dict[str, str]:
        """Every long option shown hyphenated; returns {underscore spelling: hyphenated} for the input's aliases."""
        aliases = {}
        for action in self._actions:
            spellings = []
            for option in action.option_strings:
                hyphenated = _hyphenated(option)
                if hyphenated not in spellings:
                    spellings.append(hyphenated)
                self._option_string_actions[hyphenated] = action
                if option.startswith("--"):
                    aliases["--" + option[2:].replace("-", "_")] = hyphenated
            action.option_strings = spellings
        return aliases

    def parse_known_args(self, args=None, namespace=None):
        aliases = self._restyle()
        args = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args([_canonical(a, aliases) for a in args], namespace)

    def format_usage(self) -> str:
        self._restyle()
        return super().format_usage()

    def format_help(self) -> str:
        self._restyle()
        return super().format_help()


def _canonical(arg: str, aliases: dict[str, str]) -> str:
    """`--batch_size` -> `--batch-size` and `--batch_size=8` -> `--batch-size=8`; anything else unchanged."""
    if not arg.startswith("--") or arg == "--":
        return arg
    name, sep, value = arg.partition("=")
    return aliases.get(name, name) + sep + value
