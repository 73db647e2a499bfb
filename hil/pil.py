"""Processor in the loop over CAN, the host side (thesis sections 4.2.3 and 4.3.3).

The host runs the simulation: the motion (any scenario, or a telemetry CSV) through the sensor models (the board
``vimu simulate`` emulates: BMI160, BM1422, GPS), and sends every step's readings to the node as PIL frames
(``vimu.firmware_sim.sensors.pil``: the sensors' own registers), the step frame last. The node, in a PIL mode,
ignores its own sensors, runs its filter on the received readings and answers every cycle with its state in float32
(``PIL_Attitude``, ``PIL_State``, ``PIL_Filter``, ``PIL_Bias``). Beside it the host runs the reference in-process
(model in the loop): the firmware's own Node, offline, in float64, fed with exactly the frames the node received,
so node and reference differ by what the transport and the state frames' float32 leave, nothing else.

Pacing: ``lockstep`` (the node runs one cycle per step frame, with the frame's dt; the host sends the next steps as
the answers come, a few in flight: deterministic, as fast as host and bus allow) or ``realtime`` (the node keeps its
own 10 ms tick and uses the newest readings it has; the host sends on a 10 ms grid from the node's first cycle on
step 0; late inputs are counted). The result (``vimu.hil.pilresult.PilResult``) holds per step the angles and flags of
both, and the assert helpers a PIL test calls.

    with can.Bus(...) as bus:
        session = PilSession(bus, scenarios.make("sine"), "ekf-gps")
        result = session.run(30.0)
        print(result.deviation())          # node vs reference, deg: {"roll": {"max": ..., "rms": ...}, ...}
        result.assert_deviation()          # within what the session can promise (lockstep: float32)
"""
from __future__ import annotations

import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Callable, Iterable, Sequence

import can
import numpy as np

from vimu.firmware_sim import filters
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.errors import ConfigError, ProtocolError, ResponseTimeoutError
from vimu.firmware_sim.faults import MAX_DURATION_S, TARGETS, Fault, from_arguments
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scenarios import Scenario
from vimu.firmware_sim.sensors.bm1422 import UT_PER_LSB
from vimu.firmware_sim.sensors.bmi160 import ACCEL_LSB_PER_G, GYRO_LSB_PER_DPS, TEMP_LSB_PER_K, TEMP_ZERO_C, Bmi160Noise
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.firmware_sim.sensors.pil import GYRO_RANGE_CODES, MODES, SATURATED_LSB, state_bits
from vimu.firmware_sim.udp_filter import receive_only
from vimu.firmware_sim.units import RAD, wrap_deg
from vimu.hil.client import ConfigClient
from vimu.hil.pilresult import PilResult

PACINGS = {"lockstep": "pil-lockstep", "realtime": "pil-realtime"}
#: lockstep: steps sent ahead of the node's answers, topped up in bursts when half are answered (fewer hand-overs
#: between host and node). 8 steps are 40 input frames in flight; over udp_multicast each socket also receives its
#: own frames (python-can's multicast loops back), and 16 steps overflowed the default 208 KiB socket buffer now and
#: then (5-11 of 6,000 steps lost, measured); a small hardware FIFO may want fewer (``vimu pil --window``).
WINDOW = 8
#: no answer for this long: the node is not there (or not in PIL mode)
ANSWER_TIMEOUT_S = 2.0
GPS_STEP_HZ = 10.0
#: default tolerances (deg) of :meth:`PilSession.verdict` (``vimu pil --tolerance``): lockstep leaves the float32 of
#: the state frames (~1e-5 deg at 180 deg); real time the jitter of the node's own tick against the host's
TOLERANCE = {"lockstep": 1e-3, "realtime": 0.5}
#: a fault as a session takes it: a Fault, or what ``--fault`` takes (a spec such as ``gps-outage@30+10``, or a
#: TOML file of them)
FaultLike = Fault | str | os.PathLike[str]


class PilError(ProtocolError):
    """A PIL session that cannot go on: no node, no answers."""


class NoNodeError(PilError):
    """No node answered the session's first request on 0x0E5."""


# --- the host's sensors: a step's readings as the PIL frames -----------------------------------------------------
def _registers(values: np.ndarray, lsb_per_unit: float) -> list[int]:
    """Physical values to int16 registers; -32768 is reserved for 'no sample', so full scale goes as +-32767."""
    return [int(v) for v in np.clip(np.rint(np.asarray(values, dtype=float) * lsb_per_unit), -SATURATED_LSB,
                                    SATURATED_LSB)]


