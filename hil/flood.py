"""A flooded bus (issue 12, section 2): the traffic, paced and bounded, and the count of the node's answers to it.

The flood is what a busy ECU network throws at the node: ``foreign_rate`` frames/s of foreign IDs (random standard
IDs the node neither hears nor sends, so that its acceptance filter drops them) and ``config_rate`` frames/s on
0x0E5, a mix of

* parameter reads (``Get``, no unlock needed): answered with an ACK;
* unknown command bytes: answered ``Invalid`` / UnknownCommand;
* wrong DLC (0-7 bytes): answered WrongDlc;
* a known command with a non-zero ErrorCode byte: answered BadRequest, never executed;
* another node's answers (the Response bit set): accepted by the RX FIFO, not answered.

Never a wrong ``Unlock`` key (three in a row trip the brute-force lockout, protocol.MAX_ATTEMPTS, and the Busy
answers would then be the lockout's, not the flood's), never a ``Reset`` that runs, never a write: the flood must
not change what it measures. No frame of it uses :data:`LEGIT_COMMAND`, the legitimate client's Get, so that the
client's answers are told apart from the flood's by their command alone.

Every ``burst_every_s`` the flood adds a burst of ``burst`` wheel-speed frames (an accepted ID) back to back: more
than the RX FIFO holds (node.RX_FIFO_DEPTH) between two services of the CAN task, so that the overflow is counted;
0x0E5 requests pause for :data:`BURST_QUIET_S` after a burst, so that none of them is lost with it.

The flood runs on python-can's in-process ``virtual`` bus or on SocketCAN vcan0 in the VM, never on udp_multicast
(IP traffic); every loop here is bounded in count and in time.
"""
from __future__ import annotations

import random
import threading
import time
from dataclasses import dataclass, field
from collections.abc import Callable

import can

from vimu.firmware_sim import params
from vimu.firmware_sim.frames import CONFIG_ID, Frames
from vimu.firmware_sim.errors import NackError, ResponseTimeoutError
from vimu.firmware_sim.protocol import COMMANDS, filler_values
from vimu.hil.client import ConfigClient

#: the legitimate client's request: a Get of the output rate (no flood frame uses this command)
LEGIT_PARAM = "rate"
LEGIT_COMMAND = COMMANDS[params.get(LEGIT_PARAM).signal]
#: after a burst, no 0x0E5 request for this long (the node services its FIFO meanwhile)
BURST_QUIET_S = 0.05
#: the pacing grid: the frames of each tick go out together
TICK_S = 0.001
#: the node's output block above any base ID it may be given (0x100..0x10F), the estimator's at 0x200
_OUTPUT_BLOCKS = (range(0x100, 0x110), range(0x200, 0x210))


def foreign_ids(frames: Frames | None = None) -> list[int]:
    """Standard IDs no frame of the DBC uses, outside the node's output blocks: the node neither hears nor sends
    them."""
    f = frames if frames is not None else Frames()
    used = {m.frame_id for m in f.db.messages} | {CONFIG_ID}
    for block in _OUTPUT_BLOCKS:
        used |= set(block)
    return [i for i in range(0x7FF + 1) if i not in used]


@dataclass(frozen=True)
class FloodFrame:
    """One 0x0E5 frame of the flood, whether the node answers it, and its kind (get, unknown, dlc, bad,
    response)."""

    msg: can.Message
    #: the node answers it (exactly once)
    answered: bool
    kind: str


