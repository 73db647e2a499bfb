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
"""
from __future__ import annotations

import math

import numpy as np

from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.sensors.noise import NormalRows
from vimu.firmware_sim.units import G0

KMH = 1.0 / 3.6
RESOLUTION_MS = 0.01 * KMH


class WheelSpeed:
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
