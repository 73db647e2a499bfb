r"""The processor's execution time: what each of the three tasks costs on the board's MCU (thesis section 3.6).

On the host the tasks take microseconds; on the thesis' dsPIC33EP (16-bit, 70 MIPS, no FPU) the EKF+GPS cycle took
35 ms (frames at about 28 Hz instead of 100) and the EKF+magnetometer cycle up to 100 ms (10 Hz); the filter moved to
an STM32G4 (32-bit, 170 MHz, single-precision FPU) fed with the IMU board's readings over CAN. This module gives the
scheduler's cost hook (:data:`vimu.firmware_sim.scheduler.CostModel`) a model of that: the emulated execution time of a
task is *derived* from what the task did this cycle, not tabled per configuration:

* **read**: the sensor transfers at their bus clock (BMI160 on SPI: a 12-byte burst of accel and gyro and the
  2-byte temperature; the BM1422 magnetometer on I2C: register address, repeated start, 6 bytes; a GPS velocity
  or the sensor board's frames from the CAN controller's RX buffers), the raw-to-physical conversions, the
  temperature compensation (eq. 3.15, when set) and the zero offsets;
* **filter**: the floating-point operations of the step that ran (:func:`filter_ops`, from what the filter reports
  it computed, :meth:`vimu.firmware_sim.filters.base.Filter.work`): the EKF's prediction every cycle (state dimension
  ``n``), each measurement update that ran (dimension ``m``: the GPS velocity on its 10 Hz cycles, the GPS course
  above 5 m/s, the magnetometer on every cycle with a reading; one rejected at the chi-square gate costs its
  innovation, S and the gate only), the backup filter beside it (its angles only when output);
* **transmit**: the frames queued to the CAN controller (a transmit buffer each, its signals scaled to int16).

Operation counts (:class:`Ops`). The matrix expressions are counted as code generated from them runs them: dense,
``n x n`` by ``n x n`` products at ``n^3`` multiply-adds, whatever zeros they hold (Embedded Coder does not exploit
the structure of a Jacobian). One prediction (eq. 3.7, A_k of eq. 3.13):

    4 n^3 (A P A^T) + 2 n^2 (A = I + dt F, P + Q) + 3 nnz(F) + 114 (x + dt f(x, u), Q's M M^T) flops,
    7 trig (sin and cos of the three angles, tan theta), 2 divisions

One update of dimension ``m`` (eqs. 3.8-3.12, ``P = (I - K H) P^-`` then symmetrised, as the firmware does):

    H P: 2 m n^2, (H P) H^T: 2 m^2 n, S^-1: 2 m^3 (+ m divisions), P H^T: 2 m n^2, K: 2 m^2 n, h and y~: 2 m n + m,
    the chi-square gate: 2 m^2 + 2 m, x: 2 n m + n, K H: 2 m n^2, I - K H: n^2, (I - K H) P: 2 n^3, symmetrise 2 n^2

The magnetometer's model ``h = R(Theta) m`` and its Jacobian (eq. 2.28) are counted as the expanded symbolic
expressions (:data:`MAG_MODEL_TERMS`), every sine and cosine evaluated where it appears, as a symbolic toolbox
writes them out without common subexpressions: 98 trig calls per update (29 for h, 69 for the three partial
derivatives). The prediction's A_k, by contrast, is written in closed form over shared sines and cosines (thesis
eq. 3.13, and the Simulink model's rotation blocks): 7 calls.

Why that asymmetry: it is the reading of the two thesis figures under which both come out with positive costs per
operation. With the GPS (an update of 1,566 flops ten times a second of real time) the mean cycle is 35 ms, with the
magnetometer (an update of 1,566 + 145 flops on every cycle) 100 ms: the magnetometer cycle costs the
prediction plus 65 ms more than the GPS configuration's average. Linear algebra of the same dimension cannot make
that difference (the two updates are the same size); the magnetometer's trigonometry does, at 32,000 cycles per
call, and the prediction can then hold only a few such calls (with 98 there too, no positive cost per flop fits both
figures). It is a hypothesis about code the thesis does not show, calibrated on the two numbers it does.

The MCUs (:data:`MCUS`; cost per operation in CPU cycles, and the clock):

* ``dspic33ep``: the thesis' board as first built (dsPIC33EP512MU810, 70 MIPS, no FPU: soft float). Calibrated on
  the thesis' 6-state filters, with the complementary filter as backup (the thesis' firmware): 1,200 cycles per
  add or multiply and 32,000 per trig call reproduce ekf-gps at 100 Hz with cycles of 25.6 ms (prediction only)
  and 52.6 ms (GPS update), a mean of 35.0 ms (28.5 Hz), and ekf-mag at 99.5 ms (10 Hz), on the static bench
  (the constants are the best fit of a grid search over the node in virtual time). These are effective costs of the
  generated code as first compiled, not of a soft-float library routine alone: they include the generated loops'
  indexing, the 16-bit core's moves of 32-bit values, the calls (a hypothesis: the thesis gives no breakdown). A
  trig call at about 27 flops is a polynomial with its range reduction. Division and square root: 4 flops each. The
  CF's filter task takes 2.7 ms (fits 10 ms), ahrs' 9.9 ms (its cycle 10.6 ms: just does not).
* ``dspic33ep-opt``: the same board after the thesis' optimisation (the Performance Advisor with execution time as
  target, and the task management redesigned): the same operations at 372 cycles per flop and 9,920 per trig call
  (x 0.31, the factor that brings the GPS configuration's update cycle under the 20 ms the thesis reached: 16.5 ms).
  At ``rate 50`` ekf-gps holds its 20 ms cycle without an overrun; ekf-mag still needs 31 ms ("the optimizations
  ... were not sufficient").
* ``stm32g4``: the STM32G491RE demo board (Cortex-M4F, 170 MHz, single-precision FPU): 3 cycles per flop (the
  FPU's multiply-accumulate with its loads in a generated loop), 14 per division or square root (VDIV, VSQRT),
  120 per trig call (a single-precision library sine). ekf-mag fits in well under a millisecond.
* ``host``: no emulated time (today's behaviour: the tasks cost what they cost on the host).

Bus transfers take their bit time (SPI at 10 MHz, I2C at 400 kHz: 9 bits a byte) plus a transaction's set-up; the
CAN controller's buffers cost a fixed number of cycles per frame. The figures the model predicts for the
configurations the thesis did not measure are in the README (``vimu mcu --table``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from vimu.firmware_sim import HARDWARE_REVISION, params
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.filters.base import Work

@dataclass(frozen=True)
class Ops:
    """Floating-point work: adds and multiplies (``flops``), divisions, square roots, trig calls."""

    flops: int = 0
    divs: int = 0
    sqrts: int = 0
    trigs: int = 0

    def __add__(self, other: Ops) -> Ops:
        return Ops(self.flops + other.flops, self.divs + other.divs, self.sqrts + other.sqrts,
                   self.trigs + other.trigs)

    def __mul__(self, k: int) -> Ops:
        return Ops(self.flops * k, self.divs * k, self.sqrts * k, self.trigs * k)


@dataclass(frozen=True)
class Mcu:
    """One processor: its clock and the cycles each operation costs there."""

    name: str
    part: str
    #: the Identify answer's HwRevision (DBC value table)
    hw_revision: int
    clock_hz: float
    flop_cycles: float
    div_cycles: float
    sqrt_cycles: float
    trig_cycles: float
    #: the precision its filters compute in unless told otherwise
    precision: str = "float32"
    spi_hz: float = 10e6
    i2c_hz: float = 400e3
    #: set-up of one SPI or I2C transaction (chip select, start condition, the driver's call)
    transaction_cycles: float = 200.0
    #: one frame into (or out of) a CAN controller buffer
    can_frame_cycles: float = 100.0
    #: the firmware build's defaults that differ from the parameter table's (a Defaults command restores these)
    defaults: dict[str, str] = field(default_factory=dict)
    summary: str = ""

    @property
    def emulated(self) -> bool:
        """Whether tasks cost emulated time on this MCU (not on the host)."""
        return self.clock_hz > 0

    def ns(self, ops: Ops, extra_cycles: float = 0.0) -> int:
        """The execution time of ``ops`` (plus ``extra_cycles``), in ns."""
        if not self.emulated:
            return 0
        cycles = (ops.flops * self.flop_cycles + ops.divs * self.div_cycles + ops.sqrts * self.sqrt_cycles
                  + ops.trigs * self.trig_cycles + extra_cycles)
        return int(round(cycles * 1e9 / self.clock_hz))

    def spi_ns(self, n_bytes: int) -> int:
        return int(round(n_bytes * 8 * 1e9 / self.spi_hz + self.transaction_cycles * 1e9 / self.clock_hz))

    def i2c_ns(self, n_bytes: int) -> int:
        # 8 bits and the acknowledge per byte, the start, repeated start and stop conditions
        return int(round((n_bytes * 9 + 3) * 1e9 / self.i2c_hz + self.transaction_cycles * 1e9 / self.clock_hz))

    def describe(self) -> str:
        return f"{self.name} ({self.summary})"

    def config(self) -> Config:
        """The firmware build's default configuration: the parameter table's, with this build's own (the dsPIC
        builds run the thesis' 6-state filters with the complementary filter as backup)."""
        config = Config()
        if self.defaults:
            config.update_raw({name: params.get(name).parse(text) for name, text in self.defaults.items()})
        return config


