"""``vimu run``'s status line on the console: the cycle times, the counters of trouble, the mode; when to show
it (:class:`StatusLine`: in place on a terminal, a line a minute and on a change off one)."""
from __future__ import annotations

from typing import TYPE_CHECKING
from collections.abc import Callable

import numpy as np

from vimu.firmware_sim.sensors.pil import MODES

if TYPE_CHECKING:
    from vimu.firmware_sim.node import Node

#: on a terminal the status line is rewritten in place this often
STATUS_EVERY_S = 0.5
#: off a terminal (a log file, a pipe) a status line this often ...
STATUS_OFF_TTY_S = 60.0
#: ... and one when something a user watches changed (overruns, host stalls, send errors, a fallback, ...), at most
#: this often
STATUS_CHANGE_MIN_S = 5.0


def status_line(node: Node) -> str:
    st = node.scheduler.stats
    p50 = float(np.median(st.periods_ns)) * 1e-6 if st.periods_ns else 0.0
    line = (f"cycle p50 {p50:.3f} ms max {st.max_period_ns * 1e-6:.3f} ms | overruns {st.overruns} | host stalls "
            f"{st.host_stalls} (max {st.max_host_stall_ns * 1e-6:.1f} ms) | frames {node.frames_sent} | send errors "
            f"{node.send_errors} | base 0x{node.frames.base_id:03X}")
    if node.mcu.emulated:
        line += f" | mcu {node.mcu.name}"
    if node.hil:
        rig = node.scenario
        line += f" | rig frames {rig.frames} (lost {rig.lost})"  # type: ignore[attr-defined]
        gps = node.board.gps
        if gps is not None and hasattr(gps, "no_fix"):
            line += f", GPS fixes {gps.fixes} (no fix {gps.no_fix}, lost {gps.lost})"
    if node.remote is not None:
        r = node.remote.counters
        line += f" | from the sensor board: frames {r.frames}, missing cycles {r.missing}, rejected {r.rejected}"
    c = node.pil.counters
    if node.mode:
        mode = {v: k for k, v in MODES.items()}[node.mode]
        line += (f" | {mode}: steps {c.steps}, lost {c.lost}, repeated {c.repeated}, late {c.late}, rejected "
                 f"{c.total_rejected()}")
    if node.attitude.fallback:
        line += " | fallback: the backup filter's angles"
    return line


def status_events(node: Node) -> tuple[object, ...]:
    """What of the status line a user watches for changes (its counters of trouble, the base, the mode, a
    fallback); the cycle times and the frame count change all the time and are left out."""
    st = node.scheduler.stats
    key: tuple[object, ...] = (st.overruns, st.host_stalls, node.send_errors, node.frames.base_id, node.mode,
                               node.attitude.fallback)
    if node.hil:
        rig, gps = node.scenario, node.board.gps
        key += (rig.lost, getattr(gps, "no_fix", None), getattr(gps, "lost", None))  # type: ignore[attr-defined]
    if node.remote is not None:
        r = node.remote.counters
        key += (r.missing, r.rejected)
    if node.mode:
        c = node.pil.counters
        key += (c.lost, c.repeated, c.late, c.total_rejected())
    return key


class StatusLine:
    """When ``vimu run`` shows its status line (``write`` gets the text). On a terminal every
    :data:`STATUS_EVERY_S`, rewritten in place; off a terminal one line at the first check, then one a minute
    (:data:`STATUS_OFF_TTY_S`) and one when :func:`status_events` changed, at most every :data:`STATUS_CHANGE_MIN_S`
    (a change within that is shown when it has passed)."""

    def __init__(self, tty: bool, write: Callable[[str], None], now: float) -> None:
        self.tty = tty
        self.write = write
        self._next_check = now + STATUS_EVERY_S
        self._printed_at: float | None = None
        self._printed: tuple[object, ...] | None = None
        self.lines = 0

    def on_cycle(self, node: Node, now: float) -> None:
        if now < self._next_check:
            return
        self._next_check = max(self._next_check + STATUS_EVERY_S, now + STATUS_EVERY_S / 2)  # a grid, no drift
        if self.tty:
            self._show(status_line(node), now)
            return
        events = status_events(node)
        # half a check of slack: the checks come on a 0.5 s grid of cycles that may end a little early
        since = None if self._printed_at is None else now - self._printed_at + STATUS_EVERY_S / 2
        if since is None or since >= STATUS_OFF_TTY_S or (events != self._printed and since >= STATUS_CHANGE_MIN_S):
            self._printed = events
            self._show(status_line(node), now)

    def _show(self, line: str, now: float) -> None:
        self._printed_at = now
        self.lines += 1
        self.write(("\r" + line + "\x1b[K") if self.tty else line + "\n")
