"""The MCU execution-time model (vimu.firmware_sim.mcu): its calibration on the thesis' figures (section 3.6), under
virtual time, as a CAN sniffer sees it: the frames' cycle times as medians of 1 s windows, with tolerances."""
from __future__ import annotations

from typing import Any

import can
import numpy as np
import pytest

from vimu.firmware_sim import mcu, params
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from tests.nodeutil import Harness

FRAMES = Frames()


class Sniffer:
    """A node on the virtual clock whose frames are stamped with the time they were queued."""

    def __init__(self, mcu_name: str, filter_name: str, rate: int | None = None, **kw: Any) -> None:
        self.clock = VirtualClock()
        self.frames: list[tuple[int, can.Message]] = []
        self.node = Node(self.clock, sink=lambda m: self.frames.append((self.clock.now_ns(), m)),
                         noise=Bmi160Noise.none(), mcu=mcu_name, **kw)
        values = {"filter": params.get("filter").parse(filter_name)}
        if rate is not None:
            values["rate"] = rate
        self.node.config.update_raw(values)
        self.node.apply_config()

    def run(self, seconds: float) -> None:
        self.node.run(duration_s=seconds)

    def stamps(self, frame_id: int, after_s: float = 2.0) -> np.ndarray:
        t = np.array([ns for ns, m in self.frames if m.arbitration_id == frame_id], dtype=float) * 1e-9
        return t[t >= after_s]

    def window_periods_ms(self, frame_id: int = 0x100, window_s: float = 1.0) -> np.ndarray:
        """The mean period of ``frame_id`` in each window of ``window_s`` (what PCAN-View's cycle time shows)."""
        t = self.stamps(frame_id)
        edges = np.arange(t[0], t[-1], window_s)
        out = []
        for a, b in zip(edges[:-1], edges[1:]):
            w = t[(t >= a) & (t < b)]
            if len(w) >= 2:
                out.append((w[-1] - w[0]) / (len(w) - 1) * 1e3)
        return np.array(out)

    def decoded(self, name: str) -> list[dict[str, Any]]:
        fid = FRAMES.frame_id(name)
        return [FRAMES.message(name).decode(bytes(m.data), decode_choices=False) for _, m in self.frames
                if m.arbitration_id == fid]


def test_dspic_ekf_gps_at_100_hz_stretches_to_about_35_ms_and_28_hz() -> None:
    s = Sniffer("dspic33ep", "ekf-gps")
    s.run(20.0)
    periods = s.window_periods_ms(0x100)
    assert abs(float(np.median(periods)) - 35.0) < 3.0
    for fid in (0x101, 0x102):  # every frame of the cycle at the stretched rate
        assert abs(float(np.median(s.window_periods_ms(fid))) - 35.0) < 3.0
    st = s.node.scheduler.stats
    assert st.overruns > 0.9 * st.cycles  # every cycle overran its 10 ms
    status = s.decoded("IMU_Status")[-1]
    assert st.overruns - 1 <= status["OverrunCount"] <= st.overruns  # sent in the cycle before the last
    assert status["CycleTimeMax"] > 45.0  # the GPS-update cycles
    tasks = s.decoded("IMU_StatusTasks")
    assert max(t["TaskFilterTime"] for t in tasks) > 20.0  # the filter task dominates


def test_dspic_ekf_mag_runs_at_about_10_hz() -> None:
    s = Sniffer("dspic33ep", "ekf-mag")
    s.run(20.0)
    assert abs(float(np.median(s.window_periods_ms(0x100))) - 100.0) < 8.0


@pytest.mark.slow
def test_dspic_cf_and_stm32g4_ekf_mag_fit_the_10_ms_budget() -> None:
    for mcu_name, filt in (("dspic33ep", "cf"), ("stm32g4", "ekf-mag"), ("stm32g4", "ekf-gps-mag")):
        s = Sniffer(mcu_name, filt)
        s.run(10.0)
        assert abs(float(np.median(s.window_periods_ms(0x100))) - 10.0) < 0.2, (mcu_name, filt)
        assert s.node.scheduler.stats.overruns == 0, (mcu_name, filt)
        assert s.node.scheduler.stats.last_task_ns["filter"] > 0  # the emulated time is there, within budget


def test_the_thesis_trade_off_50_hz_on_the_optimised_dspic_holds_20_ms() -> None:
    opt = Sniffer("dspic33ep-opt", "ekf-gps", rate=50)
    opt.run(20.0)
    # (a frame leaves after the filter task: a GPS cycle's frame later in its cycle than the others')
    assert abs(float(np.median(opt.window_periods_ms(0x100))) - 20.0) < 0.4
    assert opt.node.scheduler.stats.overruns == 0 and opt.node.scheduler.stats.max_period_ns <= 20_000_000
    # the unoptimised build cannot: 50 Hz alone does not make it
    base = Sniffer("dspic33ep", "ekf-gps", rate=50)
    base.run(20.0)
    assert float(np.median(base.window_periods_ms(0x100))) > 30.0 and base.node.scheduler.stats.overruns > 0


