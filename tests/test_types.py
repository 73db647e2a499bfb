"""The packages type-check (mypy, its configuration in pyproject.toml): a change that breaks an annotation, or code
the annotations say cannot work, fails here.

mypy finds modules by their folders and does not run the import hooks of an editable install, so it is given the
house as a wheel lays it out: a folder ``vimu`` whose rooms link to the checkout's folders (``vimu/firmware_sim``
-> ``firmware_sim``, ...), checked as the package ``vimu``."""
from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def wheel_layout(root: Path) -> Path:
    """``root/vimu`` laid out as installed, its rooms linked to the checkout's folders (pyproject's package-dir)."""
    dirs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    (root / "vimu").mkdir(parents=True)
    for f in (REPO / "vimu").glob("*.py"):
        shutil.copy(f, root / "vimu" / f.name)
    for name, folder in dirs.items():
        if name != "vimu":
            (root / Path(*name.split("."))).symlink_to(REPO / folder, target_is_directory=True)
    return root


def mypy(cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mypy", "--config-file", str(REPO / "pyproject.toml"),
                           "--no-incremental", *args], capture_output=True, text=True, cwd=cwd, timeout=600)


def test_mypy_finds_no_type_error(tmp_path: Path) -> None:
    pytest.importorskip("mypy", reason="mypy comes with the test extra: pip install -e '.[test]'")
    r = mypy(wheel_layout(tmp_path), "-p", "vimu")
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "Success: no issues found" in r.stdout
    rooms = ("vimu", "dbc", "firmware_sim", "analysis", "hil", "tools")
    assert f"in {sum(len(list((REPO / room).rglob('*.py'))) for room in rooms)} source files" in r.stdout


def test_the_check_sees_a_type_error_across_rooms(tmp_path: Path) -> None:
    """The layout resolves imports between rooms: a wrong call into the board from the command line is an error."""
    pytest.importorskip("mypy", reason="mypy comes with the test extra: pip install -e '.[test]'")
    root = wheel_layout(tmp_path)
    (root / "probe.py").write_text("from vimu.firmware_sim.units import wrap_deg\nwrap_deg('ten')\n")
    r = mypy(root, "probe.py")
    assert r.returncode == 1 and "wrap_deg" in r.stdout and "str" in r.stdout, r.stdout
