"""The lab's devices as bus nodes (thesis 4.2.4, 4.3.4): the stepper rig (the motor and the Arduino that counts its
steps) and the GPS node (the lab has no sky: velocities from the motion plus noise). Each is a small periodic device
on the bus, run by the firmware's own three-task scheduler (one task here) on a real or a virtual clock, and each can
be replaced by a real one that sends the same frames (``dbc/vimu.dbc``: RIG_State, RIG_Command, GPS_Velocity).

**The rig** (:class:`StepperRig`, ``vimu rig``) runs a motion profile: the stepper scenario's seeded sweeps or a
step list (:func:`vimu.firmware_sim.scenarios.stepper.read_steps`), several of them selectable. Every 10 ms it sends
``RIG_State``: the shaft angle it knows from the steps, the mean rate over the last period (the steps in it), the
time into the profile, whether it runs and has ended. It starts stopped at the profile's start (``autostart``: at
once) and obeys ``RIG_Command``: stop (hold), start (run or resume), rewind, select a profile. A profile runs once and
ends (RigDone), at rest where it ended; ``loop`` repeats it.

**The GPS node** (:class:`GpsNode`, ``vimu gps``) gives a fix every 100 ms: the velocity of its motion source (the
rig's motion as RIG_State tells it, :class:`~vimu.firmware_sim.scenarios.rig.RigMotion`, or any scenario run on its own
clock) plus the GPS model's noise (:class:`~vimu.firmware_sim.sensors.gps.Gps`, on the stream a board of the same seed
draws its own fixes from, :func:`~vimu.firmware_sim.sensors.gps.gps_stream`), with dropouts and outages (GpsFix 0) and
degraded windows (the noise times a factor, GpsFix 2). On the rig the IMU turns about an axis through itself: its
velocity is zero, a lever arm ``r`` (body axes, m) gives ``omega x r`` in NED.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from collections.abc import Callable, Iterator

import can
import numpy as np
from cantools.database.errors import DecodeError

from vimu.firmware_sim.clock import Clock
from vimu.firmware_sim.frames import Frames, accept_only
from vimu.firmware_sim.kinematics import rotation_ned_to_body
from vimu.firmware_sim.scenarios import Scenario
from vimu.firmware_sim.scenarios.rig import RigMotion
from vimu.firmware_sim.scenarios.stepper import Stepper
from vimu.firmware_sim.scheduler import Scheduler
from vimu.firmware_sim.sensors.gps import Gps, gps_stream
from vimu.firmware_sim.units import DEG, RAD

log = logging.getLogger(__name__)

PERIOD_NS = 10_000_000
FRAMES = Frames()
RIG_STATE_ID = FRAMES.frame_id("RIG_State")
RIG_COMMAND_ID = FRAMES.frame_id("RIG_Command")
GPS_VELOCITY_ID = FRAMES.frame_id("GPS_Velocity")
STOP, START, REWIND, SELECT = 0, 1, 2, 3
COMMANDS = {"stop": STOP, "start": START, "rewind": REWIND, "select": SELECT}


def received(bus: can.BusABC, limit: int = 64) -> Iterator[can.Message]:
    """The frames waiting on ``bus`` (at most ``limit`` a period, as a controller's FIFO); a receive error skips."""
    for _ in range(limit):
        try:
            msg = bus.recv(0.0)
        except (can.CanError, OSError, ValueError):
            continue
        if msg is None:
            return
        yield msg


def send(bus: can.BusABC | None, msg: can.Message, sent: int, errors: int, who: str) -> tuple[int, int]:
    """``msg`` sent on ``bus`` (None: nowhere); the counts of frames sent and failed after it, the first failure
    logged (not every frame's)."""
    if bus is None:
        return sent, errors
    try:
        bus.send(msg, timeout=0.002)
        return sent + 1, errors
    except (can.CanError, OSError) as exc:
        if not errors:
            log.warning("%s: send failed: %s", who, exc)
        return sent, errors + 1


def command(name: str, profile: int = 0) -> can.Message:
    """A RIG_Command frame: ``stop``, ``start``, ``rewind`` or ``select`` (with ``profile``)."""
    return FRAMES.encode("RIG_Command", {"RigCommand": COMMANDS[name], "RigCommandProfile": profile})


class StepperRig:
    """The stepper rig on ``bus`` (see the module docstring); ``profiles``: the motions it can run."""

    def __init__(self, bus: can.BusABC | None, clock: Clock, profiles: list[Stepper], autostart: bool = False,
                 loop: bool = False) -> None:
        if not profiles:
            raise ValueError("the rig needs a profile")
        if len(profiles) > 8:
            raise ValueError("at most 8 profiles (RigProfile has 3 bits)")
        self.bus = bus
        self.clock = clock
        self.profiles = profiles
        self.loop = loop
        self.index = 0
        self.running = autostart
        self.t = 0.0  #: the time into the profile (s): it advances only while the rig runs
        self.counter = 0
        self.sent = 0
        self.send_errors = 0
        self.commands = 0
        self._prev: float | None = None
        accept_only(bus, [RIG_COMMAND_ID])
        self.scheduler = Scheduler(clock, PERIOD_NS, [("rig", self.tick)])

    @property
    def profile(self) -> Stepper:
        return self.profiles[self.index]

    @property
    def done(self) -> bool:
        return not self.loop and self.t >= self.profile.duration

    def handle(self, msg: can.Message) -> None:
        """A RIG_Command (others are ignored)."""
        if msg.arbitration_id != RIG_COMMAND_ID or msg.is_remote_frame or msg.is_extended_id:
            return
        try:
            d = FRAMES.decode(msg, decode_choices=False)
        except DecodeError:  # too short for the DBC: ignored (a rig has no NACK)
            return
        if d is None:
            return
        cmd, prof = int(d.signals["RigCommand"]), int(d.signals["RigCommandProfile"])
        self.commands += 1
        if cmd == STOP:
            self.running = False
        elif cmd == START:
            if self.done:
                self.t = 0.0
            self.running = True
        elif cmd == REWIND:
            self.running, self.t, self._prev = False, 0.0, None
        elif cmd == SELECT and 0 <= prof < len(self.profiles):
            self.index, self.running, self.t, self._prev = prof, False, 0.0, None
        log.info("rig: %s (profile %d, t=%.2f s)", {v: k for k, v in COMMANDS.items()}.get(cmd, cmd), self.index,
                 self.t)

    def state(self) -> tuple[float, float]:
        """The shaft's angle (deg) now and its mean rate over the last period (deg/s)."""
        p = self.profile
        t = self.t % p.duration if self.loop and p.duration > 0 else min(self.t, p.duration)
        angle = p.angle_rate(t)[0] * RAD
        prev = self._prev if self._prev is not None else angle
        self._prev = angle
        return angle, (angle - prev) / (PERIOD_NS * 1e-9)

    def tick(self) -> None:
        """One period: the commands that came, RIG_State sent (the shaft at the profile's time), the profile
        advanced while running."""
        if self.bus is not None:
            for msg in received(self.bus):
                self.handle(msg)
        angle, rate = self.state()  # the shaft now (the profile at t), then the profile advances a period
        if self.done:
            self.running = False
        self.send(angle, rate)
        if self.running:
            self.t = min(self.t + PERIOD_NS * 1e-9, self.profile.duration) if not self.loop else \
                self.t + PERIOD_NS * 1e-9

    def send(self, angle: float, rate: float) -> None:
        msg = FRAMES.encode("RIG_State", {"RigAngle": angle, "RigRate": rate, "RigTime": self.t % 655.36,
                                          "RigCounter": self.counter, "RigRunning": int(self.running),
                                          "RigDone": int(self.done), "RigProfile": self.index})
        self.counter = (self.counter + 1) & 0xFF
        self.sent, self.send_errors = send(self.bus, msg, self.sent, self.send_errors, "rig")


@dataclass
class GpsWindows:
    """The GPS node's own fault plan: ``outages`` (start, end) without a fix, ``degraded`` (start, end, factor)
    with the noise times ``factor``, in seconds of the node's time."""

    outages: list[tuple[float, float]] = field(default_factory=list)
    degraded: list[tuple[float, float, float]] = field(default_factory=list)

    def factor(self, t: float) -> float:
        f = 1.0
        for a, b, k in self.degraded:
            if a <= t < b:
                f = max(f, k)
        return f


class GpsNode:
    """The GPS node on ``bus`` (see the module docstring). ``source``: None for the rig's motion from RIG_State,
    or a scenario run on the node's own clock."""

    def __init__(self, bus: can.BusABC | None, clock: Clock, source: Scenario | None = None, seed: int = 0,
                 sigma: float = 0.1, dropout: float = 0.0, windows: GpsWindows | None = None,
                 lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.bus = bus
        self.clock = clock
        self.motion = RigMotion() if source is None else source
        self.follows_rig = source is None
        self.windows = windows if windows is not None else GpsWindows()
        self.gps = Gps(gps_stream(seed), vel_sigma=sigma, dropout=dropout,
                       outages=tuple((float(a), float(b)) for a, b in self.windows.outages))
        self._sigma = float(sigma)
        self.lever_arm = np.asarray(lever_arm, dtype=float)
        self.counter = 0
        self.sent = 0
        self.send_errors = 0
        self.t0_ns = clock.now_ns()
        if self.follows_rig:
            accept_only(bus, [RIG_STATE_ID])
        self.scheduler = Scheduler(clock, PERIOD_NS, [("gps", self.tick)])

    def velocity(self, t: float) -> np.ndarray:
        """The truth's NED velocity at the antenna: the motion's, plus omega x r rotated to NED."""
        tr = self.motion.sample(t)
        v = np.asarray(tr.velocity, dtype=float)
        if np.any(self.lever_arm):
            phi, theta, psi = (float(a) for a in tr.euler)
            v = v + rotation_ned_to_body(phi, theta, psi).T @ np.cross(tr.omega, self.lever_arm)
        tr.velocity = v
        return v

    def tick(self) -> None:
        t = (self.clock.now_ns() - self.t0_ns) * 1e-9
        if self.bus is not None and self.follows_rig:
            for msg in received(self.bus):
                if msg.arbitration_id == RIG_STATE_ID and not msg.is_remote_frame:
                    try:
                        d = FRAMES.decode(msg, decode_choices=False)
                    except DecodeError:  # too short for the DBC: not a rig state
                        continue
                    if d is not None:
                        s = d.signals
                        self.motion.feed(float(s["RigAngle"]) * DEG, float(s["RigRate"]) * DEG, t,  # type: ignore
                                         int(s["RigCounter"]))
        tr = self.motion.sample(t)
        if np.any(self.lever_arm):
            tr.velocity = self.velocity(t)
        factor = self.windows.factor(t)
        self.gps.vel_sigma = self._sigma * factor
        lost = self.gps.lost
        vel = self.gps.read(tr)
        if vel is None and self.gps.lost == lost:
            return  # no fix due this period
        fix = 0 if vel is None else (2 if factor > 1.0 else 1)
        vn, ve, vd = (0.0, 0.0, 0.0) if vel is None else (float(x) for x in vel)
        msg = FRAMES.encode("GPS_Velocity", {"GpsVelN": vn, "GpsVelE": ve, "GpsVelD": vd, "GpsCounter": self.counter,
                                             "GpsFix": fix})
        self.counter = (self.counter + 1) & 0xFF
        self.sent, self.send_errors = send(self.bus, msg, self.sent, self.send_errors, "gps")


def stepper_profiles(seed: int = 0, files: list[str] | None = None, **options: float) -> list[Stepper]:
    """The rig's profiles: the step lists of ``files`` (in order), or the seeded stepper sweeps when none."""
    if files:
        return [Stepper.from_file(f, seed=seed, **options) for f in files]
    return [Stepper(seed=seed, **options)]  # type: ignore[arg-type]



def run_together(schedulers: list[Scheduler], until_s: float, on_cycle: Callable[[int], None] | None = None) -> None:
    """Devices on their own virtual clocks (started at 0) run as one bench in virtual time: always the one whose
    next tick is the earliest, so that a frame is sent before any device reads the bus at a later instant (rig, GPS
    and IMU node of ``vimu hil`` in one process, for tests and studies; a node whose cycles stretch, an emulated MCU,
    simply ticks less often). ``on_cycle(i)`` after each cycle of scheduler ``i``."""
    until_ns = int(until_s * 1e9)
    while True:
        nxt = [s.next_tick_ns if s.next_tick_ns is not None else s.clock.now_ns() for s in schedulers]
        i = min(range(len(schedulers)), key=lambda j: (nxt[j], j))
        if nxt[i] >= until_ns:
            return
        schedulers[i].run_cycle()
        if on_cycle is not None:
            on_cycle(i)
