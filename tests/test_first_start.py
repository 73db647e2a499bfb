"""The first start with an empty kernel cache (``pip install`` without ``make``, a new user, a CI image): the node
sends at once on its numpy code and says so in one line, the kernels compile in another process, and the node
switches to them when they are cached; a batch run says that it compiles. Each with a NUMBA_CACHE_DIR of its own."""
from __future__ import annotations

import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from vimu.firmware_sim import kernels
from vimu.firmware_sim.bus import choose, open_bus
from test_crossprocess import _collect, _group, wait_for_line

pytestmark = [pytest.mark.crossprocess,
              pytest.mark.skipif(kernels.load() is None, reason="numba not installed or VIMU_JIT=0")]
REPO = Path(__file__).resolve().parents[1]
COMPILING = "compiling the filter kernels in the background"
SWITCHED = "the filters and sensors run the compiled kernels from cycle"


def _env(cache: Path) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "NUMBA_CACHE_DIR": str(cache)}
    env.pop("VIMU_JIT", None)
    return env


def _complete(env: dict[str, str]) -> Path:
    """The mark of a complete cache under ``env``'s NUMBA_CACHE_DIR."""
    out = subprocess.run([sys.executable, "-c", "from vimu.firmware_sim import kernels; print(kernels.cache_dir())"],
                         env=env, capture_output=True, text=True, timeout=60, check=True).stdout.strip()
    return Path(out) / "complete"


def _node(group: str, tmp_path: Path, env: dict[str, str]) -> tuple[subprocess.Popen[str], Path]:
    log = tmp_path / "node.log"
    with open(log, "w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "vimu", "run", "-i", "udp_multicast", "-c", group,
                                 "--config-store", str(tmp_path / "ee.json"), "--quiet"], cwd=REPO, env=env,
                                stdout=subprocess.DEVNULL, stderr=f, text=True)
    return proc, log


def _first(bus: can.BusABC, frame_id: int, proc: subprocess.Popen[str], timeout: float) -> can.Message:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None and m.arbitration_id == frame_id:
            return m
        assert proc.poll() is None, f"the node ended ({proc.returncode})"
    raise AssertionError(f"no 0x{frame_id:03X} within {timeout} s")


def _compiles_for(pid: int) -> list[int]:
    """The background compiles of process ``pid`` (``python -m vimu.firmware_sim.kernels``, VIMU_KERNELS_FOR=pid)."""
    out = []
    for d in Path("/proc").iterdir():
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
            env = (d / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"vimu.firmware_sim.kernels" in argv and f"VIMU_KERNELS_FOR={pid}".encode() in env:
            out.append(int(d.name))
    return out


@pytest.mark.slow
def test_an_empty_cache_sends_at_once_compiles_in_the_background_and_switches(tmp_path: Path) -> None:
    env = _env(tmp_path / "numba")
    complete = _complete(env)
    group = _group()
    with open_bus(choose("udp_multicast", group)) as bus:
        proc, log = _node(group, tmp_path, env)
        try:
            wait_for_line(log, COMPILING, proc, timeout=60.0)
            _first(bus, 0x100, proc, timeout=60.0)
            # the frames came before the compile was done: nothing cached yet, no switch
            assert not complete.exists()
            assert SWITCHED not in log.read_text()
            wait_for_line(log, SWITCHED, proc, timeout=900.0)
            assert complete.exists()
            while bus.recv(0) is not None:
                pass
            stamps = [m.timestamp for m in _collect(bus, 2.0)[0x100]]
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
    periods = [b - a for a, b in zip(stamps, stamps[1:])]
    assert len(periods) > 150 and statistics.median(periods) == pytest.approx(0.010, abs=0.0005)
    text = log.read_text()
    assert text.count("compiling the filter kernels") == 1, text  # one line, the background's


def test_the_background_compile_ends_with_its_node(tmp_path: Path) -> None:
    """A node killed (SIGKILL: no exit handler runs) takes its compile with it: no orphan eats the CPU."""
    if not sys.platform.startswith("linux"):
        pytest.skip("the parent-death signal is Linux's")
    env = _env(tmp_path / "numba")
    group = _group()
    proc, log = _node(group, tmp_path, env)
    try:
        wait_for_line(log, COMPILING, proc, timeout=60.0)
        children = _compiles_for(proc.pid)
        assert len(children) == 1
    finally:
        proc.kill()
        proc.wait(30)
    end = time.monotonic() + 20.0
    while _compiles_for(proc.pid) and time.monotonic() < end:
        time.sleep(0.1)
    assert _compiles_for(proc.pid) == []


@pytest.mark.slow
def test_a_batch_run_says_once_that_it_compiles(tmp_path: Path) -> None:
    """``vimu simulate`` with a cache not marked complete says in one line that it compiles (here numba finds
    the kernels in a copy of this run's cache, so the test takes seconds), and marks it: the next run says nothing."""
    env = _env(tmp_path / "numba")
    complete = _complete(env)
    shutil.copytree(kernels.cache_dir(), complete.parent, ignore=shutil.ignore_patterns("complete", "lock"))
    argv = [sys.executable, "-m", "vimu", "simulate", "--scenario", "ride", "--filter", "ekf-gps", "--duration",
            "2", "--out", str(tmp_path / "r.csv")]
    said = []
    for _ in range(2):
        r = subprocess.run(argv, env=env, cwd=REPO, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        said.append([line for line in r.stderr.splitlines() if "compiling the filter kernels" in line])
    assert len(said[0]) == 1 and said[0][0].startswith("vimu: compiling the filter kernels (") and said[1] == []
    assert complete.exists()


def test_two_checkouts_of_the_same_sources_keep_each_its_mark(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Checkouts of the same sources (worktrees, a CI clone beside a developer's) share one cache directory, numba
    keeping each one's machine code apart: each keeps its own mark of a complete cache. (With one mark, the last to
    load took it from the others, which then found the cache incomplete in turn: a compile in the background at
    every start, the node and a PIL session's reference on their numpy code meanwhile.)"""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    os.makedirs(kernels.cache_dir())
    for key in ("checkout A", "checkout B"):
        monkeypatch.setattr(kernels, "_cache_key", lambda key=key: key)
        assert not kernels.cached()
        kernels._mark_cached()
        assert kernels.cached()
    monkeypatch.setattr(kernels, "_cache_key", lambda: "checkout A")
    assert kernels.cached()  # B's mark left A's as it was
    monkeypatch.setattr(kernels, "_cache_key", lambda: "checkout C")
    assert not kernels.cached()
