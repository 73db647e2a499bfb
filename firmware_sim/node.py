"""The board: sensors -> filter -> CAN, driven by the scheduler.

One firmware code path whether the node runs on a bus (``port`` is a python-can ``BusABC``), in virtual time
(``VirtualClock``), or offline (no port: frames are still encoded, and handed to ``sink`` if one is given).

The three tasks of each cycle (thesis section 3.6):

1. ``read_sensors``: sample the scenario's truth through the BMI160 model, convert the registers to g, deg/s and
   degC, subtract the temperature compensation curves (eqs. 3.14-3.15) and the zero offsets.
2. ``run_filter``: one step of the selected filter with the measured time since the previous sample. The BMI160's
   low-pass makes the IMU readings lag the motion by its group delay (about 9 ms at 20.8 Hz); with ``lag-comp`` on
   the GPS and magnetometer readings are held back by the same (in whole cycles) so the filter sees one instant,
   and its output is advanced by the delay with the Euler rates of eq. 2.2.
3. ``transmit``: serve the 0x0E5 requests that arrived (the CAN RX FIFO), then send the accel, gyro and angle
   frames, the magnetometer frames (compensated and raw) when the board has one, and the status frames at 10 Hz
   (the emulator's own ``SIM_HostStatus`` among them: host stalls, counted apart from the firmware's overruns).
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque
from typing import Callable

import can
import numpy as np

from vimu.firmware_sim import filters, kernels
from vimu.firmware_sim.clock import Clock
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.errors import ConfigError, StoreError
from vimu.firmware_sim.faults import FaultPlan
from vimu.firmware_sim.faults import from_frame as fault_from_frame
from vimu.firmware_sim.filters.base import Attitude, ImuSample
from vimu.firmware_sim.filters.ekf import Ekf
from vimu.firmware_sim.filters.supervisor import Supervised
from vimu.firmware_sim.frames import (CONFIG_ID, FAULT_NAME, PIL_INPUT_NAMES, WHEEL_SPEED_NAME, Frames, accept_only,
                                 decode_raw)
from vimu.firmware_sim.mcu import CycleInputs, Mcu, TaskCosts
from vimu.firmware_sim.mcu import get as get_mcu
from vimu.firmware_sim.protocol import ConfigServer
from vimu.firmware_sim.scenarios import Scenario
from vimu.firmware_sim.samples import Readings, Truth
from vimu.firmware_sim.scenarios.rig import RigMotion
from vimu.firmware_sim.scenarios.static import Static
from vimu.firmware_sim.scheduler import CostModel, Scheduler
from vimu.firmware_sim.sensors.bmi160 import Bmi160, Bmi160Noise, full_scale
from vimu.firmware_sim.sensors.bm1422 import FULL_SCALE_UT as MAG_FULL_SCALE_UT
from vimu.firmware_sim.sensors.board import SensorBoard, clip_to_ranges
from vimu.firmware_sim.sensors.gps import BusGps
from vimu.firmware_sim.sensors.pil import (FALLBACK, LOCKSTEP, MODES, NORMAL, SATURATED, STALE, STEP_LOST, VALID,
                                      PilCounters, PilInputs, StepFrame)
from vimu.firmware_sim.sensors.remote import RemoteImu
from vimu.firmware_sim.store import NvStore
from vimu.firmware_sim.units import DEG, RAD, wrap_deg

log = logging.getLogger("vimu.node")
#: after an overrun, at most this many unread BMI160 samples run through its low-pass model (1 s at 50 Hz)
MAX_UNREAD_SAMPLES = 50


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

#: what the node's receive returns for a frame it could not read (or one the rx-loss fault dropped)
_RX_ERROR = can.Message(arbitration_id=0x7FF, is_error_frame=True)
STATUS_PERIOD_NS = 100_000_000
SEND_ERROR_HOLD_NS = 1_000_000_000
ZERO_SAMPLES = 32
RX_FIFO_DEPTH = 64
SEND_TIMEOUT_S = 0.002
PIN_ID = 0x7F0
ROLES = ("board", "sensor", "estimator")
#: the scenario's own wheel speeds (or a recording's speed) come back this long (s) after the last frame on the bus
WHEEL_TIMEOUT_S = 0.5
WHEEL_INVALID_RAW = 0xFFFF
#: the HIL rig's and the GPS node's frames (fixed IDs): the motion and the fixes of a node in HIL mode
RIG_STATE_NAME = "RIG_State"
GPS_VELOCITY_NAME = "GPS_Velocity"
#: a received frame's age from its timestamp is believed up to this (s); beyond, the clocks disagree: age 0
MAX_FRAME_AGE_S = 0.1
#: a sensor whose three readings have not changed for this long reads stuck (IMU_Health)
STUCK_S = 0.25
#: no GPS fix for this long: IMU_Health.GpsLost (5 fixes of the 10 Hz receiver missed)
GPS_LOST_S = 0.5
#: a read error, an RX FIFO overflow, a rejected GPS fix flags IMU_Health for this long (s)
HEALTH_HOLD_S = 1.0
#: at most this many frames are taken from the bus per service of the RX FIFO (the rest wait for the next cycle):
#: the acceptance filter drops foreign IDs for free, a flood cannot hold the CAN task longer than this
RX_DRAIN_MAX = 1024


class Node:
    """The IMU board's firmware: the three tasks of each cycle (read the sensors, run the filter, transmit) on
    its :class:`~vimu.firmware_sim.scheduler.Scheduler`, the 0x0E5 configuration server, its store, its modes (normal,
    PIL) and health. One code path on a bus, in virtual time and offline (``port=None``)."""

    # the read task's checks (:meth:`_reset_checks` sets them)
    _kept: Readings | None
    _accel_bytes: bytes
    _gyro_bytes: bytes
    _accel_since: float
    _gyro_since: float
    _changes: deque[tuple[float, int, int]]
    _change_counts: list[int]
    _accel_stuck: bool
    _gyro_stuck: bool
    _saturated_accel: bool
    _saturated_gyro: bool
    _last_fix_t: float | None
    _read_error_t: float
    _gps_rejected_t: float
    _gps_rejected_seen: int
    _imu_fail_since: float | None
    _rates_bad: bool

    def __init__(self, clock: Clock, port: can.BusABC | None = None, store: NvStore | None = None,
                 scenario: Scenario | None = None, seed: int = 0, noise: Bmi160Noise | None = None,
                 cost_model: CostModel | None = None,
                 sink: Callable[[can.Message], None] | None = None, board: SensorBoard | None = None,
                 transmit: bool = True, role: str = "board", sensor_base_id: int = 0x100,
                 mcu: Mcu | str = "host", precision: str | None = None, faults: FaultPlan | None = None) -> None:
        if role not in ROLES:
            raise ValueError(f"role {role!r}; known: {', '.join(ROLES)}")
        #: board (sensors and filter, the thesis' single board), sensor (the IMU board sending its readings, no
        #: filter) or estimator (the STM32G4 of section 3.6: the filter on the sensor board's frames; it does not
        #: serve 0x0E5, the IMU board's configuration protocol)
        self.role = role
        #: the node answers 0x0E5 (not the estimator, another product; not a node that found another answering it)
        self.serves_config = role != "estimator"
        self.remote = RemoteImu(sensor_base_id) if role == "estimator" else None
        self._input_late = False
        self.clock = clock
        self.port = port
        self.store = store
        self.scenario = scenario if scenario is not None else Static(seed=seed)
        self.sink = sink
        self.frames = Frames()
        self.server = ConfigServer(self.frames, self)
        self.rng = np.random.default_rng(seed)
        self.board = board if board is not None else SensorBoard.default(self.rng, noise)
        self.imu: Bmi160 = self.board.imu
        tasks = [("read", self.read_sensors), ("filter", self.run_filter)]
        if transmit:  # an offline simulation may leave the CAN task out: it does not touch the angles
            tasks.append(("transmit", self.transmit))
        #: the processor emulated (its execution time per task, the Identify answer, the build's defaults)
        self.mcu = get_mcu(mcu) if isinstance(mcu, str) else mcu
        #: the filter's arithmetic: float64 or float32 (the MCU's; default: the MCU model's, float64 on the host)
        self.precision = np.dtype(precision if precision is not None else self.mcu.precision).name
        self.hw_revision = self.mcu.hw_revision
        self.frames_sent = 0
        #: the injected faults (``--fault``, SIM_Fault): the emulator's, not the firmware's
        self.faults = faults if faults is not None else FaultPlan(seed=seed)
        self._inputs = CycleInputs(idle=True)
        #: data frames taken from the CAN controller (wheel speed, the sensor board's, PIL inputs), and at the last read
        self._rx_data_frames = 0
        self._rx_data_frames_read = 0
        self.task_costs: TaskCosts | None = None
        if cost_model is None and self.mcu.emulated:
            self.task_costs = TaskCosts(self.mcu, self)
            cost_model = self.task_costs
        self.scheduler = Scheduler(clock, 10_000_000, tasks, cost_model)
        self.config = Config()
        self.filter: filters.Filter | None = None
        self._filter_built_from: tuple[int, ...] = ()
        self.sample: ImuSample | None = None
        #: the truth the sensors saw this cycle (None for recorded telemetry)
        self.truth: Truth | None = None
        self.attitude = Attitude(0.0, 0.0, 0.0, valid=False)
        self.t0_ns = clock.now_ns()
        # counters
        self.send_errors = 0
        self.rx_errors = 0
        self._last_send_error_ns: int | None = None
        self._rx_error_logged = False
        #: sending fails since (a frame sent clears it): the rest of the cycle's frames do not wait for the queue
        self._send_failing_since_ns: int | None = None
        self._unsent = 0
        #: frames lost to a full RX FIFO (and when it last happened, node time, s), failed sensor reads
        self.rx_overflows = 0
        self.sensor_read_errors = 0
        self._rx_overflow_t = -math.inf
        self._rx_accepted = 0
        self._reset_checks()
        self.restarts_after_fault = 0
        #: this cycle's readings were at full scale (the chip's, the PIL input's, or a fault's)
        self.saturated = False
        self._angle_counter = 0
        self._mag_counter = 0
        self._status_counter = 0
        #: this cycle's magnetometer reading: raw (uT, as the registers give it) and hard-iron compensated
        self.mag_raw: np.ndarray | None = None
        self.mag_comp: np.ndarray | None = None
        self._next_status_ns = clock.now_ns()
        self._prev_sample_t: float | None = None
        #: when the BMI160 was last read (its unread samples after an overrun are run through its low-pass)
        self._last_read_t: float | None = None
        self._zero_buf: deque[np.ndarray] = deque(maxlen=ZERO_SAMPLES)
        self._zero_input = False
        self._reset_pending = False
        self._inbox: deque[can.Message] = deque()
        # processor in the loop: the inputs from the bus, the step being run, the virtual time of lockstep
        self.pil = PilInputs(self.frames)
        self.mode = NORMAL
        self._pil_step: StepFrame | None = None
        self._pil_last_counter: int | None = None
        self._pil_time_ns = 0
        self._pil_step_lost = False
        self._pil_corrections = [0, 0, 0, 0]
        #: this cycle has no readings (a PIL mode before its first input): no filter step, no data frames
        self._idle = False
        self._pil_cycle = False
        self._pil_last_outputs: list[can.Message] = []
        self._aiding: deque[tuple[np.ndarray | None, np.ndarray | None]] = deque()
        #: the ECU's wheel speeds from the bus (front, rear, m/s; NaN: no reading), new since the last cycle
        self._wheel_rx: tuple[float, float] | None = None
        #: the cycle time (s) of the last wheel-speed frame from the bus
        self._wheel_bus_t: float | None = None
        self.wheel_frames = 0
        self._wheel_source = 1
        #: what the last boot found in the store: ok, missing, corrupt, other-build (an image of another firmware
        #: build, not loaded), none (no store); and the build that wrote the image found
        self.store_status = "none"
        self.store_build: str | None = None
        self.store_write_failed = False
        self.active_bitrate = 0
        self.boots = 0
        #: called with the new bit rate (bit/s) when a reset makes a changed bit rate effective
        self.on_bitrate_change: Callable[[int], None] | None = None
        #: built while the kernels are compiled in the background: the filters and sensors run their numpy code
        #: until the first cycle after it (:meth:`_use_kernels`)
        self._kernels_pending = kernels.deferred()
        self.attach(port)
        self.boot()

    # --- life cycle ------------------------------------------------------------------------------------------
    def boot(self) -> None:
        """Power-on or reset: load the non-volatile store, apply it, lock the configuration."""
        if self.store is not None:
            result = self.store.load(build=self.mcu.name)  # another build's image: this build's defaults
            self.config = result.config if result.status == "ok" else self.defaults()
            self.store_status = result.status
            self.store_build = result.build
            if result.status == "corrupt":
                log.error("%s", result.message)
            elif self.boots:  # at power-on `vimu run`'s start line says it (app.store_line)
                log.info("%s", result.message)
        else:
            self.config = self.defaults()
            self.store_status = "none"
            self.store_build = None
        self.server.lock()
        self.filter = None
        self._prev_sample_t = None
        self._last_read_t = None
        self._zero_buf.clear()
        self.apply_config()
        bitrate = int(self.config.value("bitrate"))
        if self.boots and bitrate != self.active_bitrate:
            log.info("CAN bit rate now %d kbit/s", bitrate)
            if self.on_bitrate_change is not None:
                self.on_bitrate_change(bitrate * 1000)
        self.active_bitrate = bitrate
        self.scheduler.stats.reset_counters()
        self.boots += 1

    def apply_config(self) -> None:
        """Make the RAM configuration effective (all parameters but the bit rate act at once)."""
        cfg = self.config
        wheel_id = self.frames.wheel_id
        self.frames.set_base(cfg.raw["CanBaseId"], cfg.raw["WheelSpeedId"])
        if self.frames.wheel_id != wheel_id:
            self._install_rx_filters()
        self._wheel_source = int(cfg.raw["WheelSpeedSource"])
        self._wheel_crown = float(cfg.value("wheel-crown"))
        rate = float(cfg.value("rate"))
        self.scheduler.period_ns = round(1e9 / rate)
        self._accel_range, self._gyro_range = int(cfg.value("accel-range")), int(cfg.value("gyro-range"))
        self.imu.configure(self._accel_range, self._gyro_range, float(cfg.value("accel-cutoff")),
                           float(cfg.value("gyro-cutoff")), rate)
        key = self._filter_key(cfg)
        if self.filter is None or key != self._filter_built_from:
            self.filter = filters.make(cfg.raw["FilterType"], cfg, dtype=self.precision)
            self._filter_built_from = key
        self._tc6 = np.vstack((cfg.tc_polynomials("accel", int(cfg.value("accel-range"))),
                               cfg.tc_polynomials("gyro", int(cfg.value("gyro-range")))))
        self._tc_active = bool(np.any(self._tc6))
        self._zero6 = np.array(cfg.zero_accel + cfg.zero_gyro)
        self._lag_comp = bool(cfg.raw["LagCompensation"])
        mode = int(cfg.raw["Mode"])
        if mode != self.mode:
            self._enter_mode(mode)
        self._mag_offset = np.array([cfg.value("mag-offset-x"), cfg.value("mag-offset-y"), cfg.value("mag-offset-z")],
                                    dtype=float)
        self._mag_field_norm = math.sqrt(sum(float(cfg.value(f"mag-field-{a}")) ** 2 for a in "ned"))
        self.config_crc = cfg.crc16()

    def _use_kernels(self) -> None:
        """The background compile is over: the sensors and the filter switch to the compiled kernels, their state
        carried over (the same equations: the run goes on as it would have), at the start of a cycle."""
        self._kernels_pending = False
        k = kernels.load()
        if k is None:  # the compile failed (said): the numpy code goes on
            return
        self.board.use_kernels(k)
        if self.filter is not None:
            self.filter.use_kernels(k)
        took = kernels.background_seconds()
        log.info("the filters and sensors run the compiled kernels from cycle %d on (compiled in the background in "
                 "%.1f s)", self.scheduler.stats.cycles, took if took is not None else 0.0)

    @staticmethod
    def _filter_key(cfg: Config) -> tuple[int, ...]:
        """The parameters the filter is built from: a change of any restarts the filter."""
        names = ("FilterType", "CfAlpha", "MagFieldN", "MagFieldE", "MagFieldD", "EkfTimeout", "EkfRollVarMax",
                 "EkfAccelNoise", "EkfGyroNoise", "EkfGpsNoise", "EkfMagNoise", "EkfBiasStates", "EkfBackup",
                 "EkfFallbackRule", "Mode")
        return tuple(cfg.raw[n] for n in names)

    # --- Device interface of the config protocol -------------------------------------------------------------
    def save(self) -> None:
        if self.store is None:
            self.store_write_failed = True
            raise StoreError("this node runs without a non-volatile store")
        try:
            self.store.save(self.config, build=self.mcu.name)
        except StoreError:
            self.store_write_failed = True
            raise
        self.store_write_failed = False

    def defaults(self) -> Config:
        """The firmware build's defaults: the parameter table's, with the MCU build's own (the dsPIC builds run the
        thesis' 6-state filters with the complementary filter as backup)."""
        return self.mcu.config()

    def restore_defaults(self) -> None:
        """The build's defaults in RAM; the unlock key stays (a security setting, not a parameter)."""
        key = self.config.unlock_key
        self.config = self.defaults()
        self.config.unlock_key = key
        self.apply_config()

    def cycle_inputs(self) -> CycleInputs:
        """What this cycle's read-sensors task fetched (for the MCU's execution-time model)."""
        return self._inputs

    def request_reset(self) -> None:
        self._reset_pending = True

    def zero(self) -> None:
        """Capture the current offsets: the mean of the last readings becomes (0, 0, -1 g) and 0 deg/s."""
        if len(self._zero_buf) < ZERO_SAMPLES:
            raise ConfigError(f"zero needs {ZERO_SAMPLES} samples, {len(self._zero_buf)} so far")
        mean = np.mean(np.array(self._zero_buf), axis=0)
        # float32, as the board stores them (and as ZeroOffset reads them back)
        self.config.zero_accel = [float(np.float32(v)) for v in mean[:3] - np.array([0.0, 0.0, -1.0])]
        self.config.zero_gyro = [float(np.float32(v)) for v in mean[3:]]
        self.apply_config()
        log.info("zero offsets captured: accel %s g, gyro %s deg/s", self.config.zero_accel, self.config.zero_gyro)

    def set_zero_input(self, grounded: bool) -> None:
        """The datasheet's zero-offset input pin: grounding it (an open -> grounded edge) captures the offsets."""
        if grounded and not self._zero_input:
            try:
                self.zero()
            except ConfigError as exc:
                log.warning("zero input ignored: %s", exc)
        self._zero_input = grounded

    def inject(self, msg: can.Message) -> None:
        """Queue a received frame (offline runs and tests without a bus)."""
        self._inbox.append(msg)

    def stop_serving_config(self) -> None:
        """Leave 0x0E5 to another node on the bus (``vimu run --allow-duplicate`` when one answers it): its requests
        no longer pass the acceptance filter."""
        self.serves_config = False
        self._install_rx_filters()

    # --- processor in the loop -----------------------------------------------------------------------------
    def _enter_mode(self, mode: int) -> None:
        """Readings from the sensors (normal) or from the PIL frames; the filter starts again (apply_config builds
        it anew: the mode is part of its key), and so do the PIL step count and time. Entering a PIL mode starts a
        session: its counters (PIL_Status: steps lost, repeated, inputs late, frames rejected) start at 0, as on a
        fresh node, whatever an earlier session or PIL frames in normal mode left; normal mode keeps them."""
        name = {v: k for k, v in MODES.items()}.get(mode, str(mode))
        log.info("mode %s", name)
        self.mode = mode
        self.pil.reset()
        if mode != NORMAL:
            self.pil.counters = PilCounters()
        self._pil_step = None
        self._pil_last_counter = None
        self._pil_time_ns = 0
        self._prev_sample_t = None
        self._last_read_t = None
        self._aiding.clear()
        self._wheel_rx, self._wheel_bus_t = None, None
        self._reset_checks()  # on the new source, in lockstep on the steps' time
        self.attitude = Attitude(0.0, 0.0, 0.0, valid=False)  # the filter starts again: so does its output
        self.scheduler.restart()

    def lockstep(self, msg: can.Message) -> bool:
        """pil-lockstep: run one cycle for a PIL_Step frame (True), with its dt. A step that repeats the last is not
        run again (its outputs are sent again); a jump in the counter counts the steps lost. The offline
        reference of a PIL session drives its node with the same call."""
        step = self.pil.step(msg)
        if step is None:
            return False
        last = self._pil_last_counter
        c = self.pil.counters
        if last is not None and step.counter == last:
            c.repeated += 1
            for out in self._pil_last_outputs:
                self._send(out)
            return False
        self._pil_step_lost = last is not None and step.counter != (last + 1) & 0xFFFF
        if last is not None and self._pil_step_lost:
            c.lost += (step.counter - last - 1) & 0xFFFF
        self._pil_last_counter = step.counter
        c.steps += 1
        self._pil_step = step
        self._pil_time_ns += step.dt_ns
        self.scheduler.period_ns = step.dt_ns
        self.scheduler.run_now()
        return True

    def _on_frame(self, msg: can.Message, now: int) -> None:
        """A received frame: configuration and pins answered or applied, PIL inputs taken (or ignored outside a
        PIL mode), a PIL step run (lockstep) or noted (real time)."""
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or fid not in self._rx_ids:
            return
        if fid == CONFIG_ID:
            response = self.server.handle(msg, now)
            if response is not None:
                self._send(response)
        elif fid == PIN_ID:
            if len(msg.data) >= 1 and not msg.is_remote_frame:
                self.set_zero_input(bool(msg.data[0] & 0x01))
        elif fid == self._fault_id:
            self._on_fault_frame(msg, now)
        elif fid == self.frames.wheel_id:
            self._rx_data_frames += 1
            self._on_wheel_speed(msg)
        elif self.remote is not None and fid in self.remote.ids:
            self._rx_data_frames += 1
            self.remote.accept(msg)
        elif fid == self._rig_id or fid == self._gps_id:
            self._rx_data_frames += 1
            self._on_hil_frame(msg, now)
        elif self.mode == NORMAL or msg.is_remote_frame:
            self.pil.counters.ignored += 1
        elif fid == self._pil_step_id:
            if self.mode == LOCKSTEP:
                self.lockstep(msg)
            else:
                step = self.pil.step(msg)
                if step is not None:
                    self.pil.note_step(step)
        else:
            self._rx_data_frames += 1
            self.pil.accept(msg, self._accel_range, self._gyro_range)

    def _on_fault_frame(self, msg: can.Message, now: int) -> None:
        """SIM_Fault: a fault injected now (or every fault cleared). A malformed frame is a receive error."""
        message = self.frames.message(FAULT_NAME)
        try:
            if msg.is_remote_frame:
                raise ValueError("a remote frame")
            fault = fault_from_frame(decode_raw(message, bytes(msg.data[:message.length])),
                                     self._task_time((now - self.t0_ns) * 1e-9))
        except Exception as exc:  # cantools' DecodeError (too short), a ConfigError (no such kind): one bad frame
            self.rx_errors += 1
            log.warning("SIM_Fault ignored: %s", exc)
            return
        if fault is None:
            log.info("every fault cleared (SIM_Fault)")
            self.faults.clear()
        else:
            self.faults.add(fault)

    def _task_time(self, t: float) -> float:
        """The read task's time, the faults' and the checks': the node's (``t``, s since it started), in pil-lockstep
        the steps' (the PIL session's reference model, offline, then applies a SIM_Fault at the very step the node
        does, and its checks see the same times)."""
        return self._pil_time_ns * 1e-9 if self.mode == LOCKSTEP else t

    @property
    def hil(self) -> bool:
        """Hardware in the loop (``vimu run --hil``): the motion comes from the rig's frames (the scenario is a
        :class:`~vimu.firmware_sim.scenarios.rig.RigMotion`)."""
        return isinstance(self.scenario, RigMotion)

    def _on_hil_frame(self, msg: can.Message, now: int) -> None:
        """The rig's shaft (its motion drives the sensor models) or the GPS node's fix (the board's GPS input). A
        frame too short for the DBC, or a remote frame, counts as a receive error."""
        if msg.is_remote_frame:
            self.rx_errors += 1
            return
        name = RIG_STATE_NAME if msg.arbitration_id == self._rig_id else GPS_VELOCITY_NAME
        message = self.frames.message(name)
        try:
            v = decode_raw(message, bytes(msg.data[:message.length]))
        except Exception:  # cantools' DecodeError (too short): one bad frame, not a stopped node
            self.rx_errors += 1
            return
        v = {sig.name: v[sig.name] * float(sig.scale) + float(sig.offset) for sig in message.signals}
        if name == RIG_STATE_NAME:
            assert isinstance(self.scenario, RigMotion)
            # the rig's report is as old as the frame: its bus timestamp (a real clock) tells, in real time
            age = 0.0
            if not self.clock.is_virtual and msg.timestamp:
                age = time.time() - float(msg.timestamp)
                age = age if 0.0 <= age <= MAX_FRAME_AGE_S else 0.0
            self.scenario.feed(float(v["RigAngle"]) * DEG, float(v["RigRate"]) * DEG,
                               (now - self.t0_ns) * 1e-9 - age, int(v["RigCounter"]))
        else:
            gps = self.board.gps
            assert isinstance(gps, BusGps)
            gps.accept(float(v["GpsVelN"]), float(v["GpsVelE"]), float(v["GpsVelD"]), int(v["GpsFix"]),
                       int(v["GpsCounter"]))

    def _on_wheel_speed(self, msg: can.Message) -> None:
        """The ECU's wheel-speed frame (in every mode: the ECU sends it whatever the node does). A frame too short
        for the DBC layout, or a remote frame, is counted as a receive error and ignored."""
        if msg.is_remote_frame:
            return
        message = self.frames.message(WHEEL_SPEED_NAME)
        try:
            raw = decode_raw(message, bytes(msg.data[:message.length]))
        except Exception:  # cantools' DecodeError (too short) and friends: one bad frame, not a stopped node
            self.rx_errors += 1
            return
        speeds = []
        for name in ("WheelSpeedFront", "WheelSpeedRear"):
            value = int(raw[name])
            speeds.append(math.nan if value == WHEEL_INVALID_RAW
                          else value * float(message.get_signal_by_name(name).scale) / 3.6)
        self._wheel_rx = (speeds[0], speeds[1])
        self.wheel_frames += 1

    def _speed(self, r: Readings, t: float) -> float | None:
        """The speed the filters get this cycle (m/s along the body x axis) or None. The ECU's frame from the bus
        when one came since the last cycle; while the bus had one in the last 0.5 s, nothing else (the bus wins
        over the scenario's own wheel model); else the scenario's wheel model or the recording's speed column.
        The wheel of parameter wheel-source (none when off), corrected for the tyre's lean (wheel-crown)."""
        wheels, self._wheel_rx = self._wheel_rx, None  # each frame's reading counts once
        source = self._wheel_source
        if source == 0:
            return None
        if wheels is not None:
            self._wheel_bus_t = t
        elif self._wheel_bus_t is None or not t - self._wheel_bus_t <= WHEEL_TIMEOUT_S:
            wheels = r.wheels_ms
            if wheels is None:
                return r.speed_ms  # a recording's speed column: a vehicle speed already
        if wheels is None:
            return None
        value = wheels[source - 1]
        if not math.isfinite(value):
            return None
        # a leaned motorcycle tyre rolls on r0 (1 - k (1 - cos phi)): the wheel reads v / that; the roll is the last
        # output (the correction is 6 % at 50 deg, and the roll a cycle old is within a fraction of a degree)
        return value * (1.0 - self._wheel_crown * (1.0 - math.cos(self.attitude.roll * DEG)))

    def _pil_readings(self) -> tuple[float, Readings | None]:
        accel_range, gyro_range = self._accel_range, self._gyro_range
        if self.mode == LOCKSTEP:
            assert self._pil_step is not None, "a lockstep cycle runs for a step"
            r = self.pil.readings_lockstep(self._pil_step, accel_range, gyro_range)
            t = self._pil_time_ns * 1e-9
        else:
            self._receive()  # the RX FIFO: the inputs that arrived since the last cycle
            r = self.pil.readings_realtime(accel_range, gyro_range)
            t = (self.scheduler.cycle_start_ns - self.t0_ns) * 1e-9
        if r is not None:
            r.delay_s = self.imu.gyro_delay_s  # the firmware knows its own low-pass
        return t, r

    def _receive(self) -> None:
        """Empty the controller's RX FIFO into the firmware (configuration requests are answered in the CAN task)."""
        while self._inbox and self._inbox[0].arbitration_id not in (CONFIG_ID, PIN_ID):
            self._on_frame(self._inbox.popleft(), self.clock.now_ns())
        if self.port is None:
            return
        for _ in range(RX_DRAIN_MAX):
            msg = self._recv(0.0)
            if msg is None:
                return
            if msg is _RX_ERROR or not self._fifo_accepts(msg):
                continue
            if msg.arbitration_id in (CONFIG_ID, PIN_ID):
                self._inbox.append(msg)
            else:
                self._on_frame(msg, self.clock.now_ns())

    def _recv(self, timeout: float) -> can.Message | None:
        """One frame from the bus (None: none came). A receive error is counted (and logged once, until frames come
        again) and returned as ``_RX_ERROR``; the rx-loss fault drops frames here, before the RX FIFO."""
        assert self.port is not None
        try:
            msg = self.port.recv(timeout)
        except (can.CanError, OSError, ValueError) as exc:  # a malformed packet must not stop the node
            self.rx_errors += 1
            if not self._rx_error_logged:
                self._rx_error_logged = True
                log.warning("receive error: %s (counted in IMU_Health.RxErrorCount, not logged again until frames "
                            "come)", exc)
            return _RX_ERROR
        if msg is not None:
            self._rx_error_logged = False
            if self.faults.active and self.faults.drop_rx():
                return _RX_ERROR
        return msg

    def _fifo_accepts(self, msg: can.Message) -> bool:
        """The controller's acceptance filter (foreign IDs never reach the firmware), then its RX FIFO: beyond
        RX_FIFO_DEPTH frames accepted since the CAN task last emptied it, a frame is lost and counted."""
        if msg.is_extended_id or msg.arbitration_id not in self._rx_ids:
            return False
        self._rx_accepted += 1
        if self._rx_accepted > RX_FIFO_DEPTH:
            self.rx_overflows += 1
            self._rx_overflow_t = (self.clock.now_ns() - self.t0_ns) * 1e-9
            return False
        return True

    # --- the three tasks -------------------------------------------------------------------------------------
    def read_sensors(self) -> None:
        if self._kernels_pending and not kernels.deferred():
            self._use_kernels()
        t = (self.scheduler.cycle_start_ns - self.t0_ns) * 1e-9
        sc = self.scenario
        plan = self.faults
        plan.cycle(self._task_time(t))
        if plan.active:
            stall = plan.stall_ns()
            if stall:  # the host stalls (clock-stall): time passes that the firmware does not run
                self.clock.stall_ns(stall)
        self._idle = False
        inputs = self._inputs = CycleInputs()
        self._pil_cycle = self.mode != NORMAL  # this cycle runs on PIL readings: the CAN task answers with its state
        unreadable: frozenset[str] = frozenset()
        if self.mode != NORMAL:  # processor in the loop: the host's readings, not the chips'
            t, pil = self._pil_readings()
            self.truth = None
            if pil is None:  # no readings yet: the filter waits, the CAN task sends only its status
                self._idle = inputs.idle = True
                self._count_rx(inputs)
                return
            r, unreadable = pil, self.pil.unreadable
        elif self.remote is not None:  # the estimator: the sensor board's frames
            remote, fresh = self.remote.readings()
            self.truth = None
            if remote is None:
                self._idle = inputs.idle = True
                self._count_rx(inputs)
                return
            self._input_late = not fresh
            # how old the readings are: the sensor board's low-pass (configured alike) and the cycle they waited in
            # the RX FIFO; lag-comp advances the angles by that
            remote.delay_s = self.imu.gyro_delay_s + self.scheduler.period_ns * 1e-9
            r = remote
        elif sc.recorded:  # a recording stands for the chips' reads
            r = clip_to_ranges(sc.readings(t), self._accel_range, self._gyro_range)
            self.truth = None
            inputs.imu = True
            inputs.mag = r.mag_ut is not None
        else:
            period = self.scheduler.period_ns * 1e-9
            last = self._last_read_t
            if last is not None and t - last > 1.5 * period:
                # a cycle overran: the BMI160 went on sampling at its output data rate (the configured rate) and
                # its low-pass ran on those samples; the firmware reads the latest (its data registers, no FIFO)
                missed = min(MAX_UNREAD_SAMPLES, int(round((t - last) / period)) - 1)
                for i in range(1, missed + 1):
                    self.imu.track(sc.sample(last + i * (t - last) / (missed + 1)))
            self._last_read_t = t
            if sc.bandwidth_hz is not None and sc.bandwidth_hz * period > 0.5:  # faster than the loop's Nyquist
                k = min(32, int(math.ceil(2.0 * sc.bandwidth_hz * period)))
                self.truth = sc.sample_mean(t - period, t, k)
            else:
                self.truth = sc.sample(t)
            if plan.active:
                self.truth = plan.truth(self.truth)  # temp-step: the board's surroundings
            r = self.board.read(self.truth, wheels=sc.wheels)
            inputs.imu = True
            inputs.mag = r.mag_ut is not None
            if r.gps_vel is not None:  # the external GPS's velocity frame
                inputs.rx_frames += 1
        # the rates checked on the chips' readings and the PIL host's (which stand for them), not on a recording's
        # nor on the sensor board's (the estimator)
        r = self._checked(r, t, self.truth is not None or self.mode != NORMAL, unreadable)
        inputs.temp_comp = self._tc_active
        self._count_rx(inputs)
        temp = r.temp_c
        phys = r.imu6 if r.imu6 is not None else np.concatenate((r.accel_g, r.gyro_dps))  # [accel g, gyro deg/s]
        if self._tc_active:  # eqs. 3.14-3.15: CompensatedValue(T) = SensorValue - Comp(T)
            phys = phys - self._tc6 @ np.array([temp ** 3, temp ** 2, temp, 1.0])
        self._zero_buf.append(phys)
        out = phys - self._zero6
        mag = None if r.mag_ut is None else r.mag_ut - self._mag_offset  # hard-iron compensation (thesis 3.8)
        self.mag_raw, self.mag_comp = r.mag_ut, mag
        gps = r.gps_vel
        if self._lag_comp and r.delay_s:
            # the low-pass makes the IMU readings lag by its group delay; the GPS and the magnetometer do not: hold
            # them back by the same (whole cycles) so the filter sees one instant, and advance its output after
            steps = int(round(r.delay_s / (self.scheduler.period_ns * 1e-9)))
            if steps:
                self._aiding.append((mag, gps))
                if len(self._aiding) <= steps:
                    mag, gps = None, None
                else:
                    mag, gps = self._aiding.popleft()
        speed = self._speed(r, t)
        self.sample = ImuSample(t, out[:3], out[3:], temp, mag, gps, r.delay_s, speed)
        self.saturated = r.saturated

    def _checked(self, r: Readings, t: float, watched: bool, unreadable: frozenset[str] = frozenset()) -> Readings:
        """The readings as the read task gets them: with the injected sensor faults (a failed read keeps the last
        value and counts), then watched as the firmware does: a sensor stuck, a reading at full scale, the time of
        the last GPS fix; ``watched``: the rates the filter integrates are checked too (:meth:`_watch_rates`).
        ``unreadable``: the sensors the source could not read (a PIL input of no sample: it kept the last one)."""
        plan = self.faults
        failed = set(unreadable)
        if plan.active:
            sigma = float(getattr(self.board.gps, "vel_sigma", 0.1) or 0.1)
            r, injected = plan.readings(r, self._kept, full_scale(self._accel_range, self._gyro_range), sigma,
                                        self.truth is not None)
            failed |= injected
        if failed:
            self.sensor_read_errors += len(failed)
            self._read_error_t = t
        self._track_changes(r, t, "imu" in failed)
        gyro_saturated = False
        if r.saturated:
            fa, fg = full_scale(self._accel_range, self._gyro_range)
            self._saturated_accel |= float(np.max(np.abs(r.accel_g))) >= 0.999 * fa
            gyro_saturated = float(np.max(np.abs(r.gyro_dps))) >= 0.999 * fg
            self._saturated_gyro |= gyro_saturated
        if "imu" not in failed:
            self._imu_fail_since = None
        elif self._imu_fail_since is None:
            self._imu_fail_since = t
        if r.gps_vel is not None:
            self._last_fix_t = t
        if watched:
            self._watch_rates(t, gyro_saturated)
        return r

    def _track_changes(self, r: Readings, t: float, read_failed: bool) -> None:
        """When each sensor's readings changed last (a failed read is no reading: not an unchanged one), and which
        reads stuck: unchanged for STUCK_S while the other's readings changed in most cycles of that time (a real
        chip's noise changes them every cycle). An ideal board reads both unchanged at rest, and one settling into
        or out of rest; and a gyro of exactly 0 deg/s on every axis going straight while it brakes, which a real
        chip's noise never reads for long: none of these is stuck."""
        first = self._kept is None
        a, g = r.accel_g.tobytes(), r.gyro_dps.tobytes()
        accel_changed = read_failed or first or a != self._accel_bytes
        gyro_changed = read_failed or first or g != self._gyro_bytes
        if accel_changed:
            self._accel_since = t
        if gyro_changed:
            self._gyro_since = t
        self._accel_bytes, self._gyro_bytes = a, g
        self._kept = r
        window, counts = self._changes, self._change_counts
        window.append((t, int(accel_changed), int(gyro_changed)))
        counts[0] += accel_changed
        counts[1] += gyro_changed
        while t - window[0][0] >= STUCK_S:
            _t, da, dg = window.popleft()
            counts[0] -= da
            counts[1] -= dg
        n = len(window)
        self._accel_stuck = t - self._accel_since >= STUCK_S and 2 * counts[1] > n
        self._gyro_stuck = t - self._gyro_since >= STUCK_S and 2 * counts[0] > n and bool(np.any(r.gyro_dps))

    def _watch_rates(self, t: float, gyro_saturated: bool) -> None:
        """The rates the filter integrates are wrong while the gyro reads stuck, reads full scale, or its reads
        fail for STUCK_S: the angles are flagged not valid, and once the rates are right again the filter starts
        afresh (the angles it integrated meanwhile are off by the error's integral)."""
        bad = (gyro_saturated or self._gyro_stuck
               or self._imu_fail_since is not None and t - self._imu_fail_since >= STUCK_S)
        if bad and not self._rates_bad:
            self._rates_bad = True
            log.warning("the gyro's rates are wrong (%s): angles not valid until they are right again",
                        "saturated" if gyro_saturated else "reads failing" if self._imu_fail_since is not None
                        else "stuck")
        elif not bad and self._rates_bad:
            self._rates_bad = False
            self.restarts_after_fault += 1
            if self.filter is not None:
                self.filter.reset()
            ekf = self._ekf()
            if ekf is not None:  # on the road: level in motion (the centripetal and the braking accelerations)
                ekf.start_in_motion()
            log.info("the gyro's rates are right again: the filter starts afresh")

    def _reset_checks(self) -> None:
        """The read task's checks start afresh (at power-on, and in a new mode: its clock may start again)."""
        #: the readings the read task kept last (a failed read keeps them), and when each sensor's changed last
        self._kept = None
        self._accel_bytes = self._gyro_bytes = b""
        self._accel_since = self._gyro_since = 0.0
        #: the cycles of the last STUCK_S: (time, the accelerometer's readings changed, the gyro's did: 1 or 0), and
        #: how many of them each changed in
        self._changes = deque()
        self._change_counts = [0, 0]
        self._accel_stuck = self._gyro_stuck = False
        self._saturated_accel = self._saturated_gyro = False
        #: when the last GPS fix came, a sensor read failed last, the EKF last rejected a fix (the task's time, s)
        self._last_fix_t = None
        self._read_error_t = -math.inf
        self._gps_rejected_t = -math.inf
        self._gps_rejected_seen = 0
        self._imu_fail_since = None
        #: the gyro's rates are wrong now (stuck, saturated, reads failing): the angles are not valid
        self._rates_bad = False

    def _count_rx(self, inputs: CycleInputs) -> None:
        inputs.rx_frames += self._rx_data_frames - self._rx_data_frames_read
        self._rx_data_frames_read = self._rx_data_frames

    def run_filter(self) -> None:
        if self._idle or self.role == "sensor":  # the sensor board sends its readings; the filter is elsewhere
            return
        s = self.sample
        assert s is not None and self.filter is not None
        self._inputs.filtered = True
        dt = self.scheduler.period_ns * 1e-9 if self._prev_sample_t is None else s.t - self._prev_sample_t
        self._prev_sample_t = s.t
        before = self._corrections() if self.mode != NORMAL else None
        att = self.filter.step(s, dt)
        if before is not None:
            after = self._corrections()
            self._pil_corrections = [int(x > y) for x, y in zip(after, before)]
        if s.delay_s and self._lag_comp:
            att = lag_compensated(att, s.gyro_dps, s.delay_s)
        if self._rates_bad:
            att = Attitude(att.roll, att.pitch, att.yaw, False, att.fallback)
        self.attitude = att

    def transmit(self) -> None:
        self._service_rx()
        if self._idle:  # lockstep still answers the step (its state says stale and not valid)
            if self._pil_cycle and self.mode == LOCKSTEP:
                self._send_pil()
            self._status_if_due()
            return
        s, a = self.sample, self.attitude
        assert s is not None and self.filter is not None
        f = self.frames
        if self.role != "estimator":  # the estimator has no sensors of its own: it sends the angles
            ax, ay, az = s.accel_g.tolist()
            gx, gy, gz = s.gyro_dps.tolist()
            self._send(f.encode("IMU_Accel", {"AccelX": ax, "AccelY": ay, "AccelZ": az}))
            self._send(f.encode("IMU_Gyro", {"GyroX": gx, "GyroY": gy, "GyroZ": gz, "Temperature": s.temp_c}))
        if self.role != "sensor":
            self._angle_counter = (self._angle_counter + 1) & 0xFF
            stale = self.remote is not None and self.remote.stale
            self._send(f.encode("IMU_Angles", {
                "Roll": a.roll, "Pitch": a.pitch, "Yaw": a.yaw, "AngleFilter": self.filter.code,
                "AngleValid": int(a.valid and not stale), "AngleFallback": int(a.fallback),
                "AngleSpeedAided": int(self.filter.speed_aided()), "AngleInputLate": int(self._input_late),
                "AngleCounter": self._angle_counter}))
        if self.board.mag is not None and self.role != "estimator":
            self._send_mag()
        if self._pil_cycle and self.mode != NORMAL:  # a cycle on PIL readings (not one that entered the mode)
            self._send_pil()
        self._status_if_due()

    def _status_if_due(self) -> None:
        now = self.clock.now_ns()
        if now >= self._next_status_ns:
            self._next_status_ns += STATUS_PERIOD_NS
            if self._next_status_ns <= now:  # after a stretched cycle: no burst of status frames
                self._next_status_ns = now + STATUS_PERIOD_NS
            self._send_status(now)
        if self._reset_pending:
            self._reset_pending = False
            self.boot()

    # --- CAN -------------------------------------------------------------------------------------------------
    def attach(self, port: can.BusABC | None) -> None:
        """Connect the CAN controller to ``port`` (None: offline). Kernel receive filters where the interface has
        them (SocketCAN); elsewhere the node filters by itself, so that ``recv(0)`` returning None always means
        an empty FIFO."""
        self.port = port
        self._pil_step_id = self.frames.frame_id("PIL_Step")
        self._install_rx_filters()

    def _install_rx_filters(self) -> None:
        self._rig_id = self.frames.frame_id(RIG_STATE_NAME) if self.hil else -1
        self._gps_id = self.frames.frame_id(GPS_VELOCITY_NAME) if isinstance(self.board.gps, BusGps) else -1
        self._fault_id = self.frames.frame_id(FAULT_NAME)
        # the estimator (the STM32G4 demo board, another product) does not serve 0x0E5: --set/--config configure it
        self._rx_ids = ({PIN_ID, self._fault_id, self.frames.wheel_id}
                        | ({CONFIG_ID} if self.serves_config else set())
                        | {self.frames.frame_id(n) for n in PIL_INPUT_NAMES}
                        | (set(self.remote.ids) if self.remote is not None else set())
                        | ({self._rig_id, self._gps_id} - {-1}))
        accept_only(self.port, self._rx_ids)

    def _service_rx(self) -> None:
        """The CAN task empties the RX FIFO: the frames injected or kept for it, then what the bus holds (at most
        RX_DRAIN_MAX frames a cycle, the acceptance filter and the FIFO's depth applied)."""
        now = self.clock.now_ns()
        for _ in range(RX_DRAIN_MAX):
            if self._inbox:
                msg: can.Message | None = self._inbox.popleft()
            elif self.port is not None and self.mode != LOCKSTEP:  # in lockstep the main loop reads the bus
                msg = self._recv(0.0)
                if msg is _RX_ERROR or msg is not None and not self._fifo_accepts(msg):
                    continue
            else:
                msg = None
            if msg is None:
                break
            if self.mode == LOCKSTEP and msg.arbitration_id == self._pil_step_id:
                continue  # a step frame is the main loop's, never run from inside a cycle
            self._on_frame(msg, now)
        self._rx_accepted = 0

    def _send(self, msg: can.Message) -> None:
        """Hand a frame to the CAN controller. A send that raises (python-can's CanError on a full queue, bus-off,
        an interface down; the tx-fail fault) is counted, sets ErrSendFailed, and the frame is lost: the loop goes
        on, and while sending fails the cycle's other frames do not wait for the queue (timeout 0)."""
        try:
            if self.faults.active and self.faults.tx_failing:
                self.faults.counters.tx_failed += 1
                raise can.CanOperationError("the transmit queue is full (injected fault tx-fail)")
            if self.sink is not None:
                self.sink(msg)
            if self.port is not None:
                self.port.send(msg, timeout=SEND_TIMEOUT_S if self._send_failing_since_ns is None else 0.0)
        except (can.CanError, OSError) as exc:
            self._send_failed(exc)
            return
        if self._send_failing_since_ns is not None:
            took = (self.clock.now_ns() - self._send_failing_since_ns) * 1e-9
            log.info("sending again after %.1f s (%d frames not sent)", took, self._unsent)
            self._send_failing_since_ns = None
        self.frames_sent += 1

    def _send_failed(self, exc: BaseException) -> None:
        self.send_errors += 1
        self._unsent += 1
        now = self.clock.now_ns()
        self._last_send_error_ns = now
        if self._send_failing_since_ns is None:
            self._send_failing_since_ns = now
            self._unsent = 1
            log.warning("send failed: %s (frames counted in IMU_Health.TxFailCount, ErrSendFailed set, not logged "
                        "each)", exc)

    def _ekf(self) -> Ekf | None:
        """The EKF the filter runs (inside its CF-backup supervisor), None for the CF."""
        f = self.filter
        inner = f.ekf if isinstance(f, Supervised) else f
        return inner if isinstance(inner, Ekf) else None

    def _corrections(self) -> tuple[int, int, int, int]:
        """The EKF's accepted and rejected GPS and magnetometer updates so far (zeros for the CF)."""
        ekf = self._ekf()
        if ekf is None:
            return 0, 0, 0, 0
        acc, rej = ekf.accepted, ekf.rejected
        return acc.get("gps", 0), rej.get("gps", 0), acc.get("mag", 0), rej.get("mag", 0)

    def pil_flags(self) -> int:
        """The flags of this cycle's PIL state (what PIL_State carries) as ``sensors.pil.FLAG_BITS``: how a PIL
        host reads its offline reference's beside the node's."""
        a, f = self.attitude, self.pil.last_flags
        saturated = self.saturated and not self._idle  # as _send_pil: the readings the cycle ran on
        return ((VALID if a.valid else 0) | (FALLBACK if a.fallback else 0) | (STALE if f.get("stale") else 0)
                | (SATURATED if saturated else 0) | (STEP_LOST if self._pil_step_lost else 0))

    def _send_pil(self) -> None:
        """The PIL state of this cycle: angles in float32, the step echoed, the filter's flags, its task time."""
        a, f = self.attitude, self.frames
        step = self._pil_last_counter if self.mode == LOCKSTEP else self.pil.used_counter
        counter = (step or 0) & 0xFFFF
        gps_acc, gps_rej, mag_acc, mag_rej = self._pil_corrections
        flags = self.pil.last_flags
        saturated = 0 if self._idle else int(self.saturated)  # the readings the cycle ran on (a fault's too)
        ekf = self._ekf()
        var = ekf.roll_variance_deg2() if ekf is not None and ekf.initialised else 0.0
        outs = [
            f.encode("PIL_Attitude", {"PilRoll": a.roll, "PilPitch": a.pitch}),
            f.encode("PIL_State", {
                "PilYaw": a.yaw, "PilStepEcho": counter, "PilValid": int(a.valid), "PilFallback": int(a.fallback),
                "PilGpsAccepted": gps_acc, "PilGpsRejected": gps_rej, "PilMagAccepted": mag_acc,
                "PilMagRejected": mag_rej, "PilInputStale": flags.get("stale", 0),
                "PilInputSaturated": saturated, "PilInputsFresh": flags.get("fresh", 0),
                "PilStepLost": int(self._pil_step_lost)}),
            f.encode("PIL_Filter", {"PilFilterTime": self.scheduler.stats.last_task_ns.get("filter", 0) * 1e-6,
                                    "PilRollVar": min(float(var), 3.4e38), "PilFilterStep": counter}),
        ]
        if ekf is not None and ekf.n_bg and ekf.initialised:
            bx, by, bz = (float(v) * RAD for v in ekf.x[6:9])
            outs.append(f.encode("PIL_Bias", {"PilBiasGx": bx, "PilBiasGy": by, "PilBiasGz": bz,
                                              "PilBiasStep": counter}))
        for out in outs:
            self._send(out)
        self._pil_last_outputs = outs

    def _send_mag(self) -> None:
        raw, comp = self.mag_raw, self.mag_comp
        self._mag_counter = (self._mag_counter + 1) & 0xFF
        if raw is None or comp is None:
            zero = {"MagX": 0.0, "MagY": 0.0, "MagZ": 0.0}
            self._send(self.frames.encode("IMU_Mag", {**zero, "MagValid": 0, "MagSaturated": 0, "MagDisturbed": 0,
                                                      "MagCounter": self._mag_counter}))
            return
        mx, my, mz = comp.tolist()
        limit = 327.67
        norm = math.sqrt(mx * mx + my * my + mz * mz)
        ref = self._mag_field_norm
        self._send(self.frames.encode("IMU_Mag", {
            "MagX": mx, "MagY": my, "MagZ": mz, "MagValid": 1,
            "MagSaturated": int(max(abs(mx), abs(my), abs(mz)) > limit),
            "MagDisturbed": int(ref > 0 and abs(norm - ref) > 0.2 * ref), "MagCounter": self._mag_counter}))
        rx, ry, rz = raw.tolist()
        self._send(self.frames.encode("IMU_MagRaw", {
            "MagRawX": rx, "MagRawY": ry, "MagRawZ": rz,
            "MagRawSaturated": int(max(abs(rx), abs(ry), abs(rz)) >= MAG_FULL_SCALE_UT), "MagRawCounter": self._mag_counter}))

    def _send_status(self, now: int) -> None:
        st = self.scheduler.stats
        code = self.filter.code if self.filter is not None else 0
        send_failed = self._last_send_error_ns is not None and now - self._last_send_error_ns < SEND_ERROR_HOLD_NS
        self._status_counter = (self._status_counter + 1) & 0xFF
        self._send(self.frames.encode("IMU_Status", {
            "CycleTimeLast": st.last_period_ns * 1e-6, "CycleTimeMax": st.max_period_ns * 1e-6,
            "OverrunCount": min(st.overruns, 65535), "ActiveFilter": code,
            "FallbackActive": int(self.attitude.fallback), "ErrSendFailed": int(send_failed),
            "ErrStoreCorrupt": int(self.store_status == "corrupt"), "ErrStoreWrite": int(self.store_write_failed),
            "ConfigUnlocked": int(self.server.unlocked(now)), "FrameCounter": self._status_counter & 0x3F,
            "Mode": self.mode}))
        tasks = st.last_task_ns
        self._send(self.frames.encode("IMU_StatusTasks", {
            "TaskReadTime": tasks.get("read", 0) * 1e-6, "TaskFilterTime": tasks.get("filter", 0) * 1e-6,
            "TaskTransmitTime": tasks.get("transmit", 0) * 1e-6, "ConfigCrc": self.config_crc}))
        if self.mode != NORMAL or self.pil.counters.total_rejected():
            c = self.pil.counters
            self._send(self.frames.encode("PIL_Status", {
                "PilStepsLost": min(c.lost, 65535), "PilStepsRepeated": min(c.repeated, 65535),
                "PilInputsLate": min(c.late, 65535), "PilFramesRejected": min(c.total_rejected(), 65535)}))
        self._send(self.frames.encode("SIM_HostStatus", {
            "HostStallCount": min(st.host_stalls, 65535), "HostStallLast": st.last_host_stall_ns * 1e-6,
            "HostStallMax": st.max_host_stall_ns * 1e-6, "HostLatenessMax": st.max_lateness_ns * 1e-6}))
        self._send(self.frames.encode("IMU_Health", self.health(now)))
        self._saturated_accel = self._saturated_gyro = False
        plan = self.faults
        self._send(self.frames.encode("SIM_FaultStatus", {
            "FaultActiveMask": plan.active_mask, "FaultsStarted": min(plan.counters.started, 65535),
            "FaultsEnded": min(plan.counters.ended, 65535), "FaultRxDropped": min(plan.counters.rx_dropped, 65535)}))

    def health(self, now: int) -> dict[str, int]:
        """The IMU_Health signals at ``now`` (ns): the counters, and the flags of the sensors and the bus (the
        sensors' on the read task's time: in pil-lockstep the steps')."""
        t = (now - self.t0_ns) * 1e-9
        ts = self._task_time(t)
        ekf = self._ekf()
        if ekf is not None:
            rejected = ekf.rejected.get("gps", 0) + ekf.skipped.get("gps", 0)
            if rejected != self._gps_rejected_seen:
                self._gps_rejected_seen = rejected
                self._gps_rejected_t = ts
        fix = self._last_fix_t
        gps_expected = fix is not None or (self.board.gps is not None and self.mode == NORMAL
                                           and self.remote is None and not self.scenario.recorded)
        sensing = self.remote is None  # the estimator's sensors are the sensor board's (its own IMU_Health)
        return {
            "TxFailCount": min(self.send_errors, 65535), "RxOverflowCount": min(self.rx_overflows, 65535),
            "SensorReadErrors": min(self.sensor_read_errors, 65535), "RxErrorCount": min(self.rx_errors, 255),
            "AccelStuck": int(sensing and self._accel_stuck), "GyroStuck": int(sensing and self._gyro_stuck),
            "AccelSaturated": int(self._saturated_accel), "GyroSaturated": int(self._saturated_gyro),
            "ErrSensorRead": int(ts - self._read_error_t < HEALTH_HOLD_S),
            "ErrRxOverflow": int(t - self._rx_overflow_t < HEALTH_HOLD_S),
            "GpsLost": int(gps_expected and ts - (fix if fix is not None else 0.0) > GPS_LOST_S),
            "GpsRejected": int(ts - self._gps_rejected_t < HEALTH_HOLD_S)}

    # --- running ---------------------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None, cycles: int | None = None,
            should_stop: Callable[[], bool] | None = None) -> None:
        """Run until ``duration_s`` passed, ``cycles`` cycles ran, or ``should_stop()``. On the timer in normal and
        pil-realtime mode; in pil-lockstep one cycle per step frame as they arrive (offline: as they were injected,
        and no longer than there are frames)."""
        until = None if duration_s is None else self.clock.now_ns() + int(duration_s * 1e9)
        st = self.scheduler.stats
        start = st.cycles

        def stop() -> bool:
            return should_stop is not None and should_stop()

        while not stop():
            left = None if cycles is None else cycles - (st.cycles - start)
            if left is not None and left <= 0:
                break
            if until is not None and self.clock.now_ns() >= until:
                break
            if self.mode == LOCKSTEP:
                if self.port is not None:
                    self._lockstep_wait(0.05)
                    continue
                if not self._inbox:  # offline: the frames injected are all there is to wait for
                    break
                self._on_frame(self._inbox.popleft(), self.clock.now_ns())
                if self._reset_pending:
                    self._reset_pending = False
                    self.boot()
                continue
            self.scheduler.run(cycles=left, until_ns=until, should_stop=lambda: stop() or self.mode == LOCKSTEP)
            if self.mode != LOCKSTEP:
                break

    def _lockstep_wait(self, timeout: float) -> None:
        """pil-lockstep: wait for a frame; a step runs its cycle, a configuration request is answered at once."""
        msg = self._recv(timeout)
        if msg is not None and msg is not _RX_ERROR:
            self._on_frame(msg, self.clock.now_ns())
            if self._reset_pending:  # a Reset answered between steps
                self._reset_pending = False
                self.boot()
