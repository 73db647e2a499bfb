"""``--id-filter`` of replay, record and monitor (issue 20, 5): one parser, candump's forms, python-can's
``can_filters`` that pass exactly the IDs the filter names, and record/monitor keeping only those IDs."""
from __future__ import annotations

import io
import json
import threading
import time
import uuid
from pathlib import Path

import can
import can.interfaces.virtual as virtual
import pytest

from vimu.tools import cli, monitor
from vimu.tools.canutils import BadInput, bus_filter, parse_id_filter

#: standard IDs 0-0x7FF and extended IDs around the edges of the masks and ranges below
EXT_IDS = (0x100, 0x10F, 0x110, 0x1FF, 0x200, 0x12345100, 0x1234510F, 0x1FFFFFFF)
SENT = [(0x0FF, False), (0x100, False), (0x101, False), (0x102, False), (0x1F0, False), (0x405, False),
        (0x40F, False), (0x410, False), (0x7F0, False), (0x100, True), (0x12345100, True)]


def _channel() -> str:
    return f"vimu-idf-{uuid.uuid4().hex[:8]}"


def _passed_by_python_can(text: str) -> set[tuple[int, bool]]:
    """The (ID, extended) of every probe frame a python-can bus opened with the filter's can_filters receives."""
    ch = _channel()
    kwargs, _ = bus_filter(parse_id_filter(text))
    assert kwargs, "expressible as python-can filters"
    got: set[tuple[int, bool]] = set()
    with can.Bus(interface="virtual", channel=ch, **kwargs) as rx, can.Bus(interface="virtual", channel=ch) as tx:
        probes = [(i, False) for i in range(0x800)] + [(i, True) for i in EXT_IDS]
        for i, ext in probes:
            tx.send(can.Message(arbitration_id=i, is_extended_id=ext, data=b""))
            while (m := rx.recv(0)) is not None:
                got.add((m.arbitration_id, m.is_extended_id))
    return got


@pytest.mark.parametrize("text", ["100", "100-10F", "0x102-104,7F0", "1-6,100:7F0", "200:700",
                                  "12345100:1FFFFF00", "0-1FFFFFFF", "3-7FE"])
def test_can_filters_pass_exactly_what_the_filter_matches(text: str) -> None:
    f = parse_id_filter(text)
    want = {(i, False) for i in range(0x800) if f.matches(i)} | {(i, True) for i in EXT_IDS if f.matches(i)}
    assert _passed_by_python_can(text) == want
    assert want  # each filter passes something


def test_forms_of_candump() -> None:
    f = parse_id_filter("100:7F0")  # candump's can_id:mask: 0x100-0x10F, standard and extended alike
    assert [i for i in range(0x800) if f.matches(i)] == list(range(0x100, 0x110))
    assert f.matches(0x12345105)  # 29 bits compared: the mask leaves the high bits free, as candump's 123:7FF
    inv = parse_id_filter("400~7F0")  # candump's inverse
    assert not any(inv.matches(i) for i in range(0x400, 0x410)) and inv.matches(0x3FF) and inv.matches(0x410)
    assert inv.can_filters() is None and bus_filter(inv) == ({}, inv.matches)  # python-can has no "not"
    # a range is aligned blocks, one mask each: 100-10F is one filter, 1-6 four (1, 2-3, 4-5, 6)
    assert parse_id_filter("100-10F").can_filters() == [{"can_id": 0x100, "can_mask": 0x1FFFFFF0}]
    assert len(parse_id_filter("1-6").can_filters() or []) == 4
    # the caller's own ID (the monitor's 0x0E5) is added unless the filter passes it already
    kw, _ = bus_filter(parse_id_filter("100"), also=(0x0E5,))
    assert kw["can_filters"][-1] == {"can_id": 0x0E5, "can_mask": 0x1FFFFFFF, "extended": False}
    assert len(bus_filter(parse_id_filter("0-7FF"), also=(0x0E5,))[0]["can_filters"]) == 1