def config_mix(seed: int = 0, n: int = 1000, frames: Frames | None = None) -> list[FloodFrame]:
    """``n`` 0x0E5 frames of the mix in the module docstring (about 50 % Gets, 15 % unknown commands, 15 % wrong
    DLC, 10 % BadRequest, 10 % others' answers), in a seeded random order."""
    f = frames if frames is not None else Frames()
    rng = random.Random(seed)
    msg = f.message("IMU_Config")
    gets = [COMMANDS[p.signal] for p in params.PARAMS if COMMANDS[p.signal] != LEGIT_COMMAND]
    unknown = sorted(set(range(256)) - set(COMMANDS.values()) - {LEGIT_COMMAND}) + [COMMANDS["Invalid"]]
    known = sorted(set(COMMANDS.values()) - {LEGIT_COMMAND, COMMANDS["Invalid"]})

    def encoded(code: int, response: int = 0, error: int = 0) -> bytes:
        payload = {"Command": code, "Response": response, "Write": 0, "ErrorCode": error, **filler_values(code)}
        return bytes(msg.encode(payload, scaling=False, strict=False))

    def frame(data: bytes, dlc: int | None = None) -> can.Message:
        return can.Message(arbitration_id=CONFIG_ID, data=data if dlc is None else data[:dlc], is_extended_id=False)

    out: list[FloodFrame] = []
    for _ in range(n):
        r = rng.random()
        if r < 0.50:
            out.append(FloodFrame(frame(encoded(rng.choice(gets))), True, "get"))
        elif r < 0.65:
            data = bytes([rng.choice(unknown), rng.randrange(256) & 0xFE]) + rng.randbytes(6)
            out.append(FloodFrame(frame(data), True, "unknown"))
        elif r < 0.80:
            data = bytes([rng.choice(unknown + known), rng.randrange(256) & 0xFE]) + rng.randbytes(6)
            out.append(FloodFrame(frame(data, rng.randrange(8)), True, "dlc"))
        elif r < 0.90:
            out.append(FloodFrame(frame(encoded(rng.choice(known), error=rng.randrange(1, 256))), True, "bad"))
        else:
            out.append(FloodFrame(frame(encoded(rng.choice(gets), response=1)), False, "response"))
    return out


def foreign_frames(seed: int = 0, n: int = 4000, frames: Frames | None = None) -> list[can.Message]:
    rng = random.Random(seed + 1)
    ids = foreign_ids(frames)
    return [can.Message(arbitration_id=rng.choice(ids), data=rng.randbytes(rng.randrange(9)), is_extended_id=False)
            for _ in range(n)]


def is_flood_answer(msg: can.Message) -> bool:
    """A node's answer on 0x0E5 to anything but the legitimate client's request."""
    data = bytes(msg.data)
    return (msg.arbitration_id == CONFIG_ID and not msg.is_extended_id and len(data) == 8 and bool(data[1] & 1)
            and data[0] != LEGIT_COMMAND)


@dataclass
class FloodCounts:
    """What a flood sent and received: frames per kind, bursts, the node's answers, the sends refused."""

    foreign: int = 0
    config: int = 0
    #: the 0x0E5 frames sent that the node answers
    expected: int = 0
    bursts: int = 0
    burst_frames: int = 0
    answers: int = 0
    #: sends that raised (a full queue): not counted as sent
    send_errors: int = 0
    seconds: float = 0.0
    #: the IMU_Health frames' data the flooder received last (None: it listens to 0x0E5 only)
    last_health: bytes | None = None
    kinds: dict[str, int] = field(default_factory=dict)


