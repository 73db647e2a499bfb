"""A kill -9 storm (issue 12, section 4): 200 SIGKILLs of the node at random moments while a client loops Unlock, Set
and Save over the bus. After each kill the store loads: status ok, the value of the last acknowledged Save or of the
Save in flight, never a corrupt file, never the defaults unless no Save had reached the disk yet; the restarted node
takes its store (the lock of the killed one does not hold it), loads the same value and removes the temporary file
a kill inside the atomic write left.

The node runs as ``vimu run`` runs it (``NvStore.acquire``, then a ``Node`` on the real clock on the bus), in a
child forked from the test process: the modules are imported and the filters compiled once, so a restart takes
milliseconds instead of the 1.5 s of a fresh interpreter. The bus is udp_multicast on a group of the test's own
(hop_limit=0: host-local); the traffic is the node's cyclic frames and the client's requests, one at a time.
"""
from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import random
import signal
import time
from pathlib import Path
from typing import Any

import can
import pytest

from vimu.firmware_sim.bus import choose, open_bus
from vimu.firmware_sim.clock import RealClock
from vimu.firmware_sim.errors import ProtocolError, StoreLockedError
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.params import get as param
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.store import NvStore
from vimu.hil.client import ConfigClient

KILLS = int(os.environ.get("VIMU_STORM_KILLS", "200"))
#: the longest a node lives before its kill (s), and the bound of the whole storm (s)
MAX_LIFE_S = 0.12
STORM_LIMIT_S = 150.0
#: the node's own bound, should the test process die before it kills it
CHILD_LIFE_S = 30.0
PARAM = "mag-offset-x"  # a value with room for a unique number per Save (raw +-1,200,000), without side effects


def _group() -> str:
    """A multicast group of this test's own (239/8 administratively scoped, hop_limit=0), never the default
    239.74.163.2 (as tests/test_crossprocess.py draws them)."""
    return f"239.74.{random.randint(164, 243)}.{random.randint(1, 250)}"


def _child(group: str, path: str, conn: multiprocessing.connection.Connection) -> None:
    """The node of ``vimu run``: take the store, boot on it, say what it loaded, run until killed."""
    try:
        store = NvStore(path)
        store.acquire()
        bus = open_bus(choose("udp_multicast", group))
        node = Node(RealClock(), port=bus, store=store, noise=Bmi160Noise.none())
        conn.send(("ready", node.store_status, node.config.raw[param(PARAM).signal]))
    except StoreLockedError as exc:
        conn.send(("locked", str(exc), None))
        return
    except BaseException as exc:  # noqa: BLE001 - whatever it is, the test says it
        conn.send(("error", f"{type(exc).__name__}: {exc}", None))
        return
    node.run(duration_s=CHILD_LIFE_S)


class _Killed(Exception):
    """The node was killed while the client waited."""