class HostSensors:
    """The readings of each step of a source as PIL frames: a scenario through the sensor models of the board
    ``vimu simulate --seed N`` emulates, or a recording's readings quantised to the registers."""

    def __init__(self, source: Scenario, config: Config, seed: int = 0, noise: Bmi160Noise | None = None,
                 board: SensorBoard | None = None) -> None:
        self.source = source
        self.frames = Frames(wheel_id=int(config.raw["WheelSpeedId"]))
        self.accel_range = int(config.value("accel-range"))
        self.gyro_range = int(config.value("gyro-range"))
        self.rate_hz = float(config.value("rate"))
        self.dt_ns = round(1e9 / self.rate_hz)
        self.board = board if board is not None else SensorBoard.default(np.random.default_rng(seed), noise)
        self.board.imu.configure(self.accel_range, self.gyro_range, float(config.value("accel-cutoff")),
                                 float(config.value("gyro-cutoff")), self.rate_hz)
        self.has_mag = (self.board.mag is not None) if not source.recorded else bool(getattr(source, "has_mag", 0))
        self.has_gps = (self.board.gps is not None) if not source.recorded else bool(getattr(source, "has_gps", 0))

    def step(self, k: int) -> tuple[list[can.Message], np.ndarray | None]:
        """The frames of step ``k`` (inputs, then the step frame) and the true Euler angles (deg) if known."""
        t = k * self.dt_ns * 1e-9
        f = self.frames
        low = k & 0xFF
        sc = self.source
        truth_deg = None
        wheels = None
        if sc.recorded:
            r = sc.readings(t)
            accel = _registers(r.accel_g, ACCEL_LSB_PER_G[self.accel_range])
            gyro = _registers(r.gyro_dps, GYRO_LSB_PER_DPS[self.gyro_range])
            temp_lsb = int(round((r.temp_c - TEMP_ZERO_C) * TEMP_LSB_PER_K))
            mag = None if r.mag_ut is None else _registers(r.mag_ut, 1.0 / UT_PER_LSB)
            gps = r.gps_vel
            e = sc.sample(t).euler
            if np.all(np.isfinite(e)):
                truth_deg = np.array([wrap_deg(e[0] * RAD), e[1] * RAD, wrap_deg(e[2] * RAD)])
        else:
            period = self.dt_ns * 1e-9
            if sc.bandwidth_hz is not None and sc.bandwidth_hz * period > 0.5:  # as the node's front end does
                n = min(32, int(math.ceil(2.0 * sc.bandwidth_hz * period)))
                truth = sc.sample_mean(t - period, t, n)
            else:
                truth = sc.sample(t)
            reading = self.board.imu.read(truth)
            accel = [max(int(v), -SATURATED_LSB) for v in reading.accel_lsb]
            gyro = [max(int(v), -SATURATED_LSB) for v in reading.gyro_lsb]
            temp_lsb = int(reading.temp_lsb)
            mag = None if self.board.mag is None else \
                [max(int(v), -SATURATED_LSB) for v in self.board.mag.read_lsb(truth)]
            gps = None if self.board.gps is None else self.board.gps.read(truth)
            if sc.wheels and self.board.wheels is not None:  # the ECU's wheel-speed frame, as it sends it
                wheels = self.board.wheels.read(truth)
            e = truth.euler
            truth_deg = np.array([wrap_deg(e[0] * RAD), e[1] * RAD, wrap_deg(e[2] * RAD)])
        out = [
            f.encode("PIL_Accel", {"PilAccelX": accel[0], "PilAccelY": accel[1], "PilAccelZ": accel[2],
                                   "PilAccelRange": self.accel_range, "PilAccelStep": low}),
            f.encode("PIL_Gyro", {"PilGyroX": gyro[0], "PilGyroY": gyro[1], "PilGyroZ": gyro[2],
                                  "PilGyroRange": GYRO_RANGE_CODES.index(self.gyro_range), "PilGyroStep": low}),
        ]
        if mag is not None:
            out.append(f.encode("PIL_Mag", {"PilMagX": mag[0], "PilMagY": mag[1], "PilMagZ": mag[2],
                                            "PilMagStep": low}))
        if gps is not None:
            out.append(f.encode("PIL_Gps", {"PilVelN": float(gps[0]), "PilVelE": float(gps[1]),
                                            "PilVelD": float(gps[2]), "PilGpsValid": 1, "PilGpsStep": low}))
        if wheels is not None:
            out.append(f.encode("ECU_WheelSpeed", {"WheelSpeedFront": wheels[0] * 3.6,
                                                   "WheelSpeedRear": wheels[1] * 3.6}))
        out.append(f.encode("PIL_Step", {"PilStep": k & 0xFFFF, "PilDt": self.dt_ns * 1e-9,
                                         "PilTemp": max(min(temp_lsb, 32767), -32768)}))
        return out, truth_deg


