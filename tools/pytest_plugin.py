"""pytest fixtures for PIL and CAN tests against the virtual IMU node (registered with the ``pytest11`` entry
point: ``pip install vimu`` gives them to any project). The README's "PIL tests in pytest" lists them with an
example; each has its docstring in ``pytest --fixtures``.

* ``vimu_bus_choice``, ``vimu_bus``, ``vimu_open_bus``: the bus, chosen as every vimu program chooses it
  (``--vimu-interface``/``--vimu-channel``/``--vimu-bitrate``, python-can's configuration, vcan0), but never the
  machine-wide embedded udp_multicast group: the run takes a group of its own (hop_limit=0, the group's own port).
  The report header names it.
* ``vimu_node``: a running node on the bus (``python -m vimu run``; in-process on a ``virtual`` bus) with a
  temporary store, its log attached to a failing test's report, stopped at teardown (also on Ctrl-C, and with a
  killed pytest on Linux). ``@pytest.mark.vimu_node(scenario=, filter=, mcu=, args=[...], scope=)``; ``scope``
  ``"module"`` or ``"session"`` shares one node, reset between the tests (:meth:`NodeHandle.reset`).
* ``vimu_client``: its :class:`~vimu.hil.client.ConfigClient`; ``vimu_pil``: a factory of PIL sessions
  (:class:`~vimu.hil.plugin_session.PluginSession`).
* ``vimu_filter``, ``vimu_scenario``, ``vimu_mcu``: the ``--vimu-filter``/``--vimu-scenario``/``--vimu-mcu``
  options, and what a test parametrises (``@pytest.mark.parametrize("vimu_filter", ["cf", "ekf-gps"])``).

Where a setting comes from, the most specific first: the ``vimu_pil(...)`` call's argument, the test's
parametrisation of ``vimu_filter``/``vimu_scenario``/``vimu_mcu``, the closest marker, the ``--vimu-*`` option,
and the node's own (its filter) or the default (scenario sine, the host's processor).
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
from typing import Any
from collections.abc import Callable, Iterator

import can
import pytest

from vimu.firmware_sim.bus import COMMAND_LINE, CONFIGURED, UDP_GROUP_IPV4, BusChoice, choose, open_bus
from vimu.firmware_sim.errors import ProtocolError, VimuError
from vimu.hil.artifacts import CURRENT, Artifacts
from vimu.hil.client import ConfigClient

#: how long a node may take to come up (an interpreter start, imports)
NODE_START_TIMEOUT_S = 30.0
#: how long a shared node may take to reboot at its reset between two tests
RESET_TIMEOUT_S = 2.0
#: what the markers take
NODE_OPTIONS = ("scenario", "filter", "mcu", "args", "scope")
SCOPES = ("function", "module", "session")
_LOG_KEY = pytest.StashKey[list[Path]]()
_CHOICE_KEY = pytest.StashKey[BusChoice]()
_ARTIFACTS_KEY = pytest.StashKey[Artifacts]()


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("vimu", "the virtual IMU node (vimu)")
    g.addoption("--vimu-interface", help="python-can interface of the node's bus (e.g. socketcan, udp_multicast)")
    g.addoption("--vimu-channel", help="channel of the node's bus (e.g. vcan0, a multicast group)")
    g.addoption("--vimu-bitrate", type=int, help="bit rate of the node's bus")
    g.addoption("--vimu-pacing", choices=("lockstep", "realtime"), default="lockstep",
                help="PIL pacing of the vimu_pil sessions (default lockstep)")
    g.addoption("--vimu-filter", metavar="NAME",
                help="the filter of the node and of the vimu_pil sessions, as vimu run --filter takes it "
                     "(default: the node's own)")
    g.addoption("--vimu-scenario", metavar="NAME",
                help="the motion of the vimu_pil sessions, as vimu pil --scenario takes it (default sine)")
    g.addoption("--vimu-mcu", metavar="NAME",
                help="the processor the node emulates, as vimu run --mcu takes it (default host)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "vimu_node(scenario=..., filter=..., mcu=..., args=[...], scope='function'): "
                                       "the vimu_node's options; scope 'module' or 'session' shares one node, "
                                       "reset between the tests")
    config.addinivalue_line("markers", "vimu_pil(scenario=..., telemetry=..., filter=..., pacing=..., tolerance=..., "
                                       "faults=[...], ...): defaults of the vimu_pil sessions")
    _check_names(config)


def _check_names(config: pytest.Config) -> None:
    """``--vimu-filter``/``--vimu-scenario``/``--vimu-mcu`` checked against the names (imported only when given:
    the plugin loads in every pytest run of the environment)."""
    given = {k: config.getoption(f"--vimu-{k}") for k in ("filter", "scenario", "mcu")}
    if not any(given.values()):
        return
    from vimu.firmware_sim import filters, mcu, scenarios

    known = {"filter": tuple(filters.CODES), "scenario": scenarios.NAMES, "mcu": mcu.NAMES}
    for key, value in given.items():
        if value is not None and value not in known[key]:
            raise pytest.UsageError(f"--vimu-{key} {value!r}: not a known {key}; known: {', '.join(known[key])}")


def pytest_report_header(config: pytest.Config) -> str:
    try:
        choice = _bus_choice(config)
    except VimuError as exc:
        return f"vimu: no bus: {exc}"
    return f"vimu: bus {choice.describe()}"


# --- the bus ----------------------------------------------------------------------------------------------------
def _bus_choice(config: pytest.Config) -> BusChoice:
    """The run's bus, chosen once (the report header and the fixtures name the same)."""
    if _CHOICE_KEY in config.stash:
        return config.stash[_CHOICE_KEY]
    opt = config.getoption
    choice = choose(opt("--vimu-interface"), opt("--vimu-channel"), opt("--vimu-bitrate"))
    if choice.interface == "udp_multicast" and choice.channel == UDP_GROUP_IPV4 \
            and choice.origins.get("channel") not in (COMMAND_LINE, CONFIGURED):
        group = f"239.74.{random.randint(164, 243)}.{random.randint(1, 250)}"  # a bus of this test run's own
        # chosen as the node will choose it from ``-i udp_multicast -c GROUP``: hop_limit=0, the group's own port
        choice = choose("udp_multicast", group, opt("--vimu-bitrate"),
                        given_by="vimu pytest plugin: a udp_multicast group of its own")
    if choice.interface == "virtual" and choice.channel in (None, "", 0):
        choice = BusChoice("virtual", f"vimu-{uuid.uuid4().hex[:8]}", dict(choice.options), choice.source)
    config.stash[_CHOICE_KEY] = choice
    return choice


