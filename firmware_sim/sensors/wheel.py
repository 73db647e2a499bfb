r"""The motorbike's wheel-speed sensors, as the ECU reports them on ``ECU_WheelSpeed`` (not a part of the IMU board:
the node listens for the ECU's frame; thesis 5.2 proposes the wheel speed for the centripetal compensation).

A toothed ring and a Hall sensor on each wheel; the ECU turns the tooth period into a speed ``omega r0`` with the
tyre's nominal rolling radius ``r0``, and sends both wheels every ``period_s`` (50 Hz) at 0.01 km/h. What that
reading gets wrong, modelled from the geometry:

* **Lean**: a motorcycle tyre is a torus; leaned by ``phi`` it rolls on a smaller radius,
  ``r(phi) = r0 - rho (1 - cos phi)`` with ``rho`` the crown radius of its section. At a ground speed ``v`` the
  wheel turns at ``v / r(phi)``, so the reading is ``v r0 / r(phi)``: about 6 % high at 50 deg of lean on the
  front tyre (r0 0.30 m, rho 0.06 m).
* **Slip**: the rear wheel spins faster under drive, the front one slower under braking,
  ``v (1 + k a_x / g)`` on the wheel that transmits the force, with ``k`` = 0.05: a longitudinal slip stiffness
  of about 20 times the load (Cossalter, *Motorcycle Dynamics*, ch. 2), so 5 % of slip at 1 g of braking.
* **Scale**: tyre wear and pressure, a fixed factor per bike (``scale_sigma``, drawn once from the seed).
* **Noise**: the tooth-period jitter, ``noise_ms`` white, and the frame's 0.01 km/h.
* Below ``min_speed_ms`` (2 km/h) a tooth period is too long to time: the ECU reports 0.

``read`` returns ``(front, rear)`` in m/s on the cycles where the ECU's frame comes, else None.
:class:`WheelInput` is the node's side: the ECU's frames from the bus, and the speed the filters get each cycle.
"""
from __future__ import annotations

import math

import can
import numpy as np
from cantools.database.errors import DecodeError

from vimu.firmware_sim.frames import WHEEL_SPEED_NAME, Frames, decode_raw
from vimu.firmware_sim.samples import Readings, Truth
from vimu.firmware_sim.sensors.noise import NormalRows
from vimu.firmware_sim.units import DEG, G0

KMH = 1.0 / 3.6
#: the scenario's own wheel speeds (or a recording's speed) come back this long (s) after the last frame on the bus
WHEEL_TIMEOUT_S = 0.5
WHEEL_INVALID_RAW = 0xFFFF
RESOLUTION_MS = 0.01 * KMH


class WheelSpeed:
    """The wheel-speed sensors' model: the rolling radius shrinking with the lean (r0 - rho (1 - cos roll)), slip,
    a scale error and noise, no reading below walking pace; a frame every ``period_s``."""
    def __init__(self, rng: np.random.Generator, period_s: float = 0.02, r0_front: float = 0.30,
                 rho_front: float = 0.06, r0_rear: float = 0.315, rho_rear: float = 0.09,
                 slip_k: float = 0.05, scale_sigma: float = 0.005, noise_ms: float = 0.02,
                 min_speed_ms: float = 2.0 * KMH) -> None:
        self.rng = rng
        self.period_s = period_s
        self.r0 = (r0_front, r0_rear)
        self.rho = (rho_front, rho_rear)
        self.slip_k = slip_k
        self.noise_ms = noise_ms
        self.min_speed_ms = min_speed_ms
        self.scale = tuple(1.0 + scale_sigma * float(rng.standard_normal()) for _ in range(2))
        self._next_t: float | None = None
        # the jitter of both wheels, a row a frame (the stream's own order: front, rear, front, ...)
        self._white = NormalRows(rng, 2)

    def read(self, truth: Truth) -> tuple[float, float] | None:
        t = truth.t
        if self._next_t is not None and t < self._next_t - 1e-9:
            return None
        self._next_t = t + self.period_s if self._next_t is None or t - self._next_t > self.period_s \
            else self._next_t + self.period_s
        vn, ve, _ = truth.velocity.tolist()
        v = math.hypot(vn, ve)
        phi, theta, _ = truth.euler.tolist()
        # the longitudinal acceleration: the specific force along x less gravity's share
        a_x = truth.specific_force.tolist()[0] + G0 * math.sin(theta)
        slip = (-self.slip_k * max(-a_x, 0.0) / G0, self.slip_k * max(a_x, 0.0) / G0)
        noise = self._white.next() if self.noise_ms else (0.0, 0.0)
        out = []
        for i in range(2):
            radius = self.r0[i] - self.rho[i] * (1.0 - math.cos(phi))
            reading = v * self.r0[i] / radius * (1.0 + slip[i]) * self.scale[i]
            if self.noise_ms:
                reading += self.noise_ms * noise[i]
            reading = 0.0 if reading < self.min_speed_ms else round(reading / RESOLUTION_MS) * RESOLUTION_MS
            out.append(reading)
        return out[0], out[1]


class WheelInput:
    """The wheel speed the filters get: the ECU's ``ECU_WheelSpeed`` frames from the bus (in every mode: the ECU
    sends them whatever the node does), else the scenario's wheel model or a recording's speed column; the wheel
    of parameter wheel-source, corrected for the tyre's lean (wheel-crown)."""

    def __init__(self, frames: Frames) -> None:
        self.frames = frames
        #: frames taken from the bus
        self.received = 0
        self.source, self.crown = 1, 0.0
        self.reset()

    def reset(self) -> None:
        #: the bus's wheel speeds (front, rear, m/s; NaN: no reading) new since the last cycle, and the cycle time
        #: (s) of the last frame
        self._rx: tuple[float, float] | None = None
        self._bus_t: float | None = None

    def accept(self, msg: can.Message) -> bool:
        """Take the ECU's frame; False for one too short for the DBC layout (a receive error). A remote frame is
        ignored."""
        if msg.is_remote_frame:
            return True
        message = self.frames.message(WHEEL_SPEED_NAME)
        try:
            raw = decode_raw(message, bytes(msg.data[:message.length]))
        except DecodeError:  # too short: one bad frame, not a stopped node
            return False
        speeds = [math.nan if int(raw[n]) == WHEEL_INVALID_RAW
                  else int(raw[n]) * float(message.get_signal_by_name(n).scale) / 3.6
                  for n in ("WheelSpeedFront", "WheelSpeedRear")]
        self._rx = (speeds[0], speeds[1])
        self.received += 1
        return True

    def speed(self, r: Readings, t: float, roll_deg: float) -> float | None:
        """The speed (m/s along the body x axis) this cycle, or None. The bus's frame when one came since the last
        cycle; while the bus had one in the last WHEEL_TIMEOUT_S, nothing else (the bus wins over the scenario's
        wheel model). A leaned tyre rolls on r0 (1 - k (1 - cos phi)): the wheel reads v / that (``roll_deg``:
        the last output, within a fraction of a degree of this cycle's)."""
        wheels, self._rx = self._rx, None  # each frame's reading counts once
        if self.source == 0:
            return None
        if wheels is not None:
            self._bus_t = t
        elif self._bus_t is None or not t - self._bus_t <= WHEEL_TIMEOUT_S:
            wheels = r.wheels_ms
            if wheels is None:
                return r.speed_ms  # a recording's speed column: a vehicle speed already
        if wheels is None:
            return None
        value = wheels[self.source - 1]
        if not math.isfinite(value):
            return None
        return value * (1.0 - self.crown * (1.0 - math.cos(roll_deg * DEG)))
