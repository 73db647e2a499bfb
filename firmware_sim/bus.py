"""Which CAN bus to use, the python-can way.

Order: the ``-i/--interface``, ``-c/--channel``, ``-b/--bitrate`` flags; then python-can's own configuration
(``can.rc``, the ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE`` environment, ``can.ini``/``~/.canrc`` files); then
the embedded default: SocketCAN ``vcan0`` when it exists, else ``udp_multicast`` on python-can's IPv4 group
239.74.163.2 with ``hop_limit=0`` (host-local: no packet leaves the machine).

A ``udp_multicast`` bus chosen any other way also gets ``hop_limit=0`` unless a hop limit is configured
explicitly: python-can's own default (1) would put the traffic on the local network. It also gets a UDP port of its
group's own unless a port is configured (``udp_port``): Linux hands a socket bound to a port the datagrams of every
group joined on that port, so two groups on one port are one bus for a python-can client that does not isolate
itself (``can.logger``, ``can.viewer``, a user's script); two ports are two buses for every client.
"""
from __future__ import annotations

import gc
import ipaddress
import logging
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import can.util

from vimu.firmware_sim.errors import BusSelectionError

UDP_GROUP_IPV4 = "239.74.163.2"
#: python-can's udp_multicast defaults: its port (the embedded default group keeps it) and its IPv6 group
UDP_PORT = 43113
UDP_GROUP_IPV6 = "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"
#: the ports ``udp_port`` hands out: 1024-65534 (python-can refuses 65535)
_PORT_LOW, _PORT_SPAN = 1024, 65535 - 1024
DEFAULT_VCAN = "vcan0"

#: where a setting came from (BusChoice.origins); the embedded default's own labels are EMBEDDED_*
COMMAND_LINE = "command line"
CONFIGURED = "python-can configuration"
EMBEDDED_VCAN = "embedded default, vcan0 exists"
EMBEDDED_UDP = "embedded default, no vcan0 here"
UDP_DEFAULTS = "vimu's udp_multicast defaults"


def udp_port(group: Any) -> int | None:
    """The UDP port of a udp_multicast group: python-can's 43113 for 239.74.163.2, plus the group's distance from
    239.74.163.2 (239.74.163.9 -> 43120, 239.74.164.1 -> 43368), wrapped into 1024-65534. Every group from
    239.74.0.0 to 239.74.250.151 has a port of its own (all groups vimu hands out among them); an IPv6 group
    counts from python-can's IPv6 default the same way. None for a channel that is no multicast address."""
    try:
        addr = ipaddress.ip_address(str(group))
    except ValueError:
        return None
    if not addr.is_multicast:
        return None
    base = ipaddress.ip_address(UDP_GROUP_IPV4 if addr.version == 4 else UDP_GROUP_IPV6)
    return _PORT_LOW + (UDP_PORT - _PORT_LOW + int(addr) - int(base)) % _PORT_SPAN


@dataclass
class BusChoice:
    """The bus a program opens: python-can's interface, channel and options, and where each came from (the command
    line, python-can's configuration, the embedded default), as every program prints it."""
    interface: str
    channel: Any
    options: dict[str, Any] = field(default_factory=dict)
    source: str = "embedded default"
    #: where each of interface, channel and the options came from (``choose`` fills it; ``source`` says it)
    origins: dict[str, str] = field(default_factory=dict)

    def describe(self) -> str:
        extra = " ".join(f"{k}={v}" for k, v in sorted(self.options.items()))
        return f"{self.interface} channel {self.channel}" + (f" {extra}" if extra else "") + f" ({self.source})"

    def kwargs(self) -> dict[str, Any]:
        return {"interface": self.interface, "channel": self.channel, **self.options}


def vcan0_exists() -> bool:
    return Path("/sys/class/net", DEFAULT_VCAN).exists()


