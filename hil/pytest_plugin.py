"""pytest fixtures for PIL and CAN tests against the virtual IMU node (registered with the ``pytest11`` entry
point: ``pip install vimu`` gives them to any project).

Fixtures:

* ``vimu_bus_choice``: the bus, chosen as every vimu program chooses it: ``--vimu-interface``/``--vimu-channel``/
  ``--vimu-bitrate``, then python-can's configuration (``CAN_INTERFACE``, ``CAN_CHANNEL``, can.ini), then vcan0
  when it exists. One exception: where that would be the machine-wide embedded default group of udp_multicast,
  the session takes a udp_multicast group of its own (hop_limit=0, the group's own UDP port as every vimu program
  derives it), so that tests never hear a node a user runs and a user's python-can tools never hear the tests.
* ``vimu_bus``: a python-can bus on that choice for the test (shut down after it); ``vimu_open_bus()`` opens more
  (an ECU under test on its own connection, as on a real bus).
* ``vimu_node``: a running node on the bus, in a separate process (``python -m firmware_sim``; in-process on a
  ``virtual`` bus, which only lives in one process), with a temporary configuration store; its log is attached to
  the report of a failing test; stopped at teardown (SIGTERM, then SIGKILL), also on Ctrl-C; on Linux it also
  dies with the pytest process when that is killed (a CI timeout).
  ``@pytest.mark.vimu_node(scenario="ride", filter="ekf-gps", args=[...])`` sets its options.
* ``vimu_client``: the node's :class:`~hil.client.ConfigClient` (0x0E5).
* ``vimu_pil``: a factory of :class:`~hil.pil.PilSession` on the bus (the node started first):
  ``vimu_pil(scenario="ride", filter="ekf-gps").run(60.0)``; the pacing from ``@pytest.mark.vimu_pil(pacing=...)``
  or ``--vimu-pacing`` (default lockstep).
"""
from __future__ import annotations

import atexit
import os
import random
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Iterator

import can
import pytest

from firmware_sim.bus import COMMAND_LINE, CONFIGURED, UDP_GROUP_IPV4, BusChoice, choose, open_bus
from hil.client import ConfigClient