# the thesis' build of the dsPIC firmware: no bias states, the complementary filter as backup, its fallback rule (4.1)
_THESIS_BUILD = {"ekf-bias": "none", "ekf-backup": "cf", "ekf-fallback": "thesis"}

MCUS: dict[str, Mcu] = {
    "host": Mcu("host", "the host's CPU", HARDWARE_REVISION, 0.0, 0, 0, 0, 0, precision="float64",
                summary="the host's own speed, no emulated time"),
    "dspic33ep": Mcu("dspic33ep", "dsPIC33EP512MU810", 2, 70e6, 1200.0, 4800.0, 4800.0, 32000.0,
                     defaults=dict(_THESIS_BUILD),
                     summary="dsPIC33EP512MU810, 16-bit, 70 MIPS, soft float, the thesis' firmware as first built"),
    "dspic33ep-opt": Mcu("dspic33ep-opt", "dsPIC33EP512MU810", 3, 70e6, 372.0, 1488.0, 1488.0, 9920.0,
                         defaults=dict(_THESIS_BUILD),
                         summary="dsPIC33EP512MU810, the thesis' optimised firmware (execution-time target)"),
    "stm32g4": Mcu("stm32g4", "STM32G491RE", 4, 170e6, 3.0, 14.0, 14.0, 120.0, can_frame_cycles=60.0,
                   summary="STM32G491RE, Cortex-M4F, 170 MHz, single-precision FPU"),
}