class KillingBus(can.BusABC):
    """The client's bus, which kills the node at ``kill_at`` (time.monotonic) while the client waits for an answer
    (where a client spends its time), then raises _Killed: the request in flight is never answered."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.pid = 0
        self.kill_at = float("inf")
        self.killed = False
        super().__init__(channel=None)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        end = time.monotonic() + (timeout or 0.0)
        while True:
            now = time.monotonic()
            if now >= self.kill_at and not self.killed:
                os.kill(self.pid, signal.SIGKILL)
                self.killed = True
            if self.killed:
                raise _Killed
            msg = self.bus.recv(max(0.0, min(end, self.kill_at) - now))
            if msg is not None or time.monotonic() >= end:
                return msg, False

    def shutdown(self) -> None:
        super().shutdown()


def _loop(client: ConfigClient, serial: list[int], state: dict[str, Any]) -> None:
    """Unlock, Set, Save with a new value each round until the node is killed (_Killed). ``state``: ``committed``
    the value of the last acknowledged Save, ``pending`` the one of the Save in flight."""
    for _ in range(1000):  # bounded: a node lives at most MAX_LIFE_S, a round takes a few of its cycles
        serial[0] += 1
        value = serial[0] % 1_200_000
        client.unlock()
        client.set_raw(PARAM, value, unlock=False)
        state["pending"] = value
        client.save()
        state["committed"], state["pending"] = value, None
    raise AssertionError("the node was not killed within 1000 rounds")


@pytest.mark.slow
@pytest.mark.crossprocess
def test_kill_storm_the_store_is_old_or_new_never_corrupt(tmp_path: Path) -> None:
    path = tmp_path / "ee.json"
    rng = random.Random(12)
    ctx = multiprocessing.get_context("fork")
    Node(RealClock(), noise=Bmi160Noise.none())  # the filters compiled here, once: every child inherits them
    group = _group()
    serial = [0]
    state: dict[str, Any] = {"committed": None, "pending": None}
    figures = {"in_flight": 0, "tmp_left": 0, "missing": 0}
    start = time.monotonic()
    with open_bus(choose("udp_multicast", group)) as raw_bus:
        bus = KillingBus(raw_bus)
        client = ConfigClient(bus, timeout=2.0)
        for kill in range(KILLS):
            assert time.monotonic() - start < STORM_LIMIT_S, f"the storm took too long: {kill} kills"
            parent, child_end = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_child, args=(group, str(path), child_end), daemon=True)
            proc.start()
            child_end.close()
            try:
                assert parent.poll(20.0), "the node did not start"
                what, status, loaded = parent.recv()
                # the restarted node takes the store of the killed one, and boots on what the last kill left
                assert what == "ready", (what, status)
                expected = NvStore(path).load() if path.exists() else None
                if expected is None:
                    assert status == "missing" and state["committed"] is None, (status, state)
                else:
                    assert status == "ok" and loaded == expected.config.raw[param(PARAM).signal], (status, loaded)
                assert path.with_name(path.name + ".lock").read_text().strip() == str(proc.pid)
                assert not list(tmp_path.glob(f".{path.name}.*.tmp")), "a stale temporary file was left"
                bus.pid, bus.killed = proc.pid, False
                bus.kill_at = time.monotonic() + rng.uniform(0.0, MAX_LIFE_S)
                state["pending"] = None
                try:
                    _loop(client, serial, state)
                except _Killed:
                    pass
                except ProtocolError as exc:  # a NACK or an answer missing without a kill: a failure
                    raise AssertionError(f"kill {kill}: {exc}") from exc
                if not bus.killed:  # killed between two rounds' waits: kill now
                    os.kill(proc.pid, signal.SIGKILL)
                    bus.killed = True
            finally:
                if proc.is_alive() and not bus.killed:
                    os.kill(proc.pid, signal.SIGKILL)
                proc.join(10.0)
                parent.close()
            assert proc.exitcode == -signal.SIGKILL, proc.exitcode
            figures["in_flight"] += state["pending"] is not None
            # a temporary file of a write cut short: the next node removes it when it takes the store
            figures["tmp_left"] += len(list(tmp_path.glob(f".{path.name}.*.tmp")))
            # after the kill: the last acknowledged Save's value, or the one in flight; never corrupt
            if not path.exists():
                assert state["committed"] is None, f"kill {kill}: the store vanished after a Save was acknowledged"
                figures["missing"] += 1
                continue
            r = NvStore(path).load()
            assert r.status == "ok", f"kill {kill}: {r.message}"
            value = r.config.raw[param(PARAM).signal]
            assert value in {state["committed"], state["pending"]} - {None}, (kill, value, state)
            state["committed"] = value  # what the next node boots on, and what stays unless a Save acknowledges
        bus.shutdown()
    assert not list(tmp_path.glob("*.corrupt-*"))
    assert state["committed"] is not None and serial[0] > KILLS  # Saves reached the disk, several per node
    elapsed = time.monotonic() - start
    print(f"\nkill -9 storm: {KILLS} kills in {elapsed:.1f} s, {serial[0]} Set+Save rounds; kills with a Save in "
          f"flight {figures['in_flight']}, inside the atomic write (a temporary file left) {figures['tmp_left']}; "
          f"store missing after {figures['missing']} (before the first Save); never corrupt, never another value")
