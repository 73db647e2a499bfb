"""Command-line parsing shared by every ``vimu`` program: argparse, with one-line errors and
value types that name what they expect.

* :class:`ArgumentParser` is argparse's, with two changes: an error is one line (``vimu run: error: argument
  --duration: -1 is not a positive number of seconds``, exit code 2; no usage block), and a value that starts with
  a minus sign and is made of numbers (``-60,-40,-60``, ``-1e-3``) is a value, not an option, so that vector
  options take negative components as written: ``--hard-iron -60,-40,-60``.
* Its help is plain text: the module docstrings that serve as descriptions lose their RST markup (a literal
  in double backquotes, a ``:mod:`` or ``:func:`` role), and an option that takes a value shows its default unless
  its help names one (:class:`HelpFormatter`; :class:`RawDescriptionHelpFormatter` keeps a description's layout).
* The ``type=`` functions below raise ``argparse.ArgumentTypeError`` with a sentence, which argparse prints after
  the option's name.
"""
from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import PurePath
from collections.abc import Callable
from typing import Any, NoReturn

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
#: a negative number or a comma-separated list of numbers whose first one is negative
NEGATIVE_VALUE = re.compile(rf"^-(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?(?:\s*[,;]\s*{_NUMBER})*$")


_RST_ROLE = re.compile(r":[a-z]+:`~?([^`]+)`")
_RST_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)


def plain(text: str) -> str:
    """``text`` without RST markup: a double-backquoted literal as its text, a role (``:mod:`x.y```, ``:func:`f```)
    as its target."""
    return _RST_LITERAL.sub(r"\1", _RST_ROLE.sub(lambda m: m.group(1), text))


def format_default(value: Any) -> str:
    """A default as the command line writes it: 0.4, not 0.4000; 1,2,3 for a vector; a path as given."""
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (tuple, list)):
        return ",".join(format_default(v) for v in value)
    if isinstance(value, PurePath):
        return str(value)
    return str(value)


def shows_default(action: argparse.Action) -> bool:
    """Whether an option's help gets its default appended: it takes a value, has a default worth saying
    (not None, empty or SUPPRESS) and its help does not already say one."""
    default = action.default
    if not action.option_strings or action.nargs == 0 or default is None or default is argparse.SUPPRESS:
        return False
    if isinstance(default, (list, tuple, dict, set)) and not default:
        return False
    text = action.help or ""
    return text is not argparse.SUPPRESS and "default" not in text.lower()


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help, as plain text (:func:`plain`), with each option's default (:func:`shows_default`)."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return super()._fill_text(plain(text), width, indent)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if shows_default(action):
            text += f" (default {format_default(action.default)})".replace("%", "%%")
        return text

    def _expand_help(self, action: argparse.Action) -> str:
        return plain(super()._expand_help(action))


class RawDescriptionHelpFormatter(HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """:class:`HelpFormatter`, with the description's own line breaks (a docstring's examples)."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors; numbers and number lists with a leading minus are values; plain-text help
    with the defaults (:class:`HelpFormatter`, unless another ``formatter_class`` is given)."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        # argparse decides "option or value?" for a leading '-' with this pattern (only plain negative numbers)
        self._negative_number_matcher = NEGATIVE_VALUE

    def error(self, message: str) -> NoReturn:
        message = " ".join(message.split())
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# --- value types ---------------------------------------------------------------------------------------------
def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def positive_seconds(text: str) -> float:
    """A duration or timeout in seconds, > 0."""
    value = _number(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not a positive number of seconds")
    return value


def nonnegative_seconds(text: str) -> float:
    value = _number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text} is not a number of seconds >= 0")
    return value


def positive_number(text: str) -> float:
    value = _number(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not a positive number")
    return value


def seed(text: str) -> int:
    """A random seed: an integer >= 0 (numpy's generators take no negative seed)."""
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer seed") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text} is negative: a seed is an integer >= 0")
    return value


def count(minimum: int = 1) -> Callable[[str], int]:
    """An integer >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text, 0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{text} is below {minimum}")
        return value

    parse.__name__ = "count"
    return parse


def vector(n: int, what: str = "numbers") -> Callable[[str], tuple[float, ...]]:
    """``n`` comma-separated finite numbers (``-60,-40,-60``); ``what`` names them in the error."""

    def parse(text: str) -> tuple[float, ...]:
        parts = [p.strip() for p in text.replace(";", ",").split(",")]
        try:
            values = tuple(float(p) for p in parts)
        except ValueError:
            values = ()
        if len(values) != n or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"{text!r} is not {n} comma-separated {what}")
        return values

    parse.__name__ = "vector"
    return parse


def spin_us(text: str) -> int | None:
    """``auto`` (None) or a number of microseconds >= 0."""
    if text.strip().lower() == "auto":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither auto nor a whole number of microseconds") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text} is negative: the spin margin is auto or microseconds >= 0")
    return value


def node_id(text: str) -> str:
    """A node name for its store: 1-32 letters, digits, '-', '_' or '.'."""
    if not re.fullmatch(r"[A-Za-z0-9._-]{1,32}", text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a node ID (1-32 letters, digits, '-', '_', '.')")
    return text


def print_error(prog: str, message: str) -> None:
    """The one-line error every vimu program prints on bad input."""
    print(f"{prog}: error: {' '.join(str(message).split())}", file=sys.stderr)


def base_id(text: str) -> int:
    """A node's output base ID, as the parameter can-id takes it (0x100, 256): 11 bits, clear of 0x0E5 and
    0x7F0."""
    from vimu.firmware_sim import params  # the parameter table: its range and its checks

    try:
        return params.get("can-id").parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("can-id: ")) from None


def fault(text: str) -> list:  # list[vimu.firmware_sim.faults.Fault]
    """``--fault``: a fault spec (``KIND@START[+DURATION][:TARGET][=VALUE]``) or a ``.toml`` file of them."""
    from vimu.firmware_sim.errors import ConfigError
    from vimu.firmware_sim.faults import from_arguments

    try:
        return from_arguments([text])
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def setting(text: str) -> tuple[str, int]:
    """``NAME=VALUE`` of a configuration parameter, validated as ``vimu config set NAME VALUE`` validates it:
    (name, raw value)."""
    import difflib

    from vimu.firmware_sim import params

    name, sep, value = text.partition("=")
    name, value = name.strip(), value.strip()
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE (e.g. gyro-range=2000)")
    p = params.BY_NAME.get(name)
    if p is None:
        close = difflib.get_close_matches(name, list(params.BY_NAME), n=3, cutoff=0.5)
        hint = f"; did you mean {' or '.join(close)}?" if close else ""
        raise argparse.ArgumentTypeError(f"no parameter {name!r}{hint} (vimu config list shows them all)")
    try:
        raw = p.parse(value)
        p.check_raw(raw)
    except params.ParamError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return name, raw