#: the names ``--mcu`` takes, in order
NAMES = tuple(MCUS)


def by_hw_revision(revision: int) -> Mcu | None:
    """The build whose Identify answers ``revision`` (HwRevision), or None for one this emulator does not know."""
    return next((m for m in MCUS.values() if m.hw_revision == revision), None)


def get(name: str) -> Mcu:
    try:
        return MCUS[name]
    except KeyError:
        raise ValueError(f"unknown MCU {name!r}; known: {', '.join(NAMES)}") from None


# --- operation counts ------------------------------------------------------------------------------------------
def ekf_predict_ops(n: int, n_bg: int = 0, n_ba: int = 0) -> Ops:
    """Eq. 3.7 with A_k of eq. 3.13, dense: see the module docstring."""
    nnz_f = 14 + 9 * (n_bg > 0) + 9 * (n_ba > 0)
    return Ops(flops=4 * n ** 3 + 2 * n * n + 3 * nnz_f + 114, divs=2, trigs=7)


def ekf_update_ops(n: int, m: int) -> Ops:
    """Eqs. 3.8-3.12 of dimension ``m`` on ``n`` states, dense: see the module docstring."""
    flops = (2 * m * n * n + 2 * m * m * n + 2 * m ** 3 + 2 * m * n * n + 2 * m * m * n + 2 * m * n + m
             + 2 * m * m + 2 * m + 2 * n * m + n + 2 * m * n * n + n * n + 2 * n ** 3 + 2 * n * n + m)
    return Ops(flops=flops, divs=m)