@pytest.mark.parametrize("text,says", [("", "empty entry"), ("100-", "not a hex ID"), ("10F-100", "reversed"),
                                       ("100:", "not a hex ID"), ("20000000", "0 to 1FFFFFFF"),
                                       ("1-2-3", "not an ID or a range"), ("100:7F0~1", "not a hex ID")])
def test_bad_filters_name_the_entry(text: str, says: str) -> None:
    with pytest.raises(BadInput, match=says):
        parse_id_filter(text)


@pytest.mark.parametrize("tool", ["record", "monitor"])
def test_bad_filter_is_one_line_and_exit_2(tool: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    extra = ["-o", str(tmp_path / "x.log")] if tool == "record" else []
    assert cli.main([tool, "-i", "virtual", "-c", _channel(), "--duration", "0.1", *extra,
                     "--id-filter", "100-"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad ID filter '100-'" in err[0] and "Traceback" not in err[0]


def _send_when_listening(ch: str, listeners: int) -> threading.Thread:
    """A thread that sends :data:`SENT` (each ID three times) once ``listeners`` buses besides its own are open."""
    def run() -> None:
        end = time.monotonic() + 10
        while len(virtual.channels.get(ch, ())) < listeners and time.monotonic() < end:
            time.sleep(0.005)
        with can.Bus(interface="virtual", channel=ch) as tx:
            for _ in range(3):
                for i, ext in SENT:
                    tx.send(can.Message(arbitration_id=i, is_extended_id=ext, data=b"\x01"))
                time.sleep(0.01)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


@pytest.fixture(params=["python", "leaky-kernel"])
def bus_filters(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Where the bus's can_filters act: in python-can's recv (the virtual bus), or "in the kernel" with frames of
    other IDs let through, as a SocketCAN socket python-can bound before it set its filters queues them (one 0x105
    frame in a ``--id-filter 100-102`` monitor's output on vcan0): the tool drops them itself."""
    if request.param == "leaky-kernel":
        recv_internal = virtual.VirtualBus._recv_internal

        def claims_filtered(self: virtual.VirtualBus, timeout: float | None) -> tuple[can.Message | None, bool]:
            return recv_internal(self, timeout)[0], self._filters is not None  # as SocketcanBus: "the kernel did"

        monkeypatch.setattr(virtual.VirtualBus, "_recv_internal", claims_filtered)
    return str(request.param)


@pytest.mark.slow
@pytest.mark.parametrize("text", ["100-101,7F0:7FF", "400~7F0"])
def test_record_writes_only_the_filtered_ids(tmp_path: Path, text: str, bus_filters: str) -> None:
    ch = _channel()
    path = tmp_path / "f.log"
    t = _send_when_listening(ch, 1)
    assert cli.main(["record", "-i", "virtual", "-c", ch, "-o", str(path), "--duration", "1",
                     "--id-filter", text]) == 0
    t.join(5)
    f = parse_id_filter(text)
    got = [(m.arbitration_id, m.is_extended_id) for m in can.LogReader(str(path))]
    assert sorted(set(got)) == sorted({k for k in SENT if f.matches(k[0])})
    assert len(got) == 3 * len({k for k in SENT if f.matches(k[0])})


@pytest.mark.slow
@pytest.mark.parametrize("text", ["100-101,7F0:7FF", "400~7F0"])
def test_monitor_lists_only_the_filtered_ids(text: str, bus_filters: str) -> None:
    ch = _channel()
    args = cli.build_parser().parse_args(["monitor", "-i", "virtual", "-c", ch, "--duration", "1", "--json",
                                          "--passive", "--id-filter", text])
    out = io.StringIO()
    t = _send_when_listening(ch, 1)
    assert monitor.main(args, out=out) == 0
    t.join(5)
    f = parse_id_filter(text)
    rows = json.loads(out.getvalue())
    assert sorted((r["id"], r["extended"]) for r in rows) == sorted({k for k in SENT if f.matches(k[0])})
    assert all(r["count"] == 3 for r in rows)
