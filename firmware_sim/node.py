"""The board: sensors -> filter -> CAN, driven by the scheduler.

One firmware code path whether the node runs on a bus (``port`` is a python-can ``BusABC``), in virtual time
(``VirtualClock``), or offline (no port: frames are still encoded, and handed to ``sink`` if one is given).

The three tasks of each cycle (thesis section 3.6):

1. ``read_sensors``: the cycle's readings from the node's :class:`~vimu.firmware_sim.sensors.source.ReadingSource`
   (the chips on the scenario's or the rig's motion, a recording, the PIL host's frames, the sensor board's), the
   faults applied at that seam, the checks (:mod:`~vimu.firmware_sim.checks`), then the compensation
   (:mod:`~vimu.firmware_sim.compensation`: eqs. 3.14-3.15, the zero offsets, the hard iron, lag-comp).
2. ``run_filter``: one step of the selected filter with the measured time since the previous sample. The BMI160's
   low-pass makes the IMU readings lag the motion by its group delay (about 9 ms at 20.8 Hz); with ``lag-comp`` on
   the filter's output is advanced by the delay with the Euler rates of eq. 2.2 (:func:`lag_compensated`).
3. ``transmit``: serve the 0x0E5 requests that arrived (the CAN RX FIFO), then send the data frames
   (:mod:`~vimu.firmware_sim.outputs`), the PIL state (:mod:`~vimu.firmware_sim.pil_steps`) and the status frames at
   10 Hz (:mod:`~vimu.firmware_sim.status`).

The role (:mod:`~vimu.firmware_sim.roles`) and the mode are compositions chosen when built: which source, which
frames, whether 0x0E5 is served; entering or leaving a PIL mode swaps the source.
"""
from __future__ import annotations

import logging
import math
from typing import Any
from collections.abc import Callable

import can
import numpy as np

from vimu.firmware_sim.checks import STUCK_S, InputChecks
from vimu.firmware_sim.clock import Clock
from vimu.firmware_sim.compensation import ZERO_SAMPLES, Compensation
from vimu.firmware_sim.controller import PIN_ID, RX_ERROR, RX_FIFO_DEPTH, CanController
from vimu.firmware_sim.faults import FaultPlan, apply_frame
from vimu.firmware_sim.filters.base import Attitude, ImuSample
from vimu.firmware_sim.frames import CONFIG_ID, FAULT_NAME, PIL_INPUT_NAMES, Frames
from vimu.firmware_sim.mcu import CycleInputs, Mcu, TaskCosts
from vimu.firmware_sim.mcu import get as get_mcu
from vimu.firmware_sim.nvconfig import StoredConfig
from vimu.firmware_sim.outputs import DataFrames
from vimu.firmware_sim.pil_steps import PilSteps, corrections
from vimu.firmware_sim.protocol import ConfigServer
from vimu.firmware_sim.roles import role as role_named
from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios import Scenario
from vimu.firmware_sim.scenarios.rig import RigMotion
from vimu.firmware_sim.scenarios.static import Static
from vimu.firmware_sim.scheduler import CostModel, Scheduler
from vimu.firmware_sim.settings import FILTER_BUILT_FROM, BoardSettings
from vimu.firmware_sim.sensors.bmi160 import Bmi160, Bmi160Noise
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.firmware_sim.sensors.bus_inputs import BusInputs
from vimu.firmware_sim.sensors.gps import BusGps
from vimu.firmware_sim.sensors.pil import LOCKSTEP, MODES, NORMAL, PilInputs
from vimu.firmware_sim.sensors.remote import RemoteImu
from vimu.firmware_sim.sensors.source import PilSource, ReadingSource, Request, source_for
from vimu.firmware_sim.sensors.wheel import WheelInput
from vimu.firmware_sim.status import StatusFrames
from vimu.firmware_sim.store import NvStore
from vimu.firmware_sim.units import DEG, RAD, wrap_deg

__all__ = ["Node", "lag_compensated", "RX_FIFO_DEPTH", "STUCK_S", "ZERO_SAMPLES", "PIN_ID", "FILTER_BUILT_FROM"]
log = logging.getLogger("vimu.node")