@pytest.fixture(scope="session")
def vimu_bus_choice(request: pytest.FixtureRequest) -> BusChoice:
    """The run's bus (a :class:`vimu.firmware_sim.bus.BusChoice`: ``interface``, ``channel``, ``options``, ``source``):
    ``--vimu-interface``/``--vimu-channel``/``--vimu-bitrate``, python-can's configuration, vcan0; instead of the
    machine-wide udp_multicast group, a group of the run's own (``options``: its ``port``, ``hop_limit=0``)."""
    return _bus_choice(request.config)


@pytest.fixture
def vimu_open_bus(vimu_bus_choice: BusChoice) -> Iterator[Callable[[], can.BusABC]]:
    """``vimu_open_bus()`` opens another python-can bus on the run's bus (an ECU's own connection); all are shut
    down after the test."""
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
    """A python-can bus on the run's bus for the test (shut down after it)."""
    return vimu_open_bus()


# --- what a test names: options, parametrisation, markers -------------------------------------------------------
@pytest.fixture
def vimu_filter(request: pytest.FixtureRequest) -> str | None:
    """The filter under test: ``--vimu-filter`` (None: the node's own); parametrise it to run a test on several
    (``@pytest.mark.parametrize("vimu_filter", ["cf", "ekf-gps"])``): the node and the sessions take it."""
    return request.config.getoption("--vimu-filter")


