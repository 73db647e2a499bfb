"""The complementary filter (eq. 3.5) and the conventions: FRD, specific force, roll positive right side down."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.filters.base import ImuSample
from vimu.firmware_sim.filters.complementary import ComplementaryFilter, accel_angles
from vimu.firmware_sim.kinematics import body_rates, euler_rate_matrix, rotation_ned_to_body, specific_force
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scenarios.sine import Sine
from vimu.firmware_sim.scenarios.static import Static
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.units import DEG, G0, RAD


@pytest.mark.parametrize("roll,pitch", [(30, 0), (-45, 0), (0, 20), (0, -35), (25, 15), (-60, -10)])
def test_accel_angles_follow_the_conventions(roll: float, pitch: float) -> None:
    f = specific_force(roll * DEG, pitch * DEG, 1.0, np.zeros(3)) / G0
    if roll > 0:
        assert f[1] < 0  # right side down: gravity reaction points to the left
    if pitch > 0:
        assert f[0] > 0  # nose up: the accelerometer x reads +g sin(theta)
    phi, theta = accel_angles(*f)
    assert (phi * RAD, theta * RAD) == pytest.approx((roll, pitch), abs=1e-9)


def test_rotation_and_rate_matrices_are_consistent() -> None:
    phi, theta, psi = 0.3, -0.2, 1.1
    r = rotation_ned_to_body(phi, theta, psi)
    assert r @ r.T == pytest.approx(np.eye(3))
    assert np.linalg.det(r) == pytest.approx(1.0)
    rates = np.array([0.1, -0.4, 0.25])
    assert euler_rate_matrix(phi, theta) @ body_rates(phi, theta, rates) == pytest.approx(rates)


def test_cf_converges_to_a_static_tilt_and_integrates_yaw() -> None:
    cf = ComplementaryFilter(alpha=0.98)
    f = specific_force(20 * DEG, -5 * DEG, 0.0, np.zeros(3)) / G0
    for k in range(600):
        att = cf.step(ImuSample(k * 0.01, f, np.array([0.0, 0.0, 0.0]), 25.0), 0.01)
    assert (att.roll, att.pitch) == pytest.approx((20.0, -5.0), abs=0.01)
    cf = ComplementaryFilter()
    level = np.array([0.0, 0.0, -1.0])
    for k in range(101):
        att = cf.step(ImuSample(k * 0.01, level, np.array([0.0, 0.0, 90.0]), 25.0), 0.01)
    assert att.yaw == pytest.approx(90.0, abs=0.01)  # clockwise from north is positive


def test_cf_alpha_is_the_weight_of_eq_3_5() -> None:
    cf = ComplementaryFilter(alpha=0.5)
    level = np.array([0.0, 0.0, -1.0])
    cf.step(ImuSample(0.0, level, np.zeros(3), 25.0), 0.01)  # initialises at 0
    tilted = specific_force(40 * DEG, 0.0, 0.0, np.zeros(3)) / G0
    att = cf.step(ImuSample(0.01, tilted, np.array([100.0, 0.0, 0.0]), 25.0), 0.01)
    # 0.5 * (0 + 0.01 * 100) + 0.5 * 40
    assert att.roll == pytest.approx(0.5 * 1.0 + 0.5 * 40.0, abs=1e-9)


def test_sine_scenario_is_kinematically_consistent() -> None:
    """Integrating its body rates through eq. 2.2 reproduces its attitude (pure gyro, alpha = 1)."""
    sc = Sine(seed=4)
    x = sc.sample(0.0).euler.copy()
    dt = 0.001
    for k in range(5000):
        tr = sc.sample((k + 0.5) * dt)
        x = x + dt * euler_rate_matrix(x[0], x[1]) @ tr.omega
    assert x == pytest.approx(sc.sample(5.0).euler, abs=1e-4)
    # and the specific force is R(Theta)(a - g): level components at t where the motion is known
    tr = sc.sample(1.234)
    assert np.linalg.norm(tr.specific_force) > 0.5 * G0


def test_node_cf_tracks_rotations_and_is_fooled_by_lateral_acceleration() -> None:
    def roll_rms(sc: Sine) -> float:
        node = Node(VirtualClock(), scenario=sc, noise=Bmi160Noise())
        node.config.set("filter", 0)  # cf (the default is ekf-gps-mag)
        node.apply_config()
        errs = []
        for _ in range(2000):
            node.run(cycles=1)
            assert node.sample is not None
            errs.append(node.attitude.roll - sc.sample(node.sample.t).euler[0] * RAD)
        return math.sqrt(float(np.mean(np.square(errs[500:]))))

    assert roll_rms(Sine(seed=2, speed=0.0, surge_amp=0.0, heave_amp=0.0)) < 1.0
    # with 20 m/s and a yaw oscillation the centripetal acceleration tilts the accelerometer's vertical
    assert roll_rms(Sine(seed=2)) > 5.0
    node_static = Node(VirtualClock(), scenario=Static(roll=10 * DEG), noise=Bmi160Noise.none())
    node_static.config.set("filter", 0)
    node_static.apply_config()
    node_static.run(cycles=300)
    assert node_static.attitude.roll == pytest.approx(10.0, abs=0.05)


def test_ned_to_body_is_r_of_eq_2_4() -> None:
    from vimu.firmware_sim.kinematics import ned_to_body

    v = np.array([23.8, 1.5, 40.5])
    for ang in [(0.3, -0.2, 1.1), (-1.0, 0.7, -2.9), (0.0, 0.0, 0.0)]:
        assert ned_to_body(*ang, v) == pytest.approx(rotation_ned_to_body(*ang) @ v)


# --- the registry -----------------------------------------------------------------------------------------------
def test_the_filter_registry_matches_the_dbc_and_builds_each_filter_by_its_code() -> None:
    from vimu import dbc
    from vimu.firmware_sim import filters
    from vimu.firmware_sim.config import Config
    from vimu.firmware_sim.filters.supervisor import Supervised

    for message, signal in (("IMU_Config", "FilterType"), ("IMU_Angles", "AngleFilter")):
        choices = dbc.load().get_message_by_name(message).get_signal_by_name(signal).choices or {}
        assert {str(v): int(k) for k, v in choices.items()} == filters.CODES, (message, signal)
    for name, code in filters.CODES.items():
        f = filters.make(code, Config())
        inner = f.ekf if isinstance(f, Supervised) else f
        assert (type(inner).name, type(inner).code) == (name, code)
        assert isinstance(f, Supervised) == name.startswith("ekf")
    with pytest.raises(ValueError, match=r"unknown filter code 7; known: 0=cf, 1=ekf-gps"):
        filters.make(7, Config())


def test_importing_the_registries_imports_no_filter_or_scenario_module() -> None:
    import json
    import subprocess
    import sys
    from pathlib import Path

    code = ("import json, sys; import vimu.firmware_sim.filters, vimu.firmware_sim.scenarios; "
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith(('vimu.firmware_sim.filters.', "
            "'vimu.firmware_sim.scenarios.')))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60,
                         cwd=Path(__file__).resolve().parents[1]).stdout
    assert json.loads(out) == ["vimu.firmware_sim.filters.base", "vimu.firmware_sim.scenarios.base"]
