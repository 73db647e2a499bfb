"""Start-up time of the ``vimu`` command line, as ratios to ``python -c "import can"`` in the same run.

    python bench/bench_startup.py [--runs 15] [--json] [--baseline OTHER_CHECKOUT]

Each command is a fresh process started with this interpreter (the ``vimu`` console script beside it, else
``python -m vimu.tools.cli``), timed from start to exit; every round runs the reference and each command once, in
turn, so that the load of the moment weighs on all of them alike (one warm-up round first, not counted: the file
cache, the bytecode, the DBC cache; ``PYTHONDONTWRITEBYTECODE`` is dropped, as a user's machine keeps the
compiled modules). The figure is the median over ``--runs`` rounds; the ratio is that median over the
reference's median. The CPU time (user + system, from the OS) is printed beside it, with its own ratio: on a
loaded host the wall time also counts the waiting for a core, the CPU time not. ``python -c pass`` shows what
the interpreter alone costs.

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
    return [str(script)] if script.exists() else [sys.executable, "-m", "vimu"]


def _env(pycache: Path, checkout: Path = REPO) -> dict[str, str]:
    """The children's environment: vimu from ``checkout``; the bus from the flags only; bytecode cached as on a
    user's machine (the modules compiled once, in the warm-up round, into a folder of this run, not beside the
    sources)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_") and k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(checkout)  # before the editable install's finder
    env["PYTHONPYCACHEPREFIX"] = str(pycache)
    return env


def commands(group: str) -> dict[str, list[str]]:
    """Label -> argv: the references, then the vimu commands (those whose label starts with "vimu")."""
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


def _run(argv: list[str], env: dict[str, str]) -> tuple[float, float]:
    """Wall time and CPU time (user + system, from the OS) of one run of ``argv``."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    err = proc.stderr.read() if proc.stderr else b""  # until the process closes it: at its exit
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {proc.returncode}: {err.decode().strip()}")
    return wall, usage.ru_utime + usage.ru_stime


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


def measure(runs: int, baseline: Path | None = None) -> dict[str, Any]:
    group = f"239.74.{random.randint(164, 243)}.{random.randint(1, 250)}"
    cmds = {label: (argv, False) for label, argv in commands(group).items()}
    if baseline is not None:  # the same vimu commands from the other checkout, in the same rounds
        cmds.update({f"{label} [{baseline.name}]": (argv, True) for label, argv in commands(group).items()
                     if label.startswith("vimu")})
    times: dict[str, list[float]] = {label: [] for label in cmds}
    cpu: dict[str, list[float]] = {label: [] for label in cmds}
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp:
        env = _env(Path(tmp) / "pycache")
        other = _env(Path(tmp) / "pycache-baseline", baseline) if baseline is not None else env
        node = start_node(group, Path(tmp) / "store.json", env)
        try:
            for round_ in range(runs + 1):
                for label, (argv, from_baseline) in cmds.items():
                    wall, used = _run(argv, other if from_baseline else env)
                    if round_:  # round 0 warms up
                        times[label].append(wall)
                        cpu[label].append(used)
        finally:
            node.terminate()
            node.wait(10)
    ref, ref_cpu = statistics.median(times[REFERENCE]), statistics.median(cpu[REFERENCE])
    rows = {label: {"median_ms": round(statistics.median(t) * 1e3, 1), "min_ms": round(min(t) * 1e3, 1),
                    "ratio": round(statistics.median(t) / ref, 2),
                    "cpu_median_ms": round(statistics.median(cpu[label]) * 1e3, 1),
                    "cpu_ratio": round(statistics.median(cpu[label]) / ref_cpu, 2), "target": TARGETS.get(label)}
            for label, t in times.items()}
    return {"python": sys.version.split()[0], "vimu": " ".join(Path(a).name for a in _vimu()), "runs": runs,
            "bus": f"udp_multicast {group} hop_limit=0, a node in another process",
            "baseline": str(baseline) if baseline is not None else None, "commands": rows}


def _print(result: dict[str, Any]) -> None:
    print(f"start-up of the vimu command line ({result['vimu']}), Python {result['python']}, median of "
          f"{result['runs']} interleaved rounds; send and config get against a node on {result['bus']}"
          + (f"; [{Path(result['baseline']).name}]: {result['baseline']}" if result["baseline"] else ""))
    width = max(len(label) for label in result["commands"])
    print(f"  {'command':<{width}} {'wall':>9} {'min':>9} {'ratio':>7} {'CPU':>9} {'ratio':>7}  target (wall)")
    for label, row in result["commands"].items():
        target = row["target"]
        verdict = "" if target is None else f"<= {target:.1f}x  {'met' if row['ratio'] <= target else 'NOT met'}"
        print(f"  {label:<{width}} {row['median_ms']:>6.1f} ms {row['min_ms']:>6.1f} ms {row['ratio']:>6.2f}x "
              f"{row['cpu_median_ms']:>6.1f} ms {row['cpu_ratio']:>6.2f}x  {verdict}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=15, help="rounds counted (after one warm-up round)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON only")
    ap.add_argument("--baseline", type=Path, metavar="CHECKOUT",
                    help="also time the vimu commands from another checkout of vimu (e.g. a worktree of an older "
                         "commit), in the same rounds: rows marked [its folder name]")
    args = ap.parse_args(argv)
    try:
        result = measure(args.runs, args.baseline.resolve() if args.baseline else None)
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