#: ``h = R(Theta) m`` and its three partial derivatives, expanded: per entry of R (body <- NED, ZYX) and of
#: dR/dphi, dR/dtheta, dR/dpsi, the number of trig factors of each monomial (each multiplies one component of m)
MAG_MODEL_TERMS: dict[str, tuple[tuple[int, ...], ...]] = {
    # R = [[ct cp, ct sp, -st], [sf st cp - cf sp, sf st sp + cf cp, sf ct],
    #      [cf st cp + sf sp, cf st sp - sf cp, cf ct]]
    "R": ((2,), (2,), (1,), (3, 2), (3, 2), (2,), (3, 2), (3, 2), (2,)),
    "dR/dphi": ((), (), (), (3, 2), (3, 2), (2,), (3, 2), (3, 2), (2,)),
    "dR/dtheta": ((2,), (2,), (1,), (3,), (3,), (2,), (3,), (3,), (2,)),
    "dR/dpsi": ((2,), (2,), (), (3, 2), (3, 2), (), (3, 2), (3, 2), ()),
}


def mag_model_ops() -> Ops:
    """h and its Jacobian as written out: each trig factor a call; a monomial of k factors is k - 1 multiplies,
    one more by the field component and an add. 98 calls, 140 flops, plus the magnitude check (|m|, 5 flops and
    a square root)."""
    trigs = sum(k for terms in MAG_MODEL_TERMS.values() for entry in terms for k in entry)
    flops = sum(k + 1 for terms in MAG_MODEL_TERMS.values() for entry in terms for k in entry)
    return Ops(flops=flops + 5, sqrts=1, trigs=trigs)


#: the complementary filter's step (eq. 3.5): the accelerometer angles (two atan2, a square root), the Euler rates
#: (M omega with tan and 1/cos), the blend and the yaw integration
CF_OPS = Ops(flops=40, divs=2, sqrts=1, trigs=4)
#: ahrs' step: the quaternion strapdown (|omega|, sin and cos of the half angle, a product, a normalisation), the
#: specific force rotated into the gyro frame and low-passed (a second-order section per axis), rotated onto the
#: down axis (the correction quaternion: a square root), the rest detector, the speed's centripetal term
AHRS_OPS = Ops(flops=260, divs=4, sqrts=4, trigs=2)
#: ahrs' heading from the magnetometer: the field rotated into the horizontal, its norm and dip checks, atan2
AHRS_MAG_OPS = Ops(flops=60, divs=2, sqrts=2, trigs=2)
#: the Euler angles out of a quaternion (two atan2, an asin)
QUAT_EULER_OPS = Ops(flops=20, trigs=3)
#: the GPS course update's own measurement (its atan2 and the speed's square root)
COURSE_OPS = Ops(flops=6, sqrts=1, trigs=1)
#: BMI160 counts to g and deg/s and the temperature (6 int-to-float conversions and scales, the temperature)
IMU_CONVERSION_OPS = Ops(flops=16)
#: eq. 3.15 on six axes: the cubic in T (Horner: 3 multiply-adds) and the subtraction, T's powers once
TEMP_COMP_OPS = Ops(flops=6 * 7 + 3)
#: the zero offsets subtracted from six axes
ZERO_OPS = Ops(flops=6)
#: a frame's signals scaled to their raw integers (4 signals: a multiply and a rounding each)
FRAME_OPS = Ops(flops=8)
#: a received frame's signals to physical values (3 signals)
RX_FRAME_OPS = Ops(flops=6)


def ekf_gated_ops(n: int, m: int) -> Ops:
    """An update stopped at the chi-square gate: H P, (H P) H^T, S^-1, the innovation and its distance only."""
    return Ops(flops=2 * m * n * n + 2 * m * m * n + 2 * m ** 3 + 2 * m * n + m + 2 * m * m + 2 * m + m, divs=m)


def joseph_extra_ops(n: int, m: int) -> Ops:
    """What the Joseph form adds to ``(I - K H) P``: the product by ``(I - K H)^T`` and ``K R K^T``."""
    return Ops(flops=2 * n ** 3 + 2 * n * m * m + 2 * n * n * m + n * n)


def filter_ops(filt: Any, sample: Any = None) -> Ops:
    """The operations of ``filt``'s last step, from what it reports it computed (:meth:`Filter.work`)."""
    return work_ops(filt.work())


