"""The command line imports what the subcommand that runs needs, nothing more (issue 20: every command took
1.2-1.6 s, each subcommand's modules, numpy, numba and the DBC loaded at start), and says the same as with every
subcommand loaded: the list of subcommands, each one's full help, the one-line error for a mistyped one."""
from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from vimu.tools import cli

REPO = Path(__file__).resolve().parents[1]
#: the subcommands' modules: every one in tools/ but the entry point and what the subcommands share
SUBCOMMAND_MODULES = {f"vimu.tools.{f.stem}" for f in (REPO / "tools").glob("*.py")} - {
    "vimu.tools.__init__", "vimu.tools.cli", "vimu.tools.common", "vimu.tools.canutils", "vimu.tools.argtypes",
    "vimu.tools.busargs"}


def _modules_after(*argv: str) -> tuple[int, set[str]]:
    """The exit code of ``cli.main(argv)`` in a fresh interpreter, and the modules it holds afterwards."""
    code = ("import json, sys\nfrom vimu.tools import cli\nrc = cli.main(sys.argv[1:])\n"
            "print('\\nMODULES', json.dumps([rc, sorted(sys.modules)]))")
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["PYTHONPATH"] = str(REPO)
    r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, env=env, cwd=REPO,
                       timeout=120)
    rc, modules = json.loads(r.stdout.rpartition("\nMODULES ")[2])
    return rc, set(modules)


def _virtual() -> list[str]:
    return ["-i", "virtual", "-c", f"lazy-{uuid.uuid4().hex[:8]}"]


@pytest.mark.parametrize("argv", [["--version"], ["--help"]])
def test_version_and_help_import_no_subcommand(argv: list[str]) -> None:
    rc, modules = _modules_after(*argv)
    assert rc == 0
    assert not modules & SUBCOMMAND_MODULES
    assert not modules & {"can", "cantools", "numpy", "numba", "dbc", "vimu.firmware_sim.frames", "hil"}


def test_send_imports_send_and_no_dbc_for_a_raw_frame() -> None:
    rc, modules = _modules_after("send", *_virtual(), "123#01")
    assert rc == 0
    assert modules & SUBCOMMAND_MODULES == {"vimu.tools.send"}
    assert not modules & {"cantools", "numpy", "numba", "vimu.firmware_sim.params", "hil"}


def test_send_by_name_loads_the_dbc_it_needs() -> None:
    rc, modules = _modules_after("send", *_virtual(), "IMU_Angles", "Roll=1")
    assert rc == 0
    assert {"vimu.tools.send", "cantools"} <= modules and not modules & {"numpy", "numba", "vimu.tools.monitor"}


def test_config_get_imports_config_without_numpy() -> None:
    rc, modules = _modules_after("config", *_virtual(), "--timeout", "0.05", "get", "rate")
    assert rc == 3  # no node on this bus: no answer (exit 3, as in every tool)
    assert modules & SUBCOMMAND_MODULES == {"vimu.tools.config"}
    assert not modules & {"numpy", "numba", "vimu.firmware_sim.node", "vimu.firmware_sim.filters"}


def test_the_table_gives_each_subcommand_the_help_line_its_register_gives() -> None:
    for name, (module, line) in cli.SUBCOMMANDS.items():
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(module).register(sub)
        registered = {a.dest: a.help for a in sub._choices_actions}
        assert registered == {name: line}, f"cli.SUBCOMMANDS[{name!r}] should say {registered.get(name)!r}"


def _help(argv: list[str], parser: argparse.ArgumentParser | None, capsys: pytest.CaptureFixture[str]) -> str:
    if parser is None:
        assert cli.main(argv) == 0
    else:
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
    return capsys.readouterr().out


def test_help_is_the_same_as_with_every_subcommand_loaded(capsys: pytest.CaptureFixture[str]) -> None:
    full = cli.build_parser()
    listing = _help(["--help"], None, capsys)
    assert listing == _help(["--help"], full, capsys)
    for name, (_, line) in cli.SUBCOMMANDS.items():
        assert name in listing and line.split()[0] in listing
        assert _help([name, "--help"], None, capsys) == _help([name, "--help"], full, capsys), name


def test_a_mistyped_subcommand_is_one_line_with_the_choices(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["sned", "123#01"]) == 2
    io = capsys.readouterr()
    lines = io.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vimu: error: argument COMMAND: invalid choice: 'sned'"), lines
    assert "'send'" in lines[0] and io.out == ""
    assert cli.main(["--debug", "send", *_virtual(), "123#01"]) == 0  # the top-level options come first
