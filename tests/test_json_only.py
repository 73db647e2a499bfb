"""``--json`` prints JSON only, for every bench and every tool that has it (issue 20, section 7): each is run in a
cheap configuration (seconds), and its whole stdout must be one JSON document (a table or a progress line before it
used to break ``json.loads``). Buses: python-can's virtual bus, or udp_multicast groups of the test's own
(hop_limit=0)."""
from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from collections.abc import Iterator

import pytest

from test_crossprocess import REPO, NodeProcess, _group

BENCH = REPO / "bench"
#: a cheap configuration of every bench with --json (the arguments besides --json); the group of its own is filled in
BENCHES: dict[str, list[str]] = {
    "bench_broad.py": ["--trials", "01", "--filters", "cf"],
    "bench_faults.py": ["--starts", "2", "--duration", "1", "--after", "1", "--kinds", "gyro-stuck"],
    "bench_flood.py": ["--seconds", "2", "--warmup", "0.5"],
    "bench_node.py": ["--cycles", "200", "--cost-cycles", "200"],
    "bench_node_cost.py": ["--alone-s", "1", "--nodes", "0", "--spin-variants", "", "--group", "{group}"],
    "bench_node_scope.py": ["--tests", "2", "--steps", "20", "--runs", "1"],
    "bench_pil.py": ["--steps", "200", "--realtime-s", "0", "--transports", "virtual"],
    "bench_pil_plugin.py": ["--steps", "100", "--runs", "1", "--mcus", "host", "-i", "udp_multicast", "-c", "{group}"],
    "bench_precision.py": ["--duration", "2", "--hours", "0.0005", "--filters", "ekf-gps"],
    "bench_rate.py": ["--duration", "8", "--seeds", "1"],
    "bench_ride_speed.py": ["--seeds", "1", "--duration", "8", "--filters", "cf", "--jobs", "1"],
    "bench_simulate.py": ["--duration", "2", "--repeats", "1", "--filters", "cf"],
    "bench_startup.py": ["--runs", "1"],
    "bench_two_boards.py": ["--duration", "6", "--filters", "cf"],
    "soak.py": ["--virtual", "0.002"],
}
#: benches whose cheapest run takes minutes: their --json was checked by hand (issue 20's report), not here
SLOW = {"bench_accuracy.py": "--quick runs the whole accuracy matrix once (minutes)",
        "bench_ekf.py": "its throughput legs compile and run the CLI (half a minute at best)",
        "bench_first_start.py": "it compiles the kernels into an empty cache (minutes on a loaded host)"}
#: the benches whose exit code reports a check of theirs (a short soak fails its lock check): only stdout counts
CHECKING = {"soak.py"}


def _json_stdout(argv: list[str], timeout: float = 300) -> tuple[object, subprocess.CompletedProcess[str]]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE"):
        env.pop(key, None)
    r = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, env=env, timeout=timeout)
    try:
        return json.loads(r.stdout), r
    except json.JSONDecodeError as exc:
        raise AssertionError(f"{' '.join(argv[1:])}: stdout is not JSON only ({exc}):\n{r.stdout[:600]}\n"
                             f"stderr: {r.stderr[-600:]}") from None


def test_every_bench_with_json_is_checked() -> None:
    with_json = {p.name for p in BENCH.glob("*.py") if re.search(r'"--json"', p.read_text())}
    assert with_json == set(BENCHES) | set(SLOW), sorted(with_json ^ (set(BENCHES) | set(SLOW)))


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BENCHES))
def test_a_bench_prints_json_only(name: str, tmp_path: Path) -> None:
    if name == "bench_broad.py":
        if importlib.util.find_spec("vqf") is None:
            pytest.skip("bench_broad needs the bench extras (pip install -e '.[bench]')")
    args = [a.replace("{group}", _group()) for a in BENCHES[name]]
    out, r = _json_stdout([sys.executable, str(BENCH / name), *args, "--json"])
    assert r.returncode in ((0, 1) if name in CHECKING else (0,)), r.stderr[-600:]
    assert isinstance(out, (dict, list)) and out


@pytest.fixture(scope="module")
def node(tmp_path_factory: pytest.TempPathFactory) -> Iterator[NodeProcess]:
    d = tmp_path_factory.mktemp("json-node") / "n"
    d.mkdir()
    n = NodeProcess(_group(), d / "ee.json", "--scenario", "magcal")
    yield n
    n.stop()