def lag_compensated(att: Attitude, gyro_dps: np.ndarray, delay_s: float) -> Attitude:
    """The attitude ``delay_s`` later: the BMI160's low-pass makes the readings (and so the filter) lag the motion
    by its group delay; extrapolate with the Euler rates of eq. 2.2, Theta + delay M(Theta) omega."""
    phi, theta = att.roll * DEG, att.pitch * DEG
    gx, gy, gz = gyro_dps.tolist()
    p, q, r = gx * DEG, gy * DEG, gz * DEG
    sf, cf, ct = math.sin(phi), math.cos(phi), math.cos(theta)
    a = q * sf + r * cf
    return Attitude(wrap_deg(att.roll + delay_s * (p + a * math.tan(theta)) * RAD),
                    att.pitch + delay_s * (q * cf - r * sf) * RAD,
                    wrap_deg(att.yaw + delay_s * a / ct * RAD), att.valid, att.fallback)


def _alias(part: str, name: str) -> Any:
    """An attribute of the node that lives in one of its parts (read and written there)."""
    return property(lambda self: getattr(getattr(self, part), name),
                    lambda self, v: setattr(getattr(self, part), name, v), doc=f"``{part}.{name}``")


def _aliases(part: str, *names: str) -> tuple[Any, ...]:
    return tuple(_alias(part, n) for n in names)


