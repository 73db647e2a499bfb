"""udp_multicast's receive filter in the kernel (``vimu.firmware_sim.udp_filter``): the datagrams of other IDs dropped
before python-can unpacks them (a node's own frames among them), everything else kept; the node's link and
``accept_only`` put it on the bus, the same way SocketCAN filters in its kernel."""
from __future__ import annotations

from collections.abc import Iterator

import can
import pytest

from vimu.firmware_sim.bus import BusChoice, choose, open_bus
from vimu.firmware_sim.frames import accept_only
from vimu.firmware_sim.link import Link
from vimu.firmware_sim.udp_filter import receive_only, standard_ids
from test_crossprocess import _group

pytestmark = pytest.mark.crossprocess


@pytest.fixture
def choice() -> BusChoice:
    return choose("udp_multicast", _group(), given_by="test: a group of its own")


@pytest.fixture
def pair(choice: BusChoice) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    a, b = open_bus(choice), open_bus(choice)
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


def _send(bus: can.BusABC, *ids: int, extended: bool = False) -> None:
    for i in ids:
        bus.send(can.Message(arbitration_id=i, data=b"\x01", is_extended_id=extended))


def _heard(bus: can.BusABC, timeout: float = 0.3) -> list[object]:
    """What ``bus`` receives until it is quiet: IDs, or the error of a datagram python-can cannot unpack."""
    out: list[object] = []
    while True:
        try:
            msg = bus.recv(timeout)
        except can.CanOperationError:
            out.append("unpack error")
            continue
        if msg is None:
            return out
        out.append(msg.arbitration_id)


def test_only_the_ids_given_in_every_encoding_of_an_id_and_none_removes_it(pair: tuple[can.BusABC, can.BusABC]
                                                                             ) -> None:
    a, b = pair
    assert receive_only(b, [0x12, 0x90, 0x0E5, 0x7F1])
    sent = [0x12, 0x13, 0x90, 0x91, 0x0E5, 0x100, 0x7F1, 0x7F2]  # fixint, uint8 and uint16 in python-can's packing
    _send(a, *sent)
    assert _heard(b) == [0x12, 0x90, 0x0E5, 0x7F1]
    assert _heard(a) == sent  # no filter on a: the multicast loop hands a its own frames back
    assert receive_only(b, None) is False
    _send(a, 0x13, 0x100)
    assert _heard(b) == [0x13, 0x100]
    assert receive_only(b, [0x100, 0x800]) is False  # beyond the standard IDs: no filter, python-can's as before
    _send(a, 0x13)
    assert _heard(b) == [0x13]


def test_what_is_not_python_cans_packing_of_a_standard_id_is_kept(pair: tuple[can.BusABC, can.BusABC]) -> None:
    """A superset, never fewer frames: a 29-bit ID and a datagram of another layout pass (python-can decides)."""
    a, b = pair
    assert receive_only(b, [0x7F1])
    _send(a, 0x1234567, extended=True)
    sock = a._multicast._socket  # type: ignore[attr-defined]
    sock.sendto(b"not a CAN frame", a._multicast._send_destination)  # type: ignore[attr-defined]
    assert _heard(b) == [0x1234567, "unpack error"]


def test_a_nodes_link_drops_its_own_frames_in_the_kernel(choice: BusChoice, pair: tuple[can.BusABC, can.BusABC]
                                                         ) -> None:
    """The node's link on udp_multicast: its receive filters in the kernel (python-can then filters nothing), so
    the node's own frames, handed back by the multicast loop, are never unpacked; a reopened bus gets them again."""
    a, other = pair
    link = Link(choice, bus=a)
    accept_only(link, [0x0E5, 0x7F1])
    assert link._is_filtered  # type: ignore[attr-defined]
    _send(link, 0x100, 0x101)  # the node's frames: the multicast loop hands them back to it
    _send(other, 0x0E5, 0x200, 0x7F1)
    assert _heard(link) == [0x0E5, 0x7F1]
    assert _heard(other) == [0x100, 0x101, 0x0E5, 0x200, 0x7F1]  # the link's and its own
    link.reopen()
    _send(link, 0x100)
    _send(other, 0x7F1)
    assert _heard(link) == [0x7F1]
    link.shutdown()


def test_python_can_filters_of_one_standard_id_each_go_to_the_kernel_others_stay() -> None:
    std = [{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}, {"can_id": 0x0E5, "can_mask": 0x7FF}]
    assert standard_ids(std) == [0x100, 0x0E5]
    assert standard_ids(std + [{"can_id": 0x100, "can_mask": 0x700}]) is None
    assert standard_ids([{"can_id": 0x100, "can_mask": 0x7FF, "extended": True}]) is None
    assert standard_ids(None) is None and standard_ids([]) is None


def test_another_bus_gets_no_kernel_filter() -> None:
    with can.Bus(interface="virtual", channel="udp-filter-none") as bus:
        assert receive_only(bus, [0x100]) is False
