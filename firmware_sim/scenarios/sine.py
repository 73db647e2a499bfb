"""Sinusoidal motion, the thesis' model-in-the-loop input (chapter 4).

The attitude and the NED velocity are sums of sines; body rates follow from the inverse of eq. 2.2 and the specific
force from ``R(Theta) (a - g)``, so every signal is physically consistent with the truth (no integration error).
The seed sets the phases.
"""
from __future__ import annotations

import math

import numpy as np

from vimu.firmware_sim.kinematics import body_rates, specific_force
from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.base import Scenario
from vimu.firmware_sim.units import DEG


class Sine(Scenario):
    """Roll, pitch and yaw as sines at ``freq_hz`` x 1, 1.3 and 0.5 (seeded phases), at a forward speed with a
    sinusoidal surge and heave."""

    name = "sine"

    def __init__(self, seed: int = 0, roll_amp_deg: float = 30.0, pitch_amp_deg: float = 8.0,
                 yaw_rate_deg: float = 10.0, freq_hz: float = 0.2, speed: float = 20.0, surge_amp: float = 2.0,
                 heave_amp: float = 0.5) -> None:
        super().__init__(seed)
        rng = np.random.default_rng(seed)
        self.phase = rng.uniform(0, 2 * math.pi, size=5)
        self.roll_amp = roll_amp_deg * DEG
        self.pitch_amp = pitch_amp_deg * DEG
        self.yaw_amp = yaw_rate_deg * DEG / (2 * math.pi * freq_hz * 0.5)
        self.w = 2 * math.pi * freq_hz
        self.speed = speed
        self.surge_amp = surge_amp
        self.heave_amp = heave_amp

    def sample(self, t: float) -> Truth:
        w, ph = self.w, self.phase
        phi = self.roll_amp * math.sin(w * t + ph[0])
        theta = self.pitch_amp * math.sin(1.3 * w * t + ph[1])
        psi = self.yaw_amp * math.sin(0.5 * w * t + ph[2])
        euler_dot = np.array([
            self.roll_amp * w * math.cos(w * t + ph[0]),
            self.pitch_amp * 1.3 * w * math.cos(1.3 * w * t + ph[1]),
            self.yaw_amp * 0.5 * w * math.cos(0.5 * w * t + ph[2]),
        ])
        omega = body_rates(phi, theta, euler_dot)
        # velocity: forward speed with a sinusoidal surge, plus a small vertical oscillation
        a_amp, v_amp = self.surge_amp, self.heave_amp
        u = self.speed + (a_amp / w) * math.sin(w * t + ph[3])
        du = a_amp * math.cos(w * t + ph[3])
        vd = v_amp * math.sin(2 * w * t + ph[4])
        dvd = v_amp * 2 * w * math.cos(2 * w * t + ph[4])
        vel = np.array([u * math.cos(psi), u * math.sin(psi), vd])
        psid = euler_dot[2]
        acc = np.array([
            du * math.cos(psi) - u * math.sin(psi) * psid,
            du * math.sin(psi) + u * math.cos(psi) * psid,
            dvd,
        ])
        f = specific_force(phi, theta, psi, acc)
        return Truth(t, np.array([phi, theta, psi]), omega, f, vel)
