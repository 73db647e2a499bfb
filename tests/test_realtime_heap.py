"""`vimu run` moves its start-up's objects out of the cyclic garbage collector before its real-time loop
(:func:`vimu.firmware_sim.clock.freeze_heap`): a full collection of them took 45 ms on this host, over half a second in
the vcan VM, inside a 10 ms cycle. A run in virtual time (a library's, a batch's) freezes nothing."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from test_crossprocess import _group

pytestmark = pytest.mark.crossprocess
REPO = Path(__file__).resolve().parents[1]
#: `vimu run` in a process that says, when it ends, how many objects were frozen
PROBE = ("import atexit, gc, sys; atexit.register(lambda: print('frozen', gc.get_freeze_count(), file=sys.stderr)); "
         "from vimu.tools import cli; sys.exit(cli.main())")


def _frozen(tmp_path: Path, *args: str) -> int:
    proc = subprocess.run([sys.executable, "-c", PROBE, "run", "-i", "udp_multicast", "-c", _group(), "--quiet",
                           "--config-store", str(tmp_path / "ee.json"), "--duration", "1", "--no-gps", *args],
                          cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    return int(proc.stderr.rsplit("frozen ", 1)[1].split()[0])


@pytest.mark.slow
def test_the_real_time_loop_starts_with_the_start_ups_objects_frozen(tmp_path: Path) -> None:
    assert _frozen(tmp_path) > 20_000


def test_a_run_in_virtual_time_freezes_nothing(tmp_path: Path) -> None:
    assert _frozen(tmp_path, "--virtual-time") == 0