def test_a_gps_update_cycle_costs_the_update_on_top_of_the_prediction() -> None:
    s = Sniffer("dspic33ep", "ekf-gps")
    costs = s.node.task_costs
    assert costs is not None
    seen: dict[bool, list[int]] = {True: [], False: []}

    def record(_: object) -> None:
        sample = s.node.sample
        if sample is not None and s.node.filter is not None and s.node.filter.ekf.initialised:
            seen[sample.gps_vel is not None].append(costs.last_ns["filter"])

    s.node.scheduler.on_cycle = record
    s.run(5.0)
    m = mcu.MCUS["dspic33ep"]
    gps, pred = float(np.median(seen[True])), float(np.median(seen[False]))
    assert gps - pred == pytest.approx(m.ns(mcu.ekf_update_ops(6, 3)), rel=0.01)


def test_bias_states_cost_what_the_dimension_says() -> None:
    """The 12-state filter is predicted, not tabled: its prediction follows 4 n^3."""
    p6, p12 = mcu.ekf_predict_ops(6), mcu.ekf_predict_ops(12, 3, 3)
    assert 6.0 < p12.flops / p6.flops < 8.0  # 4 n^3 dominates: x8 in the limit
    s = Sniffer("dspic33ep", "ekf-gps")
    s.node.config.set_raw("ekf-bias", params.get("ekf-bias").parse("gyro+accel"))
    s.node.apply_config()
    s.run(20.0)
    assert float(np.median(s.window_periods_ms(0x100))) > 150.0  # about 4 Hz: 12 states do not fit the dsPIC


def test_the_magnetometer_model_is_counted_from_its_expressions() -> None:
    ops = mcu.mag_model_ops()
    assert ops.trigs == 29 + 24 + 21 + 24  # h, then d/dphi, d/dtheta, d/dpsi written out
    assert 4.0 < mcu.ekf_update_ops(12, 3).flops / mcu.ekf_update_ops(6, 3).flops < 8.0


def test_host_has_no_emulated_time() -> None:
    s = Sniffer("host", "ekf-mag")
    s.run(3.0)
    assert s.node.task_costs is None
    assert s.node.scheduler.stats.overruns == 0


def test_identify_names_the_mcu_and_defaults_are_the_builds() -> None:
    choices = FRAMES.message("IMU_Config").get_signal_by_name("HwRevision").choices
    assert choices is not None
    for name, m in mcu.MCUS.items():
        h = Harness(mcu=name)
        r = h.request("Identify")
        assert r["HwRevision"] == m.hw_revision and str(choices[m.hw_revision]) == name
    h = Harness(mcu="dspic33ep")
    bias = h.node.config.raw["EkfBiasStates"]
    assert bias == 0 and h.node.config.raw["EkfBackup"] == 0  # the thesis' 6 states, the CF as backup
    h.unlock()
    h.request("EkfBiasStates", write=True, EkfBiasStates=3)
    assert h.node.config.raw["EkfBiasStates"] == 3
    assert h.request("Defaults")["ErrorCode"] == 0
    assert h.node.config.raw["EkfBiasStates"] == 0  # Defaults restores the build's, not the host table's
    assert Harness(mcu="host").node.config.raw["EkfBiasStates"] == params.get("ekf-bias").default_raw


def test_unknown_mcu_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown MCU"):
        mcu.get("z80")


def test_after_an_overrun_the_firmware_reads_the_latest_sample_filtered_at_the_odr() -> None:
    """The BMI160 samples on at its output data rate while a long cycle runs: its low-pass runs on the unread
    samples, and the reading after the cycle is what a board read every 10 ms would have read at that instant."""
    from vimu.firmware_sim import scenarios
    from vimu.firmware_sim.sensors.bmi160 import Bmi160

    sc = scenarios.make("sine", seed=0)
    every = Bmi160(np.random.default_rng(0), Bmi160Noise.none())
    stretched = Bmi160(np.random.default_rng(0), Bmi160Noise.none())
    skipped = Bmi160(np.random.default_rng(0), Bmi160Noise.none())  # the samples in between simply lost
    for k in range(1, 400):
        truth = sc.sample(k * 0.01)
        a = every.read(truth)
        if k % 4:
            stretched.track(truth)
            continue
        b, c = stretched.read(truth), skipped.read(truth)
        assert np.array_equal(np.asarray(a.lsb6), np.asarray(b.lsb6))
        last_c = c
    # the low-pass run 4x slower would have been wrong
    assert not np.array_equal(np.asarray(a.lsb6), np.asarray(last_c.lsb6))


