"""Estimation on the node: the EKFs on a ride, the fallback to the CF, SIL bit-identity, and `vimu simulate`."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from vimu.firmware_sim import scenarios

from vimu.analysis import simulation
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.sensors.board import SensorBoard
from nodeutil import FRAMES

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ride() -> scenarios.Scenario:
    return scenarios.make("ride", seed=1)


def test_sil_node_in_virtual_time_and_simulate_are_bit_identical(ride: scenarios.Scenario) -> None:
    """Software in the loop (thesis 4.2.2): simulate leaves out the CAN task, the node runs all three."""
    res = simulation.simulate(ride, "ekf-gps-mag", 20.0, seed=4)
    sent: list[can.Message] = []
    node = simulation.make_node(ride, "ekf-gps-mag", seed=4, transmit=True)
    node.sink = sent.append
    angles = []

    def grab(_: object) -> None:
        a = node.attitude
        angles.append((a.roll, a.pitch, a.yaw))

    node.scheduler.on_cycle = grab
    node.run(cycles=len(res.t))
    assert np.array_equal(np.array(angles), res.est)  # bit-identical, not approximately equal
    # and the angle frames carry them, at the DBC's 0.1 deg
    frames = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x102]
    assert len(frames) == len(res.t)
    assert frames[-1]["Roll"] == pytest.approx(res.est[-1, 0], abs=0.051)
    assert frames[-1]["AngleFilter"] == "ekf-gps-mag" and frames[-1]["AngleValid"] == 1


@pytest.mark.parametrize("name,roll_rms,roll_max", [("ekf-gps", 0.4, 1.2), ("ekf-gps-mag", 0.3, 1.0)])
def test_ekfs_track_the_ride_and_the_cf_cannot(ride: scenarios.Scenario, name: str, roll_rms: float,
                                               roll_max: float) -> None:
    m = simulation.simulate(ride, name, 60.0, seed=2).metrics()
    assert m["roll_rms"] <= roll_rms and m["roll_max"] <= roll_max
    assert m["pitch_rms"] <= 0.75
    cf = simulation.simulate(ride, "cf", 60.0, seed=2).metrics()
    assert cf["roll_max"] > 10.0  # in a balanced turn the accelerometer reads no lean


def _outage_node(ride: scenarios.Scenario, outage: tuple[float, float]) -> Node:
    rng = np.random.default_rng(3)
    board = SensorBoard.default(rng)
    assert board.gps is not None
    board.gps.outages = (outage,)
    node = Node(VirtualClock(), scenario=ride, seed=3, board=board)
    node.config.set("filter", 1)
    node.apply_config()
    return node


def test_ekf_coasts_through_a_short_gps_gap_far_better_than_the_cf(ride: scenarios.Scenario) -> None:
    """The thesis' fallback choice, measured: a 4 s GPS gap in a corner; the EKF coasts on the gyro, the CF would
    read the balanced turn's accelerometer as no lean."""
    corner = next(t for t in np.arange(10.0, 100.0, 0.1) if abs(ride.sample(float(t)).euler[0]) > 0.7)  # 40 deg
    gap = (float(corner) - 1.0, float(corner) + 3.0)
    errors = {}
    for name in ("ekf-gps", "cf"):
        board = SensorBoard.default(np.random.default_rng(3))
        assert board.gps is not None
        board.gps.outages = (gap,)
        r = simulation.run(simulation.make_node(ride, name, seed=3, board=board), gap[1] + 1.0)
        w = (r.t >= gap[0]) & (r.t < gap[1])
        assert not r.fallback[w].any()  # shorter than the 5 s timeout: no fallback
        errors[name] = float(np.abs(r.est[w, 0] - r.true[w, 0]).max())
    assert errors["ekf-gps"] < 1.5
    assert errors["cf"] > 10 * errors["ekf-gps"]


def test_long_gps_outage_falls_back_to_the_cf_and_returns(ride: scenarios.Scenario) -> None:
    sent: list[can.Message] = []
    node = _outage_node(ride, (20.0, 32.0))
    node.sink = sent.append
    flags = []
    for _ in range(4000):
        node.run(cycles=1)
        flags.append((node.sample.t, node.attitude.fallback))  # type: ignore[union-attr]
    fb = [t for t, f in flags if f and t > 10]
    # the last fix before the outage came at t < 20; the timeout is 5 s
    assert fb and 24.9 <= fb[0] <= 25.2
    assert 31.9 <= fb[-1] <= 32.3  # back on the EKF at the first fix after the outage
    angles = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x102]
    status = [FRAMES.decode(m).signals for m in sent if m.arbitration_id == 0x103]
    assert any(a["AngleFallback"] == 1 for a in angles[2600:3100])
    assert any(s["FallbackActive"] == 1 for s in status[260:310])
    assert angles[-1]["AngleFallback"] == 0 and status[-1]["FallbackActive"] == 0


