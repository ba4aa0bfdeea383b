"""What the command-line tools share: a parser whose mistakes are one line, and argument types for numbers.

`CliParser` is argparse's parser with `error()` printing ``PROG: error: --flag: problem`` on stderr and exiting with
status 2, as every other user mistake of the tools does, instead of the whole usage text (which buried the one line
that mattered). argparse's own wording is made plain: ``argument --max-time: invalid float value: 'abc'`` becomes
``--max-time: 'abc' is not a number``. Subparsers inherit the class (argparse makes them of their parent's type).

The types (`integer`, `positive_int`, `nonneg_int`, `number`, `positive_number`, `nonneg_number`) say what was
expected in the same words, e.g. ``--episodes: expected an integer >= 1, got 0``; the number types refuse nan and
inf, which float() accepts.
"""

from __future__ import annotations

import argparse
import math
import re
from typing import NoReturn

__all__ = ["CliParser", "argparse_message", "integer", "positive_int", "nonneg_int", "number", "positive_number",
           "nonneg_number"]

_ARGUMENT = re.compile(r"^argument (\S+): ")
_INVALID = re.compile(r"^invalid (\w+) value: (.*)$", re.DOTALL)
_WHAT = {"float": "a number", "int": "an integer"}


def argparse_message(message: str) -> str:
    """argparse's error message in the tools' words, on one line: the flag first, then the problem."""
    message = " ".join(str(message).split())
    flag = ""
    m = _ARGUMENT.match(message)
    if m:
        flag = m.group(1).split("/")[-1]  # "-s/--seed": the long name
        message = message[m.end():]
    m = _INVALID.match(message)
    if m:  # a type= that raised ValueError: argparse names the type's function
        kind, value = m.groups()
        message = f"{value} is not {_WHAT.get(kind, f'a valid {kind}')}"
    message = message.replace("not allowed with argument ", "not allowed with ")  # a mutually exclusive pair
    return f"{flag}: {message}" if flag else message


class CliParser(argparse.ArgumentParser):
    """argparse that reports a mistake as ``PROG: error: MESSAGE`` (one line, see `argparse_message`), exit 2."""

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {argparse_message(message)}\n")


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:  # also an integer beyond int()'s 4300 digits
        raise argparse.ArgumentTypeError(f"{_show(text)} is not an integer") from None


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{_show(text)} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {_show(text)}")
    return value


def _show(text: str) -> str:
    return repr(text) if len(text) <= 40 else repr(text[:20] + "...")


def integer(text: str) -> int:
    """An integer (any sign)."""
    return _int(text)


def positive_int(text: str) -> int:
    """An integer >= 1: a count (episodes, jobs, drones, steps)."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def nonneg_int(text: str) -> int:
    """An integer >= 0: a seed, a count that may be zero."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def number(text: str) -> float:
    """A finite number."""
    return _float(text)


def positive_number(text: str) -> float:
    """A finite number > 0 (a rate, a duration)."""
    value = _float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return value


def nonneg_number(text: str) -> float:
    """A finite number >= 0."""
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text}")
    return value
