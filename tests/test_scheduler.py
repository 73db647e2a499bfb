"""The cooperative three-task loop: budget, overruns, stretched cycles, absolute deadlines."""
from __future__ import annotations

import statistics
from collections.abc import Callable

import can
import pytest

from vimu.firmware_sim import params
from vimu.firmware_sim.clock import RealClock, VirtualClock
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scheduler import Scheduler
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from nodeutil import FRAMES

MS = 1_000_000


def _recording(clock: VirtualClock, costs: Callable[[int, str], int]) -> tuple[Scheduler, list[int]]:
    starts: list[int] = []
    state = {"cycle": 0}

    def read() -> None:
        starts.append(clock.now_ns())

    def noop() -> None:
        pass

    def cost(task: str) -> int:
        return costs(state["cycle"], task)

    sched = Scheduler(clock, 10 * MS, [("read", read), ("filter", noop), ("transmit", noop)], cost_model=cost)

    def next_cycle(_: Scheduler) -> None:
        state["cycle"] += 1

    sched.on_cycle = next_cycle
    return sched, starts


def test_within_budget_ticks_on_absolute_deadlines() -> None:
    clock = VirtualClock()
    sched, starts = _recording(clock, lambda c, t: 3 * MS if t == "filter" else 1 * MS)
    sched.run(cycles=50)
    assert [b - a for a, b in zip(starts, starts[1:])] == [10 * MS] * 49
    assert sched.stats.overruns == 0
    assert sched.stats.last_task_ns == {"read": 1 * MS, "filter": 3 * MS, "transmit": 1 * MS}
    assert sched.stats.last_busy_ns == 5 * MS


def test_persistent_overrun_stretches_every_cycle() -> None:
    """The thesis' EKF+GPS on the dsPIC: 35 ms of work per cycle -> one cycle every 35 ms (28.6 Hz)."""
    clock = VirtualClock()
    sched, starts = _recording(clock, lambda c, t: 33 * MS if t == "filter" else 1 * MS)
    sched.run(cycles=20)
    assert [b - a for a, b in zip(starts, starts[1:])] == [35 * MS] * 19
    assert sched.stats.overruns == 20
    assert sched.stats.max_period_ns == 35 * MS


def test_single_overrun_starts_late_without_a_catch_up_burst() -> None:
    clock = VirtualClock()
    sched, starts = _recording(clock, lambda c, t: 14 * MS if (c == 3 and t == "filter") else 0)
    sched.run(cycles=8)
    # cycle 3 starts at 30 ms and ends at 44 ms: the 40 ms tick is pending, so cycle 4 starts at once at 44 ms;
    # the timer grid is kept, cycle 5 serves the 50 ms tick
    assert starts == [0, 10 * MS, 20 * MS, 30 * MS, 44 * MS, 50 * MS, 60 * MS, 70 * MS]
    assert sched.stats.overruns == 1
    assert sched.stats.max_period_ns == 14 * MS


def test_a_long_overrun_drops_the_missed_ticks() -> None:
    """No burst: the three ticks that passed during a 43 ms cycle leave one pending flag, not three."""
    clock = VirtualClock()
    sched, starts = _recording(clock, lambda c, t: 43 * MS if (c == 2 and t == "filter") else 0)
    sched.run(cycles=6)
    assert starts == [0, 10 * MS, 20 * MS, 63 * MS, 70 * MS, 80 * MS]
    assert sched.stats.overruns == 1
    assert sched.stats.last_lateness_ns == 0


def test_ending_exactly_on_the_budget_is_not_an_overrun() -> None:
    clock = VirtualClock()
    sched, starts = _recording(clock, lambda c, t: 10 * MS if t == "transmit" else 0)
    sched.run(cycles=5)
    assert sched.stats.overruns == 0
    assert [b - a for a, b in zip(starts, starts[1:])] == [10 * MS] * 4


def test_node_reports_stretched_cycles_in_its_status_and_frames_slow_down() -> None:
    sent: list[can.Message] = []
    clock = VirtualClock()
    node = Node(clock, sink=sent.append, noise=Bmi160Noise.none(),
                cost_model=lambda task: 34 * MS if task == "filter" else 0)
    node.run(cycles=30)
    # the frames come out once per stretched cycle
    assert sum(1 for m in sent if m.arbitration_id == 0x100) == 30
    status = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x103]
    tasks = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x104]
    assert status[-1]["CycleTimeLast"] == pytest.approx(34.0, abs=0.02)
    assert status[-1]["CycleTimeMax"] == pytest.approx(34.0, abs=0.02)
    assert status[-1]["OverrunCount"] >= 25
    assert tasks[-1]["TaskFilterTime"] == pytest.approx(34.0, abs=0.02)
    # status stays at about 10 Hz in time: 30 cycles x 34 ms = 1.02 s
    assert 9 <= len(status) <= 12


