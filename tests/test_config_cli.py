"""`vimu config` against a node in another process (udp_multicast, hop_limit=0): list, export/import, tempcomp."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from vimu.firmware_sim import params
from vimu.firmware_sim.store import NvStore
from test_crossprocess import REPO, NodeProcess, _group, _vimu


@pytest.fixture
def node(tmp_path: Path):  # type: ignore[no-untyped-def]
    n = NodeProcess(_group(), tmp_path / "ee.json")
    yield n
    n.stop()


@pytest.mark.slow
def test_list_reads_every_parameter(node: NodeProcess) -> None:
    r = _vimu(node.group, "--json", "list")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    rows = doc["params"]
    assert [row["name"] for row in rows] == [p.name for p in params.PARAMS]
    assert doc["zero"] == {"accel": [0.0, 0.0, 0.0], "gyro": [0.0, 0.0, 0.0]}
    assert set(doc["tempcomp"]["accel"]) == {"8"} and set(doc["tempcomp"]["gyro"]) == {"250"}  # the active ranges
    by = {row["name"]: row for row in rows}
    assert by["accel-range"]["text"] == "8g" and by["accel-range"]["default"] == "8g"
    assert by["bitrate"]["effect"] == "reset" and by["rate"]["unit"] == "Hz" and by["can-id"]["text"] == "0x100"
    text = _vimu(node.group, "list").stdout
    assert "gyro-cutoff" in text and "20.8Hz" in text


@pytest.mark.slow
def test_export_import_round_trip(node: NodeProcess, tmp_path: Path) -> None:
    g = node.group
    assert _vimu(g, "set", "gyro-range", "1000").returncode == 0
    assert _vimu(g, "mag-offset", "-60", "-40.5", "-59.25").returncode == 0
    tc = tmp_path / "tc.csv"
    tc.write_text("quantity,range,axis,coef,value\naccel,8,y,D,0.0125\ngyro,250,z,C,-0.003\n")
    r = _vimu(g, "tempcomp", "load", str(tc))
    assert r.returncode == 0 and "2 coefficients" in r.stdout, r.stderr
    exp = tmp_path / "node.toml"
    r = _vimu(g, "export", str(exp))
    assert r.returncode == 0, r.stderr
    doc = tomllib.loads(exp.read_text())
    assert doc["params"]["gyro-range"] == "1000dps" and doc["params"]["mag-offset-z"] == "-59.25uT"
    assert doc["tempcomp"]["accel"]["8"]["y"][3] == pytest.approx(0.0125)
    assert doc["tempcomp"]["gyro"]["250"]["z"][2] == pytest.approx(-0.003)
    assert _vimu(g, "defaults").returncode == 0
    assert _vimu(g, "get", "gyro-range").stdout.strip() == "gyro-range = 250dps"
    r = _vimu(g, "import", str(exp), "--save")
    assert r.returncode == 0 and "saved" in r.stdout, r.stderr
    assert _vimu(g, "get", "gyro-range").stdout.strip() == "gyro-range = 1000dps"
    again = tmp_path / "again.toml"
    assert _vimu(g, "export", str(again)).returncode == 0
    strip = lambda d: {k: v for k, v in d.items() if k != "node"}  # noqa: E731
    assert strip(tomllib.loads(again.read_text())) == strip(doc)
    node.stop()
    stored = NvStore(node_store(node)).load().config
    assert stored.raw["GyroRange"] == 1000 and stored.tc_get("accel", 2, 1, 3) == pytest.approx(0.0125)


@pytest.mark.slow
def test_zero_offsets_and_coefficients_read_back(node: NodeProcess, tmp_path: Path) -> None:
    """The zero offsets and the temperature coefficients: in list and export, restored by import, readable one
    by one (tempcomp get) and per active range (tempcomp list)."""
    g = node.group
    time.sleep(0.5)  # Zero needs the last 32 readings (0.32 s) of a running node
    assert _vimu(g, "zero").returncode == 0  # the node's board has offsets: Zero captures them
    listed = json.loads(_vimu(g, "--json", "list").stdout)
    zero = listed["zero"]
    assert max(abs(v) for v in zero["gyro"]) > 0.01 and max(abs(v) for v in zero["accel"]) > 1e-4
    text = _vimu(g, "list").stdout
    assert "zero offsets" in text and f"{zero['gyro'][0]:+.6g}" in text
    tc = tmp_path / "tc.csv"
    tc.write_text("quantity,range,axis,coef,value\naccel,8,y,D,0.0125\ngyro,500,x,A,1e-7\n")
    assert _vimu(g, "tempcomp", "load", str(tc)).returncode == 0
    r = _vimu(g, "tempcomp", "get", "accel", "8", "y", "D")
    assert r.returncode == 0 and r.stdout.strip() == "tempcomp accel 8 y D = 0.0125", r.stdout
    r = _vimu(g, "--json", "tempcomp", "get", "gyro", "500", "x", "A")
    assert json.loads(r.stdout)["value"] == 1e-7  # the float32's shortest form, not 1.0000000116860974e-07
    active = json.loads(_vimu(g, "--json", "tempcomp", "list").stdout)["tempcomp"]
    assert set(active["accel"]) == {"8"} and active["accel"]["8"]["y"] == [0.0, 0.0, 0.0, 0.0125]
    every = json.loads(_vimu(g, "--json", "tempcomp", "list", "--all").stdout)["tempcomp"]
    assert set(every["gyro"]) == {"125", "250", "500", "1000", "2000"} and every["gyro"]["500"]["x"][0] == 1e-7
    exp = tmp_path / "node.toml"
    assert _vimu(g, "export", str(exp)).returncode == 0
    doc = tomllib.loads(exp.read_text())
    assert doc["zero"] == zero
    assert _vimu(g, "defaults").returncode == 0
    assert json.loads(_vimu(g, "--json", "list").stdout)["zero"]["gyro"] == [0.0, 0.0, 0.0]
    r = _vimu(g, "import", str(exp))
    assert r.returncode == 0 and "6 zero offsets" in r.stdout, r.stderr
    assert json.loads(_vimu(g, "--json", "list").stdout)["zero"] == zero


def test_export_without_a_node_leaves_no_file(tmp_path: Path) -> None:
    out = tmp_path / "n.toml"
    r = _vimu(_group(), "--timeout", "0.3", "export", str(out))
    assert r.returncode == 3 and "no response" in r.stderr
    assert not out.exists() and not list(tmp_path.iterdir())  # no empty file, no temporary one
    out.write_text("# an earlier export\n")
    assert _vimu(_group(), "--timeout", "0.3", "export", str(out)).returncode == 3
    assert out.read_text() == "# an earlier export\n"  # and an existing one is left as it was
    r = _vimu(_group(), "export", str(tmp_path / "missing" / "n.toml"))
    assert r.returncode == 2 and "no directory" in r.stderr and not (tmp_path / "missing").exists()
    r = _vimu(_group(), "export", str(tmp_path))
    assert r.returncode == 2 and "is a directory" in r.stderr


def test_config_get_unknown_name_is_one_line_with_a_suggestion() -> None:
    r = _vimu(_group(), "get", "rat")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == ["vimu config: error: no parameter 'rat'; did you mean 'rate' or "
                                             "'bitrate'? (vimu config list shows them all)"]
    r = _vimu(_group(), "set", "foo", "1")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "no parameter 'foo'" in r.stderr


def node_store(node: NodeProcess) -> Path:
    return Path(node.proc.args[node.proc.args.index("--config-store") + 1])  # type: ignore[index, union-attr]


@pytest.mark.parametrize("content,expect", [
    ("format = 1\n[params]\naccel-range = \"3g\"\n", "not one of 2g, 4g, 8g, 16g"),
    ("format = 1\n[params]\nno-such = \"1\"\n", "unknown parameter"),
    ("format = 2\n", "unknown export format"),
    ("this is not toml = = =\n", "not TOML"),
    ("format = 1\n[tempcomp.accel.3]\nx = [0, 0, 0, 0]\n", "no coefficient"),
    ("format = 1\n[params]\nmode = \"pil-lockstep\"\n", "mode = pil-lockstep is RAM-only"),  # it silenced the node
])
def test_bad_import_files_send_nothing(tmp_path: Path, content: str, expect: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(content)
    # no node on this group: exit 2 (bad input) comes before any bus traffic, not 1 (no answer)
    r = _vimu(_group(), "import", str(f))
    assert r.returncode == 2 and expect in r.stderr and "Traceback" not in r.stderr


def test_bad_tempcomp_and_values(tmp_path: Path) -> None:
    g = _group()
    bad = tmp_path / "tc.csv"
    bad.write_text("quantity,range,axis,coef,value\naccel,8,w,D,1\n")
    r = _vimu(g, "tempcomp", "load", str(bad))
    assert r.returncode == 2 and "line 2" in r.stderr
    r = _vimu(g, "tempcomp", "load", str(tmp_path / "missing.csv"))
    assert r.returncode == 2 and "cannot read" in r.stderr
    r = _vimu(g, "mag-offset", "1", "2", "5000")
    assert r.returncode == 2 and "outside" in r.stderr
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, "-m", "vimu", "config", "set", "rate", "fast"], capture_output=True,
                       text=True, env=env, cwd=REPO, timeout=60)
    assert r.returncode == 2 and "cannot read 'fast'" in r.stderr


@pytest.mark.slow
def test_list_shows_the_builds_defaults_and_export_leaves_the_ram_only_mode_out(tmp_path: Path) -> None:
    """Issue 20 (4): `vimu config list`'s default column is the node's build's (Identify's HwRevision names it), an
    export holds only what a Save keeps (no `mode`, which imported back silenced the node), and an import of a file
    with `mode` is refused: one line, exit 2, nothing written."""
    node = NodeProcess(_group(), tmp_path / "ee.json", "--mcu", "dspic33ep", "--filter", "cf")  # cf: 10 ms cycles
    try:
        g = node.group
        doc = json.loads(_vimu(g, "--json", "list").stdout)
        by = {row["name"]: row for row in doc["params"]}
        assert doc["build"] == "dspic33ep"
        assert (by["ekf-bias"]["default"], by["ekf-backup"]["default"], by["ekf-fallback"]["default"]) == \
            ("none", "cf", "thesis")
        assert by["filter"]["text"] == "cf" and by["filter"]["default"] == "ekf-gps-mag"  # --filter: RAM only
        text = _vimu(g, "list").stdout.splitlines()
        assert text[0].split()[2:4] == ["default", "(dspic33ep)"]
        assert not by["mode"]["saved"] and [line for line in text if line.startswith("mode ")][0].endswith("(RAM only)")
        assert _vimu(g, "set", "mode", "pil-realtime").returncode == 0
        exp = tmp_path / "node.toml"
        r = _vimu(g, "export", str(exp))
        assert r.returncode == 0, r.stderr
        exported = tomllib.loads(exp.read_text())
        assert "mode" not in exported["params"] and exported["node"]["build"] == "dspic33ep"
        assert set(exported["params"]) == {p.name for p in params.PARAMS if p.persist}
        assert _vimu(g, "set", "mode", "normal").returncode == 0
        bad = tmp_path / "bad.toml"
        bad.write_text(exp.read_text().replace('accel-range = "8g"', 'accel-range = "4g"') + '\n')
        bad.write_text(bad.read_text().replace("[params]\n", '[params]\nmode = "pil-lockstep"\n'))
        r = _vimu(g, "import", str(bad), "--save")
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "is RAM-only" in r.stderr, r
        assert _vimu(g, "get", "accel-range").stdout.strip() == "accel-range = 8g"  # nothing written
        assert _vimu(g, "get", "mode").stdout.strip() == "mode = normal"
    finally:
        node.stop()
    assert not (tmp_path / "ee.json").exists()  # nothing saved


def test_export_to_another_format_is_refused_before_the_bus(tmp_path: Path) -> None:
    """Issue 20: ``vimu config export x.json`` wrote TOML into x.json. An export is TOML: another name is one line,
    exit 2, no file, nothing sent (no node on this group: 3 would mean it asked one)."""
    for name in ("x.json", "node"):
        r = _vimu(_group(), "--timeout", "0.3", "export", str(tmp_path / name))
        assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
            f"vimu config: error: cannot write {tmp_path / name}: an export is a TOML file (what vimu config import "
            f"and vimu run --config read); name it {Path(name).with_suffix('.toml').name}"), r.stderr
    assert not list(tmp_path.iterdir())


def test_counts_are_said_in_the_singular_for_one(node: NodeProcess, tmp_path: Path) -> None:
    """Issue 20: "imported 1 parameters"."""
    one = tmp_path / "one.toml"
    one.write_text('format = 1\n[params]\nrate = "50Hz"\n[tempcomp.accel.8]\nx = [0, 0, 0, 0.001]\n')
    r = _vimu(node.group, "import", str(one))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "imported 1 parameter, 0 zero offsets and 4 coefficients (not saved: add --save)"
    tc = tmp_path / "tc.csv"
    tc.write_text("quantity,range,axis,coef,value\naccel,8,y,D,0.0125\n")
    r = _vimu(node.group, "tempcomp", "load", str(tc))
    assert r.stdout.strip() == "tempcomp: 1 coefficient written (save to keep them)", r.stdout + r.stderr
