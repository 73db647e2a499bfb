"""Bus selection: flags, then python-can's configuration, then the embedded default."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from vimu.firmware_sim import bus as busmod
from vimu.firmware_sim.bus import (COMMAND_LINE, CONFIGURED, EMBEDDED_UDP, UDP_DEFAULTS, UDP_GROUP_IPV4, UDP_GROUP_IPV6,
                              choose, open_bus, udp_port)
from vimu.firmware_sim.errors import BusSelectionError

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


def test_the_udp_port_rule() -> None:
    """python-can's 43113 for the embedded default group (and python-can's IPv6 default), plus the distance from it;
    a port of its own for every group from 239.74.0.0 to 239.74.250.151, within python-can's range."""
    assert udp_port(UDP_GROUP_IPV4) == 43113 == udp_port(UDP_GROUP_IPV6)
    assert (udp_port("239.74.163.9"), udp_port("239.74.164.1"), udp_port("239.74.163.1")) == (43120, 43368, 43112)
    ports = [udp_port(f"239.74.{c}.{d}") for c in range(251) for d in range(256) if (c, d) <= (250, 151)]
    assert len(set(ports)) == len(ports) == 250 * 256 + 152
    assert min(ports) >= 1024 and max(ports) <= 65534  # type: ignore[operator]
    assert udp_port("vcan0") is None and udp_port("10.0.0.1") is None and udp_port(None) is None


def test_each_udp_multicast_group_gets_a_port_of_its_own(clean_env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert choose().options["port"] == 43113  # python-can's: `-i udp_multicast -c 239.74.163.2` meets the default
    a, b = choose(channel="239.74.201.1"), choose("udp_multicast", "239.74.201.2")
    assert (a.options["port"], b.options["port"]) == (udp_port("239.74.201.1"), udp_port("239.74.201.2"))
    assert len({a.options["port"], b.options["port"], 43113}) == 3
    monkeypatch.setenv("CAN_CONFIG", '{"port": 5000}')  # a configured port wins, as in python-can's tools
    c = choose(channel="239.74.201.1")
    assert c.options["port"] == 5000 and c.origins["port"] == CONFIGURED
    monkeypatch.delenv("CAN_CONFIG")
    (clean_env / ".canrc").write_text("[default]\ninterface = udp_multicast\nchannel = 239.74.201.3\nport = 5001\n")
    assert (choose().channel, choose().options["port"]) == ("239.74.201.3", 5001)
    (clean_env / ".canrc").unlink()
    monkeypatch.setattr(busmod, "vcan0_exists", lambda: True)  # SocketCAN: no port, no hop limit
    c = choose()
    assert (c.interface, c.channel, c.options) == ("socketcan", "vcan0", {})


def test_the_bus_line_says_where_each_setting_came_from(clean_env: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert choose().describe() == (f"udp_multicast channel {UDP_GROUP_IPV4} hop_limit=0 port=43113 "
                                   f"({EMBEDDED_UDP})")
    c = choose(channel="239.74.201.4")  # `vimu run -c 239.74.201.4`: the channel is the user's, the rest vimu's
    assert c.origins == {"interface": EMBEDDED_UDP, "channel": COMMAND_LINE, "hop_limit": EMBEDDED_UDP,
                         "port": EMBEDDED_UDP}
    assert c.describe() == (f"udp_multicast channel 239.74.201.4 hop_limit=0 port={udp_port('239.74.201.4')} "
                            f"(interface, hop_limit, port: {EMBEDDED_UDP}; channel: {COMMAND_LINE})")
    readme = " ".join((REPO / "README.md").read_text().split())
    assert f"`vimu run -c 239.74.163.9` prints `({choose(channel='239.74.163.9').source})`" in readme
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    assert choose(interface="virtual", bitrate=500000).describe() == (
        f"virtual channel from-env bitrate=500000 (interface, bitrate: {COMMAND_LINE}; channel: {CONFIGURED})")
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    monkeypatch.setenv("CAN_CHANNEL", "239.74.201.5")
    c = choose()
    assert c.source == f"interface, channel: {CONFIGURED}; hop_limit, port: {UDP_DEFAULTS}"


def test_bad_interface_and_missing_bus_are_clear_errors(clean_env: Path) -> None:
    with pytest.raises(BusSelectionError, match="bad bus configuration"):
        choose(interface="no-such-interface")
    with pytest.raises(BusSelectionError, match="cannot open the CAN bus socketcan channel vcan9"):
        open_bus(choose(interface="socketcan", channel="vcan9"))


def test_programs_print_the_bus_and_fail_cleanly_without_one(tmp_path: Path) -> None:
    # VIMU_JIT=0: a fresh HOME has no compiled kernels, and compiling them (minutes on a loaded host) is not tested here
    env = {**os.environ, "PYTHONPATH": str(REPO), "HOME": str(tmp_path), "VIMU_JIT": "0"}
    env.pop("CAN_INTERFACE", None)
    for argv in (["-m", "vimu", "run", "-i", "socketcan", "-c", "vcan9", "--duration", "1"],
                 ["-m", "vimu", "config", "-i", "socketcan", "-c", "vcan9", "get", "rate"]):
        r = subprocess.run([sys.executable, *argv], capture_output=True, text=True, env=env, timeout=60)
        assert r.returncode == 2, r
        assert "cannot open the CAN bus socketcan channel vcan9" in r.stderr
        assert "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "vimu", "run", "-i", "virtual", "-c", "x", "--duration", "0.2",
                        "--config-store", str(tmp_path / "ee.json"), "--quiet"],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stderr.startswith("vimu run: bus virtual channel x (command line)") and not r.stdout
    r = subprocess.run([sys.executable, "-m", "vimu", "run", "-i", "virtual", "--duration", "0.2",
                        "--config-store", str(tmp_path / "ee.json"), "--quiet"],
                       capture_output=True, text=True, env={**env, "CAN_CHANNEL": "y"}, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stderr.startswith("vimu run: bus virtual channel y (interface: command line; channel: python-can "
                               "configuration)"), r.stderr