def test_rate_parameter_sets_the_tick() -> None:
    clock = VirtualClock()
    node = Node(clock, noise=Bmi160Noise.none())
    node.config.set("rate", 50)
    node.apply_config()
    node.run(cycles=11)
    assert clock.now_ns() == 10 * 20 * MS + node.scheduler.stats.last_busy_ns


def test_real_time_median_period_is_10_ms() -> None:
    """Behaviour, not speed: on a shared host the median period must still be the 10 ms tick."""
    with can.Bus(interface="virtual", channel="sched-rt", receive_own_messages=False) as port, \
            can.Bus(interface="virtual", channel="sched-rt") as listener:
        node = Node(RealClock(), port=port, noise=Bmi160Noise.none())
        node.run(duration_s=1.5)
        stamps = []
        while (m := listener.recv(0)) is not None:
            if m.arbitration_id == 0x100:
                stamps.append(m.timestamp)
    periods = [b - a for a, b in zip(stamps, stamps[1:])]
    assert len(periods) > 100
    assert statistics.median(periods) == pytest.approx(0.010, abs=0.0005)
    assert statistics.median(node.scheduler.stats.periods_ns) == pytest.approx(10 * MS, abs=0.5 * MS)


# --- host stalls are not firmware overruns ---------------------------------------------------------------------
class StallingClock(VirtualClock):
    """Virtual time in which the host can stall: ``stall_ns`` passes on the clock but is no work of the firmware
    (as a preempted process or a late wake-up on the real clock). ``oversleep_ns`` is added to every sleep."""

    def __init__(self) -> None:
        super().__init__()
        self._host_ns = 0
        self.oversleep_ns = 0

    def stall(self, ns: int) -> None:
        self._t += ns
        self._host_ns += ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        before = self._t
        super().sleep_until_ns(deadline_ns)
        if self._t > before and self.oversleep_ns:
            self.stall(self.oversleep_ns)

    def work_ns(self) -> int:
        return self._t - self._host_ns


def test_a_host_stall_is_counted_apart_from_the_firmware_overruns() -> None:
    clock = StallingClock()
    stalls = {5: 30 * MS, 9: 12 * MS}  # the host preempts the filter task of cycles 5 and 9

    def costs(cycle: int, task: str) -> int:
        if task == "filter" and cycle in stalls:
            clock.stall(stalls[cycle])
        if task == "filter" and cycle == 15:
            return 14 * MS  # the firmware itself overruns once
        return 1 * MS

    sched, starts = _recording(clock, costs)
    sched.run(cycles=30)
    st = sched.stats
    assert st.overruns == 1 and st.host_stalls == 2
    assert st.last_host_stall_ns == 12 * MS and st.max_host_stall_ns == 30 * MS
    # the loop's semantics are the same either way: the stalled cycle stretches and the next starts at once
    assert starts[6] - starts[5] == 33 * MS
    assert max(b - a for a, b in zip(starts, starts[1:])) == 33 * MS


def test_a_late_wake_up_is_the_host_and_a_firmware_overrun_stays_one() -> None:
    clock = StallingClock()
    clock.oversleep_ns = 9 * MS  # every sleep wakes 9 ms late: with 3 ms of work each cycle ends at +12 ms
    sched, _ = _recording(clock, lambda c, t: 1 * MS)
    sched.run(cycles=20)
    assert sched.stats.overruns == 0 and sched.stats.host_stalls >= 9
    assert sched.stats.max_lateness_ns >= 9 * MS
    clock2 = StallingClock()
    clock2.oversleep_ns = 2 * MS  # late too, but 12 ms of work of its own overruns regardless of the host
    sched2, _ = _recording(clock2, lambda c, t: 10 * MS if t == "filter" else 1 * MS)
    sched2.run(cycles=20)
    assert sched2.stats.host_stalls == 0 and sched2.stats.overruns == 20
    clock3 = StallingClock()
    clock3.oversleep_ns = 2 * MS  # 9 ms of work fits the budget: only the late wake-up makes it overrun
    sched3, _ = _recording(clock3, lambda c, t: 7 * MS if t == "filter" else 1 * MS)
    sched3.run(cycles=20)
    assert sched3.stats.overruns == 0 and sched3.stats.host_stalls >= 5


