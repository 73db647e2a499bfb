"""Is another node already on this bus? The check ``vimu run`` makes before its node sends anything.

Two nodes with the same base ID send the same frames (an ECU cannot tell whose angles it reads), and two nodes that
both serve 0x0E5 both answer every request (a client takes whichever answer comes first). Before the loop starts,
:func:`probe` listens for a short window (:data:`LISTEN_S`: a node's status frames come at 10 Hz, its data frames at
100 Hz, so several of either) for frames on this node's output IDs, and sends one ``Identify`` request on 0x0E5
(``Response=0``, encoded through the DBC) to see whether any node answers (``Response=1``). What it saw comes back
as :class:`Clash` records (the ID, how many frames, the other node's Identify answer). The probe's own request is
not taken for anyone else's (udp_multicast hands a sender its own frames back, unmarked).

Frames the node itself would have to act on that arrive meanwhile (a request on 0x0E5, the pin frame) are kept in
:attr:`Probe.held` for the node to handle once it runs: every request still gets its answer. The others (the sensor
board's frames, wheel speeds, PIL inputs) are stale by then and dropped, as a board that is still booting misses
them.

Nodes started together (a fleet: their windows overlap) settle it by the order of their Identify requests on the
bus: the first to probe serves 0x0E5. Another node's probe is no running node (its request is held, not counted);
a node whose probe sees a request that was sent before its own (a node that started first, or a client) listens
on until that one's window has ended and :data:`GRACE_S` more, so that the answer of the node that started first
always lands in the window of every node that started after it. A node started with ``--allow-duplicate`` that
finds another node answering 0x0E5 starts without serving 0x0E5 (:func:`at_start`): 0x0E5 stays one node's per
bus, and a fleet started together with ``--allow-duplicate`` (each node on a base ID of its own) comes up with the
first of them serving 0x0E5.

What it cannot see: a node in pil-lockstep that does not serve 0x0E5 (it sends only when stepped).
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import can
from cantools.database.errors import DecodeError

from vimu import dbc

from vimu.firmware_sim.clock import Clock
from vimu.firmware_sim.frames import CONFIG_ID, DBC_BASE_ID, OUTPUT_NAMES, RESERVED_TOP_ID, Frames, decode_raw
from vimu.firmware_sim.protocol import COMMANDS, MESSAGE, filler_values

#: how long the probe listens (s, real time)
LISTEN_S = 0.4
#: after an earlier node's window, how long a probe listens on for that node's answer (s): the time it takes a
#: node from the end of its window to its first cycle's answers, with room for a loaded host
GRACE_S = 0.15
#: at most this many frames are read in one window (a flooded bus ends the window early, never the loop)
MAX_FRAMES = 50_000
#: what the bus queued before the probe is read for at most this long (s) before its request is sent
DRAIN_MAX_S = 0.05
SEND_TIMEOUT_S = 0.05
PIN_NAME = "SIM_Pins"
#: python-can's ``virtual`` bus lives in one process: in ``vimu run``'s own process nobody else is on it, and the
#: in-process users (the pytest plugin, the benches, the tests) build their nodes without ``vimu run``
NOT_PROBED = ("virtual",)
#: the python-can buses that always hand a sender its own frames back
HANDS_BACK = ("UdpMulticastBus",)
IDENTIFY_FIELDS = ("ProtocolVersion", "FwMajor", "FwMinor", "FwPatch", "HwRevision")


def hw_name(revision: int) -> str:
    """The HwRevision's name in the DBC's value table (the processor), else the number."""
    signal = dbc.load().get_message_by_name(MESSAGE).get_signal_by_name("HwRevision")
    choices: dict[Any, Any] = signal.choices or {}
    return str(choices.get(revision, revision))


@dataclass(frozen=True)
class Clash:
    """Another node's traces: ``count`` frames on ``frame_id`` (``name``), one of this node's output IDs, or answers
    on 0x0E5 (``name`` IMU_Config); ``identify``: the other node's Identify answer when one came."""

    frame_id: int
    name: str
    count: int
    identify: dict[str, int] | None = None

    def describe(self) -> str:
        if self.frame_id != CONFIG_ID:
            return f"{self.name} 0x{self.frame_id:03X} seen {self.count} time{'s' if self.count != 1 else ''}"
        if self.identify is None:
            return f"{self.count} answer{'s' if self.count != 1 else ''} on 0x{CONFIG_ID:03X}"
        i = self.identify
        return f"Identify answered: firmware {i['FwMajor']}.{i['FwMinor']}.{i['FwPatch']} on {hw_name(i['HwRevision'])}"