@pytest.fixture
def vimu_scenario(request: pytest.FixtureRequest) -> str | None:
    """The motion of the vimu_pil sessions: ``--vimu-scenario`` (None: sine); parametrise it as ``vimu_filter``."""
    return request.config.getoption("--vimu-scenario")


@pytest.fixture
def vimu_mcu(request: pytest.FixtureRequest) -> str | None:
    """The processor the node emulates: ``--vimu-mcu`` (None: the host); parametrise it as ``vimu_filter`` (a
    shared node restarts when it changes)."""
    return request.config.getoption("--vimu-mcu")


def _param(request: pytest.FixtureRequest, name: str) -> tuple[bool, Any]:
    """Whether the test parametrises the fixture ``name``, and its value there."""
    params = getattr(getattr(request.node, "callspec", None), "params", {})
    return name in params, params.get(name)


def _named(request: pytest.FixtureRequest, name: str, marker: str, option_value: Any) -> Any:
    """A setting of the test: its parametrisation of ``vimu_<name>``, else the closest ``marker``'s, else the
    option's value (``option_value``: the ``vimu_<name>`` fixture's)."""
    given, value = _param(request, f"vimu_{name}")
    if given:
        return value
    m = request.node.get_closest_marker(marker)
    if m is not None and m.kwargs.get(name) is not None:
        return m.kwargs[name]
    return option_value