class Node:
    """The IMU board's firmware: the three tasks of each cycle (read the sensors, run the filter, transmit) on its
    :class:`~vimu.firmware_sim.scheduler.Scheduler`; the 0x0E5 server acts on its ``settings``. ``role`` (board,
    sensor, estimator) and ``scenario`` (a motion, a recording, the rig's motion) choose the reading source and the
    frames sent. One code path on a bus, in virtual time and offline (``port=None``)."""

    port, sink, frames_sent, send_errors, rx_errors, rx_overflows = _aliases(
        "can", "port", "sink", "frames_sent", "send_errors", "rx_errors", "rx_overflows")
    store, store_status, store_build, store_write_failed = _aliases(
        "stored", "store", "status", "build", "write_failed")
    config, filter, config_crc, active_bitrate, boots, on_bitrate_change, stored = _aliases(
        "settings", "config", "filter", "config_crc", "active_bitrate", "boots", "on_bitrate_change", "stored")
    sensor_read_errors, wheel_frames = _alias("checks", "read_errors"), _alias("wheel", "received")
    #: the virtual time of the pil-lockstep steps run so far (ns): what a PIL session's offline reference is at
    pil_time_ns, _pil_last_counter = _aliases("steps", "time_ns", "last_counter")

    def __init__(self, clock: Clock, port: can.BusABC | None = None, store: NvStore | None = None,
                 scenario: Scenario | None = None, seed: int = 0, noise: Bmi160Noise | None = None,
                 cost_model: CostModel | None = None,
                 sink: Callable[[can.Message], None] | None = None, board: SensorBoard | None = None,
                 transmit: bool = True, role: str = "board", sensor_base_id: int = 0x100,
                 mcu: Mcu | str = "host", precision: str | None = None, faults: FaultPlan | None = None) -> None:
        self.duties, self.role, self.clock = role_named(role), role, clock
        self.serves_config = self.duties.serves_config
        self.scenario = scenario if scenario is not None else Static(seed=seed)
        self.frames = Frames()
        self.rng = np.random.default_rng(seed)
        self.board = board if board is not None else SensorBoard.default(self.rng, noise)
        self.imu: Bmi160 = self.board.imu
        #: the processor emulated; the filter's arithmetic (float64 or float32: default the MCU model's)
        self.mcu = get_mcu(mcu) if isinstance(mcu, str) else mcu
        self.precision = np.dtype(precision if precision is not None else self.mcu.precision).name
        self.hw_revision = self.mcu.hw_revision
        #: the configuration side (0x0E5 acts on it): the RAM configuration, the store, the filter they build
        self.settings = BoardSettings(self, StoredConfig(store, self.mcu), self.precision)
        self.server = ConfigServer(self.frames, self.settings)
        #: the injected faults (``--fault``, SIM_Fault): the emulator's, not the firmware's
        self.faults = faults if faults is not None else FaultPlan(seed=seed)
        self.can = CanController(clock, self.faults, sink)
        self.checks, self.comp, self.steps = InputChecks(), Compensation(), PilSteps()
        self.data, self.status, self.wheel = DataFrames(self.frames), StatusFrames(self.frames, clock.now_ns()), \
            WheelInput(self.frames)
        self.remote = RemoteImu(sensor_base_id) if self.duties.remote else None
        gps = self.board.gps if isinstance(self.board.gps, BusGps) else None
        rig = self.scenario if isinstance(self.scenario, RigMotion) else None
        self.inputs = BusInputs(self.frames, clock, self.wheel, self.remote, rig, gps)
        #: the processor in the loop's inputs; the mode (normal, pil-lockstep, pil-realtime)
        self.pil, self.mode = PilInputs(self.frames), NORMAL
        self.source: ReadingSource
        #: the role's and the scenario's source (normal mode), and this cycle's (a PIL mode's: the frames)
        self.base_source = self.source = source_for(self.scenario, self.board, self.remote)
        tasks = [("read", self.read_sensors), ("filter", self.run_filter)]
        if transmit:  # an offline simulation may leave the CAN task out: it does not touch the angles
            tasks.append(("transmit", self.transmit))
        self.task_costs = TaskCosts(self.mcu, self) if cost_model is None and self.mcu.emulated else None
        self.scheduler = Scheduler(clock, 10_000_000, tasks, cost_model if cost_model is not None else self.task_costs)
        #: this cycle's sample, the truth the sensors saw (None unless modelled), the filter's output
        self.sample: ImuSample | None = None
        self.truth: Truth | None = None
        self.attitude, self.t0_ns = Attitude(0.0, 0.0, 0.0, valid=False), clock.now_ns()
        self._inputs = CycleInputs(idle=True)
        #: data frames taken from the CAN controller, and at the last read; filter restarts after wrong rates
        self._rx_data_frames = self._rx_data_frames_read = self.restarts_after_fault = 0
        #: this cycle's readings were at full scale; its magnetometer reading raw and hard-iron compensated
        self.saturated = False
        self.mag_raw: np.ndarray | None = None
        self.mag_comp: np.ndarray | None = None
        self._prev_sample_t: float | None = None
        self._idle = self._pil_cycle = self._input_late = False
        self.attach(port)
        self.boot()

    # --- life cycle (the configuration side: :class:`~vimu.firmware_sim.settings.BoardSettings`) ---------------
    def boot(self) -> None:
        """Power-on or reset: load the non-volatile store, apply it, lock the configuration."""
        self.settings.boot()

    def power_on(self) -> None:
        """The cycle's state at a boot: 0x0E5 locked, no previous sample, the source and the compensation afresh."""
        self.server.lock()
        self._prev_sample_t = None
        self.base_source.reset()
        self.comp.clear(zero=True)

    def apply_config(self) -> None:
        """Make the RAM configuration effective (all parameters but the bit rate act at once)."""
        self.settings.apply_config()

    def cycle_inputs(self) -> CycleInputs:
        """What this cycle's read-sensors task fetched (for the MCU's execution-time model)."""
        return self._inputs

    def request_reset(self) -> None:
        self.settings.request_reset()

    def inject(self, msg: can.Message) -> None:
        """Queue a received frame (offline runs and tests without a bus)."""
        self.can.inbox.append(msg)

    def stop_serving_config(self) -> None:
        """Leave 0x0E5 to another node on the bus (``vimu run --allow-duplicate`` when one answers it): its requests
        no longer pass the acceptance filter."""
        self.serves_config = False
        self.install_rx_filters()

    # --- modes -----------------------------------------------------------------------------------------------
    def enter_mode(self, mode: int) -> None:
        """Readings from the role's source (normal) or from the PIL frames; the filter starts again (apply_config
        builds it anew: the mode is part of its key), and so do the PIL step count and time. Entering a PIL mode
        starts a session: its counters (PIL_Status) start at 0; normal mode keeps them."""
        log.info("mode %s", {v: k for k, v in MODES.items()}.get(mode, str(mode)))
        self.mode = mode
        self.steps.start(mode, self.pil)
        self.source = (self.base_source if mode == NORMAL
                       else PilSource(self.pil, step=lambda: self.steps.step) if mode == LOCKSTEP
                       else PilSource(self.pil, receive=lambda: self.can.drain_inputs(self.receive)))
        self.source.reset()
        self.base_source.reset()
        self._prev_sample_t = None
        self.comp.clear()
        self.wheel.reset()
        self.checks.reset()  # on the new source, in lockstep on the steps' time
        self.attitude = Attitude(0.0, 0.0, 0.0, valid=False)  # the filter starts again: so does its output
        self.scheduler.restart()

    def lockstep(self, msg: can.Message) -> bool:
        """pil-lockstep: run one cycle for a PIL_Step frame (True), with its dt. A step that repeats the last is not
        run again (its outputs are sent again). The offline reference of a PIL session drives its node alike."""
        step = self.steps.take(msg, self.pil, self.can.send)
        if step is None:
            return False
        self.scheduler.period_ns = step.dt_ns
        self.scheduler.run_now()
        return True

    def _task_time(self, t: float) -> float:
        """The read task's time, the faults' and the checks': the node's (``t``, s since it started), in pil-lockstep
        the steps' (a PIL session's offline reference then applies a SIM_Fault at the very step the node does)."""
        return self.steps.time_ns * 1e-9 if self.mode == LOCKSTEP else t

    @property
    def hil(self) -> bool:
        """Hardware in the loop (``vimu run --hil``): the motion comes from the rig's frames."""
        return self.inputs.rig is not None

    # --- received frames -------------------------------------------------------------------------------------
    def receive(self, msg: can.Message, now: int | None = None) -> None:
        """A received frame: configuration and pins answered or applied, a fault injected, data frames taken, PIL
        inputs taken (ignored outside a PIL mode), a PIL step run (lockstep) or noted (real time). ``now``: when it
        arrived (ns; None: the clock's now)."""
        now = self.clock.now_ns() if now is None else now
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or fid not in self.can.rx_ids:
            return
        if fid == CONFIG_ID:
            response = self.server.handle(msg, now)
            if response is not None:
                self.can.send(response)
        elif fid == PIN_ID:
            if len(msg.data) >= 1 and not msg.is_remote_frame:
                self.settings.set_zero_input(bool(msg.data[0] & 0x01))
        elif fid == self._fault_id:
            t = self._task_time((now - self.t0_ns) * 1e-9)
            self.can.rx_errors += not apply_frame(self.faults, msg, self.frames.message(FAULT_NAME), t)
        elif (taken := self.inputs.accept(msg, (now - self.t0_ns) * 1e-9)) is not None:
            self._rx_data_frames += 1
            self.can.rx_errors += not taken
        elif self.mode == NORMAL or msg.is_remote_frame:
            self.pil.counters.ignored += 1
        elif fid != self._pil_step_id:
            self._rx_data_frames += 1
            self.pil.accept(msg, self.settings.accel_range, self.settings.gyro_range)
        elif self.mode == LOCKSTEP:
            self.lockstep(msg)
        elif (step := self.pil.step(msg)) is not None:
            self.pil.note_step(step)

    # --- the three tasks -------------------------------------------------------------------------------------
    def read_sensors(self) -> None:
        """The read task: the source's readings (none yet: the cycle idles), the sensor faults applied at that seam,
        the checks, then the compensation; the sample the filter steps on."""
        self.settings.use_kernels_when_built()
        t = self._task_time((self.scheduler.cycle_start_ns - self.t0_ns) * 1e-9)
        plan = self.faults
        plan.cycle(t)
        if plan.active and (stall := plan.stall_ns()):  # clock-stall: time passes that the firmware does not run
            self.clock.stall_ns(stall)
        inputs = self._inputs = CycleInputs()
        self._pil_cycle = self.mode != NORMAL  # this cycle runs on PIL readings: the CAN task answers with its state
        period = self.scheduler.period_ns * 1e-9
        taken = self.source.read(Request(t, period, self.settings.accel_range, self.settings.gyro_range,
                                         self.imu.gyro_delay_s, plan, inputs))
        self.truth = None if taken is None else taken.truth
        self._idle = inputs.idle = taken is None
        inputs.rx_frames += self._rx_data_frames - self._rx_data_frames_read
        self._rx_data_frames_read = self._rx_data_frames
        if taken is None:  # no readings yet: the filter waits, the CAN task sends only its status
            return
        self._input_late, inputs.temp_comp = taken.late, self.comp.tc_active
        sigma = float(getattr(self.board.gps, "vel_sigma", 0.1) or 0.1)
        r, restart = self.checks.run(taken.readings, set(taken.unreadable), taken.truth is not None, t, plan,
                                     (self.settings.accel_range, self.settings.gyro_range), sigma, self.source.watched)
        if restart:  # the rates the filter integrates are right again: it starts afresh
            self.restarts_after_fault += 1
            self.settings.restart_filter()
        out, self.mag_comp, mag, gps = self.comp.apply(r, period)
        self.mag_raw = r.mag_ut
        speed = self.wheel.speed(r, t, self.attitude.roll)
        self.sample = ImuSample(t, out[:3], out[3:], r.temp_c, mag, gps, r.delay_s, speed)
        self.saturated = r.saturated

    def run_filter(self) -> None:
        """The filter task: one step on the sample, with the time since the previous one (not on the sensor board of
        the two-board setup, nor in an idle cycle); lag-comp advances the output; wrong rates make it not valid."""
        if self._idle or not self.duties.filters:
            return
        s = self.sample
        assert s is not None and self.filter is not None
        self._inputs.filtered = True
        dt = self.scheduler.period_ns * 1e-9 if self._prev_sample_t is None else s.t - self._prev_sample_t
        self._prev_sample_t = s.t
        before = corrections(self.settings.ekf()) if self.mode != NORMAL else None
        att = self.filter.step(s, dt)
        if before is not None:
            self.steps.note_corrections(before, corrections(self.settings.ekf()))
        if s.delay_s and self.comp.lag_comp:
            att = lag_compensated(att, s.gyro_dps, s.delay_s)
        if self.checks.rates_bad:
            att = Attitude(att.roll, att.pitch, att.yaw, False, att.fallback)
        self.attitude = att

    def transmit(self) -> None:
        """The CAN task: the RX FIFO served, the role's data frames (none in an idle cycle), the PIL state on a PIL
        cycle (lockstep answers an idle step too: stale, not valid), the status when due, a reset requested."""
        self._service_rx()
        if not self._idle:
            self._send_data()
        if self._pil_cycle and self.mode != NORMAL and (not self._idle or self.mode == LOCKSTEP):
            self._send_pil()
        now = self.clock.now_ns()
        if self.status.due(now):
            for msg in self.status.encode(self, now):
                self.can.send(msg)
            self.checks.saturated_accel = self.checks.saturated_gyro = False
        self._reboot_if_asked()

    def _send_data(self) -> None:
        s, a, f, d = self.sample, self.attitude, self.filter, self.duties
        assert s is not None and f is not None
        out = self.data.readings(s) if d.sends_readings else []
        if d.sends_angles:
            stale = self.remote is not None and self.remote.stale
            out.append(self.data.angles(a, f.code, f.speed_aided(), stale, self._input_late))
        if self.board.mag is not None and d.sends_readings:
            out += self.data.mag(self.mag_raw, self.mag_comp, self.settings.mag_field_norm)
        for msg in out:
            self.can.send(msg)

    def _send_pil(self) -> None:
        step = self.steps.last_counter if self.mode == LOCKSTEP else self.pil.used_counter
        saturated = self.saturated and not self._idle  # the readings the cycle ran on (a fault's too)
        for msg in self.steps.outputs(self.frames, self.attitude, (step or 0) & 0xFFFF, self.pil, saturated,
                                      self.settings.ekf(), self.scheduler.stats.last_task_ns.get("filter", 0)):
            self.can.send(msg)

    def pil_flags(self) -> int:
        """This cycle's PIL state flags (``sensors.pil.FLAG_BITS``): how a PIL host reads its reference's."""
        return self.steps.flags(self.attitude, self.pil, self.saturated and not self._idle)

    # --- CAN -------------------------------------------------------------------------------------------------
    def attach(self, port: can.BusABC | None) -> None:
        """Connect the CAN controller to ``port`` (None: offline)."""
        self.can.port = port
        self._pil_step_id = self.frames.frame_id("PIL_Step")
        self.install_rx_filters()

    def install_rx_filters(self) -> None:
        self._fault_id = self.frames.frame_id(FAULT_NAME)
        self.can.accept_only({PIN_ID, self._fault_id} | ({CONFIG_ID} if self.serves_config else set())
                             | {self.frames.frame_id(n) for n in PIL_INPUT_NAMES} | self.inputs.ids())

    def _service_rx(self) -> None:
        """The CAN task empties the RX FIFO (in lockstep the main loop reads the bus, and runs the steps)."""
        now = self.clock.now_ns()
        lockstep = self.mode == LOCKSTEP
        self.can.service(lambda m: self.receive(m, now), not lockstep, self._pil_step_id if lockstep else -1)

    def health(self, now: int) -> dict[str, int]:
        """The IMU_Health signals at ``now`` (ns): the CAN controller's, and the sensors' flags on the read task's
        time (in pil-lockstep the steps')."""
        ekf = self.settings.ekf()
        rejected = None if ekf is None else ekf.rejected.get("gps", 0) + ekf.skipped.get("gps", 0)
        return {**self.can.health(now), "SensorReadErrors": min(self.checks.read_errors, 65535),
                **self.checks.flags(self._task_time((now - self.t0_ns) * 1e-9), rejected, not self.duties.remote,
                                    self.source.expects_gps)}

    # --- running ---------------------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, cycles: int | None = None,
            should_stop: Callable[[], bool] | None = None) -> None:
        """Run until ``duration_s`` passed, ``cycles`` cycles ran, or ``should_stop()``. On the timer in normal and
        pil-realtime mode; in pil-lockstep one cycle per step frame as they arrive (offline: as they were injected,
        and no longer than there are frames)."""
        until = None if duration_s is None else self.clock.now_ns() + int(duration_s * 1e9)
        st = self.scheduler.stats
        start = st.cycles
        stop = should_stop if should_stop is not None else (lambda: False)
        while not stop():
            left = None if cycles is None else cycles - (st.cycles - start)
            if left is not None and left <= 0 or until is not None and self.clock.now_ns() >= until:
                break
            if self.mode != LOCKSTEP:
                self.scheduler.run(cycles=left, until_ns=until, should_stop=lambda: stop() or self.mode == LOCKSTEP)
                if self.mode != LOCKSTEP:
                    break
            elif self.port is None and not self.can.inbox:  # offline: the frames injected are all there are
                break
            else:
                self._lockstep_next(0.05)

    def _lockstep_next(self, timeout: float) -> None:
        """pil-lockstep: the next frame (the bus's, or offline the next injected); a step runs its cycle, a
        configuration request is answered at once (a Reset between steps too)."""
        msg = self.can.recv(timeout) if self.port is not None else self.can.inbox.popleft()
        if msg is not None and msg is not RX_ERROR:
            self.receive(msg, self.clock.now_ns())
        self._reboot_if_asked()

    def _reboot_if_asked(self) -> None:
        """A Reset answered: the node reboots (at the end of its cycle, in lockstep between steps)."""
        if self.settings.reset_pending:
            self.settings.reset_pending = False
            self.boot()