@dataclass
class Probe:
    """What one probe saw: the clashes (none: alone on the bus, as far as a window can tell), the window, whether
    the Identify request went out, and the frames held for the node."""

    base_id: int
    output_ids: list[int]
    listened_s: float
    identify_sent: bool
    clashes: list[Clash] = field(default_factory=list)
    held: list[can.Message] = field(default_factory=list)
    send_error: str | None = None
    #: Identify requests of others seen in the window (nodes starting as this one does, or clients)
    requests: int = 0

    @property
    def same_base(self) -> list[Clash]:
        return [c for c in self.clashes if c.frame_id != CONFIG_ID]

    @property
    def config_answers(self) -> Clash | None:
        return next((c for c in self.clashes if c.frame_id == CONFIG_ID), None)

    def summary(self) -> str:
        """One line: what showed another node (or that nothing did), e.g. ``IMU_Status 0x103 seen 4 times, 7 more
        of this node's IDs (330 frames); Identify answered: firmware 0.1.0 on host; in 0.4 s``."""
        span = f"0x{min(self.output_ids):03X}-0x{max(self.output_ids):03X}"
        window = f"in {self.listened_s:.1f} s"
        if not self.clashes:
            what = f"nothing on {span}"
            what += f", no answer to Identify on 0x{CONFIG_ID:03X}" if self.identify_sent else ""
            return f"{what} {window}"
        parts = []
        same = self.same_base
        if same:  # its status frame names it best (10 Hz, whatever its filter), else the most seen
            first = next((c for c in same if c.name == "IMU_Status"), max(same, key=lambda c: c.count))
            text = first.describe()
            rest = [c for c in same if c is not first]
            if rest:
                text += (f", {len(rest)} more of this node's IDs ({sum(c.count for c in rest)} frame"
                         f"{'s' if sum(c.count for c in rest) != 1 else ''})")
            parts.append(text)
        answers = self.config_answers
        if answers is not None:
            parts.append(answers.describe())
        return "; ".join(parts + [window])

    def headline(self) -> str:
        """Who is there: another node at this base, one answering 0x0E5, or both."""
        same = bool(self.same_base)
        answers = self.config_answers is not None
        if same and answers:
            return f"another node is on this bus at base 0x{self.base_id:03X}, answering 0x{CONFIG_ID:03X}"
        if same:
            return f"another node is on this bus at base 0x{self.base_id:03X}"
        return f"another node on this bus answers 0x{CONFIG_ID:03X}"


def identify_request(frames: Frames) -> can.Message:
    """The Identify request (``Response=0``), through the DBC as any client sends it."""
    code = COMMANDS["Identify"]
    return frames.encode(MESSAGE, {"Command": code, "Response": 0, "Write": 0, "ErrorCode": 0,
                                   **filler_values(code)}, scaling=False)


def _identify_answer(frames: Frames, data: bytes) -> dict[str, int] | None:
    if len(data) != 8:
        return None
    try:
        v: dict[str, Any] = decode_raw(frames.message(MESSAGE), data)
    except (DecodeError, ValueError, KeyError):
        return None
    if int(v["Command"]) != COMMANDS["Identify"] or int(v["ErrorCode"]) != 0:
        return None
    return {k: int(v[k]) for k in IDENTIFY_FIELDS}


def _is_request(data: bytes) -> bool:
    """An Identify request (Response=0) as every prober and client sends it."""
    return len(data) >= 2 and data[0] == COMMANDS["Identify"] and not data[1] & 0x01


def _window_of(msg: can.Message, listen_s: float) -> float:
    """How long from now (s) the window of the node whose request ``msg`` is lasts, with :data:`GRACE_S`: from
    the frame's receive time (python-can's timestamp, the host's wall clock; now when it has none)."""
    now = time.time()
    sent = float(msg.timestamp) if msg.timestamp and abs(now - float(msg.timestamp)) < 10 * listen_s else now
    return max(0.0, sent + listen_s + GRACE_S - now)


