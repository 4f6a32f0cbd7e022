"""One flag style across the commands (issue 22): hyphenated long options, the underscore spelling accepted as an
alias but not shown, no abbreviations; and every command of the package and the benchmarks parses with it."""

from __future__ import annotations

import pathlib
import re

import pytest

from anchorvla_jax.arguments import ArgumentParser

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog="tool")
    p.add_argument("--batch_size", type=int, default=1)  # written the old way
    p.add_argument("--image-size", type=int, default=2)
    p.add_argument_group("limits").add_argument("--max_steps", type=int)
    p.add_mutually_exclusive_group().add_argument("--no_warmup", action="store_true")
    return p


def test_both_spellings_reach_the_same_option_and_help_shows_hyphens():
    p = _parser()
    a = p.parse_args(["--batch-size", "3", "--image_size=5", "--max_steps", "7", "--no-warmup"])
    b = p.parse_args(["--batch_size=3", "--image-size", "5", "--max-steps=7", "--no_warmup"])
    assert vars(a) == vars(b) == {"batch_size": 3, "image_size": 5, "max_steps": 7, "no_warmup": True}
    text = p.format_help()
    assert "--batch-size" in text and "--max-steps" in text and "--no-warmup" in text
    assert not re.search(r"--\w+_\w+", text), text


def test_abbreviations_and_unknown_options_are_refused(capsys):
    for argv in (["--batch", "3"], ["--batchsize", "3"]):
        with pytest.raises(SystemExit) as exit_info:
            _parser().parse_args(argv)
        assert exit_info.value.code == 2
    assert "unrecognized arguments: --batchsize" in capsys.readouterr().err


def test_every_command_uses_the_projects_parser():
    plain = [str(path.relative_to(ROOT)) for folder in ("anchorvla_jax", "benchmarks")
             for path in sorted((ROOT / folder).rglob("*.py"))
             if path.name != "arguments.py" and "argparse.ArgumentParser(" in path.read_text()]
    assert not plain, f"commands parsing with argparse.ArgumentParser instead of anchorvla_jax.arguments: {plain}"