def test_real_clock_work_is_cpu_time_not_wall_time() -> None:
    import time

    clock = RealClock(spin_ns=0)
    w0, t0 = clock.work_ns(), clock.now_ns()
    time.sleep(0.05)  # the thread waits: the host's time, not work
    assert clock.now_ns() - t0 >= 45 * MS and clock.work_ns() - w0 < 20 * MS
    w1 = clock.work_ns()
    clock.consume_ns(20 * MS)  # emulated execution time is work, even when the clock waits it out
    assert 19 * MS <= clock.work_ns() - w1 <= 21 * MS


def test_the_status_frames_carry_both_counters() -> None:
    clock = StallingClock()
    calls = {"n": 0}
    node = Node(clock, noise=Bmi160Noise.none(), sink=(sent := []).append)
    read = node.read_sensors

    def stalled_read() -> None:
        calls["n"] += 1
        if calls["n"] == 3:
            clock.stall(25 * MS)
        read()

    node.scheduler.tasks[0] = ("read", stalled_read)
    node.run(cycles=40)
    status = [FRAMES.decode(m) for m in sent if m.arbitration_id == 0x103]
    host = [FRAMES.decode(m) for m in sent if m.arbitration_id == 0x107]
    assert status and host
    assert status[-1].signals["OverrunCount"] == 0
    assert host[-1].signals["HostStallCount"] == 1
    assert host[-1].signals["HostStallMax"] == pytest.approx(25.0, abs=0.5)


# --- host load never moves the firmware's OverrunCount (issue 20, section 7) -----------------------------------
def test_stalls_in_a_row_are_the_hosts_and_so_is_the_lateness_the_next_cycles_inherit() -> None:
    """6 ms of work a cycle, and the host stalls 8 ms in each of five cycles in a row: every cycle after the first
    starts late (at the end of the stalled one) and overruns; the board itself, 6 ms from its tick, never would."""
    clock = StallingClock()

    def costs(cycle: int, task: str) -> int:
        if task == "filter" and 5 <= cycle < 10:
            clock.stall(8 * MS)
        return 2 * MS

    sched, starts = _recording(clock, costs)
    sched.run(cycles=40)
    st = sched.stats
    assert st.overruns == 0
    assert st.host_stalls >= 5
    assert starts[7] - starts[6] == 14 * MS  # the loop as before: each stalled cycle starts the next at once, late
    assert st.max_host_stall_ns <= 16 * MS  # the host made a cycle end at most 2 stalls late (8 + 8 inherited)


def test_a_clock_stall_fault_over_several_cycles_moves_the_host_counters_only() -> None:
    """The node's clock-stall fault (the host not running the firmware for 7 ms in each cycle for 0.3 s) on a node
    whose tasks take 5 ms (an MCU cost model): IMU_Status.OverrunCount stays 0, SIM_HostStatus counts it all."""
    from vimu.firmware_sim.faults import Fault, FaultPlan

    clock = VirtualClock()
    node = Node(clock, noise=Bmi160Noise.none(), sink=(sent := []).append,
                cost_model=lambda task: 4 * MS if task == "filter" else MS // 2,
                faults=FaultPlan([Fault("clock-stall", 1.0, 0.3, value=7.0)]))
    node.run(duration_s=3.0)
    st = node.scheduler.stats
    status = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x103]
    host = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x107]
    assert st.overruns == 0 and status[-1]["OverrunCount"] == 0
    assert st.host_stalls >= 10 and host[-1]["HostStallCount"] == st.host_stalls


def test_a_firmware_that_overruns_every_cycle_keeps_its_overruns_under_host_stalls() -> None:
    """The dsPIC's EKF with GPS (about 35 ms a cycle) overruns every cycle on its own: host stalls on top of it
    change nothing in OverrunCount's count, and none of those cycles is the host's."""
    from vimu.firmware_sim.faults import Fault, FaultPlan

    def run(faults: list[Fault]) -> Node:
        node = Node(VirtualClock(), noise=Bmi160Noise.none(), mcu="dspic33ep", faults=FaultPlan(faults))
        node.config.update_raw({"filter": params.get("filter").parse("ekf-gps")})
        node.apply_config()
        node.run(cycles=90)
        return node

    calm, stalled = run([]).scheduler.stats, run([Fault("clock-stall", 1.0, 0.5, value=7.0)]).scheduler.stats
    assert calm.overruns >= 85 and stalled.overruns == calm.overruns and stalled.host_stalls == 0