def test_the_filter_integrates_over_the_stretched_cycle() -> None:
    s = Sniffer("dspic33ep", "ekf-gps")
    dts: list[float] = []
    assert s.node.filter is not None
    step = s.node.filter.step

    def recording_step(sample: Any, dt: float) -> Any:
        dts.append(dt)
        return step(sample, dt)

    s.node.filter.step = recording_step  # type: ignore[method-assign]
    s.run(10.0)
    d = np.array(dts[1:]) * 1e3
    assert abs(float(np.median(d)) - 25.6) < 1.5 and abs(float(np.max(d)) - 52.6) < 3.0
    periods = np.array(s.node.scheduler.stats.periods_ns)[-len(d) + 1:] * 1e-6
    assert np.allclose(d[1:], periods, atol=1e-6)  # the filter's dt is the start-to-start period


def test_an_mcu_computes_in_float32_unless_told_otherwise() -> None:
    for name, precision, expected in (("host", None, np.float64), ("dspic33ep", None, np.float32),
                                      ("stm32g4", None, np.float32), ("stm32g4", "float64", np.float64),
                                      ("host", "float32", np.float32)):
        s = Sniffer(name, "ekf-gps", precision=precision)
        s.run(1.0)
        f = s.node.filter
        assert f is not None and s.node.precision == np.dtype(expected).name
        assert f.ekf.x.dtype == expected and f.ekf.P.dtype == expected, (name, precision)  # type: ignore[attr-defined]


def test_a_host_builds_saved_configuration_does_not_run_on_the_dspic(tmp_path) -> None:
    """Issue 20 (4): `vimu config save` on the host build, then `vimu run --mcu dspic33ep --filter ekf-gps` on the
    same store ran the host's 12-state ekf-gps with its ahrs backup at 265 ms cycles. The image records its build:
    the dsPIC boots on its own build's defaults (6 states, CF backup, the thesis' rule) at ~35 ms, and the host's
    image is never lost (a Save of the dsPIC's keeps it aside)."""
    from vimu.firmware_sim.store import NvStore

    path = tmp_path / "ee.json"
    host = Harness(store=NvStore(path))
    host.unlock()
    assert host.request("Save")["ErrorCode"] == 0
    host_image = path.read_bytes()
    s = Sniffer("dspic33ep", "ekf-gps", store=NvStore(path))  # --filter ekf-gps: in RAM over the stored one
    node = s.node
    assert node.store_status == "other-build" and node.store_build == "host"
    expected = mcu.get("dspic33ep").config()
    expected.update_raw({"filter": params.get("filter").parse("ekf-gps")})
    assert node.config.raw == expected.raw  # the build's defaults, not the host's saved configuration
    s.run(12.0)
    work = node.filter.work()
    assert work.filter == "ekf-gps" and work.n == 6 and work.backup is not None and work.backup.filter == "cf"
    assert abs(float(np.median(s.window_periods_ms(0x100))) - 35.0) < 3.0  # the README's ~36 ms, not 265
    assert path.read_bytes() == host_image  # booting changed nothing
    # the dsPIC's Save: its own image in the store, the host's kept beside it, byte for byte
    node.settings.save()
    assert NvStore(path).load(build="dspic33ep").status == "ok"
    aside = list(tmp_path.glob("ee.json.host-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == host_image
    back = Harness(store=NvStore(path))  # the host build on the dsPIC's image: the host's defaults
    assert back.node.store_status == "other-build" and back.node.store_build == "dspic33ep"
    assert back.node.config.raw == mcu.get("host").config().raw


def test_a_store_image_written_before_builds_were_recorded_is_the_host_builds(tmp_path) -> None:
    """Format 1 (no build in the image): the host build loads it as before; an MCU build takes its defaults."""
    import json
    import zlib

    from vimu.firmware_sim.config import Config
    from vimu.firmware_sim.store import NvStore

    cfg = Config()
    cfg.set("gyro-range", 2000)
    body = cfg.to_dict()
    crc = zlib.crc32(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"format": 1, "crc32": crc, "config": body}))
    assert Harness(store=NvStore(path)).node.config.raw["GyroRange"] == 2000
    dspic = Harness(store=NvStore(path), mcu="dspic33ep").node
    assert dspic.store_status == "other-build" and dspic.config.raw == mcu.get("dspic33ep").config().raw