# --- the node ---------------------------------------------------------------------------------------------------
class NodeHandle:
    """A running node: ``log`` (its stderr), ``stop()``; ``node`` when it runs in this process, ``proc`` when in
    another; ``filter``: the filter the test started it on (None: the build's own); ``mcu`` its processor."""

    def __init__(self, choice: BusChoice, workdir: Path, scenario: str | None, filt: str | None,
                 args: list[str], mcu: str | None = None) -> None:
        self.choice = choice
        self.log = workdir / "vimu-node.log"
        self.store = workdir / "eeprom.json"
        self.proc: subprocess.Popen[bytes] | None = None
        self.node: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._bus: can.BusABC | None = None
        #: the store's image of the node's start configuration (a shared node's, :meth:`keep_start`)
        self._start_image: bytes | None = None
        argv = ["--config-store", str(self.store), "--quiet"]
        if scenario:
            argv += ["--scenario", scenario]
        if filt:
            argv += ["--filter", filt]
        if mcu:
            argv += ["--mcu", mcu]
        argv += list(args)
        self.filter = filt
        self.mcu = mcu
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
            self.proc = subprocess.Popen([sys.executable, "-m", "vimu", "run", *bus, *argv], stdout=log,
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

        from vimu.firmware_sim import assembly, kernels
        from vimu.firmware_sim.clock import RealClock
        from vimu.firmware_sim.store import NvStore
        from vimu.tools.argtypes import ArgumentParser
        from vimu.tools.nodeargs import add_run_arguments

        parser = ArgumentParser(prog="vimu node")
        add_run_arguments(parser)
        opts = assembly.NodeOptions.of(parser.parse_args(argv))
        self._bus = open_bus(self.choice)
        kernels.background()  # an empty cache: the node starts on its numpy code, switches when compiled
        handler = logging.FileHandler(self.log)
        logging.getLogger("vimu").addHandler(handler)
        self._handler = handler
        self.node = assembly.build_node(opts, RealClock(), self._bus, NvStore(self.store),
                                        assembly.make_source(opts), assembly.make_board(opts))
        self._thread = threading.Thread(target=self.node.run, kwargs={"should_stop": self._stop.is_set},
                                        name="vimu-node", daemon=True)
        self._thread.start()

    def alive(self) -> bool:
        if self.proc is not None:
            return self.proc.poll() is None
        return self._thread is not None and self._thread.is_alive()

    # --- a node shared by the tests of a module or of the session --------------------------------------------
    def keep_start(self) -> None:
        """Save the node's start configuration (its build's defaults, the marker's ``args``) in its store: what
        :meth:`reset` boots it on again."""
        with open_bus(self.choice) as bus:
            client = ConfigClient(bus)
            client.unlock()
            client.save()
        self._start_image = self.store.read_bytes()

    def reset(self, filt: str | None) -> None:
        """Between two tests: every fault cleared, the start configuration back in the store and a Reset (the node
        reboots on it: normal mode, locked, its filter and the status frames' counters started afresh), then the
        test's filter. Raises VimuError or OSError when the node does not take it (the caller starts a fresh one)."""
        from vimu.firmware_sim.frames import Frames
        from vimu.firmware_sim.store import write_atomically

        assert self._start_image is not None, "keep_start() first"
        with open_bus(self.choice) as bus:
            client = ConfigClient(bus)
            client.unlock()  # a node whose key a test changed (or locked out) refuses: a fresh node then
            client.set("mode", "normal", unlock=False)  # out of a PIL mode: the frames below are not steps
            bus.send(Frames().encode("SIM_Fault", {"FaultKind": 0, "FaultTarget": 0, "FaultAction": 1,
                                                   "FaultDuration": 0, "FaultValue": 0.0}))
            if not self.store.exists() or self.store.read_bytes() != self._start_image:
                write_atomically(self.store, self._start_image)
            client.reset()
            self._rebooted(client)
            if filt is not None:
                client.set("filter", filt)
        self.filter = filt

    @staticmethod
    def _rebooted(client: ConfigClient) -> None:
        """Wait until the node has rebooted (it answers a Reset, then reboots at the end of its cycle): it locks
        its configuration, so a write without an Unlock is refused from then on."""
        end = time.monotonic() + RESET_TIMEOUT_S
        while time.monotonic() < end:
            try:
                client.set_raw("mode", 0, unlock=False)
            except ProtocolError as exc:
                if getattr(exc, "reason", None) == "Locked":
                    return
                raise
            time.sleep(0.002)
        raise ProtocolError(f"the node did not reboot within {RESET_TIMEOUT_S:g} s of its Reset")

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


class SharedNode:
    """The node of one scope (a module, the session) and the options it started with: a test with the same options
    gets it back reset (:meth:`NodeHandle.reset`); one with other options (``scenario``, ``mcu``, ``args``), or
    after a reset that failed (the node died, a changed key), stops it and gets a fresh one."""

    def __init__(self, choice: BusChoice, factory: pytest.TempPathFactory, others: list[SharedNode]) -> None:
        self.choice = choice
        self.factory = factory
        self.handle: NodeHandle | None = None
        self.key: tuple[Any, ...] | None = None
        #: the run's shared nodes (this one too): one node serves a bus, the others stop before this one starts
        self.others = others
        others.append(self)

    def get(self, scenario: str | None, filt: str | None, mcu: str | None, args: list[str]) -> NodeHandle:
        key = (scenario, mcu, tuple(args))
        if self.handle is not None and key == self.key and self.handle.alive():
            try:
                self.handle.reset(filt)
                return self.handle
            except (VimuError, OSError, can.CanError) as exc:
                print(f"vimu pytest plugin: the shared node did not reset ({exc}): a fresh one", file=sys.stderr)
        make_room(self.others)
        handle = NodeHandle(self.choice, self.factory.mktemp("vimu-node"), scenario, None, args, mcu)
        self.handle, self.key = handle, key
        handle.keep_start()
        if filt is not None:
            with open_bus(self.choice) as bus:
                ConfigClient(bus).set("filter", filt)
            handle.filter = filt
        return handle

    def close(self) -> None:
        if self.handle is not None:
            self.handle.stop()
        self.handle = self.key = None


def make_room(shared: list[SharedNode]) -> None:
    """Stop the shared nodes running: a node is about to start (one node serves 0x0E5 on a bus)."""
    for one in shared:
        one.close()


_SHARED_KEY = pytest.StashKey[list[SharedNode]]()


def _shared(request: pytest.FixtureRequest) -> list[SharedNode]:
    return request.config.stash.setdefault(_SHARED_KEY, [])


def _shared_node(request: pytest.FixtureRequest, choice: BusChoice,
                 tmp_path_factory: pytest.TempPathFactory) -> Iterator[SharedNode]:
    """A node shared by the fixture's scope (a module's or the run's tests), closed after its last test."""
    shared = SharedNode(choice, tmp_path_factory, _shared(request))
    yield shared
    shared.close()
    shared.others.remove(shared)


@pytest.fixture(scope="module")
def _vimu_module_node(request: pytest.FixtureRequest, vimu_bus_choice: BusChoice,
                      tmp_path_factory: pytest.TempPathFactory) -> Iterator[SharedNode]:
    yield from _shared_node(request, vimu_bus_choice, tmp_path_factory)


@pytest.fixture(scope="session")
def _vimu_session_node(request: pytest.FixtureRequest, vimu_bus_choice: BusChoice,
                       tmp_path_factory: pytest.TempPathFactory) -> Iterator[SharedNode]:
    yield from _shared_node(request, vimu_bus_choice, tmp_path_factory)


def _node_options(request: pytest.FixtureRequest, vimu_filter: str | None, vimu_mcu: str | None) -> dict[str, Any]:
    marker = request.node.get_closest_marker("vimu_node")
    kw = dict(marker.kwargs) if marker is not None else {}
    unknown = sorted(set(kw) - set(NODE_OPTIONS))
    if unknown:
        pytest.fail(f"@pytest.mark.vimu_node: unknown option(s) {', '.join(unknown)}; it takes "
                    f"{', '.join(NODE_OPTIONS)}", pytrace=False)
    scope = kw.get("scope") or "function"
    if scope not in SCOPES:
        pytest.fail(f"@pytest.mark.vimu_node(scope={scope!r}): one of {', '.join(SCOPES)}", pytrace=False)
    return {"scenario": kw.get("scenario"), "filt": _named(request, "filter", "vimu_node", vimu_filter),
            "mcu": _named(request, "mcu", "vimu_node", vimu_mcu), "args": [str(a) for a in kw.get("args", [])],
            "scope": scope}


@pytest.fixture
def vimu_node(request: pytest.FixtureRequest, vimu_bus_choice: BusChoice, vimu_filter: str | None,
              vimu_mcu: str | None, tmp_path_factory: pytest.TempPathFactory) -> Iterator[NodeHandle]:
    """A running node on the run's bus (:class:`NodeHandle`), in its own process (in this one on a ``virtual``
    bus), on a temporary store; its log is attached to a failing test's report. Options:
    ``@pytest.mark.vimu_node(scenario="ride", filter="ekf-gps", mcu="stm32g4", args=["--set", "rate=50"])``;
    ``scope="module"`` or ``"session"``: one node for the module's (the run's) tests, reset between them."""
    o = _node_options(request, vimu_filter, vimu_mcu)
    if o["scope"] != "function":
        shared: SharedNode = request.getfixturevalue(f"_vimu_{o['scope']}_node")
        handle = shared.get(o["scenario"], o["filt"], o["mcu"], o["args"])
        request.node.stash.setdefault(_LOG_KEY, []).append(handle.log)
        yield handle
        return
    make_room(_shared(request))
    handle = NodeHandle(vimu_bus_choice, tmp_path_factory.mktemp("vimu-node"), o["scenario"], o["filt"], o["args"],
                        o["mcu"])
    request.node.stash.setdefault(_LOG_KEY, []).append(handle.log)
    try:
        yield handle
    finally:
        handle.stop()


@pytest.fixture
def vimu_client(vimu_node: NodeHandle, vimu_bus: can.BusABC) -> ConfigClient:
    """The node's :class:`~vimu.hil.client.ConfigClient` (0x0E5: ``get``, ``set``, ``save``, ``identify``, ...)."""
    return ConfigClient(vimu_bus)


#: what a vimu_pil call takes beside PilSession's options
SESSION_SOURCE = ("scenario", "telemetry")


@pytest.fixture
def vimu_pil(request: pytest.FixtureRequest, vimu_node: NodeHandle, vimu_bus: can.BusABC,
             vimu_filter: str | None, vimu_scenario: str | None) -> Callable[..., Any]:
    """A factory of PIL sessions on the node: ``vimu_pil(scenario="ride", filter="ekf-gps", seed=0,
    faults=["gps-outage@5+2"], tolerance=1e-3).run(60.0)``, or ``telemetry="log.csv"`` for a recording; any other
    :class:`~vimu.hil.pil.PilSession` option (``pacing``, ``max_rate``, ``mcu``, ``timeout``, ``window``). Defaults
    from ``@pytest.mark.vimu_pil(...)``, ``--vimu-pacing``, ``--vimu-filter``, ``--vimu-scenario``; without a
    filter the session runs the node's. ``run()`` returns a :class:`~vimu.hil.pil.PilResult` (``t``, ``node``, ``ref``,
    ``truth``, ``deviation()``, ``accuracy()``); given a tolerance it fails the test beyond it."""
    from vimu.firmware_sim import kernels

    # the reference model starts on its numpy code when the kernels' cache is empty (compiled meanwhile)
    compiling = kernels.background()
    if compiling is not None:
        print(f"vimu pytest plugin: {compiling}", file=sys.stderr, flush=True)
    marker = request.node.get_closest_marker("vimu_pil")
    defaults = dict(marker.kwargs) if marker is not None else {}
    defaults["filter"] = _named(request, "filter", "vimu_pil", vimu_filter)
    if _param(request, "vimu_scenario")[0]:  # the test's parametrisation beats the marker's recording
        defaults.pop("telemetry", None)
    if defaults.get("telemetry") is None:
        defaults["scenario"] = _named(request, "scenario", "vimu_pil", vimu_scenario)
    defaults.setdefault("pacing", request.config.getoption("--vimu-pacing"))

    def make(**call: Any) -> Any:
        return _session(vimu_bus, defaults, call)

    return make


def _session(bus: can.BusABC, defaults: dict[str, Any], call: dict[str, Any]) -> Any:
    """The session of a vimu_pil call: the call's options over the defaults (a call naming its source, a scenario
    or a recording, sets both)."""
    from vimu.firmware_sim.assembly import source_of
    from vimu.hil.plugin_session import PluginSession

    if any(call.get(k) is not None for k in SESSION_SOURCE):
        defaults = {k: v for k, v in defaults.items() if k not in SESSION_SOURCE}
    opts = {**defaults, **{k: v for k, v in call.items() if v is not None or k not in defaults}}
    seed = opts.pop("seed", 0)
    scenario, telemetry = opts.pop("scenario", None), opts.pop("telemetry", None)
    source = source_of(scenario if scenario is not None or telemetry is not None else "sine", telemetry, seed=seed)
    filt = opts.pop("filter", None)
    return PluginSession(bus, source, filt, seed=seed, check=opts.get("tolerance") is not None, **opts)


# --- the report: the node's log, the PIL result's files and figures ----------------------------------------
def _tmp_path(item: pytest.Item) -> Path:
    """The test's own ``tmp_path`` (made when first asked: a passing test makes none)."""
    request = getattr(item, "_request", None)  # a test function's fixture request
    if request is None:
        return Artifacts().directory()
    return Path(request.getfixturevalue("tmp_path"))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Iterator[None]:
    """A PIL result's assert helpers save their CSV and PNG in the test's ``tmp_path`` and note their figures as its
    JUnit properties (``user_properties``)."""
    found = Artifacts(lambda: _tmp_path(item), properties=item.user_properties)
    item.stash[_ARTIFACTS_KEY] = found
    token = CURRENT.set(found)
    try:
        yield
    finally:
        CURRENT.reset(token)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[Any]:
    outcome: Any = yield
    report = outcome.get_result()
    if not report.failed:
        return
    for log in item.stash.get(_LOG_KEY, []):
        try:
            text = log.read_text(errors="replace")
        except OSError:
            continue
        report.sections.append((f"vimu node log ({log})", text[-20000:]))
    found = item.stash.get(_ARTIFACTS_KEY, None)
    if call.when == "call" and found is not None and found.files:
        report.sections.append(("vimu PIL files", "\n".join(str(f) for f in found.files)))