def test_a_firmware_overrun_after_a_host_stall_is_still_the_firmwares() -> None:
    clock = StallingClock()

    def costs(cycle: int, task: str) -> int:
        if task == "filter" and cycle == 4:
            clock.stall(9 * MS)  # a host stall; the next cycle starts late
        if task == "filter" and cycle == 5:
            return 12 * MS  # and overruns by itself, late or not
        return 1 * MS

    sched, _ = _recording(clock, costs)
    sched.run(cycles=20)
    assert sched.stats.overruns == 1 and sched.stats.host_stalls == 1


def test_a_reset_clears_the_host_stall_count_with_its_maximum_and_the_overruns() -> None:
    """``vimu config reset`` is a reboot: HostStallCount, HostStallMax and OverrunCount all start again from 0 (the
    count used to stay at its value while the maximum went back to 0)."""
    from vimu.firmware_sim.frames import CONFIG_ID
    from vimu.firmware_sim.protocol import COMMANDS, filler_values

    clock = StallingClock()
    costs = {"n": 0}

    def cost(task: str) -> int:
        if task == "filter":
            costs["n"] += 1
            if costs["n"] in (3, 8):
                clock.stall(25 * MS)  # two host stalls
            if costs["n"] == 12:
                return 14 * MS  # and one overrun of the firmware's own
        return 0

    node = Node(clock, noise=Bmi160Noise.none(), sink=(sent := []).append, cost_model=cost)
    node.run(cycles=30)
    host = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x107]
    status = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x103]
    assert host[-1]["HostStallCount"] == 2 and host[-1]["HostStallMax"] == pytest.approx(25.0, abs=0.5)
    assert status[-1]["OverrunCount"] == 1
    code = COMMANDS["Reset"]
    data = FRAMES.message("IMU_Config").encode({"Command": code, "Response": 0, "Write": 0, "ErrorCode": 0,
                                                **filler_values(code)}, scaling=False)
    node.inject(can.Message(arbitration_id=CONFIG_ID, data=data, is_extended_id=False))
    sent.clear()
    node.run(cycles=25)
    assert node.boots == 2
    host = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x107]
    status = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x103]
    assert (host[-1]["HostStallCount"], host[-1]["HostStallMax"], host[-1]["HostStallLast"]) == (0, 0.0, 0.0)
    assert status[-1]["OverrunCount"] == 0 and status[-1]["CycleTimeMax"] < 10.5


# --- what waiting costs: the real clock's spin and the timer slack (issue 20, section 7) -----------------------
def test_auto_spin_stays_within_its_cpu_budget_on_a_host_whose_sleeps_overshoot(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A host whose sleeps all wake 1 ms late: spinning a ms before every tick cost 10 % of a core (and nodes on
    one core starved each other); auto learns the overshoot but spins at most 50 us (0.5 % of a 10 ms cycle)."""
    import time as _time

    import vimu.firmware_sim.clock as clock_module

    real_sleep = _time.sleep
    monkeypatch.setattr(clock_module.time, "sleep", lambda s: real_sleep(s + 0.001))
    clock = RealClock()
    t = clock.now_ns()
    for _ in range(2 * RealClock.AUTO_EVERY):
        t += 2 * MS
        clock.sleep_until_ns(t)
    assert 0 <= clock.spin_ns <= 50_000


@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="PR_SET_TIMERSLACK is Linux's")
def test_the_thread_that_sleeps_to_the_tick_has_its_timer_slack_shrunk() -> None:
    """The kernel may delay a sleeping thread's wake-up by its timer slack (50 us by default): the node's thread sleeps
    with 1 ns, so that a sleep alone wakes close to the tick (no spin needed to be precise)."""
    import ctypes
    import threading

    got: list[int] = []

    def sleeper() -> None:
        clock = RealClock(spin_ns=0)
        clock.sleep_until_ns(clock.now_ns() + MS)
        got.append(ctypes.CDLL(None).prctl(30, 0, 0, 0, 0))  # PR_GET_TIMERSLACK

    th = threading.Thread(target=sleeper)
    th.start()
    th.join()
    assert got == [1]
