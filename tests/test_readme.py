"""The commands of the README and of the guide's pages (``docs/*.md``), section by section, as written, against
nodes in other processes: the documentation cannot drift from the code.

Every line of every ``sh`` block is a command (a ``\\`` continues it, ``#`` starts a comment). A section is a ``#``
or ``##`` heading of one page (deeper ones belong to theirs). Each section runs as a user at a terminal runs it:
the node is the section's own ``vimu run`` (a later ``vimu run`` replaces it: one node serves 0x0E5 on a bus; an
estimator joins the sensor board), or, for a section without one, a plain ``vimu run`` as ``make run`` starts it;
``vimu rig`` and ``vimu gps`` stay up beside it; the other commands run to their end, and those that run until
Ctrl-C (``vimu monitor``/``record`` without ``--duration``) get it after a while. The bus and the user's data
directory come from the environment, as a user's shell gives them: ``CAN_INTERFACE=udp_multicast
CAN_CHANNEL=<a group of the test's own>`` and an ``XDG_DATA_HOME`` of the section's own (each section starts from
fresh configuration stores, as a new user would). The files a command reads that a user brings (``phone.csv``
...) are made in the working directory first (``USER_FILES``); the project's data beside the repository
(``../shared/data/broad``) is linked there (a checkout without it, a worktree, leaves those commands out). A command
this test cannot run is in ``NOT_RUN`` with the reason; any other command, a new one too, is run."""
from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable

import numpy as np
import pytest

from vimu.firmware_sim.samples import Truth
from test_crossprocess import REPO, _group

pytestmark = [pytest.mark.crossprocess, pytest.mark.slow]

#: commands that run until Ctrl-C: interrupted this long after their bus banner
INTERACTIVE_S = 2.0
#: a command that ends by itself gets this long (the slowest, `vimu mcu --table` and the ride's simulations, take
#: seconds on an idle machine)
COMMAND_TIMEOUT_S = 300.0
#: a background program (`vimu run`, `rig`, `gps`) is up when its log has this line
READY = {"run": "vimu run: no other node seen on this bus", "rig": "vimu rig: ", "gps": "vimu gps: fixes"}
#: the pages' commands this test cannot run as written, and why (each is covered elsewhere where it can be)
NOT_RUN: dict[str, str] = {
    "make run": "creates .venv and starts the node on the machine-wide embedded default bus; the sections' `vimu run` "
                "is the same node on the test's bus",
    "make test": "the whole suite and the VM suite: this test is part of it",
    "sudo modprobe vcan": "root, and a kernel with SocketCAN (this one has none: the VM suite runs on vcan0)",
    "sudo ip link add dev vcan0 type vcan": "root and SocketCAN, as above",
    "sudo ip link set up vcan0": "root and SocketCAN, as above",
    "candump vcan0": "vcan0 and can-utils: the VM suite (tests/test_vcan.py) checks the node with candump",
    "python -m can.viewer -i socketcan -c vcan0": "vcan0, and a terminal for its curses screen",
    "python -m can.logger -i udp_multicast -c 239.74.163.2 --bus-kwargs port=43113 hop_limit=0":
        "the machine-wide embedded default bus; tests/test_bus_ports.py runs this line on groups of its own",
    "python -m can.viewer -i udp_multicast -c 239.74.163.2 --bus-kwargs port=43113 hop_limit=0":
        "a terminal for its curses screen, and the machine-wide embedded default bus",
    "python -m can.logger -i udp_multicast -c 239.74.163.9 --bus-kwargs port=43120 hop_limit=0":
        "a fixed group other programs on this machine may use; tests/test_bus_ports.py runs this line on groups of "
        "its own",
    "python -m can.viewer -i udp_multicast -c 239.74.163.9 --bus-kwargs port=43120 hop_limit=0":
        "a terminal for its curses screen",
    "vimu pil --scenario ride --filter ekf-gps-mag --realtime --duration 60 --out pil_ride":
        "60 s of real time; tests/test_pil.py runs real-time PIL for seconds",
    "vimu calibrate mag --upload": "70 s of real time (60 s recorded, 10 s verified); tests/test_calibration.py runs "
                                   "the upload against a node on a virtual bus",
    "vimu hil --filter ekf-gps@dspic33ep,ekf-mag@stm32g4 --out hil-out":
        "minutes: 64 s of rig motion per filter after the IMU settles; tests/test_hil.py runs vimu hil on a short "
        "profile",
    "vimu hil --analyze hil-out/hil-ekf-mag@stm32g4.trc": "reads the recording of the line above",
}
#: options whose value is a file or folder the command writes
OUTPUT_OPTIONS = ("-o", "--out", "--csv", "--plot")
#: vimu subcommands that talk to a node (a section without a `vimu run` before them gets a plain one)
NODE_TOOLS = ("config", "monitor", "record", "pil", "send", "replay")
#: vimu subcommands that run until Ctrl-C unless given --duration (and `send --period` without --count)
UNTIL_STOPPED = ("monitor", "record")
#: python-can's programs that run until Ctrl-C (they print no bus banner: interrupted after a few seconds)
CAN_UNTIL_STOPPED = ("can.logger",)
#: vimu subcommands that stay up beside the others (devices on the bus)
BACKGROUND = ("run", "rig", "gps")
#: commands whose warning is the README's point (replay: the node sends 0x100-0x102 live)
WARNS = ("vimu replay ",)


