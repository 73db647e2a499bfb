"""The board's main loop: a timer tick starts three tasks in sequence, no OS, no preemption.

Semantics (as on the dsPIC board of the thesis, section 3.6): a free-running timer ticks every period ``P`` on a
fixed grid ``T_0 + n P`` (absolute deadlines, no drift) and sets a flag; the main loop waits for the flag, clears
it and runs the three tasks in order, timing each one.

* When the tasks of the cycle due at ``T_k`` end at ``E_k <= T_k + P``, the next cycle starts at ``T_k + P``.
* When they end later (an overrun), the overrun is counted and the tick that passed meanwhile has left its flag
  pending: the next cycle starts at once, at ``E_k``, late. The flag holds one tick, so the ticks missed while
  the tasks ran are dropped (no burst to catch up), and the cycle after that is due at the next tick of the grid.
  Tasks that always take 35 ms therefore run every 35 ms, and the frames come out at that stretched rate.
* The cycle time reported is the start-to-start period, what a CAN sniffer sees; lateness is the start's delay
  after the tick it serves.
* Overruns are the firmware's or the host's. The firmware's own execution time of a cycle is what the clock counts
  as work (``Clock.work_ns``: the thread's CPU time plus any emulated cost on the real clock, all of it on the
  virtual clock); the host's time is the rest (a sleep that woke late, a preempted process). The scheduler keeps
  the board's own timeline beside the real one: when the board would have started and ended each cycle had the
  host never stalled (``board_start = max(tick, the board's previous end)``, ``board_end = board_start + work``).
  A cycle overruns by the firmware (``overruns``, the status frame's OverrunCount) when the board's own end is past
  its budget; an overrunning cycle that the board would have ended in time is a host stall (``host_stalls``), and so
  is every cycle after it that overruns only because it started late, inheriting the stall's lateness: host load
  never moves OverrunCount.

The loop is the same under the real and the virtual clock; a cost model gives each task the execution time it
takes on an emulated MCU (:mod:`vimu.firmware_sim.mcu`: a slower CPU than the host), and the clock is held until the
task has taken that long.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from collections.abc import Callable, Sequence

from vimu.firmware_sim.clock import Clock

Task = Callable[[], None]
#: a task's execution time on the emulated MCU, in ns, asked for after the task ran; the clock is held until the task
#: has taken that long (the host's own work for it, its CPU time, counts toward it; on the virtual clock that is none)
CostModel = Callable[[str], int]


@dataclass
class CycleStats:
    """What the scheduler measured: cycles, overruns (the firmware's own time) and host stalls (the host's), periods
    and task times, lateness; the status frames report them."""
    cycles: int = 0
    #: cycles that overran because of the firmware's own execution time
    overruns: int = 0
    #: cycles that overran only because of the host (sleep overshoot, preemption)
    host_stalls: int = 0
    last_host_stall_ns: int = 0
    max_host_stall_ns: int = 0
    max_lateness_ns: int = 0
    last_period_ns: int = 0
    max_period_ns: int = 0
    last_busy_ns: int = 0
    last_lateness_ns: int = 0
    last_task_ns: dict[str, int] = field(default_factory=dict)
    #: recent start-to-start periods, for medians in the live status line
    periods_ns: deque[int] = field(default_factory=lambda: deque(maxlen=2000))

    def reset_max(self) -> None:
        self.max_period_ns = 0
        self.max_host_stall_ns = 0
        self.max_lateness_ns = 0

    def reset_counters(self) -> None:
        """A reboot: the status frames' counters and maxima (OverrunCount, CycleTimeMax, every SIM_HostStatus
        signal) start again from 0, together. The cycle count and the recent periods go on."""
        self.overruns = 0
        self.host_stalls = 0
        self.last_host_stall_ns = 0
        self.reset_max()


class Scheduler:
    """The firmware's timer: every ``period_ns`` it runs the tasks in order, timed; a cycle that overruns stretches the
    next start (the pending flag), and the cost model, when given, charges each task its emulated execution time."""
    def __init__(self, clock: Clock, period_ns: int, tasks: Sequence[tuple[str, Task]],
                 cost_model: CostModel | None = None) -> None:
        if period_ns <= 0:
            raise ValueError("period must be positive")
        self.clock = clock
        self.period_ns = int(period_ns)
        self.tasks = list(tasks)
        self.cost_model = cost_model
        self.stats = CycleStats()
        #: the timer tick the next cycle serves, and when it starts (later than the tick after an overrun)
        self.next_tick_ns: int | None = None
        self._start_at_ns = 0
        self.cycle_start_ns: int = 0
        self._prev_start_ns: int | None = None
        #: when the board itself (without the host's stalls) ended its last cycle; None: the grid starts again
        self._board_end_ns: int | None = None
        self._stop = False
        #: called after each cycle with the scheduler (live status, recording)
        self.on_cycle: Callable[[Scheduler], None] | None = None

    def stop(self) -> None:
        self._stop = True

    def run_cycle(self) -> None:
        clock = self.clock
        if self.next_tick_ns is None:
            self.next_tick_ns = self._start_at_ns = clock.now_ns()
        tick = self.next_tick_ns
        planned = self._start_at_ns
        clock.sleep_until_ns(planned)
        start = clock.now_ns()
        work0 = clock.work_ns()
        self.cycle_start_ns = start
        self._run_tasks()
        end = clock.now_ns()
        work = clock.work_ns() - work0
        st = self.stats
        st.cycles += 1
        st.last_busy_ns = end - start
        st.last_lateness_ns = start - tick
        if start - tick > st.max_lateness_ns:
            st.max_lateness_ns = start - tick
        if self._prev_start_ns is not None:
            period = start - self._prev_start_ns
            st.last_period_ns = period
            st.periods_ns.append(period)
            if period > st.max_period_ns:
                st.max_period_ns = period
        self._prev_start_ns = start
        p = self.period_ns
        # the board's own timeline: it starts at the tick, or when its own previous cycle ended, never later
        board_start = tick if self._board_end_ns is None else max(tick, self._board_end_ns)
        board_end = min(end, board_start + work)
        self._board_end_ns = board_end
        if end <= tick + p:
            self.next_tick_ns = self._start_at_ns = tick + p
        else:  # overrun: the flag of the last tick that passed is pending, start at once
            if board_end <= tick + p:  # the board would have made it: the host made it late
                host = end - board_end
                st.host_stalls += 1
                st.last_host_stall_ns = host
                if host > st.max_host_stall_ns:
                    st.max_host_stall_ns = host
            else:
                st.overruns += 1
            self.next_tick_ns = tick + (end - tick) // p * p
            self._start_at_ns = end
        if self.on_cycle is not None:
            self.on_cycle(self)

    def restart(self) -> None:
        """The timer grid starts again at the next cycle (no period is measured across the pause)."""
        self.next_tick_ns = None
        self._prev_start_ns = None
        self._board_end_ns = None

    def _run_tasks(self) -> None:
        """The three tasks in order, each timed (and charged by the cost model)."""
        clock = self.clock
        task_ns = self.stats.last_task_ns
        for name, task in self.tasks:
            t0 = clock.now_ns()
            if self.cost_model is None:
                task()
            else:  # the host's own work for the task counts toward its emulated time, a preemption does not
                w0 = clock.work_ns()
                task()
                clock.consume_ns(self.cost_model(name) - (clock.work_ns() - w0))
            task_ns[name] = clock.now_ns() - t0

    def run_now(self) -> None:
        """One cycle at once, off the timer grid (the node in pil-lockstep: a cycle per step frame, as fast as the
        host sends them): the three tasks in order, timed; no deadline, so no overrun. The grid starts again at
        the next ``run_cycle``."""
        clock = self.clock
        start = clock.now_ns()
        self.cycle_start_ns = start
        self._run_tasks()
        st = self.stats
        st.cycles += 1
        st.last_busy_ns = clock.now_ns() - start
        if self._prev_start_ns is not None:
            st.last_period_ns = start - self._prev_start_ns
        self._prev_start_ns = start
        self.next_tick_ns = None
        self._board_end_ns = None
        if self.on_cycle is not None:
            self.on_cycle(self)

    def run(self, cycles: int | None = None, until_ns: int | None = None,
            should_stop: Callable[[], bool] | None = None) -> None:
        """Run until ``cycles`` cycles ran, the clock passed ``until_ns``, ``stop()`` or ``should_stop()``."""
        self._stop = False
        n = 0
        while not self._stop:
            if cycles is not None and n >= cycles:
                break
            if until_ns is not None and self.next_tick_ns is not None and self.next_tick_ns >= until_ns:
                break
            if should_stop is not None and should_stop():
                break
            self.run_cycle()
            n += 1
