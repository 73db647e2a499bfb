"""Start-up time of the ``vimu`` command line, as ratios to ``python -c "import can"`` in the same run.

    python bench/bench_startup.py [--runs 15] [--json]

Each command is a fresh process started with this interpreter (the ``vimu`` console script beside it, else
``python -m tools.cli``), timed from start to exit; every round runs the reference and each command once, in
turn, so that the load of the moment weighs on all of them alike (one warm-up round first, not counted: the file
cache, the DBC cache). The figure is the median over ``--runs`` rounds; the ratio is that median over the
reference's median. ``python -c pass`` shows what the interpreter alone costs.

``vimu send`` and ``vimu config get`` run against a real node: one ``vimu run`` started once by this bench, in
another process, on a udp_multicast group of its own (``hop_limit=0``, host-local) with a configuration store in a
temporary folder; ``config get`` waits for the node's answer as a user's script does.

Targets (issue 20): ``vimu --version`` and ``vimu --help`` <= 1.0x, ``vimu send 123#01`` and ``vimu config get
rate`` <= 1.5x. Figures only, nothing asserted; exit 0 (1 when the node did not come up). ``--json`` prints JSON
only.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
#: command label -> target ratio to the reference (None: shown, no target)
TARGETS: dict[str, float | None] = {"vimu --version": 1.0, "vimu --help": 1.0, "vimu send 123#01": 1.5,
                                    "vimu config get rate": 1.5, "vimu send IMU_Angles Roll=1": None}
REFERENCE = 'python -c "import can"'


def _vimu() -> list[str]:
    script = Path(sys.executable).with_name("vimu")
    return [str(script)] if script.exists() else [sys.executable, "-m", "tools.cli"]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}  # the bus comes from the flags only
    env["PYTHONPATH"] = str(REPO)
    return env


def commands(group: str) -> dict[str, list[str]]:
    bus = ["-i", "udp_multicast", "-c", group]
    vimu = _vimu()
    return {
        REFERENCE: [sys.executable, "-c", "import can"],
        'python -c "pass"': [sys.executable, "-c", "pass"],
        "vimu --version": [*vimu, "--version"],
        "vimu --help": [*vimu, "--help"],
        "vimu send 123#01": [*vimu, "send", *bus, "123#01"],
        "vimu send IMU_Angles Roll=1": [*vimu, "send", *bus, "IMU_Angles", "Roll=1"],
        "vimu config get rate": [*vimu, "config", *bus, "get", "rate"],
    }


def _run(argv: list[str], env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, timeout=120)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {r.returncode}: {r.stderr.decode().strip()}")
    return dt


def start_node(group: str, store: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    """``vimu run`` on the group; returns once ``vimu config get rate`` gets its answer (at most 120 s: a
    first start may compile the kernels)."""
    node = subprocess.Popen([*_vimu(), "run", "-i", "udp_multicast", "-c", group, "--config-store", str(store),
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    deadline = time.monotonic() + 120
    probe = commands(group)["vimu config get rate"]
    while time.monotonic() < deadline:
        if node.poll() is not None:
            err = node.stderr.read().decode().strip() if node.stderr else ""
            raise RuntimeError(f"the node exited {node.returncode}: {err}")
        if subprocess.run(probe, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                          timeout=60).returncode == 0:
            return node
        time.sleep(0.5)
    node.terminate()
    raise RuntimeError("the node did not answer within 120 s")


def measure(runs: int) -> dict[str, Any]:
    env = _env()
    group = f"239.74.{random.randint(164, 243)}.{random.randint(1, 250)}"
    cmds = commands(group)
    times: dict[str, list[float]] = {label: [] for label in cmds}
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp:
        node = start_node(group, Path(tmp) / "store.json", env)
        try:
            for round_ in range(runs + 1):
                for label, argv in cmds.items():
                    dt = _run(argv, env)
                    if round_:  # round 0 warms up
                        times[label].append(dt)
        finally:
            node.terminate()
            node.wait(10)
    ref = statistics.median(times[REFERENCE])
    rows = {label: {"median_ms": round(statistics.median(t) * 1e3, 1), "min_ms": round(min(t) * 1e3, 1),
                    "ratio": round(statistics.median(t) / ref, 2), "target": TARGETS.get(label)}
            for label, t in times.items()}
    return {"python": sys.version.split()[0], "vimu": " ".join(Path(a).name for a in _vimu()), "runs": runs,
            "bus": f"udp_multicast {group} hop_limit=0, a node in another process", "commands": rows}


def _print(result: dict[str, Any]) -> None:
    print(f"start-up of the vimu command line ({result['vimu']}), Python {result['python']}, median of "
          f"{result['runs']} interleaved rounds; send and config get against a node on {result['bus']}")
    print(f"  {'command':<30} {'median':>9} {'min':>9} {'ratio':>7}  target")
    for label, row in result["commands"].items():
        target = row["target"]
        verdict = "" if target is None else f"<= {target:.1f}x  {'met' if row['ratio'] <= target else 'NOT met'}"
        print(f"  {label:<30} {row['median_ms']:>6.1f} ms {row['min_ms']:>6.1f} ms {row['ratio']:>6.2f}x  {verdict}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=15, help="rounds counted (after one warm-up round)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON only")
    args = ap.parse_args(argv)
    try:
        result = measure(args.runs)
    except RuntimeError as exc:
        print(f"bench_startup: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