def _no_cost(task: str) -> int:
    """The reference's cost model: its tasks take no emulated time (the virtual clock, unlike the node's, is read
    by nothing that a lockstep step computes)."""
    return 0


# --- real time: the node's states to the steps -------------------------------------------------------------------
#: a real-time node state as it came: (step echo, roll, pitch, yaw, filter ms, PIL_State flags as FLAG_BITS)
RtState = tuple[int, float, float, float, float, int]


def realtime_states(states: list[RtState], n: int, node: np.ndarray, filter_ms: np.ndarray,
                    flags: np.ndarray | None = None, cycles: list[int] | None = None) -> tuple[int, int]:
    """Real time: the node's states in the order they came into the per-step arrays (the cycle that used a step
    first: a late cycle runs on the same readings, not this step's). Returns (steps answered, late cycles): a
    cycle of the run (before the last step was used) that found no new step; ``cycles`` gets the step each cycle
    of the run ran on. The 16-bit echo is unwrapped, so runs longer than 65,536 steps map right."""
    answered: set[int] = set()
    late = 0
    prev: int | None = None
    for echo, roll, pitch, yaw, ms, bits in states:
        k = echo if prev is None else prev + ((echo - prev + 0x8000) & 0xFFFF) - 0x8000
        tail = prev is not None and k == prev and prev >= n - 1
        if prev is not None and k == prev and not tail:
            late += 1
        prev = k
        if cycles is not None and 0 <= k < n and not tail:
            cycles.append(k)
        if 0 <= k < n and k not in answered:
            node[k] = (roll, pitch, yaw)
            filter_ms[k] = ms
            if flags is not None:
                flags[k] = bits
            answered.add(k)
    return len(answered), late


class NodeStalls:
    """The node's host stalls during a session (cycles late because its host held it: the stale readings held
    longer), from its SIM_HostStatus frames (10 Hz): where the count went up, the last stall's length (the
    earlier ones of the same 100 ms at the largest since the node started)."""

    def __init__(self) -> None:
        self.count: int | None = None
        self.seconds: list[float] = []

    def note(self, signals: dict[str, Any]) -> None:
        count = int(signals["HostStallCount"])
        if self.count is not None and count > self.count:
            last, most = float(signals["HostStallLast"]) * 1e-3, float(signals["HostStallMax"]) * 1e-3
            self.seconds += [last] + [max(last, most)] * (count - self.count - 1)
        self.count = count


@dataclass
class _RtRun:
    """A real-time run while it collects the node's answers: its grid's origin and phase lock, what came."""

    start: float
    phase: PhaseLock
    attitude: tuple[float, float] | None = None
    states: list[RtState] = field(default_factory=list)
    status: dict[str, int] = field(default_factory=dict)
    stalls: NodeStalls = field(default_factory=NodeStalls)


class PhaseLock:
    """Real-time pacing: where in the host's send period the node's answers arrive, and the shift of the host's
    grid that brings them to half a period after its sends (the node's tick in the middle between two sends).
    The arrival phase is averaged on the circle (a node ticking right at the sends scatters to both ends)."""

    def __init__(self, period_s: float, max_step_s: float = 0.5e-3, gain: float = 0.5) -> None:
        self.period = period_s
        self.max_step = max_step_s
        self.gain = gain
        self._angles: deque[complex] = deque(maxlen=20)

    def note(self, since_grid_start_s: float) -> None:
        """An answer of the node, ``since_grid_start_s`` after the host's grid origin."""
        self._angles.append(complex(math.cos(2 * math.pi * since_grid_start_s / self.period),
                                    math.sin(2 * math.pi * since_grid_start_s / self.period)))

    def error(self) -> float | None:
        """Seconds the answers come after half a period after the sends (-P/2 ... P/2); None with too few."""
        if len(self._angles) < 5:
            return None
        mean = sum(self._angles) / len(self._angles)
        after_send = (math.atan2(mean.imag, mean.real) / (2 * math.pi)) % 1.0 * self.period
        return after_send - self.period / 2

    def correction(self) -> float:
        """Seconds to add to the grid origin now (negative: send earlier); 0 until enough answers came."""
        err = self.error()
        if err is None:
            return 0.0
        self._angles.clear()
        return max(-self.max_step, min(self.max_step, self.gain * err))