#: how long a node may take to come up (an interpreter start, imports)
NODE_START_TIMEOUT_S = 30.0
_LOG_KEY = pytest.StashKey[list[Path]]()


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("vimu", "the virtual IMU node (vimu)")
    g.addoption("--vimu-interface", help="python-can interface of the node's bus (e.g. socketcan, udp_multicast)")
    g.addoption("--vimu-channel", help="channel of the node's bus (e.g. vcan0, a multicast group)")
    g.addoption("--vimu-bitrate", type=int, help="bit rate of the node's bus")
    g.addoption("--vimu-pacing", choices=("lockstep", "realtime"), default="lockstep",
                help="PIL pacing of the vimu_pil sessions (default lockstep)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "vimu_node(scenario=..., filter=..., args=[...]): options of the vimu_node")
    config.addinivalue_line("markers", "vimu_pil(filter=..., pacing=...): defaults of the vimu_pil sessions")


# --- the bus ----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def vimu_bus_choice(request: pytest.FixtureRequest) -> BusChoice:
    opt = request.config.getoption
    choice = choose(opt("--vimu-interface"), opt("--vimu-channel"), opt("--vimu-bitrate"))
    if choice.interface == "udp_multicast" and choice.channel == UDP_GROUP_IPV4 \
            and choice.origins.get("channel") not in (COMMAND_LINE, CONFIGURED):
        group = f"239.74.{random.randint(164, 243)}.{random.randint(1, 250)}"  # a bus of this test run's own
        # chosen as the node will choose it from ``-i udp_multicast -c GROUP``: hop_limit=0, the group's own port
        choice = choose("udp_multicast", group, opt("--vimu-bitrate"),
                        given_by="vimu pytest plugin: a udp_multicast group of its own")
    if choice.interface == "virtual" and choice.channel in (None, "", 0):
        choice = BusChoice("virtual", f"vimu-{uuid.uuid4().hex[:8]}", dict(choice.options), choice.source)
    return choice


@pytest.fixture
def vimu_open_bus(vimu_bus_choice: BusChoice) -> Iterator[Callable[[], can.BusABC]]:
    opened: list[can.BusABC] = []

    def open_one() -> can.BusABC:
        bus = open_bus(vimu_bus_choice)
        opened.append(bus)
        return bus

    yield open_one
    for bus in opened:
        bus.shutdown()


@pytest.fixture
def vimu_bus(vimu_open_bus: Callable[[], can.BusABC]) -> can.BusABC:
    return vimu_open_bus()


# --- the node ---------------------------------------------------------------------------------------------------
class NodeHandle:
    """A running node: ``log`` (its stderr), ``stop()``; ``node`` when it runs in this process."""

    def __init__(self, choice: BusChoice, workdir: Path, scenario: str | None, filt: str | None,
                 args: list[str]) -> None:
        self.choice = choice
        self.log = workdir / "vimu-node.log"
        self.store = workdir / "eeprom.json"
        self.proc: subprocess.Popen[bytes] | None = None
        self.node: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._bus: can.BusABC | None = None
        argv = ["--config-store", str(self.store), "--quiet"]
        if scenario:
            argv += ["--scenario", scenario]
        argv += list(args)
        self.filter = filt
        if choice.interface == "virtual":
            self._start_in_process(argv)
        else:
            self._start_process(argv)

    def _start_process(self, argv: list[str]) -> None:
        bus = ["-i", str(self.choice.interface), "-c", str(self.choice.channel)]
        if "bitrate" in self.choice.options:
            bus += ["-b", str(self.choice.options["bitrate"])]
        env = dict(os.environ)
        for key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE"):
            env.pop(key, None)  # the flags say it all; hop_limit=0 and the group's port are added for udp_multicast
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "firmware_sim", *bus, *argv], stdout=log,
                                         stderr=subprocess.STDOUT, env=env, preexec_fn=_die_with_parent())
        _RUNNING.add(self.proc)
        end = time.monotonic() + NODE_START_TIMEOUT_S
        while time.monotonic() < end:
            text = self.log.read_text(errors="replace")
            # the banner, then the check for another node on the bus (0.4 s): passed, or overridden
            if "vimu run: configuration store" in text and ("vimu run: no other node seen on this bus" in text
                                                            or "starting anyway (--allow-duplicate)" in text):
                return
            if self.proc.poll() is not None:
                raise RuntimeError(f"the vimu node exited ({self.proc.returncode}) at start:\n{text}")
            time.sleep(0.02)
        self.stop()
        raise RuntimeError(f"the vimu node did not start within {NODE_START_TIMEOUT_S:g} s")

    def _start_in_process(self, argv: list[str]) -> None:
        import logging

        from firmware_sim import app, kernels
        from firmware_sim.argtypes import ArgumentParser
        from firmware_sim.clock import RealClock
        from firmware_sim.store import NvStore

        parser = ArgumentParser(prog="vimu node")
        app.add_arguments(parser)
        args = parser.parse_args(argv)
        self._bus = open_bus(self.choice)
        kernels.background()  # an empty cache: the node starts on its numpy code, switches when compiled
        handler = logging.FileHandler(self.log)
        logging.getLogger("vimu").addHandler(handler)
        self._handler = handler
        self.node = app.build_node(args, RealClock(), self._bus, NvStore(self.store), app.make_source(args),
                                   app.make_board(args))
        self._thread = threading.Thread(target=self.node.run, kwargs={"should_stop": self._stop.is_set},
                                        name="vimu-node", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(10)
            _RUNNING.discard(self.proc)
        if self._thread is not None:
            self._stop.set()
            self._thread.join(10)
            self._thread = None
            logging_handler = getattr(self, "_handler", None)
            if logging_handler is not None:
                import logging

                logging.getLogger("vimu").removeHandler(logging_handler)
                logging_handler.close()
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None


_RUNNING: set[subprocess.Popen[bytes]] = set()


def _die_with_parent() -> Callable[[], None] | None:
    """Linux: the node gets SIGTERM when the pytest process dies, even by SIGTERM or SIGKILL (which run no
    teardown and no atexit): no node outlives its test run. Elsewhere teardown and atexit do it."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None
    parent = os.getpid()

    def preexec() -> None:
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)

    return preexec


@atexit.register
def _kill_leftovers() -> None:  # a test run killed hard: no node outlives it
    for proc in list(_RUNNING):
        if proc.poll() is None:
            proc.kill()


@pytest.fixture
def vimu_node(request: pytest.FixtureRequest, vimu_bus_choice: BusChoice,
              tmp_path_factory: pytest.TempPathFactory) -> Iterator[NodeHandle]:
    marker = request.node.get_closest_marker("vimu_node")
    kw = dict(marker.kwargs) if marker is not None else {}
    workdir = tmp_path_factory.mktemp("vimu-node")
    handle = NodeHandle(vimu_bus_choice, workdir, kw.get("scenario"), kw.get("filter"), list(kw.get("args", [])))
    request.node.stash.setdefault(_LOG_KEY, []).append(handle.log)
    try:
        if handle.filter is not None:
            with open_bus(vimu_bus_choice) as bus:
                ConfigClient(bus).set("filter", handle.filter)
        yield handle
    finally:
        handle.stop()


@pytest.fixture
def vimu_client(vimu_node: NodeHandle, vimu_bus: can.BusABC) -> ConfigClient:
    return ConfigClient(vimu_bus)


@pytest.fixture
def vimu_pil(request: pytest.FixtureRequest, vimu_node: NodeHandle, vimu_bus: can.BusABC) -> Callable[..., Any]:
    """``vimu_pil(scenario="ride", filter="ekf-gps", pacing=None, seed=0, **session_options) -> PilSession``."""
    from firmware_sim import kernels, scenarios
    from hil.pil import PilSession

    # the reference model starts on its numpy code when the kernels' cache is empty (compiled meanwhile)
    compiling = kernels.background()
    if compiling is not None:
        print(f"vimu pytest plugin: {compiling}", file=sys.stderr, flush=True)
    marker = request.node.get_closest_marker("vimu_pil")
    defaults = dict(marker.kwargs) if marker is not None else {}
    defaults.setdefault("pacing", request.config.getoption("--vimu-pacing"))

    def make(scenario: str = "sine", filter: str | None = None, seed: int = 0, **kw: Any) -> PilSession:
        opts = {**defaults, **kw}
        filt = filter or opts.pop("filter", None) or vimu_node.filter or "ekf-gps"
        opts.pop("filter", None)
        pacing = opts.pop("pacing", "lockstep")
        return PilSession(vimu_bus, scenarios.make(scenario, seed=seed), filt, pacing=pacing, seed=seed, **opts)

    return make


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[Any]:
    outcome: Any = yield
    report = outcome.get_result()
    if report.failed:
        for log in item.stash.get(_LOG_KEY, []):
            try:
                text = log.read_text(errors="replace")
            except OSError:
                continue
            report.sections.append((f"vimu node log ({log})", text[-20000:]))
