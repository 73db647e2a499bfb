"""A bus of its own for every python-can client that follows the README, not only for vimu's programs (which also
switch IP_MULTICAST_ALL off): a node on bus A in another process; plain python-can clients, given what the README
gives a python-can tool (the group, its port, hop_limit=0), for bus A hear the node and for bus B hear nothing."""
from __future__ import annotations

import ast
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path
from collections.abc import Iterator
from typing import Any

import can
import pytest

from vimu.firmware_sim.bus import udp_port
from nodeutil import FRAMES, drain
from test_crossprocess import REPO, NodeProcess, _group

pytestmark = pytest.mark.crossprocess
README = REPO / "README.md"
#: the README's example of a bus of one's own, and its port
README_GROUP, README_PORT = "239.74.163.9", 43120
#: the node's frames a client must hear before it stops listening, and the least time it listens
ANGLE_FRAMES, LISTEN_S = 200, 2.0


def _readme() -> str:
    return README.read_text()


def readme_tool_lines() -> list[str]:
    """The README's python-can tool lines for its example bus (``python -m can.logger -i udp_multicast -c ...``)."""
    return [line.strip() for line in _readme().splitlines()
            if line.startswith("python -m can.") and f"-c {README_GROUP} " in line]


def readme_script_kwargs() -> dict[str, Any]:
    """The keyword arguments of the README's ``can.Bus(...)`` for its example bus."""
    calls = re.findall(r"`(can\.Bus\([^`]*\))`", _readme())
    call = next(c for c in calls if README_GROUP in c)
    node = ast.parse(call, mode="eval").body
    assert isinstance(node, ast.Call) and not node.args
    return {k.arg: ast.literal_eval(k.value) for k in node.keywords if k.arg}


def for_group(group: str, text: str) -> str:
    """A README line for its example bus, made for ``group``: the group and its port in place of the example's."""
    return text.replace(README_GROUP, group).replace(f"port={README_PORT}", f"port={udp_port(group)}")


def test_the_readme_gives_python_can_each_groups_port() -> None:
    text = _readme()
    pairs = (re.findall(r"-c (239\.[\d.]+) --bus-kwargs port=(\d+) hop_limit=0", text)
             + re.findall(r'channel="(239\.[\d.]+)", port=(\d+), hop_limit=0', text)
             + re.findall(r"channel (239\.[\d.]+) hop_limit=0 port=(\d+)", text)
             + re.findall(r"""CAN_CHANNEL=(239\.[\d.]+) CAN_CONFIG='\{"port": (\d+), "hop_limit": 0\}'""", text)
             + re.findall(r"`channel = (239\.[\d.]+)`,\s+`port = (\d+)`", text))
    assert len(pairs) >= 7, pairs
    assert all(int(port) == udp_port(group) for group, port in pairs), pairs
    assert ("239.74.163.2", "43113") in pairs and (README_GROUP, str(README_PORT)) in pairs
    assert {line.split()[2] for line in readme_tool_lines()} == {"can.logger", "can.viewer"}
    assert readme_script_kwargs() == {"interface": "udp_multicast", "channel": README_GROUP, "port": README_PORT,
                                      "hop_limit": 0}


@pytest.fixture(scope="module")
def bus_a(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    """A node on bus A (``python -m vimu run -i udp_multicast -c A``); yields A and a group B without one."""
    a = _group()
    b = _group()
    while b == a:
        b = _group()
    store = tmp_path_factory.mktemp("bus-a") / "store" / "ee.json"
    store.parent.mkdir()
    node = NodeProcess(a, store)
    assert f" port={udp_port(a)} " in node.banner, node.banner
    yield a, b
    node.stop(signal.SIGKILL)


def _plain(group: str) -> can.BusABC:
    """A python-can client as the README's script line makes it (nothing of vimu's: no isolation of the group)."""
    return can.Bus(**{**readme_script_kwargs(), "channel": group, "port": udp_port(group)})


@pytest.mark.slow
def test_a_plain_python_can_client_for_bus_b_hears_none_of_bus_a(bus_a: tuple[str, str]) -> None:
    a, b = bus_a
    with _plain(a) as on_a, _plain(b) as on_b:
        drain(on_a)
        heard: list[can.Message] = []
        angles = 0
        start = time.monotonic()
        while (angles < ANGLE_FRAMES or time.monotonic() - start < LISTEN_S) and time.monotonic() - start < 30:
            m = on_a.recv(0.05)
            if m is not None:
                heard.append(m)
                angles += m.arbitration_id == 0x102
        on_b_heard = drain(on_b)
    assert on_b_heard == [], f"bus B heard {len(on_b_heard)} frames, e.g. {on_b_heard[:3]}"
    assert {0x100, 0x101, 0x102, 0x105, 0x106} <= {m.arbitration_id for m in heard}
    counters = []
    for m in heard:
        if m.arbitration_id == 0x102:
            decoded = FRAMES.decode(m)
            assert decoded is not None
            counters.append(int(decoded.signals["AngleCounter"]))
    # all of it: every angle frame the node sent while the client listened, none from anyone else
    assert len(counters) >= ANGLE_FRAMES
    assert [(y - x) % 256 for x, y in zip(counters, counters[1:])] == [1] * (len(counters) - 1)


def _logger(line: str, group: str, out: Path) -> subprocess.Popen[bytes]:
    argv = shlex.split(for_group(group, line))
    assert argv[:3] == ["python", "-m", "can.logger"]
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("CAN_")}, "PYTHONUNBUFFERED": "1"}
    with open(out, "wb") as f:
        return subprocess.Popen([sys.executable, *argv[1:]], stdout=f, stderr=subprocess.STDOUT, env=env)


def _wait_for(path: Path, proc: subprocess.Popen[bytes], ready: Any, timeout: float = 30.0) -> str:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        text = path.read_text(errors="replace")
        if ready(text):
            return text
        assert proc.poll() is None, f"can.logger ended ({proc.returncode}): {text}"
        time.sleep(0.05)
    raise AssertionError(f"can.logger: not within {timeout} s: {path.read_text(errors='replace')[-2000:]}")


def test_the_readmes_can_logger_line_for_bus_b_logs_none_of_bus_a(bus_a: tuple[str, str], tmp_path: Path) -> None:
    a, b = bus_a
    line = next(x for x in readme_tool_lines() if x.startswith("python -m can.logger "))
    logs = {g: tmp_path / f"{name}.txt" for name, g in (("a", a), ("b", b))}
    procs = {g: _logger(line, g, logs[g]) for g in (a, b)}
    try:
        for g in (a, b):
            _wait_for(logs[g], procs[g], lambda text: "Connected to" in text)
        start = time.monotonic()
        _wait_for(logs[a], procs[a], lambda text: text.count("ID:      102 ") >= ANGLE_FRAMES)
        time.sleep(max(0.0, LISTEN_S - (time.monotonic() - start)))
    finally:
        for proc in procs.values():
            proc.send_signal(signal.SIGINT)
        for proc in procs.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    on_b = [x for x in logs[b].read_text().splitlines() if x.startswith("Timestamp:")]
    assert on_b == [], f"can.logger on bus B logged {len(on_b)} frames, e.g. {on_b[:3]}"
    on_a = logs[a].read_text()
    assert all(f"ID:      {fid:x} " in on_a for fid in (0x100, 0x101, 0x102))