def _vimu(*argv: str) -> list[str]:
    return [sys.executable, "-m", "vimu", *argv]


OFFLINE_TOOLS = {
    "mcu": ["mcu", "--json"],
    "simulate": ["simulate", "--scenario", "static", "--filter", "cf", "--duration", "1", "--out", "{tmp}/s.csv"],
    "observability": ["observability", "--setup", "{setup}", "--duration", "2"],
    "calibrate temp": ["calibrate", "temp"],
    "calibrate mag": ["calibrate", "mag", "--emulated", "--duration", "3", "--verify", "0"],
    "telemetry import": ["telemetry", "import", "{tmp}/imu.csv", "-o", "{tmp}/tel.csv"],
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(OFFLINE_TOOLS))
def test_a_tool_without_a_node_prints_json_only(name: str, tmp_path: Path) -> None:
    from vimu.analysis import observability

    (tmp_path / "imu.csv").write_text("t,ax,ay,az,gx,gy,gz\n" + "".join(
        f"{k * 0.01:.2f},0,0,-1,{0.1 * k:.1f},0,0\n" for k in range(300)))
    argv = [a.replace("{tmp}", str(tmp_path)).replace("{setup}", next(iter(observability.SETUPS)))
            for a in OFFLINE_TOOLS[name]]
    out, r = _json_stdout(_vimu(*argv, *([] if "--json" in argv else ["--json"])))
    assert r.returncode == 0, r.stderr[-600:]


NODE_TOOLS = {
    "config get": ["config", "{bus}", "get", "rate"],
    "config list": ["config", "{bus}", "list"],
    "monitor": ["monitor", "{bus}", "--duration", "1"],
    "pil": ["pil", "{bus}", "--scenario", "sine", "--filter", "cf", "--duration", "1"],
    "calibrate mag": ["calibrate", "mag", "{bus}", "--duration", "2", "--verify", "0"],
}


@pytest.mark.slow
@pytest.mark.crossprocess
@pytest.mark.parametrize("name", sorted(NODE_TOOLS))
def test_a_tool_against_a_node_prints_json_only(name: str, node: NodeProcess) -> None:
    argv: list[str] = []
    for a in NODE_TOOLS[name]:
        argv += ["-i", "udp_multicast", "-c", node.group] if a == "{bus}" else [a]
    out, r = _json_stdout(_vimu(*argv, "--json"))
    assert r.returncode == 0, r.stderr[-600:]


@pytest.mark.slow
@pytest.mark.crossprocess
def test_hil_and_its_analysis_print_json_only(tmp_path: Path) -> None:
    out, r = _json_stdout(_vimu("hil", "-i", "udp_multicast", "-c", _group(), "--filter", "cf", "--duration", "2",
                                "--settle", "0.5", "--sweeps", "1", "--out", str(tmp_path / "run"), "--no-plot",
                                "--json"))
    assert r.returncode == 0, r.stderr[-600:]
    rec = next((tmp_path / "run").glob("hil-*.trc"))
    time.sleep(0.1)
    out, r = _json_stdout(_vimu("hil", "--analyze", str(rec), "--settle", "0.5", "--out", str(tmp_path / "an"),
                                "--no-plot", "--json"))
    assert r.returncode == 0, r.stderr[-600:]


@pytest.mark.slow
def test_bench_pil_takes_the_bus_options_as_every_program_does() -> None:
    out, r = _json_stdout([sys.executable, str(BENCH / "bench_pil.py"), "--steps", "200", "--realtime-s", "0",
                           "-i", "virtual", "-c", "bench-pil-bus-option", "--json"])
    assert r.returncode == 0, r.stderr[-600:]
    assert isinstance(out, dict) and out["bus"].startswith("virtual channel bench-pil-bus-option (command line)")
    assert list(out["lockstep"]) == ["bus"] and out["lockstep"]["bus"]["answered"] == 200
    bad = subprocess.run([sys.executable, str(BENCH / "bench_pil.py"), "-i", "no-such-interface", "--json"],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert bad.returncode == 2 and bad.stdout == "" and bad.stderr.count("\n") == 1
    assert bad.stderr.startswith("bench_pil: error: bad bus configuration"), bad.stderr