# --- the pages --------------------------------------------------------------------------------------------------
#: the pages whose sh blocks are run: the README, then the guide's pages
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


@dataclass
class Section:
    page: str
    title: str
    commands: list[str] = field(default_factory=list)

    @property
    def id(self) -> str:
        return re.sub(r"\W+", "-", f"{Path(self.page).stem}-{self.title}").strip("-")


def commands_of(block: str) -> list[str]:
    """The commands of one sh block: continuation lines joined, comments and comment-only lines left out."""
    out: list[str] = []
    pending = ""
    for line in block.splitlines():
        if pending:
            line = pending + " " + line.strip()
        elif not line.strip() or line[0].isspace() or line.startswith("#"):
            continue  # a comment's continuation, or an empty line
        command = re.sub(r"\s+#(\s.*)?$", "", line).strip()
        if command.endswith("\\"):
            pending = command[:-1].rstrip()
            continue
        pending = ""
        out.append(command)
    return out


def page_sections(page: Path) -> list[Section]:
    """One page's sections (``#`` and ``##`` headings; deeper ones belong to theirs) that hold sh blocks."""
    name = page.relative_to(REPO).as_posix()
    sections: list[Section] = []
    current = Section(name, "(top)")
    for m in re.finditer(r"^(#{1,2}) ([^\n]+)$|^```sh\n(.*?)^```", page.read_text(), re.M | re.S):
        if m.group(2) is not None:
            current = Section(name, m.group(2).strip())
            sections.append(current)
        elif m.group(3) is not None:
            current.commands += commands_of(m.group(3))
    return [s for s in sections if s.commands]


def readme_sections() -> list[Section]:
    """The sections with sh blocks of every page: the README's, then each of ``docs/``."""
    return [s for page in PAGES for s in page_sections(page)]


def quick_tour() -> list[str]:
    return next(s.commands for s in page_sections(REPO / "README.md") if s.title.startswith("A quick tour"))


# --- the files a user brings -------------------------------------------------------------------------------------
def _ride_truth(seconds: float = 20.0) -> tuple[np.ndarray, list[Truth]]:
    from vimu.firmware_sim import scenarios

    ride = scenarios.make("ride", seed=0)
    t = np.arange(int(seconds * 100)) * 0.01
    return t, [ride.sample(float(x)) for x in t]


def _phone_log(path: Path) -> None:
    """A phone's log of the same ride: ms, m/s^2, rad/s, its axes forward-left-up, the README's column names."""
    t, truth = _ride_truth()
    flu = np.array([1.0, -1.0, -1.0])
    rows = ["time,acc_x,acc_y,acc_z,gyr_x,gyr_y,gyr_z"]
    for x, tr in zip(t, truth):
        rows.append(",".join(f"{v:.6f}" for v in (x * 1e3, *(tr.specific_force * flu), *(tr.omega * flu))))
    path.write_text("\n".join(rows) + "\n")


USER_FILES: dict[str, Callable[[Path], None]] = {
    "phone.csv": _phone_log,
    "faults.toml": lambda p: p.write_text('[[fault]]\nkind = "gps-outage"\nstart = 5\nduration = 3\n\n[[fault]]\n'
                                          'kind = "gyro-spike"\nstart = 10\ntarget = "x"\n'),
}


