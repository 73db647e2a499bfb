"""Every ``vimu`` subcommand's ``--help`` as a user reads it (issue 20, section 6): every option described, plain
text (argparse prints a help string and a description as written, so RST markup such as a double-backquoted
literal or a ``:mod:`` role would show raw), the default of every option that takes a value shown, the same
``-o/--out`` for an output file or folder everywhere, and ``vimu calibrate temp --help`` about temp only."""
from __future__ import annotations

import argparse
import re
from pathlib import Path
from collections.abc import Iterator

import pytest

from vimu.tools import cli

RST = re.compile(r"``|:[a-z]+:`")


def parsers() -> Iterator[tuple[str, argparse.ArgumentParser]]:
    """Every parser of ``vimu``, with its command line (``vimu config tempcomp get``), each once."""
    seen: set[int] = set()

    def walk(parser: argparse.ArgumentParser, path: str) -> Iterator[tuple[str, argparse.ArgumentParser]]:
        if id(parser) in seen:
            return
        seen.add(id(parser))
        yield path, parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield from walk(sub, f"{path} {name}")

    yield from walk(cli.build_parser(), "vimu")


PARSERS = dict(parsers())


def _options(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if not isinstance(a, (argparse._HelpAction, argparse._VersionAction,
                                                             argparse._SubParsersAction))]


def _help_of(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    """The text ``--help`` prints for ``action`` (argparse's formatter, as the parser renders it)."""
    return parser._get_formatter()._expand_help(action)


def test_the_walk_finds_every_subcommand() -> None:
    commands = {path.split()[1] for path in PARSERS if path != "vimu"}
    assert commands == set(cli.SUBCOMMANDS)
    assert "vimu config tempcomp get" in PARSERS and "vimu calibrate temp" in PARSERS


@pytest.mark.parametrize("path", sorted(PARSERS))
def test_every_option_is_described_in_plain_text(path: str) -> None:
    parser = PARSERS[path]
    text = parser.format_help()
    assert not RST.search(text), f"{path} --help shows RST markup: {RST.search(text)}"  # type: ignore[union-attr]
    for action in _options(parser):
        if action.help is argparse.SUPPRESS:  # a hidden alias of an option that is described
            continue
        name = "/".join(action.option_strings) or action.dest
        assert action.help, f"{path}: {name} has no help"
        shown = _help_of(parser, action)
        assert not RST.search(shown), f"{path}: {name}: {shown!r}"
        if action.option_strings and action.nargs != 0 and action.default not in (None, argparse.SUPPRESS, [], {}):
            assert "default" in shown.lower(), f"{path}: {name} does not show its default: {shown!r}"


def test_a_default_is_shown_as_the_command_line_writes_it() -> None:
    text = PARSERS["vimu replay"].format_help()
    assert "(default 0.4;" in text  # --listen says its own
    text = " ".join(PARSERS["vimu rig"].format_help().split())
    assert "(default 45 deg)" in text and "(default 0.3)" in text


def test_output_files_and_folders_are_o_out_everywhere() -> None:
    """Every option that names an output file or folder is -o/--out (old spellings stay as hidden aliases)."""
    writers = ["vimu record", "vimu plot", "vimu decode", "vimu simulate", "vimu pil", "vimu hil",
               "vimu telemetry import"]
    for path in writers:
        flags = [a.option_strings for a in _options(PARSERS[path]) if "--out" in a.option_strings]
        assert flags and flags[0][:2] == ["-o", "--out"], f"{path}: {flags}"
    for path, parser in PARSERS.items():
        shown = [s for a in _options(parser) if a.help is not argparse.SUPPRESS for s in a.option_strings]
        assert "--output" not in shown and "--csv" not in shown, path


def test_calibrate_temp_and_mag_show_their_own_options_only() -> None:
    temp = PARSERS["vimu calibrate temp"].format_help()
    mag = PARSERS["vimu calibrate mag"].format_help()
    for option in ("--degree", "--accel-range", "--gyro-range"):
        assert option in temp and option not in mag, option
    for option in ("--emulated", "--hard-iron", "--soft-iron", "--fit", "--verify", "--base-id"):
        assert option in mag and option not in temp, option
    for shared in ("--telemetry", "--upload", "--json", "--plot", "--timeout", "--channel"):
        assert shared in temp and shared in mag, shared


def test_filter_defaults_to_the_builds_in_simulate_and_hil(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 20: --filter was required by simulate and pil and ekf-mag by default in hil, while vimu run runs the
    build's (the parameter table's, the MCU build's, --set filter=...). Now every tool defaults to what the node
    would run (pil: the node's own, test_pil)."""
    from vimu.firmware_sim import filters, params
    from vimu.tools.hil import resolve_filters

    default = filters.NAMES[int(params.get("filter").default)]
    out = tmp_path / "a.csv"
    assert cli.main(["simulate", "--scenario", "static", "--duration", "0.5", "-o", str(out)]) == 0
    assert capsys.readouterr().out.startswith(f"{default} on scenario static")
    assert cli.main(["simulate", "--scenario", "static", "--duration", "0.5", "-o", str(out), "--set",
                     "filter=ahrs"]) == 0
    assert capsys.readouterr().out.startswith("ahrs on scenario static")
    hil = PARSERS["vimu hil"]
    assert resolve_filters(hil.parse_args([])) == [(default, "host")]
    assert resolve_filters(hil.parse_args(["--mcu", "stm32g4", "--set", "filter=cf"])) == [("cf", "stm32g4")]
    assert resolve_filters(hil.parse_args(["--filter", "ekf-gps@dspic33ep,ahrs"])) == [("ekf-gps", "dspic33ep"),
                                                                                    ("ahrs", "host")]
