"""The README's quick tour, command by command as written, against a node in another process: the README cannot
drift from the code. The node and the commands share a udp_multicast group of their own (hop_limit=0), given to
the commands as python-can configuration (CAN_INTERFACE/CAN_CHANNEL), so they run exactly as a user types them."""
from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from test_crossprocess import REPO, NodeProcess, _group

pytestmark = pytest.mark.crossprocess
#: commands that run until Ctrl-C: interrupted after this long
INTERACTIVE_S = 2.0


def quick_tour() -> list[str]:
    """The commands of the README's quick tour (its first sh block), without their comments."""
    text = (REPO / "README.md").read_text()
    section = text.split("## A quick tour", 1)[1]
    block = section.split("```sh\n", 1)[1].split("```", 1)[0]
    commands = []
    for line in block.splitlines():
        if not line.startswith("vimu "):
            continue  # a comment's continuation
        commands.append(re.sub(r"\s+#(\s.*)?$", "", line).strip())
    return commands


def _argv(command: str) -> list[str]:
    words = shlex.split(command)
    vimu = Path(sys.executable).with_name("vimu")  # the installed command, as the README runs it
    head = [str(vimu)] if vimu.exists() else [sys.executable, "-m", "tools.cli"]
    return head + words[1:]


def test_the_quick_tour_is_what_the_readme_says() -> None:
    commands = quick_tour()
    assert len(commands) >= 10 and commands[0] == "vimu monitor"
    assert any(c.startswith("vimu record ") for c in commands) and any(c.startswith("vimu replay ") for c in commands)


def test_readme_quick_tour_against_a_node(tmp_path: Path) -> None:
    group = _group()
    (tmp_path / "store").mkdir()
    node = NodeProcess(group, tmp_path / "store" / "ee.json")
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(CAN_INTERFACE="udp_multicast", CAN_CHANNEL=group, PYTHONPATH=str(REPO))
    work = tmp_path / "work"
    work.mkdir()
    try:
        for command in quick_tour():
            argv = _argv(command)
            interactive = "--duration" not in command and command.split()[1] in ("monitor", "record")
            proc = subprocess.Popen(argv, cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True)
            try:
                out, err = proc.communicate(timeout=INTERACTIVE_S if interactive else 90)
            except subprocess.TimeoutExpired:
                assert interactive, f"{command}: still running after 90 s"
                proc.send_signal(signal.SIGINT)
                out, err = proc.communicate(timeout=20)
            assert proc.returncode == 0, f"{command}: exit {proc.returncode}\n{err}"
            if command.split()[1] not in ("decode", "plot"):  # the file tools open no bus
                assert f"bus udp_multicast channel {group} hop_limit=0" in err, f"{command}: {err}"
            assert "Traceback" not in err and ": error:" not in err and "warning" not in err.lower() or \
                command.startswith("vimu replay"), f"{command}: {err}"  # replay warns: the node sends 100-102 live
            assert node.proc.poll() is None, f"the node stopped during {command}"
            if command.startswith("vimu monitor"):
                assert "IMU_Angles" in out, out  # the node's frames, decoded
    finally:
        node.stop()
    for made in ("node.toml", "lap.trc", "lap_signals.csv", "lean.png"):
        assert (work / made).stat().st_size > 100, made
