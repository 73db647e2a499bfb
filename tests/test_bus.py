"""Bus selection: flags, then python-can's configuration, then the embedded default."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_sim import bus as busmod
from firmware_sim.bus import UDP_GROUP_IPV4, choose, open_bus
from firmware_sim.errors import BusSelectionError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(busmod, "vcan0_exists", lambda: False)
    return tmp_path


def test_embedded_default_without_vcan0_is_host_local_udp(clean_env: Path) -> None:
    c = choose()
    assert (c.interface, c.channel, c.options.get("hop_limit")) == ("udp_multicast", UDP_GROUP_IPV4, 0)
    assert "embedded default" in c.describe()


def test_embedded_default_with_vcan0_is_socketcan(clean_env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(busmod, "vcan0_exists", lambda: True)
    c = choose()
    assert (c.interface, c.channel) == ("socketcan", "vcan0")


def test_flags_win_over_environment(clean_env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    c = choose()
    assert (c.interface, c.channel, c.source) == ("virtual", "from-env", "python-can configuration")
    c = choose(interface="virtual", channel="from-flags", bitrate=500000)
    assert (c.interface, c.channel, c.options["bitrate"], c.source) == ("virtual", "from-flags", 500000, "command line")
    c = choose(channel="only-channel")
    assert (c.interface, c.channel) == ("virtual", "only-channel")


def test_config_file_is_read(clean_env: Path) -> None:
    (clean_env / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from-file\nbitrate = 250000\n")
    c = choose()
    assert (c.interface, c.channel, c.options.get("bitrate")) == ("virtual", "from-file", 250000)


def test_udp_from_config_gets_hop_limit_zero_unless_set(clean_env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    c = choose()
    assert c.options["hop_limit"] == 0 and c.channel == UDP_GROUP_IPV4
    (clean_env / ".canrc").write_text("[default]\ninterface = udp_multicast\nhop_limit = 0\n")
    assert choose().options["hop_limit"] in (0, "0")


def test_bad_interface_and_missing_bus_are_clear_errors(clean_env: Path) -> None:
    with pytest.raises(BusSelectionError, match="bad bus configuration"):
        choose(interface="no-such-interface")
    with pytest.raises(BusSelectionError, match="cannot open the CAN bus socketcan channel vcan9"):
        open_bus(choose(interface="socketcan", channel="vcan9"))


def test_programs_print_the_bus_and_fail_cleanly_without_one(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO), "HOME": str(tmp_path)}
    env.pop("CAN_INTERFACE", None)
    for argv in (["-m", "firmware_sim", "-i", "socketcan", "-c", "vcan9", "--duration", "1"],
                 ["-m", "tools.cli", "config", "-i", "socketcan", "-c", "vcan9", "get", "rate"]):
        r = subprocess.run([sys.executable, *argv], capture_output=True, text=True, env=env, timeout=60)
        assert r.returncode == 2, r
        assert "cannot open the CAN bus socketcan channel vcan9" in r.stderr
        assert "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "firmware_sim", "-i", "virtual", "-c", "x", "--duration", "0.2",
                        "--config-store", str(tmp_path / "ee.json"), "--quiet"],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stderr.startswith("vimu run: bus virtual channel x (command line)") and not r.stdout