def test_a_disturbed_magnetometer_is_skipped(ride: scenarios.Scenario) -> None:
    rng = np.random.default_rng(5)
    board = SensorBoard.default(rng)
    assert board.mag is not None
    board.mag.disturbances = ((15.0, 18.0, (30.0, 0.0, 0.0)),)  # |m| off by far more than 20 %
    res = simulation.run(simulation.make_node(ride, "ekf-gps-mag", seed=5, board=board), 30.0)
    assert res.metrics()["roll_max"] < 1.0


def test_simulate_cli(tmp_path: Path) -> None:
    out = tmp_path / "sim.csv"
    r = subprocess.run([sys.executable, "-m", "vimu", "simulate", "--scenario", "stepper", "--filter", "cf",
                        "--duration", "12", "--out", str(out), "--json"], capture_output=True, text=True,
                       cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["filter"] == "cf" and m["roll_max"] <= 1.1 and m["cycles"] == 1200
    lines = out.read_text().splitlines()
    assert lines[0] == "t,roll_est,pitch_est,yaw_est,roll_true,pitch_true,yaw_true" and len(lines) == 1201
    bad = tmp_path / "bad.csv"
    bad.write_text("t,ax,ay\n0,1,2\n")
    r = subprocess.run([sys.executable, "-m", "vimu", "simulate", "--telemetry", str(bad), "--filter", "cf",
                        "--out", str(out)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 2 and "error" in r.stderr and "Traceback" not in r.stderr


def test_monte_carlo_batch_matches_the_single_runs_statistically() -> None:
    from vimu.analysis import batch

    sc = scenarios.make("ride", seed=0)
    r = batch.monte_carlo(sc, "ekf-gps-mag", 40, 30.0, seed=1)
    assert r.roll_rms.shape == (40,) and np.all(np.isfinite(r.roll_rms))
    single = [simulation.simulate(sc, "ekf-gps-mag", 30.0, seed=s).metrics()["roll_rms"] for s in range(3)]
    assert np.median(r.roll_rms) == pytest.approx(np.median(single), rel=0.6)
    assert np.max(r.roll_max) < 2.0
    again = batch.monte_carlo(sc, "ekf-gps-mag", 40, 30.0, seed=1)
    assert np.array_equal(again.roll_rms, r.roll_rms)  # seeded and reproducible


def _fallback_entries(name: str, scenario: scenarios.Scenario, seconds: float, rule: int | None = None
                      ) -> tuple[int, float, list[tuple[float, bool]], object]:
    from vimu.firmware_sim.config import Config

    cfg = Config()
    if rule is not None:
        cfg.set("ekf-fallback", rule)
    node = simulation.make_node(scenario, name, seed=0, config=cfg)
    sup = node.filter
    edges: list[tuple[float, bool]] = []
    prev = None
    for k in range(int(seconds * 100)):
        node.scheduler.run_cycle()
        fb = bool(sup.fallback)  # type: ignore[union-attr]
        if fb != prev:
            edges.append((round(k * 0.01, 2), fb))
            prev = fb
    return sup.fallbacks, sum(1 for _, f in edges if f), edges, sup  # type: ignore[union-attr]


def test_static_ekf_mag_says_once_that_it_cannot_observe_the_inclination(caplog: pytest.LogCaptureFixture) -> None:
    """Issue 9 (b): a static bench, 60 s. The thesis' ekf-mag has no velocity measurement, so nothing corrects the
    rotation about the field, which tilts the vertical: by default the node outputs ahrs, flagged, from the start, and
    stays (it was in fallback 94.7 % of the time, with a return to the EKF between 5 and 8 s, as its roll variance
    crossed the bound). Logged once. The thesis' rule (``ekf-fallback thesis``) still does what the thesis did."""
    import logging

    with caplog.at_level(logging.INFO, logger="vimu.firmware_sim.filters.supervisor"):
        entries, _, edges, sup = _fallback_entries("ekf-mag", scenarios.make("static"), 60.0)
    assert entries == 1 and edges == [(0.0, True)]  # in fallback from the first cycle to the last
    assert "inclination unobservable" in sup.reason  # type: ignore[attr-defined]
    assert sum("inclination unobservable" in r.getMessage() for r in caplog.records) == 1
    entries, _, edges, _ = _fallback_entries("ekf-mag", scenarios.make("static"), 60.0, rule=0)
    assert entries >= 2 and any(not f for _, f in edges)  # the thesis: back on the EKF while its variance is low


def test_the_fallback_says_when_it_falls_back_and_when_it_is_back_on_the_ekf(caplog: pytest.LogCaptureFixture) -> None:
    """Issue 20: the log said "falling back to ahrs" but never that the EKF was output again. A GPS outage longer
    than ekf-timeout on the ride (no wheel speed): one line when it falls back, one when it is back, each at the
    cycle the output switched, with the reason; in virtual time."""
    import logging
    import re

    from vimu.firmware_sim.config import Config
    from vimu.firmware_sim.faults import FaultPlan, from_arguments

    cfg = Config()
    cfg.set_raw("wheel-source", 0)  # off: nothing corrects the EKF during the outage
    node = simulation.make_node(scenarios.make("ride"), "ekf-gps", config=cfg,
                                faults=FaultPlan(from_arguments(["gps-outage@20+10"])))
    sup = node.filter
    edges = []
    with caplog.at_level(logging.INFO, logger="vimu.firmware_sim.filters.supervisor"):
        node.run(cycles=500)  # the start-up (the first fixes) is done by 5 s
        caplog.clear()
        prev = sup.fallback  # type: ignore[attr-defined]
        for _ in range(3500):
            node.run(cycles=1)
            if sup.fallback != prev:  # type: ignore[attr-defined]
                edges.append((node.clock.now_ns() * 1e-9, sup.fallback))  # type: ignore[attr-defined]
                prev = sup.fallback  # type: ignore[attr-defined]
    lines = [r.getMessage() for r in caplog.records]
    assert [f for _, f in edges] == [True, False] and 24.0 < edges[0][0] < 26.0 and 29.9 < edges[1][0] < 31.0
    assert len(lines) == 2, lines
    fell = re.fullmatch(r"ekf-gps: falling back to ahrs at t=([\d.]+) s: no correction for 5 s", lines[0])
    back = re.fullmatch(r"ekf-gps: back on the EKF at t=([\d.]+) s after ([\d.]+) s on ahrs \(fallen back: no "
                        r"correction for 5 s\)", lines[1])
    assert fell and back, lines
    assert float(fell[1]) == pytest.approx(edges[0][0], abs=0.015)
    assert float(back[1]) == pytest.approx(edges[1][0], abs=0.015)
    assert float(back[2]) == pytest.approx(edges[1][0] - edges[0][0], abs=0.015)


def test_the_fallback_does_not_flap_when_the_roll_variance_hovers_at_the_bound() -> None:
    """Hysteresis of the observability rule: a roll variance oscillating about ``ekf-roll-var-max`` enters the
    fallback once; the thesis' rule flaps at every crossing."""
    from vimu.firmware_sim.filters import make
    from vimu.firmware_sim.config import Config
    from vimu.firmware_sim.filters.base import ImuSample
    from vimu.firmware_sim.units import DEG

    counts = {}
    for rule in (0, 1):
        cfg = Config()
        cfg.set("ekf-fallback", rule)
        f = make(1, cfg)  # ekf-gps
        n_entries = 0
        prev = False
        for k in range(3000):
            t = k * 0.01
            s = ImuSample(t, np.array([0.0, 0.0, -1.0]), np.zeros(3), 25.0,
                          gps_vel=np.zeros(3) if k % 10 == 0 else None)
            f.step(s, 0.01)
            ekf = f.ekf  # type: ignore[attr-defined]
            if t > 2.0:  # force the roll variance about the 4 deg^2 bound, 3.6 .. 4.4, period 1 s
                ekf.P[3, 3] = (4.0 + 0.4 * math.sin(2 * math.pi * t)) * DEG * DEG
            n_entries += f.fallback and not prev  # type: ignore[attr-defined]
            prev = f.fallback  # type: ignore[attr-defined]
        counts[rule] = n_entries
    assert counts[1] == 2  # the start-up (no fix yet), then once for good
    assert counts[0] >= 20


@pytest.mark.parametrize("name", ["ekf-gps", "ekf-gps-mag"])
def test_gps_aided_ekfs_see_the_inclination_and_stay_on_the_ekf(ride: scenarios.Scenario, name: str) -> None:
    entries, _, edges, sup = _fallback_entries(name, ride, 40.0)
    assert entries == 1 and edges[-1][1] is False and edges[-1][0] <= 2.0  # the start-up only
    assert sup.ekf.inclination_observable(40.0, 5.0)  # type: ignore[attr-defined]