# --- the user's terminals ----------------------------------------------------------------------------------------
def argv_of(command: str) -> list[str]:
    """The command's argv with the installed programs of this environment (vimu, python, pytest)."""
    words = shlex.split(command)
    bad = [w for w in words if w in ("&&", "||", "|", ";", "&", ">", ">>", "<")]
    assert not bad, f"{command!r}: one command per line, no shell operators {bad} (a test runs each as written)"
    here = Path(sys.executable)
    if words[0] == "vimu":
        vimu = here.with_name("vimu")
        return ([str(vimu)] if vimu.exists() else [sys.executable, "-m", "vimu"]) + words[1:]
    if words[0] in ("python", "python3"):
        return [sys.executable] + words[1:]
    if words[0] == "pytest":
        return [sys.executable, "-m", "pytest"] + words[1:]
    raise AssertionError(f"{command!r}: this test runs vimu, python and pytest commands; list it in NOT_RUN with "
                         f"the reason it cannot run here")


@dataclass
class Background:
    command: str
    proc: subprocess.Popen[str]
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self) -> None:
        """Ctrl-C, as at the terminal: a clean exit 0, no traceback."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            rc = self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
            raise AssertionError(f"{self.command}: did not stop on Ctrl-C within 30 s\n{self.text()}") from None
        assert rc == 0 and "Traceback" not in self.text(), f"{self.command}: exit {rc} on Ctrl-C\n{self.text()}"


class Terminals:
    """One section's shell: its environment, working directory and the programs running in the background."""

    def __init__(self, tmp: Path, group: str) -> None:
        self.group = group
        self.work = tmp / "work"
        self.work.mkdir()
        (tmp / "data").mkdir()
        for entry in REPO.iterdir():  # the clone's folders, for commands that name a file in them
            if entry.is_dir() and not entry.name.startswith(".") and not (self.work / entry.name).exists():
                (self.work / entry.name).symlink_to(entry)
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
        self.env.update(CAN_INTERFACE="udp_multicast", CAN_CHANNEL=group, XDG_DATA_HOME=str(tmp / "data"),
                        PYTHONPATH=str(REPO), MPLBACKEND="Agg")
        self.nodes: list[Background] = []
        self.devices: list[Background] = []
        self._logs = 0

    def _log(self) -> Path:
        self._logs += 1
        return self.work.parent / f"command-{self._logs}.log"

    def _start(self, command: str) -> Background:
        log = self._log()
        with open(log, "w") as fh:
            proc = subprocess.Popen(argv_of(command), cwd=self.work, env=self.env, stdout=fh, stderr=subprocess.STDOUT,
                                    text=True)
        return Background(command, proc, log)

    def _wait_for(self, bg: Background, needle: str, timeout: float = 120.0) -> None:
        end = time.monotonic() + timeout
        while needle not in bg.text():
            assert bg.proc.poll() is None, f"{bg.command}: exit {bg.proc.returncode}\n{bg.text()}"
            assert time.monotonic() < end, f"{bg.command}: no {needle!r} within {timeout:g} s\n{bg.text()}"
            time.sleep(0.05)

    def background(self, command: str) -> None:
        words = shlex.split(command)
        if words[1] == "run":
            if "estimator" not in words:  # one node serves 0x0E5 on a bus: this one replaces the last
                for node in self.nodes:
                    node.stop()
                self.nodes = []
        bg = self._start(command)
        self._wait_for(bg, READY[words[1]])
        self._check_bus(command, bg.text())
        (self.nodes if words[1] == "run" else self.devices).append(bg)

    def run(self, command: str) -> str:
        """Run ``command`` to its end (or to Ctrl-C, when it runs until then); its output. Fails on an exit code
        other than 0, a traceback or an error line."""
        words = shlex.split(command)
        sub = words[1] if words[0] == "vimu" and len(words) > 1 else ""
        if words[0] == "vimu" and sub in NODE_TOOLS + ("calibrate",) and not self.nodes:
            if sub != "calibrate" or "--upload" in words:
                self.background("vimu run")  # a section without its own node: the one `make run` starts
        until_stopped = sub in UNTIL_STOPPED and "--duration" not in words or \
            sub == "send" and "--period" in words and "--count" not in words
        bg = self._start(command)
        if until_stopped:
            self._wait_for(bg, ": bus ", timeout=COMMAND_TIMEOUT_S)
            time.sleep(INTERACTIVE_S)
            bg.proc.send_signal(signal.SIGINT)
        elif words[0].startswith("python") and words[1:2] == ["-m"] and words[2:3] and words[2] in CAN_UNTIL_STOPPED:
            time.sleep(INTERACTIVE_S + 3.0)
            bg.proc.send_signal(signal.SIGINT)
        try:
            rc = bg.proc.wait(timeout=COMMAND_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            bg.proc.kill()
            bg.proc.wait(10)
            raise AssertionError(f"{command}: still running after {COMMAND_TIMEOUT_S:g} s\n{bg.text()}") from None
        text = bg.text()
        assert rc == 0, f"{command}: exit {rc}\n{text}"
        assert "Traceback" not in text and ": error:" not in text, f"{command}:\n{text}"
        assert "warning" not in text.lower() or command.startswith(WARNS), f"{command}:\n{text}"
        self._check_bus(command, text)
        for node in self.nodes + self.devices:
            assert node.proc.poll() is None, f"{node.command} stopped during {command}\n{node.text()}"
        for made in outputs(words):
            path = self.work / made
            assert path.exists() and (any(path.iterdir()) if path.is_dir() else path.stat().st_size > 0), \
                f"{command}: wrote no {made}"
        return text

    def _check_bus(self, command: str, text: str) -> None:
        """Every bus banner names the test's group (never the machine-wide default)."""
        for banner in re.findall(r": bus (.*)", text):
            assert banner.startswith(f"udp_multicast channel {self.group}"), f"{command}: on bus {banner}"

    def close(self) -> None:
        try:
            for bg in self.nodes + self.devices:
                bg.stop()
        finally:
            for bg in self.nodes + self.devices:
                if bg.proc.poll() is None:
                    bg.proc.kill()
                    bg.proc.wait(10)


def outputs(words: list[str]) -> list[str]:
    """The files or folders a command says it writes."""
    made = [words[k + 1] for k, w in enumerate(words[:-1]) if w in OUTPUT_OPTIONS]
    if words[:3] == ["vimu", "config", "export"] and len(words) > 3:
        made.append(words[3])
    return made


# --- the tests -----------------------------------------------------------------------------------------------------
SECTIONS = readme_sections()


def test_the_readme_commands_are_what_this_test_runs() -> None:
    commands = [c for s in SECTIONS for c in s.commands]
    tour = quick_tour()
    assert len(tour) >= 10 and tour[0] == "vimu monitor"
    assert any(c.startswith("vimu record ") for c in tour) and any(c.startswith("vimu replay ") for c in tour)
    assert len(SECTIONS) >= 8 and len(commands) >= 40
    pages = {s.page for s in SECTIONS}
    assert "README.md" in pages and len(pages) >= 6, f"sh blocks only on {sorted(pages)}"
    stale = [c for c in NOT_RUN if c not in commands]
    assert not stale, f"NOT_RUN names commands no page has any more: {stale}"
    for c in commands:
        if c not in NOT_RUN:
            argv_of(c)  # one command, of a program this test runs


@pytest.mark.parametrize("section", SECTIONS, ids=[s.id for s in SECTIONS])
def test_readme_section_as_written(section: Section, tmp_path: Path) -> None:
    runnable = [c for c in section.commands if c not in NOT_RUN]
    if not runnable:
        pytest.skip(f"every command of this section is in NOT_RUN: {section.commands}")
    shared = REPO.parent / "shared"  # the project's data: the BROAD trials the README replays
    if not shared.is_dir():
        runnable = [c for c in runnable if "../shared/" not in c]
    shell = Terminals(tmp_path, _group())
    if shared.is_dir():
        (shell.work.parent / "shared").symlink_to(shared)  # ../shared from the working directory
    for name, make in USER_FILES.items():
        if any(name in c for c in runnable):
            make(shell.work / name)
    try:
        for command in runnable:
            words = shlex.split(command)
            if words[0] == "vimu" and words[1] in BACKGROUND:
                shell.background(command)
                continue
            out = shell.run(command)
            unfiltered = all(w in ("--duration", "--json") or not w.startswith("-") for w in words[2:])
            if words[:2] == ["vimu", "monitor"] and unfiltered:
                assert "IMU_Angles" in out, f"{command}: the node's frames not decoded\n{out}"
    finally:
        shell.close()
