"""The node on a real SocketCAN ``vcan0``, observed and driven with can-utils only (``candump``, ``cansend``).

Run inside ``../shared/vcan-vm`` (``.ci/vcan-tests``): the default pytest run deselects the ``vcan`` marker, and
every test here skips when ``vcan0`` or can-utils are missing (fails instead with ``VIMU_VCAN_REQUIRED=1``, as in
the VM). The node runs as a subprocess, exactly as a user starts it (``python -m vimu run`` with no bus flags:
it must pick SocketCAN ``vcan0`` by itself). All timing comes from candump's own kernel timestamps
(``candump -L``), never from this process.

Every payload sent with cansend is encoded through the DBC (``Frames`` and ``vimu.firmware_sim.protocol``), and every
frame candump records is decoded through it.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest
from cantools.database.errors import DecodeError

import vcan_speed

from vimu.firmware_sim.frames import CONFIG_ID, Frames
from vimu.firmware_sim.protocol import COMMANDS, ERROR_CODES, ERROR_NAMES, UNLOCK_KEY, filler_values

REPO = Path(__file__).resolve().parents[1]
IFACE = "vcan0"
PERIOD_S = 0.010
PERIOD_TOL_S = 0.0005
#: the TCG-emulated VM needs ~10 s just to import numpy/cantools; allow for a loaded CI machine
NODE_START_TIMEOUT_S = 90.0
RESPONSE_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 10.0
SETTLE_S = 0.5  # skip the first cycles after the first frame (caches warming up)
WINDOW_S = 3.5  # measured window, candump time
#: the VM is emulated and shares the host's CPUs: a window the host disturbed is measured once more (each printed)
MEASURE_WINDOWS = 2
MIN_FRAME_FRACTION = 0.7  # frames seen / nominal frames in a timing window, per ID (overruns stretch cycles)
MIN_FRAME_FRACTION_AFTER = 0.5  # the same, for "the node keeps sending" after a request
AFTER_S = 1.0  # observed after the last answer
POLL_S = 0.1
#: the filter the node runs in the tests that check the bus and not the filter (a test that gives one keeps it): the
#: cheapest, as the VM's emulated CPU runs the node ~10x slower than the host and the node's default (ekf-gps-mag)
#: there takes most of its 10 ms (the calibration test prints both)
BUS_TEST_FILTER = "cf"
NEW_BASE = 0x200

FRAMES = Frames()
FRAMES_200 = Frames(0x200)
CONFIG = FRAMES.message("IMU_Config")
CANDUMP_LINE = re.compile(r"^\((?P<t>\d+\.\d+)\)\s+(?P<iface>\S+)\s+"
                          r"(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#(?P<data>[0-9A-Fa-f]*)$")


# --- can-utils -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Frame:
    """One classic, standard-ID data frame as candump -L logged it."""

    t: float  # candump's (kernel) timestamp, s
    can_id: int
    data: bytes

    def message(self) -> can.Message:
        return can.Message(timestamp=self.t, arbitration_id=self.can_id, data=self.data, is_extended_id=False)


def parse_candump(text: str) -> list[Frame]:
    """Parse ``candump -L`` output; any line that is not a standard-ID data frame on vcan0 fails the test."""
    frames: list[Frame] = []
    for line in text.splitlines():
        if not line.strip():
            continue
        m = CANDUMP_LINE.match(line.strip())
        assert m is not None and m["iface"] == IFACE, f"unexpected candump line: {line!r}"
        frames.append(Frame(float(m["t"]), int(m["id"], 16), bytes.fromhex(m["data"])))
    return frames


class Candump:
    """``candump -L`` with kernel filters, logging to a file that is parsed incrementally, and only while a test
    waits for something: during a timing window the test just sleeps, so that it does not load the (slow) VM."""

    def __init__(self, log: Path, filters: list[str], options: tuple[str, ...] = ()) -> None:
        self._out = log.open("wb")
        self._in = log.open("rb")
        self._partial = b""
        self.frames: list[Frame] = []
        self.proc = subprocess.Popen(["candump", "-L", *options, ",".join([IFACE, *filters])], stdout=self._out,
                                     stderr=subprocess.PIPE)

    def poll(self) -> list[Frame]:
        """The frames logged since the last poll (candump flushes every frame; a line may be half written)."""
        chunk = self._in.read()
        if not chunk:
            return []
        complete, _, self._partial = (self._partial + chunk).rpartition(b"\n")
        new = parse_candump(complete.decode())
        self.frames.extend(new)
        return new

    def wait_for(self, what: str, pred: Callable[[Frame], bool], timeout_s: float) -> Frame:
        """The first newly logged frame that matches ``pred``."""
        deadline = time.monotonic() + timeout_s
        while True:
            for frame in self.poll():
                if pred(frame):
                    return frame
            if self.proc.poll() is not None:
                pytest.fail(f"candump exited ({self.proc.returncode}) while waiting for {what}")
            if time.monotonic() > deadline:
                pytest.fail(f"no {what} within {timeout_s} s on {IFACE}")
            time.sleep(POLL_S)

    def stop(self) -> list[Frame]:
        """Stop candump (SIGTERM); every frame it logged."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._out.close()
        self.poll()
        self._in.close()
        err = self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""
        assert self.proc.returncode == 0, f"candump exited {self.proc.returncode}: {err}"
        assert not self._partial, f"candump's log ends in a partial line: {self._partial!r}"
        return self.frames


def cansend(msg: can.Message) -> None:
    """Send one frame with can-utils' cansend."""
    assert not msg.is_extended_id and msg.arbitration_id <= 0x7FF
    frame = f"{msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()}"
    subprocess.run(["cansend", IFACE, frame], check=True, timeout=RESPONSE_TIMEOUT_S)


# --- requests and responses, through the DBC --------------------------------------------------------------------
def request(command: str, write: bool = False, **signals: Any) -> can.Message:
    code = COMMANDS[command]
    payload: dict[str, Any] = {"Command": code, "Response": 0, "Write": int(write), "ErrorCode": 0,
                               **filler_values(code)}
    payload.update(signals)
    msg = FRAMES.encode("IMU_Config", payload, scaling=False)
    assert msg.arbitration_id == CONFIG_ID
    return msg