def work_ops(w: Work, output: bool = True) -> Ops:
    """Operation counts of one :class:`~vimu.firmware_sim.filters.base.Work` record; ``output``: the step's angles
    were computed (a backup's only in a fallback)."""
    if w.filter == "cf":
        ops = CF_OPS
    elif w.filter == "ahrs":
        ops = AHRS_OPS
        if any(kind == "mag" and m for kind, m in w.updates + w.gated):
            ops = ops + AHRS_MAG_OPS
        if output:
            ops = ops + QUAT_EULER_OPS
    else:
        n = w.n
        if not w.predicted:  # waiting for its first fix, or initialising from it
            ops = Ops(flops=4 * n * n, trigs=3)
        else:
            biases = (n - 6) // 3
            ops = ekf_predict_ops(n, int(biases >= 1), int(biases >= 2))
        for kind, m in w.updates:
            ops = ops + ekf_update_ops(n, m) + _measurement_ops(kind)
            if w.joseph:
                ops = ops + joseph_extra_ops(n, m)
        for kind, m in w.gated:
            ops = ops + (ekf_gated_ops(n, m) + _measurement_ops(kind) if m else MAG_NORM_OPS)
    if w.backup is not None:
        ops = ops + work_ops(w.backup, output=w.fallback)
    return ops


def _measurement_ops(kind: str) -> Ops:
    if kind == "mag":
        return mag_model_ops()
    if kind == "course":
        return COURSE_OPS
    return Ops()


#: the magnetometer magnitude check alone (a sample off the reference field, not used)
MAG_NORM_OPS = Ops(flops=5, sqrts=1)


# --- the cost hook ---------------------------------------------------------------------------------------------
class Board(Protocol):
    """What the cost model reads of the node after each task (the node satisfies it)."""

    filter: Any
    sample: Any
    frames_sent: int

    def cycle_inputs(self) -> CycleInputs: ...


@dataclass
class CycleInputs:
    """What the read-sensors task fetched this cycle."""

    #: the BMI160 was read (SPI)
    imu: bool = False
    #: the magnetometer was read (I2C)
    mag: bool = False
    #: frames taken from the CAN controller's RX buffers (GPS, wheel speed, the sensor board's, PIL inputs)
    rx_frames: int = 0
    #: the temperature compensation ran
    temp_comp: bool = False
    #: no readings this cycle (a PIL mode waiting): nothing was converted
    idle: bool = False
    #: the filter task stepped the filter (not on the sensor board of the two-board setup, nor when idle)
    filtered: bool = False


class TaskCosts:
    """The scheduler's :data:`~vimu.firmware_sim.scheduler.CostModel` for ``mcu``: the emulated ns of the task just run
    on ``board``. Keeps the last cycle's figures per task (``last_ns``) for reports."""

    #: BMI160 burst read of accel and gyro (address + 12 bytes) and of the temperature (address + 2 bytes)
    IMU_SPI_BYTES = (13, 3)
    #: BM1422: register address written, repeated start, the address again and 6 data bytes
    MAG_I2C_BYTES = 9

    def __init__(self, mcu: Mcu, board: Board) -> None:
        self.mcu = mcu
        self.board = board
        self._sent_before = board.frames_sent
        self.last_ns: dict[str, int] = {}

    def __call__(self, task: str) -> int:
        mcu, b = self.mcu, self.board
        if not mcu.emulated:
            return 0
        if task == "read":
            ns = self._read_ns(b.cycle_inputs())
        elif task == "filter":
            inputs = b.cycle_inputs()
            ops = filter_ops(b.filter, b.sample) if inputs.filtered and b.filter is not None else Ops()
            ns = mcu.ns(ops)
        elif task == "transmit":
            frames = b.frames_sent - self._sent_before
            ns = mcu.ns(FRAME_OPS * frames, frames * mcu.can_frame_cycles)
        else:
            ns = 0
        self._sent_before = b.frames_sent
        self.last_ns[task] = ns
        return ns

    def _read_ns(self, c: CycleInputs) -> int:
        mcu = self.mcu
        ns = 0
        ops = Ops()
        if c.imu:
            ns += sum(mcu.spi_ns(n) for n in self.IMU_SPI_BYTES)
            ops = ops + IMU_CONVERSION_OPS
        if c.mag:
            ns += mcu.i2c_ns(self.MAG_I2C_BYTES)
            ops = ops + Ops(flops=9)  # counts to uT and the hard-iron offsets
        if c.temp_comp:
            ops = ops + TEMP_COMP_OPS
        if not c.idle:
            ops = ops + ZERO_OPS
        ops = ops + RX_FRAME_OPS * c.rx_frames
        return ns + mcu.ns(ops, c.rx_frames * mcu.can_frame_cycles)
