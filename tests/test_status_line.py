"""``vimu run``'s status line (issue 20, 5): rewritten every 0.5 s on a terminal; off a terminal once a minute and
when a counter it shows changes (at most every 5 s); none with ``--quiet``."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from vimu.tools.status import STATUS_CHANGE_MIN_S, STATUS_EVERY_S, STATUS_OFF_TTY_S, StatusLine
from nodeutil import Harness

REPO = Path(__file__).resolve().parents[1]
RIDE_S = 15 * 60  # the 15-minute ride
#: off a terminal: the first check (0.5 s), then one a minute
PER_MINUTE = 1 + int((RIDE_S - STATUS_EVERY_S) // STATUS_OFF_TTY_S)


def _ride(tty: bool, overrun_every_s: float | None = None) -> tuple[int, list[str], list[float]]:
    """StatusLine over a 15-minute run, one call per 10 ms cycle; (lines, what was written, when)."""
    node = Harness().node
    node.run(cycles=3)
    written: list[str] = []
    times: list[float] = []
    now = 0.0

    def write(text: str) -> None:
        written.append(text)
        times.append(now)

    status = StatusLine(tty, write, 0.0)
    next_overrun = overrun_every_s
    for i in range(1, RIDE_S * 100 + 1):
        now = i * 0.01
        if next_overrun is not None and now >= next_overrun:
            node.scheduler.stats.overruns += 1
            next_overrun += overrun_every_s  # type: ignore[operator]
        status.on_cycle(node, now)
    return status.lines, written, times


def test_off_a_terminal_a_line_a_minute_when_nothing_changes() -> None:
    lines, written, times = _ride(tty=False)
    assert max(b - a for a, b in zip(times, times[1:])) == pytest.approx(STATUS_OFF_TTY_S, abs=0.02)
    assert lines == PER_MINUTE == len(written) == 15
    assert all(w.endswith("\n") and "\r" not in w and "\x1b" not in w and "cycle p50" in w for w in written)


def test_off_a_terminal_a_change_is_shown_at_most_every_5_s() -> None:
    lines, written, _ = _ride(tty=False, overrun_every_s=1.0)  # an overrun every second: the counter always moves
    assert lines == pytest.approx(RIDE_S / STATUS_CHANGE_MIN_S, abs=2)
    overruns = [int(w.split("overruns ")[1].split()[0]) for w in written]
    assert overruns == sorted(overruns) and overruns[-1] >= RIDE_S - STATUS_CHANGE_MIN_S - 1
    rare, written, times = _ride(tty=False, overrun_every_s=200.0)  # four overruns in 15 min
    for k in range(1, 5):  # each shown within a check
        shown = next(t for t, w in zip(times, written) if f"overruns {k} " in w)
        assert 200 * k <= shown <= 200 * k + STATUS_EVERY_S + 0.01
    assert rare <= PER_MINUTE + 4 and max(b - a for a, b in zip(times, times[1:])) <= STATUS_OFF_TTY_S + 0.01


def test_on_a_terminal_every_half_second_in_place() -> None:
    lines, written, _ = _ride(tty=True)
    assert lines == pytest.approx(RIDE_S / STATUS_EVERY_S, abs=1)
    assert all(w.startswith("\r") and w.endswith("\x1b[K") for w in written)


@pytest.mark.slow
@pytest.mark.parametrize("quiet", [False, True])
def test_vimu_run_to_a_pipe(tmp_path: Path, quiet: bool) -> None:
    """The command itself, stderr to a pipe: one status line in 3 s (0.5 s apart: 6), none with --quiet; the final
    line stays."""
    r = subprocess.run([sys.executable, "-m", "vimu", "run", "-i", "virtual", "--duration", "3", "--config-store",
                        str(tmp_path / "ee.json"), *(["--quiet"] if quiet else [])], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    status = [ln for ln in lines if ln.startswith("cycle p50")]
    assert len(status) == (0 if quiet else 1), r.stderr
    assert "\r" not in r.stderr and "\x1b" not in r.stderr
    assert lines[-1].startswith("vimu run: stopped after") and "cycle p50" in lines[-1]