# --- the session --------------------------------------------------------------------------------------------------
def fault_list(faults: FaultLike | Iterable[FaultLike]) -> list[Fault]:
    """Faults as a session takes them: Fault objects, or the strings ``--fault`` takes (parsed by its own parser:
    ``KIND@START[+DURATION][:TARGET][=VALUE]``, or a ``.toml`` file); one string or path is one fault (or file).
    A ConfigError (a ValueError) says in one line what is wrong."""
    try:
        items = [faults] if isinstance(faults, (str, os.PathLike, Fault)) else list(faults)
    except TypeError:
        raise ConfigError(f"faults {faults!r}: a list of faults, e.g. ['gps-outage@30+10']") from None
    out: list[Fault] = []
    for f in items:
        if isinstance(f, Fault):
            out.append(f)
        elif isinstance(f, (str, os.PathLike)):
            out.extend(from_arguments([os.fspath(f)]))
        else:
            raise ConfigError(f"fault {f!r}: a Fault or a spec such as 'gps-outage@30+10' (as --fault takes it)")
    return out


def tolerance_of(tolerance: float | None, pacing: str) -> float:
    """The deviation (deg) a session accepts: ``tolerance``, or the pacing's default (:data:`TOLERANCE`)."""
    if tolerance is None:
        return TOLERANCE[pacing]
    try:
        value = float(tolerance)
    except (TypeError, ValueError):
        value = math.nan
    if isinstance(tolerance, bool) or not 0 < value < math.inf:
        raise ValueError(f"tolerance {tolerance!r}: a positive number of degrees, e.g. 1e-3")
    return value