def run_flood(send: Callable[[can.Message], None], receive: Callable[[], can.Message | None], seconds: float,
              foreign_rate: float = 8000.0, config_rate: float = 1000.0, burst: int = 150,
              burst_every_s: float = 5.0, seed: int = 0, max_frames: int | None = None,
              should_stop: Callable[[], bool] | None = None, health_id: int | None = None,
              guard: threading.Lock | None = None) -> FloodCounts:
    """Send the flood for ``seconds`` (at most ``max_frames`` frames, default the nominal count x 1.5), paced on a
    1 ms grid; ``receive()`` (non-blocking, None when nothing is there) is drained every tick, counting the node's
    answers to the flood's requests (and keeping the last IMU_Health when ``health_id`` is given). A tick that came
    late sends its own frames only: no catch-up burst. ``guard`` is held from a burst to the end of its quiet time:
    a legitimate client holding it while it sends keeps its request out of the burst's overflow."""
    mix = config_mix(seed)
    foreign = foreign_frames(seed)
    wheel = Frames().encode("ECU_WheelSpeed", {"WheelSpeedFront": 36.0, "WheelSpeedRear": 36.0})
    c = FloodCounts()
    limit = max_frames if max_frames is not None else int(1.5 * seconds * (foreign_rate + config_rate)) + 10_000
    fi = ci = 0
    f_acc = c_acc = 0.0
    t0 = time.monotonic()
    end = t0 + seconds
    next_burst = t0 + burst_every_s if burst and burst_every_s > 0 else float("inf")
    quiet_until = 0.0
    tick = t0
    sent = 0
    held = False

    def drain() -> None:
        for _ in range(100_000):
            m = receive()
            if m is None:
                return
            if is_flood_answer(m):
                c.answers += 1
            elif health_id is not None and m.arbitration_id == health_id:
                c.last_health = bytes(m.data)

    def out(m: can.Message) -> bool:
        try:
            send(m)
        except can.CanError:
            c.send_errors += 1
            return False
        return True

    while sent < limit:
        now = time.monotonic()
        if now >= end or (should_stop is not None and should_stop()):
            break
        f_acc += foreign_rate * TICK_S
        c_acc += config_rate * TICK_S
        while f_acc >= 1.0 and sent < limit:
            f_acc -= 1.0
            if out(foreign[fi % len(foreign)]):
                c.foreign += 1
                sent += 1
            fi += 1
        while c_acc >= 1.0 and sent < limit:
            c_acc -= 1.0
            if now < quiet_until:
                continue
            ff = mix[ci % len(mix)]
            ci += 1
            if out(ff.msg):
                c.config += 1
                sent += 1
                c.expected += ff.answered
                c.kinds[ff.kind] = c.kinds.get(ff.kind, 0) + 1
        if held and now >= quiet_until:
            assert guard is not None
            guard.release()
            held = False
        if now >= next_burst:
            next_burst += burst_every_s
            if guard is not None and not held:
                guard.acquire()
                held = True
            c.bursts += 1
            for _ in range(burst):
                if out(wheel):
                    c.burst_frames += 1
                    sent += 1
            quiet_until = time.monotonic() + BURST_QUIET_S
        drain()
        tick += TICK_S
        delay = tick - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -0.05:  # far behind (the host stalled us): restart the grid, no catch-up
            tick = time.monotonic()
    c.seconds = time.monotonic() - t0
    if held:
        assert guard is not None
        guard.release()
    drain()
    return c


def collect_answers(receive: Callable[[], can.Message | None], counts: FloodCounts, seconds: float = 0.3) -> None:
    """After the flood: the answers still coming (the node serves its FIFO once a cycle), for ``seconds``."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for _ in range(100_000):
            m = receive()
            if m is None:
                break
            if is_flood_answer(m):
                counts.answers += 1
        time.sleep(0.01)


def percentile(values: list[float], q: float) -> float:
    """The ``q`` quantile (0..1) of ``values``, nearest rank (nan when empty)."""
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, max(0, int(round(q * (len(s) - 1)))))]


def timed_request(bus: can.BusABC, timeout: float,
                  on_other: Callable[[can.Message], None] | None = None) -> tuple[float | None, int]:
    """The legitimate client: one Get of :data:`LEGIT_PARAM` on 0x0E5 through :class:`vimu.hil.client.ConfigClient`.
    Returns (latency s from the send to the answer's arrival, or None on timeout; the raw value, -1 for a NACK).
    The frames read meanwhile that are not the answer go to ``on_other``."""
    client = ConfigClient(bus, timeout=timeout, on_other=on_other)
    try:
        value = client.get_raw(LEGIT_PARAM)
    except ResponseTimeoutError:
        return None, -1
    except NackError:
        return client.last_latency_s, -1
    return client.last_latency_s, int(value)
