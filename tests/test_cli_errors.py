"""The error paths of the command line: bad options are one line naming the option with exit code 2, the bus
banner goes to stderr, no python-can shutdown warning, JSON figures at their resolution, messages without double
spaces and with CAN IDs in hex, vector options with negative components."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from vimu.firmware_sim import params
from vimu.firmware_sim.frames import Frames
from vimu.tools import cli

REPO = Path(__file__).resolve().parents[1]


def _vimu(*argv: str, timeout: float = 60.0, data: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["PYTHONPATH"] = str(REPO)
    if data is not None:  # the user's data directory (the default stores): the test's own
        env["XDG_DATA_HOME"] = str(data)
    return subprocess.run([sys.executable, "-m", "vimu", *argv], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=timeout)


def _virtual() -> list[str]:
    return ["-i", "virtual", "-c", f"errors-{uuid.uuid4().hex[:8]}"]


@pytest.mark.parametrize("argv,option", [
    (["run", "--duration", "-1"], "--duration"),
    (["run", "--duration", "0"], "--duration"),
    (["run", "--duration", "nan"], "--duration"),
    (["run", "--seed", "-1"], "--seed"),
    (["run", "--spin-us", "abc"], "--spin-us"),
    (["run", "--spin-us", "-5"], "--spin-us"),
    (["run", "--hard-iron", "1,2"], "--hard-iron"),
    (["run", "-b", "0"], "--bitrate"),
    (["simulate", "--scenario", "ride", "--filter", "cf", "--out", "x.csv", "--duration", "-3"], "--duration"),
    (["simulate", "--scenario", "ride", "--filter", "cf", "--out", "x.csv", "--duration", "0"], "--duration"),
    (["simulate", "--scenario", "ride", "--filter", "ekf-gps", "--batch", "0"], "--batch"),
    (["config", "--timeout", "0", "get", "rate"], "--timeout"),
    (["config", "--timeout", "-1", "get", "rate"], "--timeout"),
    (["monitor", "--duration", "-1"], "--duration"),
    (["monitor", "--base-id", "zz"], "--base-id"),
    (["record", "-o", "x.trc", "--duration", "0"], "--duration"),
    (["replay", "x.trc", "--speed", "0"], "--speed"),
    (["send", "123#00", "--period", "0.001"], "--period"),
    (["send", "IMU_Angles", "Roll=1", "--base-id", "0xE4"], "--base-id"),
    (["observability", "--setup", "imu", "--duration", "-1"], "--duration"),
    (["observability", "--setup", "imu", "--seed", "-1"], "--seed"),
    (["calibrate", "mag", "--emulated", "--hard-iron", "-60,x,-60"], "--hard-iron"),
    (["calibrate", "mag", "--timeout", "0"], "--timeout"),
])
def test_bad_options_are_one_line_naming_the_option(argv: list[str], option: str, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    # every program that takes a bus gets a virtual one of its own and a bound in time, so that a wrong
    # acceptance of the bad option ends by itself and never reaches a shared bus
    prog, rest = argv[0], argv[1:]
    bounded = {"run": ["--config-store", str(tmp_path / "ee.json")] + ([] if "--duration" in rest else
                                                                       ["--duration", "0.3"]),
               "config": [] if "--timeout" in rest else ["--timeout", "0.2"],
               "monitor": [] if "--duration" in rest else ["--duration", "0.3"],
               "send": ["--count", "3"], "calibrate": ["--duration", "0.5"]}
    if prog == "calibrate":  # after its kind: --duration is mag's
        rest = rest[:1] + _virtual() + bounded[prog] + rest[1:]
    elif prog in ("run", "config", "monitor", "record", "replay", "send"):
        rest = _virtual() + bounded.get(prog, []) + rest
    argv = [prog, *rest]
    assert cli.main(argv) == 2
    io = capsys.readouterr()
    lines = io.err.strip().splitlines()
    # the parser that refused it names itself: vimu run, vimu calibrate mag (its subcommand's options)
    prog = f"vimu {argv[0]} {argv[1]}" if argv[0] == "calibrate" else f"vimu {argv[0]}"
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: argument ") and option in lines[0], lines
    assert "usage:" not in io.err and "  " not in lines[0] and io.out == ""


def test_debug_keeps_exit_2_for_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--debug", "config", *_virtual(), "--timeout", "0.2", "set", "rate", "9999"]) == 2
    assert cli.main(["--debug", "run", *_virtual(), "--duration", "-1"]) == 2
    assert cli.main(["--debug", "replay", *_virtual(), "/nonexistent/lap.trc"]) == 2
    assert "Traceback" in capsys.readouterr().err  # --debug shows where, the exit code stays 2


@pytest.mark.parametrize("vector", [["run", "--mag-field", "-20,1,40", "--hard-iron", "-60,-40,-60",
                                     "--soft-iron", "1,0,0,0,1,0,0,0,1", "--duration", "0.2", "--quiet"]])
def test_vector_options_take_negative_components(vector: list[str], tmp_path: Path) -> None:
    r = _vimu(*vector, *_virtual(), "--config-store", str(tmp_path / "ee.json"))
    assert r.returncode == 0, r.stderr
    r = _vimu("calibrate", "mag", "--emulated", "--hard-iron", "-60,-40,-60", "--scenario-duration", "20", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["truth"]["hard_iron"] == [-60.0, -40.0, -60.0]
    r = _vimu("simulate", "--scenario", "magcal", "--filter", "ekf-mag", "--duration", "6", "--hard-iron",
              "-60,-40,-60", "--out", str(tmp_path / "m.csv"))
    assert r.returncode == 0, r.stderr


def test_the_bus_banner_goes_to_stderr_and_no_shutdown_warning(tmp_path: Path) -> None:
    r = _vimu("run", *_virtual(), "--duration", "0.2", "--quiet", "--config-store", str(tmp_path / "ee.json"))
    assert r.returncode == 0 and r.stdout == "", r
    assert r.stderr.startswith("vimu run: bus virtual channel errors-")
    # a bus that cannot be opened (10.0.0.1 is no multicast group: the socket is refused, nothing is sent)
    for argv in (["send", "123#00"], ["run", "--duration", "1"], ["config", "get", "rate"],
                 ["monitor", "--duration", "1"], ["record", "-o", str(tmp_path / "x.trc"), "--duration", "1"]):
        r = _vimu(*argv, "-i", "udp_multicast", "-c", "10.0.0.1", data=tmp_path / "data")
        assert r.returncode == 2, r
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "cannot open the CAN bus udp_multicast channel 10.0.0.1" in lines[0], lines
        assert "not properly shut down" not in r.stderr
    assert not (tmp_path / "data").exists()  # and no store or lock file was made for a node that never ran


def test_bad_bit_rate_from_the_configuration_is_one_line() -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO), "CAN_INTERFACE": "virtual", "CAN_CHANNEL": "x",
           "CAN_BITRATE": "abc"}
    r = subprocess.run([sys.executable, "-m", "vimu", "monitor", "--duration", "0.5"], capture_output=True,
                       text=True, env=env, cwd=REPO, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "vimu monitor: error: bad bit rate 'abc': a number of bit/s, e.g. 500000"]


def test_messages_name_can_ids_in_hex_and_have_no_double_spaces() -> None:
    cases = {"can-id": ["0x7FF", "2044", "-1", "0xE4", "0x7EC"]}
    for p in params.PARAMS:
        if p.choices:
            cases.setdefault(p.name, []).append("nonsense")
        else:
            cases.setdefault(p.name, []).extend([str(p.maximum * 2 + 1), str(p.minimum - 1), "1e-9"])
    seen = 0
    for name, texts in cases.items():
        for text in texts:
            try:
                params.get(name).parse(text)
            except ValueError as exc:
                msg = str(exc)
                seen += 1
                assert "  " not in msg and not msg.endswith(" "), msg
                if name == "can-id":
                    assert "0x" in msg and "2044" not in msg and "0x-" not in msg, msg
    assert seen > 40
    with pytest.raises(ValueError, match=r"0x7FC is outside 0x000\.\.0x7E6"):
        params.get("can-id").parse("2044")


def test_values_are_rounded_to_their_resolution() -> None:
    # 0.1 x 3, 0.0001 x 9800, 0.01 x 1012: the parameter's value, not the float product
    assert params.get("ekf-timeout").from_raw(3) == 0.3 and json.dumps(params.get("ekf-timeout").from_raw(7)) == "0.7"
    assert params.get("cf-alpha").from_raw(9800) == 0.98 and params.get("accel-cutoff").from_raw(1012) == 10.12
    assert params.get("mag-offset-y").format_raw(-1199995) == "-1199.995 uT"  # every digit: export/import exact
    assert params.get("mag-offset-y").parse(params.get("mag-offset-y").format_raw(-1199995)) == -1199995
    f = Frames()
    d = f.decode(f.encode("IMU_Gyro", {"GyroX": 0.3, "GyroY": -6.8, "GyroZ": 0.0, "Temperature": 27.4}))
    assert d is not None and json.dumps(d.signals) == \
        '{"GyroX": 0.3, "GyroY": -6.8, "GyroZ": 0.0, "Temperature": 27.4}'


def test_simulate_batch_writes_its_csv_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, png = tmp_path / "b.csv", tmp_path / "b.png"
    assert cli.main(["simulate", "--batch", "6", "--duration", "8", "--scenario", "ride", "--filter", "ekf-gps",
                     "--out", str(out), "--plot", str(png), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    rows = out.read_text().splitlines()
    assert rows[0] == "seed,roll_rms,roll_max,pitch_rms" and len(rows) == 7
    assert doc["out"] == str(out) and png.stat().st_size > 5000
    assert max(float(r.split(",")[1]) for r in rows[1:]) == pytest.approx(doc["roll_rms"]["max"], abs=1e-4)
    assert all(len(repr(v).split(".")[-1]) <= 4 for v in doc["roll_rms"].values())  # rounded figures
    assert cli.main(["simulate", "--batch", "6", "--duration", "8", "--scenario", "ride", "--filter", "ekf-gps",
                     "--out", str(tmp_path / "no" / "b.csv")]) == 2
    assert "no directory" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["config", "get", "rate"],
    ["config", "export", "{tmp}/n.toml"],
    ["calibrate", "mag", "--upload"],  # temp: test_calibration (its fit comes first, 10 s)
    ["pil", "--scenario", "sine", "--duration", "1"],
], ids=lambda a: " ".join(a[:2]))
def test_no_node_is_the_same_exit_code_in_every_tool(argv: list[str], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 20: no node answering was exit 1 in config and calibrate and 2 in pil (where 1 is "deviation too large");
    now 3 everywhere, after one line saying so."""
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv] + _virtual() + ["--timeout", "0.2"]
    assert cli.main(argv) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert "error" in err[-1] and ("no response" in err[-1] or "no node answers" in err[-1]), err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_an_interrupted_tool_exits_128_plus_the_signal(sig: int, code: int, tmp_path: Path) -> None:
    """A tool stopped while it waits (here `vimu config get`, waiting for a node that is not there) exits as a shell
    reports the signal: 130 for Ctrl-C, 143 for SIGTERM (a service manager, `timeout`), no traceback."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "XDG_DATA_HOME": str(tmp_path)}
    group = f"239.74.{uuid.uuid4().int % 80 + 164}.{uuid.uuid4().int % 250 + 1}"
    proc = subprocess.Popen([sys.executable, "-m", "vimu", "config", "-i", "udp_multicast", "-c", group,
                             "--timeout", "60", "get", "rate"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=REPO,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 60
        assert proc.stderr is not None
        banner = proc.stderr.readline()  # the bus line: the tool is waiting for the answer now
        assert "bus udp_multicast" in banner, banner
        while time.monotonic() < deadline and proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=2)
            except subprocess.TimeoutExpired:
                pass
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == code, err
    assert "Traceback" not in err
