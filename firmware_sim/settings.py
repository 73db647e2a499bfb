"""The board's configuration side, what the 0x0E5 server acts on (:class:`~vimu.firmware_sim.protocol.Device`).

The RAM configuration, booted from the non-volatile store (:mod:`~vimu.firmware_sim.nvconfig`), and made effective
on the board at once: the frame IDs, the cycle rate, the BMI160's ranges and cut-offs, the filter (built anew when a
parameter it is built from changes, its state kept otherwise), the compensation (eqs. 3.14-3.15), the mode. The bit
rate alone waits for a reset. Saved, restored to the build's defaults, zeroed (the command or the zero-offset pin).
"""
from __future__ import annotations

import logging
import math
from typing import Protocol
from collections.abc import Callable

from vimu.firmware_sim import filters, kernels
from vimu.firmware_sim.compensation import Compensation
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.errors import ConfigError
from vimu.firmware_sim.filters.ekf import Ekf
from vimu.firmware_sim.filters.supervisor import Supervised
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.nvconfig import StoredConfig
from vimu.firmware_sim.scheduler import Scheduler
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.firmware_sim.sensors.wheel import WheelInput

log = logging.getLogger("vimu.node")
#: the parameters the filter is built from: a change of any restarts the filter
FILTER_BUILT_FROM = ("FilterType", "CfAlpha", "MagFieldN", "MagFieldE", "MagFieldD", "EkfTimeout", "EkfRollVarMax",
                     "EkfAccelNoise", "EkfGyroNoise", "EkfGpsNoise", "EkfMagNoise", "EkfBiasStates", "EkfBackup",
                     "EkfFallbackRule", "Mode")


class Configurable(Protocol):
    """What the settings act on of the node."""

    @property
    def frames(self) -> Frames: ...
    @property
    def scheduler(self) -> Scheduler: ...
    @property
    def board(self) -> SensorBoard: ...
    @property
    def comp(self) -> Compensation: ...
    @property
    def wheel(self) -> WheelInput: ...
    @property
    def mode(self) -> int: ...

    def power_on(self) -> None: ...  # the cycle's state afresh: 0x0E5 locked, no previous sample, no zero offsets
    def install_rx_filters(self) -> None: ...
    def enter_mode(self, mode: int) -> None: ...


class BoardSettings:
    """The configuration in RAM and what it built (the filter, the ranges, the CRC); boots, saves and restores it."""

    def __init__(self, node: Configurable, stored: StoredConfig, precision: str) -> None:
        self.node, self.stored, self.precision = node, stored, precision
        #: the Identify answer's HwRevision: the processor (DBC value table)
        self.hw_revision = stored.mcu.hw_revision
        self.config = Config()
        self.filter: filters.Filter | None = None
        self._built_from: tuple[int, ...] = ()
        self.accel_range = self.gyro_range = 0
        self.mag_field_norm, self.config_crc = 0.0, 0
        #: the bit rate the controller runs (kbit/s), and the boots so far
        self.active_bitrate = self.boots = 0
        #: called with the new bit rate (bit/s) when a reset makes a changed bit rate effective
        self.on_bitrate_change: Callable[[int], None] | None = None
        #: built while the kernels compile in the background: numpy code until the first cycle after it
        self._kernels_pending = kernels.deferred()
        #: a Reset was answered: the node reboots at the end of its cycle
        self._zero_input = self.reset_pending = False

    def boot(self) -> None:
        """Power-on or reset: load the non-volatile store, apply it, lock the configuration."""
        self.config = self.stored.load(quiet=not self.boots)
        self.filter = None
        self.node.power_on()
        self.apply_config()
        bitrate = int(self.config.value("bitrate"))
        if self.boots and bitrate != self.active_bitrate:
            log.info("CAN bit rate now %d kbit/s", bitrate)
            if self.on_bitrate_change is not None:
                self.on_bitrate_change(bitrate * 1000)
        self.active_bitrate = bitrate
        self.node.scheduler.stats.reset_counters()
        self.boots += 1

    def apply_config(self) -> None:
        """Make the RAM configuration effective (all parameters but the bit rate act at once)."""
        cfg, n = self.config, self.node
        wheel_id = n.frames.wheel_id
        n.frames.set_base(cfg.raw["CanBaseId"], cfg.raw["WheelSpeedId"])
        if n.frames.wheel_id != wheel_id:
            n.install_rx_filters()
        n.wheel.source, n.wheel.crown = int(cfg.raw["WheelSpeedSource"]), float(cfg.value("wheel-crown"))
        rate = float(cfg.value("rate"))
        n.scheduler.period_ns = round(1e9 / rate)
        self.accel_range, self.gyro_range = int(cfg.value("accel-range")), int(cfg.value("gyro-range"))
        n.board.imu.configure(self.accel_range, self.gyro_range, float(cfg.value("accel-cutoff")),
                              float(cfg.value("gyro-cutoff")), rate)
        key = tuple(cfg.raw[name] for name in FILTER_BUILT_FROM)
        if self.filter is None or key != self._built_from:
            self.filter = filters.make(cfg.raw["FilterType"], cfg, dtype=self.precision)
            self._built_from = key
        n.comp.configure(cfg, self.accel_range, self.gyro_range)
        if int(cfg.raw["Mode"]) != n.mode:
            n.enter_mode(int(cfg.raw["Mode"]))
        self.mag_field_norm = math.sqrt(sum(float(cfg.value(f"mag-field-{a}")) ** 2 for a in "ned"))
        self.config_crc = cfg.crc16()

    def ekf(self) -> Ekf | None:
        """The EKF the filter runs (inside its CF-backup supervisor), None for the CF."""
        inner = self.filter.ekf if isinstance(self.filter, Supervised) else self.filter
        return inner if isinstance(inner, Ekf) else None

    def restart_filter(self) -> None:
        """The filter afresh after wrong rates; an EKF levels in motion (the centripetal and braking accelerations)."""
        if self.filter is not None:
            self.filter.reset()
        ekf = self.ekf()
        if ekf is not None:
            ekf.start_in_motion()

    def use_kernels_when_built(self) -> None:
        """At the start of a cycle, once the background compile is over: the sensors and the filter switch to the
        compiled kernels, their state carried over (the same equations: the run goes on as it would have)."""
        if not self._kernels_pending or kernels.deferred():
            return
        self._kernels_pending = False
        k = kernels.load()
        if k is None:  # the compile failed (said): the numpy code goes on
            return
        self.node.board.use_kernels(k)
        if self.filter is not None:
            self.filter.use_kernels(k)
        took = kernels.background_seconds()
        log.info("the filters and sensors run the compiled kernels from cycle %d on (compiled in the background in "
                 "%.1f s)", self.node.scheduler.stats.cycles, took if took is not None else 0.0)

    def save(self) -> None:
        """The RAM configuration into the store (StoreError, and ErrStoreWrite set, when it cannot be)."""
        self.stored.save(self.config)

    def defaults(self) -> Config:
        """The firmware build's defaults: the parameter table's, with the MCU build's own."""
        return self.stored.defaults()

    def restore_defaults(self) -> None:
        """The build's defaults in RAM; the unlock key stays (a security setting, not a parameter)."""
        key = self.config.unlock_key
        self.config = self.defaults()
        self.config.unlock_key = key
        self.apply_config()

    def request_reset(self) -> None:
        self.reset_pending = True

    def zero(self) -> None:
        """Capture the current offsets: the mean of the last readings becomes (0, 0, -1 g) and 0 deg/s."""
        self.config.zero_accel, self.config.zero_gyro = self.node.comp.zero_offsets()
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