def probe(bus: can.BusABC, frames: Frames, listen_s: float = LISTEN_S, identify: bool = True) -> Probe:
    """Listen ``listen_s`` seconds on ``bus`` for frames on ``frames``' output IDs (its base ID's) and, with
    ``identify``, send one Identify request and watch for answers on 0x0E5. Sends nothing else. What the bus
    queued before is read first: an Identify request among it came before this one's, from a node that started
    first (or a client), and the window lasts until that node's has ended (:func:`_window_of`). The bus's receive
    filters are the same afterwards as before."""
    ids = frames.output_ids()
    own = set(ids)
    pin_id = frames.frame_id(PIN_NAME)
    watch = own | {pin_id} | ({CONFIG_ID} if identify else set())  # 0x0E5 is not the estimator's
    previous = bus.filters
    try:
        bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(watch)])
    except (can.CanError, NotImplementedError, OSError):
        bus.set_filters(None)  # this loop filters by itself
    counts: dict[int, int] = {}
    answers = 0
    answer: dict[str, int] | None = None
    held: list[can.Message] = []
    request = identify_request(frames)
    # our request handed back (udp_multicast always does, a virtual bus with receive_own_messages): the first request
    # like ours is ours. Not is_rx: python-can's SocketCAN says False for every frame from this host, vcan0's all
    under = getattr(bus, "bus", None) or bus  # vimu run's Link: the python-can bus under it
    hands_back = type(under).__name__ in HANDS_BACK or bool(getattr(under, "receive_own_messages", False))
    echo = bytes(request.data) if identify and hands_back else None
    send_error = None
    requests = 0
    t0 = time.monotonic()
    end = t0 + listen_s
    sent = not identify  # the request is sent once what the bus queued before it was read
    drained_by = t0 + min(DRAIN_MAX_S, listen_s / 4)  # on a flooded bus the queue is never empty: send by then
    try:
        for _ in range(MAX_FRAMES):
            left = end - time.monotonic()
            if left <= 0:
                break
            if not sent and time.monotonic() >= drained_by:
                msg = None
            else:
                try:
                    msg = bus.recv(left if sent else 0.0)
                except (can.CanError, OSError, ValueError):  # a malformed packet: not a node, not a reason to stop
                    continue
            if msg is None and not sent:
                sent = True
                try:
                    bus.send(request, timeout=SEND_TIMEOUT_S)
                except (can.CanError, OSError) as exc:
                    send_error, echo = str(exc), None
                continue
            if msg is None or msg.is_extended_id or msg.is_error_frame:
                continue
            fid = msg.arbitration_id
            data = bytes(msg.data)
            if fid in own:
                if not msg.is_remote_frame:  # a remote frame asks for the frame; it is no node sending it
                    counts[fid] = counts.get(fid, 0) + 1
            elif fid == CONFIG_ID and identify:
                if len(data) >= 2 and data[1] & 0x01:  # Response=1: a node answered (ours or anyone's request)
                    answers += 1
                    answer = answer or _identify_answer(frames, data)
                elif sent and echo is not None and data == echo and not msg.is_remote_frame:
                    echo = None  # our own request, handed back (udp_multicast); a second one is someone else's
                else:
                    held.append(msg)
                    if _is_request(data) and not msg.is_remote_frame:
                        requests += 1
                        if not sent:  # sent before ours: that node's answer comes after its window, wait for it
                            end = max(end, time.monotonic() + _window_of(msg, listen_s))
            elif fid == pin_id:
                held.append(msg)
    finally:
        listened = time.monotonic() - t0
        try:
            bus.set_filters(previous)
        except (can.CanError, NotImplementedError, OSError):
            bus.set_filters(None)
    names = {frames.frame_id(n): n for n in OUTPUT_NAMES}
    clashes = [Clash(fid, names[fid], n) for fid, n in sorted(counts.items())]
    if answers:
        clashes.append(Clash(CONFIG_ID, MESSAGE, answers, answer))
    return Probe(frames.base_id, ids, listened, identify and sent and send_error is None, clashes, held, send_error,
                 requests)


class Starting(Protocol):
    """What the start-up check needs of the node (vimu.firmware_sim.node.Node)."""

    frames: Frames
    role: str
    clock: Clock
    t0_ns: int

    def inject(self, msg: can.Message) -> None: ...

    def stop_serving_config(self) -> None: ...


def suggest_base(base_id: int) -> int:
    """A base ID 0x100 away for the hint (below when above would run into 0x7F0)."""
    return base_id + 0x100 if base_id + 0x100 + len(OUTPUT_NAMES) - 1 < RESERVED_TOP_ID else base_id - 0x100


