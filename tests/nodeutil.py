"""Helpers for tests that drive a Node: in virtual time without a bus (``Harness``), or in real time in a thread on
a virtual bus of the test's own (``virtual_channel``, ``running``)."""
from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import can
import can.interfaces.virtual as virtual

from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.frames import CONFIG_ID, Frames
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.protocol import COMMANDS, ERROR_NAMES, UNLOCK_KEY, filler_values
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.store import NvStore

FRAMES = Frames()


class Harness:
    """A node on the virtual clock whose sent frames are captured."""

    def __init__(self, store: NvStore | None = None, **kw: Any) -> None:
        self.sent: list[can.Message] = []
        kw.setdefault("noise", Bmi160Noise.none())
        self.clock = VirtualClock()
        self.node = Node(self.clock, store=store, sink=self.sent.append, **kw)

    def cycles(self, n: int = 1) -> None:
        self.node.run(cycles=n)

    def raw_request(self, data: bytes, **msg_kw: Any) -> can.Message | None:
        """Send raw bytes on 0x0E5, run one cycle, return the node's 0x0E5 answer (or None)."""
        self.sent.clear()
        self.node.inject(can.Message(arbitration_id=CONFIG_ID, data=data, is_extended_id=False, **msg_kw))
        self.cycles(1)
        answers = [m for m in self.sent if m.arbitration_id == CONFIG_ID]
        assert len(answers) <= 1
        return answers[0] if answers else None

    def request(self, command: str, write: bool = False, **signals: Any) -> dict[str, Any]:
        code = COMMANDS[command]
        payload = {"Command": code, "Response": 0, "Write": int(write), "ErrorCode": 0, **filler_values(code)}
        payload.update(signals)
        # strict=False: a test must be able to send what the DBC range forbids, as cansend can
        data = FRAMES.message("IMU_Config").encode(payload, scaling=False, strict=False)
        answer = self.raw_request(bytes(data))
        assert answer is not None, f"no answer to {command}"
        return decode_config(answer)

    def unlock(self) -> None:
        assert self.request("Unlock", UnlockKey=UNLOCK_KEY)["ErrorCode"] == 0

    def outputs(self) -> dict[int, list[can.Message]]:
        out: dict[int, list[can.Message]] = {}
        for m in self.sent:
            out.setdefault(m.arbitration_id, []).append(m)
        return out


def decode_config(msg: can.Message) -> dict[str, Any]:
    d = FRAMES.message("IMU_Config").decode(bytes(msg.data), decode_choices=False, scaling=False)
    d = dict(d)
    d["error"] = ERROR_NAMES[int(d["ErrorCode"])]
    return d


def drain(bus: can.BusABC, limit: int = 100_000) -> list[can.Message]:
    """What ``bus`` holds now (at most ``limit`` frames), without waiting."""
    out = []
    for _ in range(limit):
        m = bus.recv(0.0)
        if m is None:
            break
        out.append(m)
    return out


def virtual_channel(prefix: str = "vimu-test") -> str:
    """A python-can ``virtual`` channel name no other test uses."""
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def wait_for_listeners(channel: str, n: int, timeout: float = 5.0) -> None:
    """Wait until ``n`` buses are open on the virtual ``channel`` (a tool started in a thread has opened its own)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if len(virtual.channels.get(channel, ())) >= n:
            return
        time.sleep(0.01)
    raise AssertionError(f"no {n} buses on virtual channel {channel}")


@contextmanager
def running(node: Node, duration_s: float = 30.0) -> Iterator[Node]:
    """``node`` running its cycle in a daemon thread for the block (``duration_s`` at most), then stopped."""
    stop = threading.Event()
    t = threading.Thread(target=node.run, kwargs={"duration_s": duration_s, "should_stop": stop.is_set}, daemon=True)
    t.start()
    try:
        yield node
    finally:
        stop.set()
        t.join(timeout=5)
