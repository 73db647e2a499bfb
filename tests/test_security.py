"""Configuration security on 0x0E5 (issue 12, section 5): the brute-force delay of UDS security access after wrong
unlock keys, and a configurable, storable key."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from vimu.firmware_sim.config import FACTORY_KEY, Config
from vimu.firmware_sim.protocol import LOCKOUT_MAX_S, LOCKOUT_S, MAX_ATTEMPTS, UNLOCK_KEY
from vimu.firmware_sim.store import NvStore
from nodeutil import Harness
from vimu.tools import cli

WRONG = 0x12345678


def _wait(h: Harness, seconds: float) -> None:
    h.cycles(int(round(seconds * 100)))


@pytest.mark.slow
def test_three_wrong_keys_lock_unlock_out_for_10_s_doubling_to_a_limit() -> None:
    """Three wrong keys: every Unlock is Busy for 10 s, the right key too, the answer carrying the seconds left;
    after it the right key unlocks. Each further lockout doubles the delay, up to 320 s; the right key resets it."""
    h = Harness()
    for _ in range(MAX_ATTEMPTS):
        assert h.request("Unlock", UnlockKey=WRONG)["error"] == "BadKey"
    busy = h.request("Unlock", UnlockKey=UNLOCK_KEY)
    assert busy["error"] == "Busy" and busy["UnlockKey"] == 10
    assert h.request("Save")["error"] == "Locked"
    _wait(h, 5.0)
    assert h.request("Unlock", UnlockKey=UNLOCK_KEY)["UnlockKey"] == 5
    _wait(h, 5.0)
    assert h.request("Unlock", UnlockKey=UNLOCK_KEY)["error"] == "Ack"
    # without a right key between them the lockouts double: 10, 20, 40, ... 320, 320
    h.node.server.lock()
    delays = []
    for _ in range(8):
        for _ in range(MAX_ATTEMPTS):
            assert h.request("Unlock", UnlockKey=WRONG)["error"] == "BadKey"
        left = h.request("Unlock", UnlockKey=WRONG)
        assert left["error"] == "Busy"
        delays.append(int(left["UnlockKey"]))
        _wait(h, left["UnlockKey"] + 0.1)
    assert delays == [min(int(LOCKOUT_S) * 2 ** k, int(LOCKOUT_MAX_S)) for k in range(8)]
    assert h.request("Unlock", UnlockKey=UNLOCK_KEY)["error"] == "Ack"
    for _ in range(MAX_ATTEMPTS):
        h.request("Unlock", UnlockKey=WRONG)
    assert h.request("Unlock", UnlockKey=UNLOCK_KEY)["UnlockKey"] == 10  # back to the first delay


def test_the_lockout_survives_a_reset_and_two_wrong_keys_do_not_lock() -> None:
    h = Harness()
    for _ in range(MAX_ATTEMPTS - 1):
        h.request("Unlock", UnlockKey=WRONG)
    assert h.request("Unlock", UnlockKey=UNLOCK_KEY)["error"] == "Ack"  # two wrong keys are no lockout
    for _ in range(MAX_ATTEMPTS):
        h.request("Unlock", UnlockKey=WRONG)
    assert h.request("Reset")["error"] == "Ack"
    h.cycles(2)  # the reboot
    assert h.request("Unlock", UnlockKey=UNLOCK_KEY)["error"] == "Busy"


def test_set_key_needs_an_unlock_is_kept_by_save_and_defaults_and_not_in_the_crc(tmp_path: Path) -> None:
    store = NvStore(tmp_path / "eeprom.json")
    h = Harness(store=store)
    new = 0x0BADCAFE
    assert h.request("SetKey", write=True, NewKey=new)["error"] == "Locked"
    h.unlock()
    assert h.request("SetKey", write=True, NewKey=0)["error"] == "OutOfRange"
    assert h.request("SetKey", write=True, NewKey=0xFFFFFFFF)["error"] == "OutOfRange"
    crc = h.node.config.crc16()
    ack = h.request("SetKey", write=True, NewKey=new)
    assert ack["error"] == "Ack" and h.node.config.unlock_key == new
    assert h.node.config.crc16() == crc  # the ConfigCrc on the bus says nothing of the key
    assert h.request("Defaults")["error"] == "Ack" and h.node.config.unlock_key == new
    assert h.request("Save")["error"] == "Ack"
    assert json.loads((tmp_path / "eeprom.json").read_text())["config"]["unlock_key"] == new
    h.request("Reset")
    h.cycles(2)
    assert h.request("Unlock", UnlockKey=UNLOCK_KEY)["error"] == "BadKey"
    assert h.request("Unlock", UnlockKey=new)["error"] == "Ack"
    # a node started again on that store has the new key
    store.release()
    h2 = Harness(store=NvStore(tmp_path / "eeprom.json"))
    assert h2.request("Unlock", UnlockKey=new)["error"] == "Ack"


def test_a_store_without_a_key_loads_the_factory_key_and_a_bad_key_is_corrupt(tmp_path: Path) -> None:
    doc = Config().to_dict()
    doc.pop("unlock_key")
    assert Config.from_dict(doc).unlock_key == FACTORY_KEY  # a store of an older firmware
    for bad in (0, -1, 2 ** 32, "x", True):
        with pytest.raises(ValueError):
            Config.from_dict({**doc, "unlock_key": bad})


@pytest.mark.parametrize("key", ["0", "0xFFFFFFFF", "nope", "0x1FFFFFFFF"])
def test_set_key_refuses_a_weak_or_malformed_key_before_sending(key: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["config", "set-key", key, "-i", "virtual", "-c", "nobody"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "key" in err