def config_response(frame: Frame) -> dict[str, int] | None:
    """The raw signals of a node's answer on 0x0E5 (Response=1); None for any other frame, e.g. our requests."""
    if frame.can_id != CONFIG_ID or len(frame.data) != CONFIG.length:
        return None  # the node always answers with 8 bytes; a short frame is one of our malformed requests
    try:
        values = CONFIG.decode(frame.data, decode_choices=False, scaling=False)
    except DecodeError:
        return None  # one of our requests, with a command the DBC does not know
    assert isinstance(values, dict)  # IMU_Config is no container message
    raw: dict[str, int] = {}
    for name, value in values.items():
        assert isinstance(value, (int, float)), (name, value)  # decode_choices=False, scaling=False
        raw[name] = int(value)
    return raw if raw["Response"] == 1 else None


def config_responses(frames: list[Frame]) -> list[tuple[Frame, dict[str, int]]]:
    return [(f, v) for f in frames if (v := config_response(f)) is not None]


def ids_at(frames: list[Frame], can_id: int) -> list[Frame]:
    return [f for f in frames if f.can_id == can_id]


def median_period_s(frames: list[Frame]) -> float:
    ts = [f.t for f in frames]
    return statistics.median(b - a for a, b in zip(ts, ts[1:]))


# --- the node ---------------------------------------------------------------------------------------------------
class NodeProcess:
    """``python -m vimu run`` on the default bus, with its own configuration store."""

    def __init__(self, tmp: Path, args: tuple[str, ...] = ()) -> None:
        if "--filter" not in args and not any(a.startswith("filter=") for a in args):
            args = ("--filter", BUS_TEST_FILTER, *args)
        self.stdout_path = tmp / "node.stdout"
        self.stderr_path = tmp / "node.stderr"
        env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}  # no python-can bus config
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
        env["PYTHONDONTWRITEBYTECODE"] = "1"
        with self.stdout_path.open("wb") as out, self.stderr_path.open("wb") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "vimu", "run", "--config-store", str(tmp / "ee.json"), "--quiet", *args],
                cwd=REPO, env=env, stdout=out, stderr=err)

    def output(self) -> str:
        return (f"--- node stdout\n{self.stdout_path.read_text(errors='replace')}"
                f"--- node stderr\n{self.stderr_path.read_text(errors='replace')}")

    def bus_line(self) -> str:
        text = self.stderr_path.read_text(errors="replace")
        lines = [ln for ln in text.splitlines() if ln.startswith("vimu run: bus ")]
        assert lines, f"the node did not print its bus\n{self.output()}"
        return lines[0]

    def final_status(self) -> str:
        """The node's own summary on stderr after it stopped (cycles, overruns, frames)."""
        lines = [ln for ln in self.stderr_path.read_text(errors="replace").splitlines() if "stopped after" in ln]
        return lines[-1] if lines else "(the node printed no final status)"

    def assert_running(self) -> None:
        assert self.proc.poll() is None, f"the node exited with {self.proc.returncode}\n{self.output()}"

    def stop(self) -> int:
        """SIGTERM, as a service manager would; the exit code (or a failure when it does not stop in time)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            pytest.fail(f"the node did not exit within {STOP_TIMEOUT_S} s of SIGTERM\n{self.output()}")


def slack(what: str, value: float, lo: float | None = None, hi: float | None = None, unit: str = "ms") -> float:
    """Print a timing test's measured value, its bound and the slack left (the margin to the nearer bound, negative
    when outside): the -rA summary carries them, one ``timing:`` line each."""
    margins = [m for m in ((value - lo) if lo is not None else None, (hi - value) if hi is not None else None)
               if m is not None]
    bound = f"[{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}]"
    print(f"timing: {what} = {value:.4g} {unit}, bound {bound} {unit}, slack {min(margins):.4g} {unit}")
    return min(margins)


@dataclass(frozen=True)
class VmSpeed:
    """The suite's calibration: the node's cycle in this VM now and on the host before it booted
    (:func:`vcan_speed.measure`'s figures)."""

    vm: dict[str, dict[str, dict[str, float]]]
    host: dict[str, dict[str, dict[str, float]]] | None

    def paced_ms(self, filter_name: str) -> float:
        return self.vm["paced"][filter_name]["cycle"]


@pytest.fixture(scope="session")
def vm_speed() -> VmSpeed:
    """Measured once, before the first node starts: :mod:`vcan_speed` in this process, and the host's figures
    (``$VIMU_VCAN_HOST_SPEED``)."""
    host_file = os.environ.get("VIMU_VCAN_HOST_SPEED")
    host = json.loads(Path(host_file).read_text()) if host_file else None
    return VmSpeed(vcan_speed.measure(), host)


def processes_of_the_suite() -> dict[int, str]:
    """The nodes, vimu tools and candumps running now (their pid and command line), from /proc."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        cmd = " ".join(a.decode(errors="replace") for a in argv if a)
        if any(key in cmd for key in ("firmware_sim", "vimu.tools.cli", "candump", "cangen")):
            found[int(entry.name)] = cmd
    return found


@pytest.fixture(autouse=True)
def no_process_outlives_the_test() -> Iterator[None]:
    """Every node, tool and candump a test starts has exited when it ends (one left running would take the VM's
    emulated CPUs from the next tests' nodes): the ones still there a second after it are killed and named."""
    before = set(processes_of_the_suite())
    yield
    deadline = time.monotonic() + 1.0
    left = {}
    while time.monotonic() < deadline:
        left = {pid: cmd for pid, cmd in processes_of_the_suite().items() if pid not in before}
        if not left:
            return
        time.sleep(0.1)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    pytest.fail(f"processes outlived the test: {left}")


@pytest.fixture
def vcan0() -> str:
    """Skip without vcan0 or can-utils, unless $VIMU_VCAN_REQUIRED=1 (the VM run): then fail."""
    problems = [] if Path("/sys/class/net", IFACE).exists() else [f"no {IFACE} here (run .ci/vcan-tests)"]
    problems += [f"can-utils' {tool} is not on PATH" for tool in ("candump", "cansend") if shutil.which(tool) is None]
    if problems:
        (pytest.fail if os.environ.get("VIMU_VCAN_REQUIRED") == "1" else pytest.skip)("; ".join(problems))
    return IFACE


StartFn = Callable[..., tuple[Candump, NodeProcess]]


@pytest.fixture
def start(vcan0: str, tmp_path: Path) -> Iterator[StartFn]:
    """Start candump (with the given filters), then the node; return once candump logged the node's 0x100."""
    started: list[Candump | NodeProcess] = []

    def _start(filters: list[str], args: tuple[str, ...] = (),
               dump_options: tuple[str, ...] = ()) -> tuple[Candump, NodeProcess]:
        dump = Candump(tmp_path / "candump.log", filters, dump_options)
        started.append(dump)
        t0 = time.monotonic()
        node = NodeProcess(tmp_path, args)
        started.append(node)
        try:
            dump.wait_for("IMU_Accel on 0x100", lambda f: f.can_id == 0x100, NODE_START_TIMEOUT_S)
        except pytest.fail.Exception as exc:
            pytest.fail(f"{exc}\n{node.output()}")
        slack("the node's start to its first frame", time.monotonic() - t0, hi=NODE_START_TIMEOUT_S, unit="s")
        assert "socketcan channel vcan0" in node.bus_line(), node.bus_line()
        return dump, node

    yield _start
    for p in reversed(started):  # leftovers after a failure; a passing test stopped both already
        if p.proc.poll() is None:
            p.proc.kill()
            p.proc.wait()


def stop_both(dump: Candump, node: NodeProcess) -> list[Frame]:
    """Stop candump, then the node (SIGTERM, exit code 0); candump's log."""
    node.assert_running()
    frames = dump.stop()
    rc = node.stop()
    assert rc == 0, f"the node exited with {rc} after SIGTERM\n{node.output()}"
    return frames


# --- tests ------------------------------------------------------------------------------------------------------
def period_stats(frames: list[Frame], ids: tuple[int, ...]) -> dict[int, tuple[int, float]]:
    """Per ID: the number of frames and the median period between them."""
    out: dict[int, tuple[int, float]] = {}
    for can_id in ids:
        seen = ids_at(frames, can_id)
        out[can_id] = (len(seen), median_period_s(seen) if len(seen) >= 2 else float("nan"))
    return out


def periods_hold(stats: dict[int, tuple[int, float]], window_s: float) -> bool:
    return all(n >= MIN_FRAME_FRACTION * window_s / PERIOD_S and abs(med - PERIOD_S) <= PERIOD_TOL_S
               for n, med in stats.values())


@pytest.mark.vcan
def test_the_calibration_the_nodes_cycle_fits_10ms_here(vcan0: str, vm_speed: VmSpeed) -> None:
    """The suite's first test, its calibration: what one cycle of the node costs in this VM now (its three tasks in
    this process, back to back and 10 ms apart as the node runs them), beside the host's figure. The bus tests run
    the complementary filter (BUS_TEST_FILTER) and need its cycle at the node's rate to fit 10 ms: when it does
    not, the VM is too slow now for any of them, and this says so first. (Measured: the VM's speed varies 2x from
    one boot to the next on an idle host, cf 2-4 ms back to back, 4-6 ms paced.)"""
    print(f"calibration: the node's cycle in this VM: {vcan_speed.describe(vm_speed.vm, vm_speed.host)}")
    assert slack(f"the node's paced cycle ({BUS_TEST_FILTER})", vm_speed.paced_ms(BUS_TEST_FILTER),
                 hi=PERIOD_S * 1e3) > 0, \
        f"the VM is too slow now for the 10 ms tests: {vcan_speed.describe(vm_speed.vm, vm_speed.host)}"


@pytest.mark.vcan
def test_output_frames_every_10ms_and_decode(start: StartFn) -> None:
    ids = (0x100, 0x101, 0x102)
    dump, node = start([f"{i:03X}:7FF" for i in ids])
    t_first = dump.frames[0].t
    for k in range(MEASURE_WINDOWS):
        t0 = t_first + SETTLE_S + k * WINDOW_S
        t1 = t0 + WINDOW_S
        time.sleep(max(0.0, t1 + 0.3 - time.time()))  # candump stamps in CLOCK_REALTIME; no polling meanwhile
        dump.poll()
        assert dump.frames[-1].t > t1, "candump's log ends before the measuring window does"
        frames = [f for f in dump.frames if t0 <= f.t <= t1]
        stats = period_stats(frames, ids)
        print(f"window {k + 1} ({WINDOW_S} s, candump -L timestamps): median period "
              + ", ".join(f"0x{i:03X} {med * 1e3:.3f} ms ({n} frames)" for i, (n, med) in stats.items()))
        if periods_hold(stats, WINDOW_S):
            break
    stop_both(dump, node)
    print(node.final_status())

    assert {f.can_id for f in frames} == set(ids), "candump's filters let other IDs through"
    for can_id, (n, med) in stats.items():
        assert slack(f"0x{can_id:03X} frames in {WINDOW_S} s", n, MIN_FRAME_FRACTION * WINDOW_S / PERIOD_S,
                     unit="frames") >= 0, f"0x{can_id:03X}: {n} frames in {WINDOW_S} s"
        assert slack(f"0x{can_id:03X} median period", med * 1e3, (PERIOD_S - PERIOD_TOL_S) * 1e3,
                     (PERIOD_S + PERIOD_TOL_S) * 1e3) >= 0, f"0x{can_id:03X}: median period {med * 1e3:.3f} ms"

    accel = [FRAMES.decode(f.message()) for f in ids_at(frames, 0x100)]
    assert all(d is not None and d.name == "IMU_Accel" for d in accel)
    ax, ay, az = (statistics.median(d.signals[name] for d in accel if d is not None)
                  for name in ("AccelX", "AccelY", "AccelZ"))
    assert az == pytest.approx(-1.0, abs=0.05), f"AccelZ {az} g: not level at rest"
    assert abs(ax) < 0.05 and abs(ay) < 0.05, f"AccelX {ax} g, AccelY {ay} g: not level at rest"

    angles = [FRAMES.decode(f.message()) for f in ids_at(frames, 0x102)]
    assert all(d is not None and d.name == "IMU_Angles" for d in angles)
    last = angles[-1]
    assert last is not None
    assert abs(last.signals["Roll"]) < 2.0 and abs(last.signals["Pitch"]) < 2.0, last.signals
    counters = [d.signals["AngleCounter"] for d in angles if d is not None]
    assert all(b != a for a, b in zip(counters, counters[1:])), "IMU_Angles repeated an AngleCounter"


@pytest.mark.vcan
def test_unlock_and_move_base_id_with_cansend(start: StartFn) -> None:
    dump, node = start(["0E5:7FF", "100:7F8", "200:7F8"])  # 0x0E5, 0x100..0x107, 0x200..0x207

    cansend(request("Unlock", UnlockKey=UNLOCK_KEY))
    dump.wait_for("answer to Unlock", lambda f: config_response(f) is not None, RESPONSE_TIMEOUT_S)
    cansend(request("CanBaseId", write=True, CanBaseId=NEW_BASE))
    t_moved = dump.wait_for("answer to the CanBaseId write", lambda f: config_response(f) is not None,
                            RESPONSE_TIMEOUT_S).t
    time.sleep(AFTER_S + 0.3)
    frames = stop_both(dump, node)
    assert frames[-1].t > t_moved + AFTER_S, "candump's log ends too early"

    responses = config_responses(frames)
    assert len(responses) == 2, f"not one answer per request: {responses}"
    (unlock_frame, unlock), (_, moved) = responses
    assert unlock["Command"] == COMMANDS["Unlock"] and unlock["Response"] == 1
    assert unlock["ErrorCode"] == ERROR_CODES["Ack"], ERROR_NAMES.get(unlock["ErrorCode"])
    assert unlock["UnlockKey"] == UNLOCK_KEY
    assert moved["Command"] == COMMANDS["CanBaseId"] and moved["Response"] == 1 and moved["Write"] == 1
    assert moved["ErrorCode"] == ERROR_CODES["Ack"], ERROR_NAMES.get(moved["ErrorCode"])
    assert moved["CanBaseId"] == NEW_BASE

    old = [f for f in frames if 0x100 <= f.can_id <= 0x104]
    new = [f for f in frames if NEW_BASE <= f.can_id <= NEW_BASE + 4]
    assert [f for f in old if f.can_id == 0x100 and f.t < unlock_frame.t], "no IMU_Accel at 0x100 before"
    assert not [f for f in new if f.t < t_moved], "frames at the new base before the write was answered"
    late_old = [f for f in old if f.t > t_moved + 0.1]
    assert not late_old, f"{len(late_old)} frames at the old base >100 ms after the move, first {late_old[0]}"
    new_after = [f for f in new if f.t <= t_moved + AFTER_S]
    for offset, period_s in ((0, PERIOD_S), (1, PERIOD_S), (2, PERIOD_S), (3, 0.1), (4, 0.1)):
        n = len(ids_at(new_after, NEW_BASE + offset))
        assert n >= MIN_FRAME_FRACTION_AFTER * AFTER_S / period_s, \
            f"0x{NEW_BASE + offset:03X}: {n} frames in {AFTER_S} s"
    accel = FRAMES.decode(can.Message(arbitration_id=0x100, data=ids_at(new, NEW_BASE)[-1].data,
                                      is_extended_id=False))
    assert accel is not None and accel.signals["AccelZ"] == pytest.approx(-1.0, abs=0.1)


@pytest.mark.vcan
def test_malformed_requests_get_nacks_and_the_node_keeps_sending(start: StartFn) -> None:
    dump, node = start(["0E5:7FF", "100:7FF"])

    # DLC 1: only the command byte of a CanBaseId read (cansend vcan0 0E5#10)
    short = request("CanBaseId")
    short.data, short.dlc = short.data[:1], 1
    # DLC 8 with a command byte the DBC does not define (the Command signal is byte 0)
    sig = CONFIG.get_signal_by_name("Command")
    assert sig.start == 0 and sig.length == 8 and sig.byte_order == "little_endian"
    unknown = min(set(range(1, 255)) - set(COMMANDS.values()))
    bogus = request("Identify")
    bogus.data = bytearray([unknown]) + bogus.data[1:]

    cansend(short)
    dump.wait_for("answer to the DLC-1 request", lambda f: config_response(f) is not None, RESPONSE_TIMEOUT_S)
    cansend(bogus)
    t_nack = dump.wait_for("answer to the unknown command", lambda f: config_response(f) is not None,
                           RESPONSE_TIMEOUT_S).t
    time.sleep(AFTER_S + 0.3)
    frames = stop_both(dump, node)
    assert frames[-1].t > t_nack + AFTER_S, "candump's log ends too early"

    responses = config_responses(frames)
    assert len(responses) == 2, f"not one answer per request: {responses}"
    (_, wrong_dlc), (_, unknown_cmd) = responses
    assert wrong_dlc["Command"] == COMMANDS["CanBaseId"] and wrong_dlc["Response"] == 1
    assert wrong_dlc["ErrorCode"] == ERROR_CODES["WrongDlc"], ERROR_NAMES.get(wrong_dlc["ErrorCode"])
    assert unknown_cmd["Command"] == COMMANDS["Invalid"] and unknown_cmd["Response"] == 1
    assert unknown_cmd["ErrorCode"] == ERROR_CODES["UnknownCommand"], ERROR_NAMES.get(unknown_cmd["ErrorCode"])
    assert unknown_cmd["RejectedCommand"] == unknown
    after = [f for f in ids_at(frames, 0x100) if t_nack < f.t <= t_nack + AFTER_S]
    assert len(after) >= MIN_FRAME_FRACTION_AFTER * AFTER_S / PERIOD_S, f"{len(after)} IMU_Accel frames after the NACKs"


@pytest.mark.vcan
def test_a_lockstep_pil_session_on_vcan0_between_two_processes(start: StartFn) -> None:
    """``vimu.hil.pil.PilSession`` in this process against the node in another, on SocketCAN vcan0: every step answered,
    the node's states the model's rounded to float32 (as on the virtual bus and udp_multicast), and candump sees the
    PIL frames on the wire, each decoding through the DBC."""
    import numpy as np

    from vimu.firmware_sim import scenarios
    from vimu.hil.pil import PilSession

    steps = 400
    dump, node = start(["100:7FF", "7F0:7F0"])  # candump: 0x100 (the start) and 0x7F0-0x7FF, the PIL block
    with can.Bus(interface="socketcan", channel=IFACE) as bus:
        session = PilSession(bus, scenarios.make("sine"), "ekf-gps", timeout=RESPONSE_TIMEOUT_S)
        t0 = time.monotonic()
        result = session.run(steps=steps)
        elapsed = time.monotonic() - t0
    time.sleep(0.3)
    frames = stop_both(dump, node)
    print(f"PIL lockstep on vcan0 (emulated VM): {steps} steps, {result.steps_per_s:.0f} steps/s in the loop, "
          f"{elapsed:.1f} s with set-up; deviation {result.deviation()}")
    assert result.sent == result.answered == steps and result.lost == 0, result.summary()
    np.testing.assert_array_equal(result.node, result.ref.astype(np.float32).astype(float))
    states = [FRAMES.decode(f.message()) for f in ids_at(frames, FRAMES.frame_id("PIL_State"))]
    echoes = [int(d.signals["PilStepEcho"]) for d in states if d is not None]
    assert echoes[:steps] == list(range(steps)), "the node's PIL_State on the wire does not echo every step in order"
    inputs = ids_at(frames, FRAMES.frame_id("PIL_Step"))
    assert len(inputs) == steps and all(FRAMES.decode(f.message()) is not None for f in inputs)


@pytest.mark.vcan
def test_the_node_takes_the_ecus_wheel_speed_from_vcan0(start: StartFn) -> None:
    """An ECU's wheel-speed frames (cansend, 0x0F0) reach ahrs: IMU_Angles.AngleSpeedAided goes to 1 while they come
    and back to 0 a second after the last; frames on another ID do nothing. The node runs without its GPS."""
    dump, node = start(["0E5:7FF", "100:7FF", "102:7FF"], ("--no-gps", "--set", "filter=ahrs"))

    def aided(frames: list[Frame]) -> list[tuple[float, int]]:
        out = []
        for f in ids_at(frames, 0x102):
            d = FRAMES.decode(can.Message(arbitration_id=0x102, data=f.data, is_extended_id=False))
            assert d is not None
            out.append((f.t, int(d.signals["AngleSpeedAided"])))
        return out

    def wheel(frame_id: int) -> can.Message:
        data = FRAMES.message("ECU_WheelSpeed").encode({"WheelSpeedFront": 72.0, "WheelSpeedRear": 72.0})
        return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)

    time.sleep(0.5)
    for _ in range(10):
        cansend(wheel(0x0F1))  # not the wheel-speed ID
    t_start = time.time()  # candump -L stamps frames with the same wall clock
    for _ in range(30):
        cansend(wheel(0x0F0))
    t_end = time.time()
    time.sleep(1.6)
    frames = stop_both(dump, node)
    flags = aided(frames)
    assert flags and all(v == 0 for t, v in flags if t < t_start), "aided before any wheel-speed frame"
    assert any(v == 1 for t, v in flags if t_start < t <= t_end + 0.2), "the wheel speed never reached the filter"
    assert all(v == 0 for t, v in flags if t > t_end + 1.3), "still aided 1.3 s after the last wheel-speed frame"


#: the dsPIC's ekf-gps filter task, the cost model's (vimu.firmware_sim.mcu; tests/test_mcu.py holds its cycles to a
#: mean of 35 +- 3 ms in virtual time): the prediction alone, and with the GPS velocity update (10 Hz)
DSPIC_FILTER_MS = (24.8, 51.8)
#: its read and transmit tasks together (the SPI and I2C transfers, the conversions, the CAN buffers)
DSPIC_IO_MS = 1.7
#: how far a filter task time may be off the model's (the waits of an emulated task wake on the VM's timer)
DSPIC_FILTER_TOL = 0.1
#: the mean period's tolerance around what the model and the VM's own work make of a cycle
DSPIC_TOL = 0.15


@pytest.mark.vcan
def test_the_dspic_with_ekf_gps_sends_at_about_28_hz_on_vcan0(start: StartFn) -> None:
    """Thesis 3.6 as candump sees it: `vimu run --mcu dspic33ep --filter ekf-gps`, the frames of the cycle stretched
    to the dsPIC's (on the host 25.6 ms and 52.6 ms cycles, a mean of 35 ms, tests/test_mcu.py), the filter task the
    dsPIC's time, the overruns in the status frame, and the cycle time the node reports is the one candump measures.

    The bounds are derived from what the node reports (IMU_StatusTasks), not fixed: where the VM's own work for a
    task exceeds the dsPIC's, the task takes the VM's, and the read and transmit tasks (1.7 ms on the dsPIC) take
    5-20 ms of Python on the emulated CPU, as fast as the host lets it run (its float32 EKF stays well under the
    dsPIC's 25-52 ms). So a cycle lasts the dsPIC's filter task plus the VM's read and transmit: candump's mean
    period lies between the prediction-only cycle and the GPS-update cycle made of them, +-15%. A cost model not
    applied (the VM's own ~10 ms), or one twice the dsPIC's, fails the filter task's check and the period's."""
    dump, node = start(["100:7FF", "101:7FF", "103:7FF", "104:7FF"], ("--mcu", "dspic33ep", "--filter", "ekf-gps"))
    time.sleep(SETTLE_S + WINDOW_S)
    frames = stop_both(dump, node)
    frames = [f for f in frames if f.t >= frames[0].t + SETTLE_S]  # the EKF's first cycles are not its own yet
    means = []
    for fid in (0x100, 0x101):
        got = ids_at(frames, fid)
        means.append((got[-1].t - got[0].t) / (len(got) - 1))
    tasks = [s for _, s in decoded(frames, 0x104)]
    io_ms = statistics.median(float(s["TaskReadTime"]) + float(s["TaskTransmitTime"]) for s in tasks)
    filter_ms = [float(s["TaskFilterTime"]) for s in tasks]
    print(f"the node's read + transmit {io_ms:.2f} ms (median; the dsPIC's {DSPIC_IO_MS} ms), its filter task "
          f"{statistics.median(filter_ms):.2f} ms (median of {len(filter_ms)}: {min(filter_ms):.2f}-"
          f"{max(filter_ms):.2f})")
    off = [min(abs(v / m - 1.0) for m in DSPIC_FILTER_MS) for v in filter_ms]  # the median: a wake-up late in the VM
    assert slack("the filter task's median deviation from the dsPIC's 24.8 / 51.8 ms", statistics.median(off),
                 hi=DSPIC_FILTER_TOL,
                 unit="") >= 0, filter_ms
    io_ms = max(io_ms, DSPIC_IO_MS)
    lo, hi = DSPIC_FILTER_MS[0] + io_ms, DSPIC_FILTER_MS[1] + io_ms
    assert slack("mean period of 0x100 (the dsPIC's filter task + the node's read and transmit, +-15%)",
                 means[0] * 1e3, lo * (1 - DSPIC_TOL), hi * (1 + DSPIC_TOL)) >= 0, means
    assert means[1] == pytest.approx(means[0], rel=0.02), means
    status = [FRAMES.decode(can.Message(arbitration_id=0x103, data=f.data, is_extended_id=False))
              for f in ids_at(frames, 0x103)]
    decoded_status = [d for d in status if d is not None]
    overruns = [int(d.signals["OverrunCount"]) for d in decoded_status]
    assert overruns and overruns[-1] > overruns[0] >= 0
    span = decoded_status and (ids_at(frames, 0x103)[-1].t - ids_at(frames, 0x103)[0].t)
    assert slack("overruns counted / cycles candump saw in the status frames' span", (overruns[-1] - overruns[0])
                 / (span / means[0]), 0.5, unit="") > 0, overruns  # every cycle overruns: ~1
    # The status frame (10 Hz) samples a two-valued cycle in step with the GPS's 10 Hz updates, so its mean is no
    # mean of the cycle: each value it reports is one of the two cycles candump sees (the 0x100 gaps below and
    # above the midpoint of the two predicted cycles), the median of their deviations within the tolerance.
    gaps = [(b.t - a.t) * 1e3 for a, b in zip(ids_at(frames, 0x100), ids_at(frames, 0x100)[1:])]
    mid = (lo + hi) / 2
    seen = [statistics.median(g) for g in ([g for g in gaps if g < mid], [g for g in gaps if g >= mid]) if g]
    reported = [float(d.signals["CycleTimeLast"]) for d in decoded_status]
    off = [min(abs(r / c - 1.0) for c in seen) for r in reported]
    print(f"candump's cycles {', '.join(f'{c:.1f}' for c in seen)} ms; reported CycleTimeLast "
          f"{min(reported):.1f}-{max(reported):.1f} ms (median {statistics.median(reported):.1f})")
    assert slack("reported CycleTimeLast's median deviation from the nearer cycle candump saw",
                 statistics.median(off), hi=DSPIC_TOL, unit="") >= 0, (reported, seen)


@pytest.mark.vcan
def test_two_boards_on_vcan0(start: StartFn, tmp_path: Path) -> None:
    """The thesis' two-board setup on a real SocketCAN bus: the sensor board and the estimator in two processes; the
    angles only from the estimator, on its base ID, valid, one frame for every cycle it counts (AngleCounter), at
    the cycle it counts itself, in candump's own timestamps. Two Python nodes share the VM's two emulated
    CPUs with candump, and one or the other stretches its cycle (10.0-11.6 ms measured, whichever the guest
    schedules late): the estimator's rate is held to its own accounting here, 100 Hz to the single node's test
    above and to the host's (tests/test_two_boards.py, virtual time)."""
    dump, sensor = start(["100:7FF", "102:7FF", "202:7FF"], ("--role", "sensor", "--scenario", "sine",
                                                             "--mcu", "dspic33ep"))
    (tmp_path / "est").mkdir()
    estimator = NodeProcess(tmp_path / "est", ("--role", "estimator", "--set", "can-id=0x200", "--mcu", "stm32g4"))
    try:
        t_both = dump.wait_for("the estimator's angles on 0x202", lambda f: f.can_id == 0x202,
                               NODE_START_TIMEOUT_S).t + SETTLE_S
        time.sleep(SETTLE_S + WINDOW_S)
    finally:
        assert estimator.stop() == 0, estimator.output()
    frames = stop_both(dump, sensor)
    print(f"the sensor board: {sensor.final_status()}\nthe estimator: {estimator.final_status()}")
    assert not ids_at(frames, 0x102), "the sensor board sent angles"
    # the window where both run (before it the sensor board shared the VM with the estimator's start: its imports
    # take one of the two emulated CPUs for half a minute, not what the two boards do)
    window = [f for f in frames if t_both <= f.t <= t_both + WINDOW_S]
    # the sensor board (no filter, the cheaper of the two) sends through the window; 100 Hz is the single node's test
    # above (its own count of cycles is no measure here: it ran longer, through the estimator's start)
    sensor_frames = ids_at(window, 0x100)
    assert slack(f"0x100 frames in {WINDOW_S} s", len(sensor_frames), 0.6 * WINDOW_S / PERIOD_S, unit="frames") > 0
    print(f"the sensor board's mean period in the window: "
          f"{(sensor_frames[-1].t - sensor_frames[0].t) / (len(sensor_frames) - 1) * 1e3:.2f} ms")
    angles = [(f, FRAMES_200.decode(f.message())) for f in ids_at(window, 0x202)]
    counters = [int(d.signals["AngleCounter"]) for _, d in angles if d is not None]
    cycles = sum((b - a) & 0xFF for a, b in zip(counters, counters[1:]))
    assert len(counters) == len(angles) and cycles == len(angles) - 1, "angle frames lost or repeated"
    est_mean = (angles[-1][0].t - angles[0][0].t) / cycles
    assert slack("the estimator's mean period (candump) / its own (cycles and seconds it counted)",
                 est_mean / own_mean_period_s(estimator), 0.9, 1.1, unit="") >= 0
    # the VM's capacity for two Python nodes at once (the calibration's paced cycle, 4-6 ms each, on 2 CPUs)
    assert slack(f"0x202 frames in {WINDOW_S} s", len(angles), 0.6 * WINDOW_S / PERIOD_S, unit="frames") > 0
    assert sum(int(d.signals["AngleValid"]) for _, d in angles if d is not None) >= 0.95 * len(angles)


# --- the interface goes away (issue 12, section 2) ---------------------------------------------------------------
#: the outages: `ip link set vcan0 down` this long, `ip link del vcan0` this long before it is added again
DOWN_S = 2.0
GONE_S = 2.5
#: the node sends again within this (the link's back-off is at most 5 s; the VM is slow)
RESUME_TIMEOUT_S = 15.0
#: the node's log lines about the bus or sending during one outage: one per change of state (failing, reopened or
#: lost, back; the node's "send failed" and "sending again"), never one per frame
MAX_OUTAGE_LINES = 6
#: IMU_Accel frames after an outage that show the node sending again (not how fast: a second of them at 10 ms is
#: 100, on a loaded emulated CPU 30)
MIN_RESUMED_FRAMES = 5
HEALTH_ID = FRAMES.frame_id("IMU_Health")
STATUS_ID = FRAMES.frame_id("IMU_Status")


def ip_link(*args: str) -> None:
    subprocess.run(["ip", "link", *args], check=True, timeout=RESPONSE_TIMEOUT_S, capture_output=True)


def restore_vcan0() -> None:
    """vcan0 as the VM boots with it (existing, up), whatever a test did to it: the later tests need it."""
    if not Path("/sys/class/net", IFACE).exists():
        subprocess.run(["ip", "link", "add", "dev", IFACE, "type", "vcan"], timeout=RESPONSE_TIMEOUT_S)
    subprocess.run(["ip", "link", "set", IFACE, "up"], timeout=RESPONSE_TIMEOUT_S)


@pytest.fixture
def ip_admin(vcan0: str) -> Iterator[str]:
    """The tests that take vcan0 down need `ip` and root (the VM has both); vcan0 is restored after them."""
    problems = [] if shutil.which("ip") is not None else ["iproute2's ip is not on PATH"]
    problems += [] if os.geteuid() == 0 else ["not root: cannot take vcan0 down"]
    if problems:
        (pytest.fail if os.environ.get("VIMU_VCAN_REQUIRED") == "1" else pytest.skip)("; ".join(problems))
    try:
        yield vcan0
    finally:
        restore_vcan0()


def outage_lines(node: NodeProcess) -> list[str]:
    """The node's log lines about the bus or sending (its start and stop lines, `vimu run: ...`, left out)."""
    text = node.stderr_path.read_text(errors="replace")
    return [ln for ln in text.splitlines() if not ln.startswith("vimu run:")
            and re.search(r"\b(bus|send|sending|sent|SocketCAN)\b", ln, re.IGNORECASE)]


def node_p50_ms(node: NodeProcess) -> float:
    m = re.search(r"cycle p50 (\d+\.\d+) ms", node.final_status())
    assert m is not None, node.output()
    return float(m[1])


def own_mean_period_s(node: NodeProcess) -> float:
    """The mean cycle a stopped node counted itself: the seconds over the cycles of its final status line."""
    m = re.search(r"stopped after (\d+) cycles \((\d+\.\d+) s\)", node.final_status())
    assert m is not None, node.output()
    return float(m[2]) / int(m[1])


def decoded(frames: list[Frame], can_id: int) -> list[tuple[float, dict[str, Any]]]:
    out = []
    for f in ids_at(frames, can_id):
        d = FRAMES.decode(f.message())
        assert d is not None, f
        out.append((f.t, dict(d.signals)))
    return out


@pytest.mark.vcan
def test_vcan0_down_for_2s_and_up_again_the_node_goes_on(start: StartFn, ip_admin: str) -> None:
    """`ip link set vcan0 down`, 2 s, `up`: the node process lives on, its frames come again on vcan0 within a few
    seconds, without a restart; it logs a few lines (one per change of state), not one per frame; after the
    outage IMU_Health.TxFailCount counts the lost frames and IMU_Status.ErrSendFailed says 1, then 0 (held 1 s
    after the last failure). candump -D keeps running through the outage."""
    dump, node = start(["100:7FF", f"{STATUS_ID:03X}:7FF", f"{HEALTH_ID:03X}:7FF"], dump_options=("-D",))
    time.sleep(1.0)
    try:
        ip_link("set", IFACE, "down")
        t_down = time.time()
        time.sleep(DOWN_S)
    finally:
        t_up_cmd = time.time()  # the node may send again before `ip` has returned
        ip_link("set", IFACE, "up")
    t_up = time.time()
    node.assert_running()
    first = dump.wait_for("IMU_Accel after vcan0 came up", lambda f: f.can_id == 0x100 and f.t > t_up,
                          RESUME_TIMEOUT_S)
    # ErrSendFailed 1 in the first status frames after the outage, then 0 (a second after the last failure)
    seen: list[int] = []
    deadline = time.monotonic() + RESUME_TIMEOUT_S
    while not (1 in seen and seen[-1] == 0) and time.monotonic() < deadline:
        for f in dump.poll():
            if f.can_id == STATUS_ID and f.t > t_up:
                d = FRAMES.decode(f.message())
                assert d is not None
                seen.append(int(d.signals["ErrSendFailed"]))
        time.sleep(POLL_S)
    time.sleep(0.5)  # an IMU_Health frame after the last status frame seen
    frames = stop_both(dump, node)
    lines = outage_lines(node)
    print(f"vcan0 down {DOWN_S:g} s: first IMU_Accel {first.t - t_up:.2f} s after `up`; ErrSendFailed after it "
          f"{seen}; the node's lines about it: {lines}; {node.final_status()}")

    # nothing while it was down (a margin: candump, starved of the emulated CPU, may stamp what it read late)
    during = [f for f in frames if t_down + 0.5 < f.t < t_up_cmd]
    assert not during, f"{len(during)} frames on vcan0 while it was down"
    after = [f for f in ids_at(frames, 0x100) if f.t > t_up]
    assert len(after) >= MIN_RESUMED_FRAMES, f"only {len(after)} IMU_Accel frames after the outage"
    status = [s for t, s in decoded(frames, STATUS_ID) if t > t_up]
    flags = [int(s["ErrSendFailed"]) for s in status]
    assert 1 in flags and flags[-1] == 0 and flags.index(1) < len(flags) - 1 - flags[::-1].index(0), flags
    before = [s for t, s in decoded(frames, HEALTH_ID) if t < t_down]
    health = [s for t, s in decoded(frames, HEALTH_ID) if t > t_up]
    assert before and int(before[-1]["TxFailCount"]) == 0, before[-1:]
    assert health and int(health[-1]["TxFailCount"]) > 0, health[-1:]
    assert 1 <= len(lines) <= MAX_OUTAGE_LINES, lines
    # the loop's 10 ms median through the outage is tests/test_link.py's (virtual time): here the node shares the
    # emulated CPU with the test and candump, and its period says how loaded the machine is, not what the node does
    print(f"the node's own cycle median: {node_p50_ms(node):.3f} ms")


@pytest.mark.vcan
def test_vcan0_deleted_and_added_again_the_node_reopens_it(start: StartFn, ip_admin: str, tmp_path: Path) -> None:
    """`ip link del vcan0`, 2.5 s, `ip link add dev vcan0 type vcan; ip link set vcan0 up`: the node's socket died
    with the interface; the link reopens the new vcan0 with its back-off, the node sends on it without a restart
    and answers an Identify (cansend) there. candump's socket died too: a new one listens on the new vcan0."""
    dump, node = start(["100:7FF"])
    time.sleep(1.0)
    try:
        ip_link("del", IFACE)
        t_gone = time.time()
        time.sleep(GONE_S)
        ip_link("add", "dev", IFACE, "type", "vcan")
        ip_link("set", IFACE, "up")
    finally:
        restore_vcan0()
    t_back = time.time()
    try:
        dump.proc.wait(STOP_TIMEOUT_S)  # candump exits when its interface goes away (its socket is dead anyway)
    except subprocess.TimeoutExpired:
        dump.proc.kill()
        dump.proc.wait()
    dump.poll()
    old = dump.frames
    assert [f for f in old if f.t < t_gone], "no frames before the interface was deleted"
    node.assert_running()
    dump2 = Candump(tmp_path / "candump2.log", ["0E5:7FF", "100:7FF", f"{HEALTH_ID:03X}:7FF"])
    try:
        first = dump2.wait_for("IMU_Accel on the new vcan0", lambda f: f.can_id == 0x100, RESUME_TIMEOUT_S)
        cansend(request("Identify"))
        answer = dump2.wait_for("answer to Identify", lambda f: config_response(f) is not None, RESPONSE_TIMEOUT_S)
        time.sleep(AFTER_S + 0.3)
    finally:
        frames = stop_both(dump2, node)
    lines = outage_lines(node)
    print(f"vcan0 deleted for {GONE_S:g} s: first IMU_Accel on the new vcan0 {first.t - t_back:.2f} s after it was "
          f"added; Identify answered; the node's lines about it: {lines}; {node.final_status()}")
    ident = config_response(answer)
    assert ident is not None and ident["Command"] == COMMANDS["Identify"], ident
    assert ident["ErrorCode"] == ERROR_CODES["Ack"], ERROR_NAMES.get(ident["ErrorCode"])
    assert len(config_responses(frames)) == 1, config_responses(frames)
    # it goes on sending (how fast is the other tests' question: here the emulated CPU is shared with the test)
    after = [f for f in ids_at(frames, 0x100) if answer.t < f.t <= answer.t + AFTER_S]
    assert len(after) >= MIN_RESUMED_FRAMES, f"{len(after)} IMU_Accel in {AFTER_S} s after the Identify"
    assert any("reopened" in ln or "back after" in ln for ln in lines), lines
    assert 1 <= len(lines) <= MAX_OUTAGE_LINES, lines
    health = [s for t, s in decoded(frames, HEALTH_ID)]
    assert health and int(health[-1]["TxFailCount"]) > 0, health[-1:]


@pytest.mark.vcan
def test_a_second_node_on_the_same_base_exits_2_on_vcan0(start: StartFn, tmp_path: Path) -> None:
    """Two nodes at one base ID on a real SocketCAN bus: the second one's check at start sees the first (the sensor
    board, which sends no angles), prints one error line and exits 2; candump sees its one Identify request and the
    first node's answer, and no angle frame: it sent nothing else. (The first node's own probe at its start went
    unanswered: no answer but the one.)"""
    dump, first = start(["0E5:7FF", "100:7FF", "102:7FF"], ("--role", "sensor"))
    (tmp_path / "second").mkdir()
    second = NodeProcess(tmp_path / "second", ("--duration", "30"))
    try:
        rc = second.proc.wait(NODE_START_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        second.proc.kill()
        second.proc.wait()
        pytest.fail(f"the second node still runs after {NODE_START_TIMEOUT_S} s\n{second.output()}")
    time.sleep(0.3)
    frames = stop_both(dump, first)
    lines = second.stderr_path.read_text(errors="replace").strip().splitlines()
    print(lines[-1])
    assert rc == 2, second.output()
    assert "socketcan channel vcan0" in second.bus_line()
    assert [ln for ln in lines if "error" in ln] == [lines[-1]], second.output()
    assert lines[-1].startswith("vimu run: error: another node is on this bus at base 0x100"), lines[-1]
    # the first serves 0x0E5 (one node's per bus): another base ID would not do, another vcan or the estimator role
    assert lines[-1].endswith("run this one on a bus of its own (-c vcan1), as the estimator on that node's readings "
                              "(--role estimator --set can-id=0x200), or --allow-duplicate"), lines[-1]
    assert not ids_at(frames, 0x102), "the second node sent angles"
    t_up = ids_at(frames, 0x100)[0].t  # the first node runs: before, candump logged its own probe's request
    requests = [f for f in ids_at(frames, CONFIG_ID) if config_response(f) is None and f.t > t_up]
    assert len(requests) == 1 and requests[0].data[0] == COMMANDS["Identify"], requests
    answers = config_responses(frames)
    assert [v["Command"] for _, v in answers] == [COMMANDS["Identify"]] and answers[0][0].t > requests[0].t


def kernel_filters(iface: str = IFACE) -> tuple[dict[str, dict[int, int]], set[str]]:
    """The kernel's CAN receive lists: per socket (the list's userdata column) its filtered IDs and their match
    counts (rx_fil and rx_sff), and the sockets that receive every frame (rx_all)."""
    filtered: dict[str, dict[int, int]] = {}
    unfiltered: set[str] = set()
    for name in ("rcvlist_fil", "rcvlist_sff", "rcvlist_all"):
        for line in Path("/proc/net/can", name).read_text().splitlines():
            cols = line.split()
            if len(cols) != 7 or cols[0] != iface or cols[-1] != "raw":
                continue
            can_id, mask, userdata, matches = int(cols[1], 16), int(cols[2], 16), cols[4], int(cols[5])
            if name == "rcvlist_all" or mask & 0x7FF == 0:
                unfiltered.add(userdata)
            else:
                filtered.setdefault(userdata, {})[can_id] = matches
    return filtered, unfiltered


@pytest.mark.vcan
def test_the_nodes_acceptance_filter_is_in_the_kernel_and_a_foreign_flood_never_reaches_it(start: StartFn) -> None:
    """On SocketCAN the node's acceptance filter is python-can's can_filters, which the kernel applies: its socket is
    in the kernel's filtered receive lists for exactly the IDs the node accepts (0x0E5, the wheel speed, SIM_Pins,
    SIM_Fault, the PIL inputs) and in no list that takes every frame. cangen then floods a foreign ID: not one of
    those frames is delivered to the node (its filters' match counts do not move), so foreign frames cost it
    nothing. Counts only, no timing: it holds however fast the emulated CPU runs the node."""
    if shutil.which("cangen") is None:
        (pytest.fail if os.environ.get("VIMU_VCAN_REQUIRED") == "1" else pytest.skip)("no cangen (can-utils)")
    dump, node = start(["100:7FF"])
    accepted = {CONFIG_ID, FRAMES.frame_id("ECU_WheelSpeed"), FRAMES.frame_id("SIM_Pins"),
                FRAMES.frame_id("SIM_Fault")} | {FRAMES.frame_id(n) for n in
                                                 ("PIL_Accel", "PIL_Gyro", "PIL_Mag", "PIL_Gps", "PIL_Step")}
    filtered, unfiltered = kernel_filters()
    mine = [ud for ud, ids in filtered.items() if CONFIG_ID in ids]
    assert len(mine) == 1, (filtered, unfiltered)
    sock = mine[0]
    assert set(filtered[sock]) == accepted, sorted(hex(i) for i in filtered[sock])
    assert sock not in unfiltered
    before = sum(filtered[sock].values())
    flood = subprocess.run(["cangen", IFACE, "-I", "300", "-L", "8", "-D", "i", "-g", "0", "-n", "20000"],
                           capture_output=True, text=True, timeout=120)
    assert flood.returncode == 0, flood.stderr
    after, unfiltered_after = kernel_filters()
    node.assert_running()
    print(f"kernel filter of the node: {len(accepted)} IDs; 20,000 frames on 0x300 delivered to it: "
          f"{sum(after[sock].values()) - before}")
    assert sum(after[sock].values()) == before and sock not in unfiltered_after
    stop_both(dump, node)
