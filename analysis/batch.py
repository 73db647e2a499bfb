"""Monte Carlo in one numpy-vectorised pass: N seeds of the board and the EKF at once.

The truth comes from one scenario; each of the N boards has its own BMI160 offsets, white noise, magnetometer and
GPS noise, drawn from one seeded generator. The sensor chain is the BMI160 model's (offset, saturation, the
configured 3 dB low-pass at the loop rate, white noise, quantisation to the range's LSB) vectorised over N; the
offsets' temperature drift is left out (it is zero at 25 degC by construction). The filter is
:class:`vimu.firmware_sim.filters.ekf_batch.BatchEkf`, the scalar EKF's equations on (N, ...) arrays.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from vimu.firmware_sim.filters.ekf import EkfNoise
from vimu.firmware_sim.filters.ekf_batch import BatchEkf
from vimu.firmware_sim.scenarios import Scenario
from vimu.firmware_sim.sensors.bm1422 import BOLOGNA_FIELD_NED, UT_PER_LSB
from vimu.firmware_sim.sensors.bmi160 import ACCEL_LSB_PER_G, GYRO_LSB_PER_DPS, Bmi160Noise
from vimu.firmware_sim.sensors.lowpass import Butterworth2, group_delay_s
from vimu.firmware_sim.units import G0, RAD

FILTERS = {"ekf-gps": (True, False), "ekf-mag": (False, True), "ekf-gps-mag": (True, True)}


@dataclass
class MonteCarloResult:
    """The errors of N seeded boards, one value per seed (deg, after the convergence window), and the time spent
    in the vectorised filter steps."""

    filter_name: str
    n_seeds: int
    steps: int
    roll_rms: np.ndarray  # (N,) after the convergence window
    roll_max: np.ndarray
    pitch_rms: np.ndarray
    filter_seconds: float  # time spent in the filter steps only

    @property
    def steps_per_s(self) -> float:
        """Filter steps (one filter, one cycle) per second of the vectorised pass."""
        return self.n_seeds * self.steps / self.filter_seconds if self.filter_seconds > 0 else 0.0


def monte_carlo(scenario: Scenario, filter_name: str, n_seeds: int, duration_s: float | None = None, seed: int = 0,
                noise: Bmi160Noise | None = None, gps_sigma: float = 0.1, mag_sigma: float = 0.3,
                accel_range: int = 8, gyro_range: int = 250, accel_cutoff: float = 20.25, gyro_cutoff: float = 20.8,
                rate_hz: float = 100.0, convergence_s: float = 5.0, ekf_noise: EkfNoise | None = None,
                gyro_bias: bool = True, accel_bias: bool = True, lag_compensation: bool = True) -> MonteCarloResult:
    use_gps, use_mag = FILTERS[filter_name]
    nz = noise if noise is not None else Bmi160Noise()
    rng = np.random.default_rng(seed)
    n = n_seeds
    dt = 1.0 / rate_hz
    steps = int(round((duration_s if duration_s is not None else (scenario.duration or 60.0)) / dt))
    offset = np.hstack((rng.normal(0, nz.accel_offset_g, (n, 3)), rng.normal(0, nz.gyro_offset_dps, (n, 3))))
    sigma = np.array([nz.accel_white_g] * 3 + [nz.gyro_white_dps] * 3)
    fs = np.array([float(accel_range)] * 3 + [float(gyro_range)] * 3)
    sens = np.array([ACCEL_LSB_PER_G[accel_range]] * 3 + [GYRO_LSB_PER_DPS[gyro_range]] * 3)
    lp = Butterworth2([accel_cutoff] * 3 + [gyro_cutoff] * 3, rate_hz, n=6)
    field = np.array(BOLOGNA_FIELD_NED)
    ekf = BatchEkf(n, ekf_noise, use_gps, use_mag, gyro_bias, accel_bias, field)
    keep = int(convergence_s / dt)
    delay = group_delay_s(gyro_cutoff, rate_hz) if lag_compensation else 0.0
    hold = int(round(delay / dt))
    held: deque[tuple[np.ndarray | None, np.ndarray | None]] = deque()
    se_roll = np.zeros(n)
    se_pitch = np.zeros(n)
    max_roll = np.zeros(n)
    filter_ns = 0
    for k in range(steps):
        t = k * dt
        tr = scenario.sample(t)
        x = np.concatenate((tr.specific_force / G0, tr.omega * RAD))[None, :] + offset
        x = lp(np.minimum(np.maximum(x, -fs), fs))
        x = x + rng.standard_normal((n, 6)) * sigma
        x = np.rint(x * sens) / sens
        gps = None
        if use_gps and k % int(round(rate_hz / 10)) == 0:
            gps = tr.velocity[None, :] + rng.standard_normal((n, 3)) * gps_sigma
        mag = None
        if use_mag:
            phi, theta, psi = tr.euler.tolist()
            cf, sf, ct, st, cp, sp = (math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), math.cos(psi),
                                      math.sin(psi))
            hn, he = cp * field[0] + sp * field[1], -sp * field[0] + cp * field[1]
            m = np.array([ct * hn - st * field[2], sf * st * hn + cf * he + sf * ct * field[2],
                          cf * st * hn - sf * he + cf * ct * field[2]])
            mag = np.rint((m[None, :] + rng.standard_normal((n, 3)) * mag_sigma) / UT_PER_LSB) * UT_PER_LSB
        if hold:  # as the node: the aiding held back by the low-pass delay, in whole cycles
            held.append((gps, mag))
            gps, mag = held.popleft() if len(held) > hold else (None, None)
        t0 = time.perf_counter_ns()
        ekf.step(x[:, :3], x[:, 3:], dt, gps, mag)
        filter_ns += time.perf_counter_ns() - t0
        if k >= keep:
            # the node's output: the estimate advanced by the low-pass group delay (vimu.firmware_sim.node)
            phi_e, theta_e = ekf.x[:, 3], ekf.x[:, 4]
            w = x[:, 3:] / RAD
            s_phi, c_phi = np.sin(phi_e), np.cos(phi_e)
            roll = phi_e + delay * (w[:, 0] + (w[:, 1] * s_phi + w[:, 2] * c_phi) * np.tan(theta_e))
            pitch = theta_e + delay * (w[:, 1] * c_phi - w[:, 2] * s_phi)
            err_r = roll * RAD - tr.euler[0] * RAD
            err_p = pitch * RAD - tr.euler[1] * RAD
            se_roll += err_r * err_r
            se_pitch += err_p * err_p
            np.maximum(max_roll, np.abs(err_r), out=max_roll)
    m_ = max(1, steps - keep)
    return MonteCarloResult(filter_name, n, steps, np.sqrt(se_roll / m_), max_roll, np.sqrt(se_pitch / m_),
                            filter_ns * 1e-9)