class PilSession:
    """One PIL run against the node on ``bus``: sets its filter and mode over 0x0E5, streams the source, collects
    the states, runs the reference beside it; leaves the node in normal mode when done (also on errors)."""

    def __init__(self, bus: can.BusABC, source: Scenario, filter_name: str | None, pacing: str = "lockstep",
                 seed: int = 0, noise: Bmi160Noise | None = None, board: SensorBoard | None = None,
                 timeout: float = ANSWER_TIMEOUT_S, window: int = WINDOW, max_rate: float | None = None,
                 mcu: str | None = None, faults: FaultLike | Sequence[FaultLike] = (),
                 tolerance: float | None = None) -> None:
        if filter_name is not None and filter_name not in filters.CODES:
            raise ValueError(f"unknown filter {filter_name!r}; known: {', '.join(filters.CODES)}")
        if pacing not in PACINGS:
            raise ValueError(f"pacing is lockstep or realtime, not {pacing!r}")
        #: the largest node-vs-model deviation (deg) :meth:`verdict` accepts (``vimu pil --tolerance``)
        self.tolerance = tolerance_of(tolerance, pacing)
        self.bus = bus
        self.source = source
        #: the filter the node runs (None: the one it has, read in :meth:`start`)
        self.filter_name = filter_name
        #: whether the node answered: it may have left its normal mode (stop() puts it back)
        self.touched = False
        #: after run(): whether the node confirmed its return to normal mode (None: it never answered)
        self.restored: bool | None = None
        #: the steps run() is to send (None before it knows)
        self.planned: int | None = None
        self.pacing = pacing
        self.seed = seed
        self.noise = noise
        self.board = board
        self.timeout = float(timeout)
        self.window = max(1, int(window))
        #: lockstep: at most this many steps per second (None: as fast as host and bus allow), for ECU code under
        #: test that reads the bus in the same busy process and must not fall behind
        self.max_rate = None if max_rate is None else float(max_rate)
        #: the processor the reference model emulates (its precision); None: the node's, from its Identify answer
        self.mcu = mcu
        #: the faults injected into the node (and the reference) over SIM_Fault, each at the step of its start
        self.faults = sorted(fault_list(faults), key=lambda f: f.start_s)
        #: the node's processor as its Identify answer names it
        self.node_mcu: str | None = None
        self.client = ConfigClient(bus, timeout=min(1.0, self.timeout))
        self.frames = Frames()
        self.config: Config | None = None
        self._tick_phase: float | None = None
        self._host_status_id = self.frames.frame_id("SIM_HostStatus")
        self._ids = {name: self.frames.frame_id(name) for name in ("PIL_Attitude", "PIL_State", "PIL_Filter",
                                                                    "PIL_Status")}

    # --- node set-up ------------------------------------------------------------------------------------------
    def start(self) -> Config:
        """Put the node in the PIL mode with the filter; its configuration (for the reference). PilError when no
        node answers."""
        c = self.client
        try:
            hw = c.identify()["HwRevision"]
            self.touched = True
            names = self.frames.message("IMU_Config").get_signal_by_name("HwRevision").choices
            self.node_mcu = str(names[hw]) if names and hw in names else None
            if self.mcu is None:
                self.mcu = self.node_mcu or "host"
            c.unlock()
            if self.filter_name is not None:
                c.set("filter", self.filter_name, unlock=False)
            c.set("mode", "normal", unlock=False)  # leave any earlier session: the filter starts afresh
            cfg = c.read_config()
            self.filter_name = filters.NAMES[int(cfg.raw["FilterType"])]
            if self.pacing == "realtime":  # the node's tick, from its frames in normal mode: lock before step 0
                self._tick_phase = self._measure_tick_phase(cfg)
            c.set("mode", PACINGS[self.pacing], unlock=False)
        except ResponseTimeoutError as exc:
            if not self.touched:
                raise NoNodeError(f"no node answers on 0x0E5 ({exc}); start one: vimu run") from None
            raise PilError(f"the node stopped answering on 0x0E5 ({exc})") from None
        cfg.raw["Mode"] = MODES[PACINGS[self.pacing]]
        self.config = cfg
        self.frames.set_base(int(cfg.raw["CanBaseId"]))  # the node's own frames (its SIM_HostStatus) where it sends
        self._host_status_id = self.frames.frame_id("SIM_HostStatus")
        return cfg

    def _measure_tick_phase(self, cfg: Config, frames: int = 10, limit_s: float = 0.5) -> float | None:
        """When the node's cycles end, as ``time.perf_counter() % period``: the arrival of its IMU_Accel frames
        (one per cycle, in normal mode) averaged on the circle; None when too few came (another rate, a busy bus)."""
        period = 1.0 / float(cfg.value("rate"))
        accel_id = int(cfg.raw["CanBaseId"])  # IMU_Accel is base+0
        lock = PhaseLock(period)
        end = time.monotonic() + limit_s
        seen = 0
        while seen < frames and time.monotonic() < end:
            msg = self.bus.recv(0.02)
            if msg is not None and msg.arbitration_id == accel_id and not msg.is_extended_id:
                lock.note(time.perf_counter())
                seen += 1
        err = lock.error()
        return None if err is None else (err + period / 2) % period

    def stop(self) -> bool:
        """Back to normal mode (best effort): whether the node confirmed it."""
        try:
            self.client.unlock()
            self.client.set("mode", "normal", unlock=False)
        except ProtocolError:
            return False
        return True

    def verdict(self, result: PilResult) -> str | None:
        """None when ``result`` is within :attr:`tolerance` (``vimu pil`` exits 0); else why not, in one line (it
        exits 1): the angle, its largest deviation, the tolerance."""
        if result.answered == 0:
            return f"the node answered none of the {result.sent} steps"
        dev = result.deviation()
        angle = max(dev, key=lambda k: dev[k]["max"] if math.isfinite(dev[k]["max"]) else math.inf)
        worst = dev[angle]["max"]
        if math.isfinite(worst) and worst <= self.tolerance:
            return None
        return (f"{angle} of the node deviates {worst:.3g} deg from the model's, beyond the tolerance of "
                f"{self.tolerance:g} deg ({self.filter_name}, {self.pacing}, {result.answered} of {result.sent} "
                f"steps answered)")

    def reference(self) -> Node:
        """The model in the loop: the firmware's Node offline, in lockstep, with the node's configuration and its
        processor's arithmetic (not its execution times: those are the node's figure, in PIL_Filter)."""
        assert self.config is not None
        ref = Node(VirtualClock(), transmit=False, noise=Bmi160Noise.none(), mcu=self.mcu or "host",
                   cost_model=_no_cost)
        ref.config = self.config.copy()
        ref.config.raw["Mode"] = MODES["pil-lockstep"]
        ref.apply_config()
        return ref

    # --- the run ------------------------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, steps: int | None = None,
            progress: Callable[[int], None] | None = None) -> PilResult:
        try:  # also when interrupted in start(): the node may have left its normal mode already
            cfg = self.start()
            host = HostSensors(self.source, cfg, self.seed, self.noise, self.board)
            n = steps if steps is not None else int(round((duration_s or self.source.duration or 60.0)
                                                          * host.rate_hz))
            end = getattr(self.source, "end", None)
            if end is not None:
                n = min(n, int(round(end * host.rate_hz)))
            self.planned = n
            if self.pacing == "lockstep":
                # udp_multicast: what the loop does not read (the node's other frames, the host's own inputs
                # looped back) dropped in the kernel, not unpacked here
                filtered = receive_only(self.bus, self._ids.values())
                try:
                    return self._lockstep(host, n, progress)
                finally:
                    if filtered:
                        receive_only(self.bus, None)
            return self._realtime(host, n, progress)
        finally:
            self.restored = self.stop() if self.touched else None

    def _fault_frames(self, t: float) -> list[can.Message]:
        """The SIM_Fault frames of the faults that start by ``t`` (sent before the step's inputs, so that the node and
        the reference apply each from the same step on)."""
        out = []
        while self.faults and self.faults[0].start_s <= t + 1e-9:
            f = self.faults.pop(0)
            out.append(self.frames.encode("SIM_Fault", {
                "FaultKind": f.code, "FaultTarget": TARGETS[f.target], "FaultAction": 0,
                "FaultDuration": min(f.duration_s, MAX_DURATION_S), "FaultValue": math.nan if f.value is None
                else f.value}, clamp=False))
        return out

    def _backup(self) -> str:
        """The filter the node's EKF falls back to (``ekf-backup``); "" for a filter without one."""
        if self.config is None or not str(self.filter_name).startswith("ekf"):
            return ""
        return "ahrs" if int(self.config.value("ekf-backup")) == 1 else "cf"

    def _arrays(self, n: int) -> dict[str, np.ndarray]:
        return {"t": np.arange(n) * 0.0, "node": np.full((n, 3), np.nan), "ref": np.full((n, 3), np.nan),
                "truth": np.full((n, 3), np.nan), "filter_ms": np.full(n, np.nan), "flags": np.zeros(n, np.uint8),
                "ref_flags": np.zeros(n, np.uint8)}

    def _drain(self) -> None:
        for _ in range(100_000):
            if self.bus.recv(0.0) is None:
                return

    def _lockstep(self, host: HostSensors, n: int, progress: Callable[[int], None] | None) -> PilResult:
        a = self._arrays(n)
        ref = self.reference()
        pending: deque[int] = deque()
        answered = 0
        attitude: tuple[float, float] | None = None
        status: dict[str, int] = {}
        self._drain()
        k_next = 0
        t0 = time.perf_counter()
        last_answer = time.monotonic()
        while answered < n:
            refill = len(pending) <= self.window // 2  # in bursts: fewer hand-overs between host and node
            wait = 0.05
            while refill and k_next < n and len(pending) < self.window:  # keep a few steps in flight
                if self.max_rate is not None:
                    due = t0 + k_next / self.max_rate - time.perf_counter()
                    if due > 0:
                        wait = min(wait, due)
                        break
                frames, truth = host.step(k_next)
                frames = self._fault_frames(k_next / host.rate_hz) + frames
                for m in frames:
                    self.bus.send(m)
                for m in frames:  # the reference gets exactly what the node gets
                    ref.receive(m, 0)
                a["t"][k_next] = ref.pil_time_ns * 1e-9
                a["ref"][k_next] = (ref.attitude.roll, ref.attitude.pitch, ref.attitude.yaw)
                a["ref_flags"][k_next] = ref.pil_flags()
                if truth is not None:
                    a["truth"][k_next] = truth
                pending.append(k_next)
                k_next += 1
            if not pending:
                last_answer = time.monotonic()  # nothing in flight (held back by max_rate): nothing to answer
            msg = self.bus.recv(wait)
            if time.monotonic() - last_answer > self.timeout:  # other traffic may go on: time, not silence
                waiting = f"step {pending[0]}" if pending else "the last steps"
                raise PilError(f"the node did not answer {waiting} within {self.timeout:g} s (is it in PIL mode? a "
                               f"node on this bus? {answered} of {n} steps answered)")
            if not pending and k_next >= n:
                break  # every step answered or given up as lost
            if msg is None:
                continue
            fid = msg.arbitration_id
            if fid == self._ids["PIL_Attitude"]:
                d = self.frames.decode(msg, decode_choices=False)
                if d is not None:
                    attitude = (float(d.signals["PilRoll"]), float(d.signals["PilPitch"]))
            elif fid == self._ids["PIL_State"]:
                d = self.frames.decode(msg, decode_choices=False)
                if d is None or attitude is None:
                    continue
                echo = int(d.signals["PilStepEcho"])
                ahead = (echo - pending[0]) & 0xFFFF if pending else 0xFFFF
                if ahead >= len(pending):
                    continue  # not a step in flight: an old or repeated answer
                for _ in range(ahead):
                    pending.popleft()  # steps the node never answered (their frames were lost)
                k = pending.popleft()
                a["node"][k] = (attitude[0], attitude[1], float(d.signals["PilYaw"]))
                a["flags"][k] = state_bits(d.signals)
                answered += 1
                last_answer = time.monotonic()
                if progress is not None:
                    progress(1)
                if k == n - 1:
                    break
            elif fid == self._ids["PIL_Filter"]:
                d = self.frames.decode(msg, decode_choices=False)
                if d is not None:
                    k = int(d.signals["PilFilterStep"])
                    if k < n:
                        a["filter_ms"][k] = float(d.signals["PilFilterTime"])
            elif fid == self._ids["PIL_Status"]:
                d = self.frames.decode(msg, decode_choices=False)
                if d is not None:
                    status = {k: int(v) for k, v in d.signals.items()}
        elapsed = time.perf_counter() - t0
        status = self._final_status(status, a["filter_ms"])
        lost = n - int(np.sum(np.all(np.isfinite(a["node"]), axis=1)))
        assert self.filter_name is not None  # start() read the node's
        return PilResult(self.filter_name, self.pacing, a["t"], a["node"], a["ref"], a["truth"], a["filter_ms"],
                         n, n - lost, lost, status.get("PilInputsLate", 0), status, n / elapsed if elapsed else 0.0,
                         flags=a["flags"], ref_flags=a["ref_flags"], backup=self._backup())

    def _final_status(self, status: dict[str, int], filter_ms: np.ndarray | None = None) -> dict[str, int]:
        """The node's PIL counters: wait for its next PIL_Status (10 Hz) after the run (and take the last steps'
        PIL_Filter frames that come before it)."""
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            d = self.frames.decode(msg, decode_choices=False) if msg.arbitration_id in self._ids.values() else None
            if d is None:
                continue
            if d.name == "PIL_Status":
                return {k: int(v) for k, v in d.signals.items()}
            if d.name == "PIL_Filter" and filter_ms is not None and int(d.signals["PilFilterStep"]) < len(filter_ms):
                filter_ms[int(d.signals["PilFilterStep"])] = float(d.signals["PilFilterTime"])
        return status

    def _realtime(self, host: HostSensors, n: int, progress: Callable[[int], None] | None) -> PilResult:
        """The host sends on its own 10 ms grid; the node runs on its tick and echoes the step it used. Each node
        state is compared with the reference at the step it echoes. Both start on step 0: it goes again until the
        node has run on it, and the grid starts from that cycle.

        The two grids have the same period but any phase: a step sent just before the node's tick is late whenever
        either side jitters. The host locks its phase to the node's: it measures when the node's answers come after
        its sends and moves its grid (at most 0.5 ms per 10 steps) until they come half a period after, the
        largest margin both ways; this also follows a board whose crystal runs off the host's clock."""
        a = self._arrays(n)
        ref = self.reference()
        self._drain()
        period = host.dt_ns * 1e-9
        t0 = time.perf_counter()
        if self._tick_phase is not None:  # the first send half a period before a tick of the node
            t0 += (self._tick_phase - period / 2 - t0) % period
        run = _RtRun(t0, PhaseLock(period))
        first: list[can.Message] = []
        for k in range(n):
            frames, truth = host.step(k)
            first = first or frames
            frames = self._fault_frames(k / host.rate_hz) + frames  # the node's own clock then starts them
            if k == 1:
                self._first_cycle(run, first, period)
            elif k % 10 == 0:
                run.start += run.phase.correction()
            self._collect(run, run.start + k * period)  # the node's answers while waiting for the send time
            for m in frames:
                self.bus.send(m)
            for m in frames:
                ref.receive(m, 0)
            a["t"][k] = ref.pil_time_ns * 1e-9
            a["ref"][k] = (ref.attitude.roll, ref.attitude.pitch, ref.attitude.yaw)
            a["ref_flags"][k] = ref.pil_flags()
            if truth is not None:
                a["truth"][k] = truth
            if progress is not None:
                progress(1)
        elapsed = time.perf_counter() - run.start + period  # n sends, one period each (the answers' tail aside)
        self._collect(run, time.perf_counter() + 0.1)
        run.status.update(self._final_status(run.status, None))
        cycles: list[int] = []
        answered, late = realtime_states(run.states, n, a["node"], a["filter_ms"], a["flags"], cycles)
        # late inputs from the run's own cycles: the node's PilInputsLate also counts its cycles after the last step
        assert self.filter_name is not None  # start() read the node's
        return PilResult(self.filter_name, self.pacing, a["t"], a["node"], a["ref"], a["truth"], a["filter_ms"],
                         n, answered, n - answered, late, run.status, n / elapsed if elapsed else 0.0,
                         flags=a["flags"], ref_flags=a["ref_flags"], cycle_steps=np.array(cycles, dtype=np.int64),
                         node_stalls_s=np.array(run.stalls.seconds), backup=self._backup())

    def _collect(self, run: _RtRun, until: float, then: Callable[[], bool] | None = None) -> None:
        """Real time: the node's answers until ``until`` (``time.perf_counter()``), at least those already there;
        sooner when ``then()`` says so."""
        attitude_id = self._ids["PIL_Attitude"]
        while True:
            left = until - time.perf_counter()
            msg = self.bus.recv(max(0.0, min(left, 0.002))) if left > 0 else self.bus.recv(0.0)
            if msg is not None:
                if msg.arbitration_id == attitude_id:
                    run.phase.note(time.perf_counter() - run.start)
                run.attitude = self._rt_frame(msg, run.attitude, run.states, run.status, run.stalls)
                if then is not None and then():
                    return
            if left <= 0 and msg is None:
                return

    def _first_cycle(self, run: _RtRun, step0: list[can.Message], period: float) -> None:
        """Real time: step 0 again each period until the node has run a cycle on it, so that node and model start
        on the same readings (a filter started on another step's differs for good: an AHRS's yaw); the host's grid
        then starts from that cycle, step 1 half a period after it. PilError when it never comes."""
        end = time.monotonic() + self.timeout

        def ran() -> bool:
            return any(s[0] == 0 for s in run.states)

        self._collect(run, run.start + period, ran)
        while not ran():
            if time.monotonic() > end:
                raise PilError(f"the node did not run step 0 within {self.timeout:g} s (is it in PIL mode? a node on "
                               f"this bus?)")
            for m in step0:
                self.bus.send(m)
            self._collect(run, time.perf_counter() + period, ran)
        run.start = time.perf_counter() - period / 2
        run.phase = PhaseLock(period)

    def _rt_frame(self, msg: can.Message, attitude: tuple[float, float] | None, states: list[RtState],
                  status: dict[str, int], stalls: NodeStalls) -> tuple[float, float] | None:
        fid = msg.arbitration_id
        if fid == self._host_status_id:
            d = self.frames.decode(msg, decode_choices=False)
            if d is not None:
                stalls.note(d.signals)
            return attitude
        if fid == self._ids["PIL_Attitude"]:
            d = self.frames.decode(msg, decode_choices=False)
            return None if d is None else (float(d.signals["PilRoll"]), float(d.signals["PilPitch"]))
        if fid == self._ids["PIL_State"] and attitude is not None:
            d = self.frames.decode(msg, decode_choices=False)
            if d is not None:
                states.append((int(d.signals["PilStepEcho"]), attitude[0], attitude[1], float(d.signals["PilYaw"]),
                               math.nan, state_bits(d.signals)))
        elif fid == self._ids["PIL_Filter"] and states:
            d = self.frames.decode(msg, decode_choices=False)
            if d is not None and int(d.signals["PilFilterStep"]) == states[-1][0]:
                s = states[-1]
                states[-1] = (s[0], s[1], s[2], s[3], float(d.signals["PilFilterTime"]), s[5])
        elif fid == self._ids["PIL_Status"]:
            d = self.frames.decode(msg, decode_choices=False)
            if d is not None:
                status.update({k: int(v) for k, v in d.signals.items()})
        return attitude

