"""The DBC is found from an installed wheel, outside the checkout."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_carries_the_dbc_and_finds_it_outside_the_checkout(tmp_path: Path) -> None:
    # built from a copy: a build in the checkout leaves build/ and vimu.egg-info/ there, and a stale egg-info on the
    # path names entry points (the pytest plugin's) of its day to every later pytest in that checkout
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info",
                                                             "__pycache__", "bench", "tests"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"),
                        str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (wheel,) = (tmp_path / "dist").glob("vimu-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        assert "vimu/dbc/vimu.dbc" in names and "vimu/py.typed" in names
        assert {"vimu/firmware_sim/node.py", "vimu/tools/cli.py", "vimu/hil/client.py",
                "vimu/analysis/simulation.py"} <= names
        assert not [n for n in names if n.split("/")[0] in ("dbc", "firmware_sim", "analysis", "hil", "tools")]
        assert any(n.endswith("entry_points.txt") and b"vimu = vimu.tools.pytest_plugin" in z.read(n) for n in names)
        assert any(n.endswith("entry_points.txt") and b"vimu = vimu.tools.cli:main" in z.read(n) for n in names)
        site = tmp_path / "site"
        z.extractall(site)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(site)
    code = ("from vimu import dbc; import vimu.firmware_sim.frames as f; print(dbc.PATH); "
            "print(f.Frames().message('IMU_Config').frame_id)")

    def run(code: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(site)!r}); {code}"],
                              capture_output=True, text=True, cwd=outside, env=env, timeout=60)

    r = run(code)
    assert r.returncode == 0, r.stderr
    path, fid = r.stdout.split()
    assert Path(path).is_relative_to(site) and int(fid) == 0x0E5
    # one name in site-packages: a user's own top-level tools (or dbc, hil, ...) is not shadowed by vimu's
    for generic in ("tools", "hil", "dbc", "firmware_sim", "analysis"):
        r = run(f"import {generic}")
        assert r.returncode != 0 and f"No module named '{generic}'" in r.stderr, generic
    r = run("import runpy, sys; sys.argv = ['vimu', '--version']; runpy.run_module('vimu', run_name='__main__')")
    assert r.returncode == 0 and r.stdout.startswith("vimu "), r.stderr


def test_the_vm_image_has_every_runtime_dependency() -> None:
    """.ci/vcan-tests installs the node's dependencies into the VM image by name (the VM has no network): each of
    pyproject's runtime dependencies must be there, or a tool fails in the VM only (vimu pil without tqdm did)."""
    import re
    import tomllib

    repo = Path(__file__).resolve().parents[1]
    deps = tomllib.loads((repo / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {re.split(r"[<>=!~ \[;]", d, maxsplit=1)[0].strip().lower().replace("_", "-") for d in deps}
    line = next(ln for ln in (repo / ".ci" / "vcan-tests").read_text().splitlines() if ln.startswith("EXTRA_PIP="))
    vm = {re.split(r"[<>=!~]", w, maxsplit=1)[0].lower().replace("_", "-")
          for w in line.split("=", 1)[1].strip('"').split()}
    assert names <= vm, f"missing from the VM image (.ci/vcan-tests EXTRA_PIP): {sorted(names - vm)}"