def choose(interface: str | None = None, channel: str | None = None, bitrate: int | None = None, *,
           given_by: str = COMMAND_LINE) -> BusChoice:
    """The bus: the arguments (``given_by`` names them: the command line for the flags), python-can's
    configuration, the embedded default; each setting's origin in ``origins``, all of them in ``source``."""
    flags = {k: v for k, v in (("interface", interface), ("channel", channel), ("bitrate", bitrate)) if v is not None}
    configured: dict[str, Any] = {}
    for layer in (can.util.load_file_config(), can.util.load_environment_config(), dict(can.rc)):
        configured.update({k: v for k, v in layer.items() if v is not None})
    if "bustype" in configured and "interface" not in configured:
        configured["interface"] = configured.pop("bustype")
    configured.pop("bustype", None)
    merged = {**configured, **flags}
    origins = {**{k: CONFIGURED for k in configured}, **{k: given_by for k in flags}}
    if "interface" not in merged:
        if vcan0_exists():
            merged.update(interface="socketcan", channel=merged.get("channel", DEFAULT_VCAN))
            origins.setdefault("channel", EMBEDDED_VCAN)
            origins["interface"] = EMBEDDED_VCAN
        else:
            merged = {**{k: v for k, v in merged.items() if k != "channel"}, "interface": "udp_multicast",
                      "channel": flags.get("channel", UDP_GROUP_IPV4)}
            origins.update(interface=EMBEDDED_UDP, channel=given_by if "channel" in flags else EMBEDDED_UDP)
    try:
        cfg = dict(can.util.load_config(config=merged))
    except (can.CanInterfaceNotImplementedError, ValueError) as exc:
        raise BusSelectionError(f"bad bus configuration {merged}: {exc}") from exc
    iface = cfg.pop("interface")
    chan = cfg.pop("channel", None)
    if "bitrate" in cfg:
        try:
            cfg["bitrate"] = int(cfg["bitrate"])
        except (TypeError, ValueError):
            raise BusSelectionError(f"bad bit rate {cfg['bitrate']!r}: a number of bit/s, e.g. 500000") from None
        if cfg["bitrate"] <= 0:
            raise BusSelectionError(f"bad bit rate {cfg['bitrate']}: a positive number of bit/s, e.g. 500000")
    if iface == "udp_multicast":
        # vimu's own additions: part of the embedded default when that chose the interface
        ours = EMBEDDED_UDP if origins["interface"] == EMBEDDED_UDP else UDP_DEFAULTS
        if chan is None:
            chan = UDP_GROUP_IPV4
            origins["channel"] = ours
        if "hop_limit" not in cfg:
            cfg["hop_limit"] = 0
            origins["hop_limit"] = ours
        if "port" not in cfg and (port := udp_port(chan)) is not None:
            cfg["port"] = port
            origins["port"] = ours
    keys = ["interface", "channel", *sorted(cfg)]
    origins = {k: origins.get(k, origins["interface"] if k == "channel" else CONFIGURED) for k in keys}
    return BusChoice(iface, chan, cfg, _label(origins), origins)


def _label(origins: dict[str, str]) -> str:
    """``command line`` when one origin gave everything, else ``interface, port: A; channel: B`` (in key order)."""
    by_origin: dict[str, list[str]] = {}
    for key, origin in origins.items():
        by_origin.setdefault(origin, []).append(key)
    if len(by_origin) == 1:
        return next(iter(by_origin))
    return "; ".join(f"{', '.join(keys)}: {origin}" for origin, keys in by_origin.items())


class _HalfOpenedBus(logging.Filter):
    """Drops python-can's "... was not properly shut down" for a bus whose constructor failed half-way: there is
    no bus to shut down, and the user already has the one-line error."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "was not properly shut down" not in str(record.msg)


def open_bus(choice: BusChoice, **extra: Any) -> can.BusABC:
    """Open the chosen bus; a missing interface or channel is a BusSelectionError with a clear message."""
    kw = {**choice.kwargs(), **extra}
    error = None
    quiet = _HalfOpenedBus()
    can_log = logging.getLogger("can.bus")
    can_log.addFilter(quiet)
    try:
        try:
            bus = can.Bus(**kw)
        except (can.CanError, OSError, ImportError, ValueError, TypeError) as exc:
            error = str(exc)
        if error is not None:
            # the half-built bus lived in the exception's traceback, gone now: collect it while the filter is on (the
            # young generations only, where it is: a full collection takes a node's whole cycle on a slow CPU, and
            # the link retries the open while the node runs)
            gc.collect(1)
            raise BusSelectionError(f"cannot open the CAN bus {choice.describe()}: {error}")
    finally:
        can_log.removeFilter(quiet)
    if choice.interface == "udp_multicast":
        isolate_multicast_group(bus)
    return bus


IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # Linux
#: at most this many datagrams queued before the group was isolated are dropped at open
MAX_QUEUED_AT_OPEN = 10_000


def isolate_multicast_group(bus: can.BusABC) -> None:
    """Receive only the bus's own group. python-can binds its UDP socket to the port on every address, and Linux
    then delivers the datagrams of every group any socket on the host joined on that port (IP_MULTICAST_ALL is on
    by default): two virtual buses on two groups would hear each other. Best effort: other systems lack the option
    (and filter by group already). The datagrams queued between python-can's bind and the option may be other
    groups': they are dropped (the bus has only just opened), so that a node's start-up check never takes another
    group's frames for a node on its own."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None or sock.family != socket.AF_INET:
        return
    try:
        sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
    except OSError:
        return
    for _ in range(MAX_QUEUED_AT_OPEN):
        try:
            sock.recv(65536, socket.MSG_DONTWAIT)
        except OSError:  # EAGAIN: the queue is empty
            return