#: a channel of another bus, per interface, for the hint (the first that is not the bus of the moment)
OTHER_CHANNELS = {"udp_multicast": ("239.74.163.9", "239.74.163.10"), "socketcan": ("vcan1", "vcan2")}


def other_bus(interface: str, channel: object) -> str:
    """``-c CHANNEL`` of another bus on this interface, for the hint (udp_multicast: another group; SocketCAN:
    another interface, which ``ip link add`` creates)."""
    choices = OTHER_CHANNELS.get(interface, ("<another channel>",))
    return "-c " + next((c for c in choices if c != str(channel)), choices[-1])


def hint(result: Probe, interface: str, channel: object = None) -> str:
    """What starts this node beside the one ``result`` found, as options of this ``vimu run``: another base ID
    only when nobody else serves 0x0E5 (one node's per bus), else a bus of its own, the estimator of the two-board
    setup (it does not serve 0x0E5; on the readings of the node at ``--sensor-base-id``), or ``--allow-duplicate``."""
    base = result.base_id
    if result.config_answers is None:  # the other one does not serve 0x0E5 (an estimator), or this one does not
        return f"give this one its own: --set can-id=0x{suggest_base(base):03X}, or --allow-duplicate"
    if result.same_base:
        sensor = "" if base == DBC_BASE_ID else f" --sensor-base-id 0x{base:03X}"
        estimator = (f"as the estimator on that node's readings (--role estimator{sensor} --set "
                     f"can-id=0x{suggest_base(base):03X})")
        why = f"0x{CONFIG_ID:03X} is one node's per bus, so another base ID is not enough"
    else:
        estimator = ("as the estimator (--role estimator --sensor-base-id <that node's base>, which does not serve "
                     f"0x{CONFIG_ID:03X})")
        why = f"0x{CONFIG_ID:03X} is one node's per bus"
    return (f"{why}: run this one on a bus of its own ({other_bus(interface, channel)}), {estimator}, or "
            f"--allow-duplicate")


def _fleet_hint(result: Probe) -> str:
    """For a node refused because of 0x0E5 while other nodes were starting with it (their Identify requests came in
    its window): how to start such a fleet on one bus."""
    if not result.requests or result.config_answers is None or result.same_base:
        return ""
    return (f" (nodes started together: the first to probe serves 0x{CONFIG_ID:03X}; for a fleet on one bus give "
            f"each node a base ID of its own and --allow-duplicate: all start, the first serving 0x{CONFIG_ID:03X})")


def at_start(prog: str, bus: can.BusABC, node: Starting, interface: str, allow_duplicate: bool = False,
             listen_s: float = LISTEN_S) -> bool:
    """``vimu run``'s check, once the node is built and before its loop: probe (the estimator, which does not
    serve 0x0E5, only for its output IDs), say what it found on stderr, hand the held requests to the node, and
    start its time after the window. False: another node is there and ``allow_duplicate`` is off (one error line
    printed, nothing sent but the probe: exit 2)."""
    if interface in NOT_PROBED:
        return True
    result = probe(bus, node.frames, listen_s, identify=node.role != "estimator")
    if not result.clashes:
        note = "" if result.send_error is None else f" (the Identify request was not sent: {result.send_error})"
        print(f"{prog}: no other node seen on this bus: {result.summary()}{note}", file=sys.stderr, flush=True)
    else:
        found = f"{result.headline()} ({result.summary()})"
        if not allow_duplicate:
            channel = getattr(getattr(bus, "choice", None), "channel", None)  # vimu run's Link knows its channel
            print(f"{prog}: error: {found}; {hint(result, interface, channel)}{_fleet_hint(result)}", file=sys.stderr,
                  flush=True)
            return False
        serving = result.config_answers is None
        if not serving:  # 0x0E5 is one node's per bus: the other node's
            node.stop_serving_config()
        print(f"{prog}: warning: {found}; starting anyway (--allow-duplicate)"
              + ("" if serving else f", without serving 0x{CONFIG_ID:03X}"), file=sys.stderr, flush=True)
        if not serving:
            result.held = [m for m in result.held if m.arbitration_id != CONFIG_ID]
    for msg in result.held:
        node.inject(msg)
    node.t0_ns = node.clock.now_ns()  # the run starts now: a telemetry file from its first row
    return True
