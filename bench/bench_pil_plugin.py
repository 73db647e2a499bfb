"""Lockstep through the pytest plugin beside ``vimu pil`` (issue 21, section 4): steps/s of each and their ratio.

    python bench/bench_pil_plugin.py [--steps 3000] [--runs 3] [--mcus host,stm32g4] [--json]
    python bench/bench_pil_plugin.py --baseline ../old-checkout      # the same legs of another checkout, same rounds
    python bench/bench_pil_plugin.py -i udp_multicast -c 239.74.207.50     # one bus of your choice (-i/-c/-b)
    python bench/bench_pil_plugin.py --profile prof/                       # cProfile of every host side and node

The same lockstep session (``--scenario``, ``--filter``, ``--steps``) two ways, each against a fresh node in another
process (``python -m vimu run ... --quiet [--mcu M]`` with a configuration store of its own, as the plugin's
``vimu_node`` starts it), in the same run, the legs' order rotated from round to round (``--runs`` rounds per MCU),
so that the load of the shared host falls on every leg alike:

* ``plugin``: pytest in another process on a generated test file, the session through the plugin's fixtures
  (``@pytest.mark.vimu_node(args=[--mcu ...])`` starts the node, ``vimu_pil(...).run(steps=N)`` runs it), as a
  user's test does; the plugin found through its ``pytest11`` entry point, the checkout first on the path (checked).
* ``cli``: ``vimu pil --json`` in another process against a node this bench starts.

With ``--baseline CHECKOUT`` both legs also run from that checkout (its code for the session and the node) in the
same rounds: the before/after ratio of each leg, measured under the same load.

Each is measured by the session's own figure (``PilResult.steps_per_s``: the lockstep loop alone, the program's and
the node's start left out) and by the wall time of its process (start, imports, node start, session, exit).
Printed per MCU (``--mcus``; ``host``: the node's float64 on the compiled kernels, ``stm32g4``: the STM32G4's float32
on the filters' own code): the median steps/s of each leg, the median of the rounds' ratios plugin / cli (goal >=
0.9) and the plugin's ratio to the goal of 2,000 steps/s on an idle host; the load average.

The bus: a udp_multicast group of this run's own (``hop_limit=0``: host-local; the group's own port), never the
embedded default; ``-i/-c/-b`` as every program takes them choose another (a ``virtual`` bus only lives in one
process: refused). ``--profile DIR`` runs every host side (``DIR/<leg>-<mcu>-<round>.prof``) and the cli legs' nodes
(``DIR/node-<mcu>-<round>.prof``; the plugin's nodes are the same program with the same arguments) under cProfile;
read them with ``python -m pstats``. Figures only, nothing asserted; ``--json`` prints JSON only; exit 0 (2 for a
bad option or bus, 1 when a leg failed: its error in one line).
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


from vimu.firmware_sim import filters, mcu
from vimu.tools import argtypes
from vimu.firmware_sim.bus import BusChoice, choose
from vimu.tools.busargs import add_bus_arguments
from vimu.firmware_sim.errors import BusSelectionError

REPO = Path(__file__).resolve().parents[1]
GOAL_STEPS_S = 2000.0
GOAL_RATIO = 0.9
#: no program of a run takes longer than this, whatever --steps says
RUN_TIMEOUT_S = 600.0
NODE_START_TIMEOUT_S = 60.0

TEST_FILE = '''
import json
import os

import pytest


@pytest.mark.vimu_node(args={args!r})
def test_lockstep(vimu_pil):
    from vimu import hil

    r = vimu_pil(scenario={scenario!r}, filter={filt!r}).run(steps={steps})
    doc = {{"steps_per_s": r.steps_per_s, "answered": r.answered, "lost": r.lost, "hil": hil.__file__}}
    with open(os.environ["BENCH_PIL_PLUGIN_OUT"], "w") as fh:
        json.dump(doc, fh)
'''


class LegError(RuntimeError):
    """A leg that did not run to its end (its program's last lines)."""


def _env(repo: Path) -> dict[str, str]:
    """``repo`` first on the path; the bus from the flags alone (no CAN_* of the caller's)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(repo), env.get("PYTHONPATH")) if p)
    return env


def _python(profile: Path | None) -> list[str]:
    return [sys.executable] + (["-m", "cProfile", "-o", str(profile)] if profile is not None else [])


def _node_args(mcu_name: str) -> list[str]:
    return [] if mcu_name == "host" else ["--mcu", mcu_name]


def _bus_flags(choice: BusChoice, plugin: bool) -> list[str]:
    """The bus as every program takes it (-i/-c/-b), or as the plugin's options."""
    names = ("--vimu-interface", "--vimu-channel", "--vimu-bitrate") if plugin else ("-i", "-c", "-b")
    out = [names[0], str(choice.interface), names[1], str(choice.channel)]
    if "bitrate" in choice.options:
        out += [names[2], str(choice.options["bitrate"])]
    return out


def _failed(what: str, p: subprocess.CompletedProcess[str]) -> LegError:
    tail = (p.stdout + p.stderr).strip().splitlines()[-3:]
    return LegError(f"{what} failed (exit {p.returncode}): {' | '.join(tail)}")


def run_plugin(repo: Path, choice: BusChoice, args: argparse.Namespace, mcu_name: str, tmp: Path,
               profile: Path | None) -> dict[str, Any]:
    """pytest on a generated test file: the session through the plugin's fixtures."""
    test = tmp / "test_bench_pil_plugin.py"
    test.write_text(TEST_FILE.format(args=_node_args(mcu_name), scenario=args.scenario, filt=args.filter,
                                     steps=args.steps))
    out = tmp / "plugin.json"
    cmd = _python(profile) + ["-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir", str(tmp), str(test),
                              *_bus_flags(choice, True)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=tmp, env={**_env(repo), "BENCH_PIL_PLUGIN_OUT": str(out)}, capture_output=True,
                       text=True, timeout=RUN_TIMEOUT_S)
    wall = time.perf_counter() - t0
    if p.returncode != 0 or not out.exists():
        raise _failed("the plugin's run", p)
    doc = json.loads(out.read_text())
    if Path(doc["hil"]).resolve().parents[1] != repo:
        raise LegError(f"the plugin ran {doc['hil']}, not {repo}'s hil")
    return {"steps_per_s": doc["steps_per_s"], "answered": doc["answered"], "lost": doc["lost"], "wall_s": wall}


def run_cli(repo: Path, choice: BusChoice, args: argparse.Namespace, mcu_name: str, tmp: Path,
            profile: Path | None, node_profile: Path | None) -> dict[str, Any]:
    """``vimu pil --json`` against a node of its own."""
    t0 = time.perf_counter()
    node = start_node(repo, choice, tmp, mcu_name, node_profile)
    try:
        cmd = _python(profile) + ["-m", "vimu", "pil", *_bus_flags(choice, False), "--scenario", args.scenario,
                                  "--filter", args.filter, "--duration", f"{args.steps / 100.0:g}", "--json"]
        p = subprocess.run(cmd, cwd=repo, env=_env(repo), capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    finally:
        stop_node(node)
    wall = time.perf_counter() - t0
    if p.returncode not in (0, 1):  # 1: outside the tolerance, still a measured run
        raise _failed("vimu pil", p)
    doc = json.loads(p.stdout)
    return {"steps_per_s": doc["steps_per_s"], "answered": doc["steps_answered"], "lost": doc["steps_lost"],
            "wall_s": wall}


def start_node(repo: Path, choice: BusChoice, tmp: Path, mcu_name: str,
               profile: Path | None) -> subprocess.Popen[bytes]:
    """The node as the plugin's ``vimu_node`` starts it (under cProfile with ``profile``), once it is up."""
    log = tmp / "node.log"
    cmd = _python(profile) + ["-m", "vimu", "run", *_bus_flags(choice, False), "--config-store",
                              str(tmp / "eeprom.json"), "--quiet", *_node_args(mcu_name)]
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, cwd=repo, env=_env(repo), stdout=fh, stderr=subprocess.STDOUT)
    end = time.monotonic() + NODE_START_TIMEOUT_S
    while time.monotonic() < end and proc.poll() is None:
        if "vimu run: no other node seen on this bus" in log.read_text(errors="replace"):
            return proc
        time.sleep(0.05)
    stop_node(proc)
    text = " | ".join(log.read_text(errors="replace").strip().splitlines()[-3:])
    raise LegError(f"the node did not start within {NODE_START_TIMEOUT_S:g} s: {text}")


def stop_node(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM (the node exits cleanly: cProfile writes its file), then SIGKILL."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def _choice(args: argparse.Namespace) -> BusChoice:
    if args.interface is None and args.channel is None and args.bitrate is None:
        group = f"239.74.{random.randint(164, 243)}.{random.randint(1, 250)}"
        return choose("udp_multicast", group, given_by="bench: a group of its own")
    choice = choose(args.interface, args.channel, args.bitrate)
    if choice.interface == "virtual":
        raise BusSelectionError("a virtual bus only lives in one process: the node and the session run in two")
    return choice


def _run_leg(leg: str, repo: Path, choice: BusChoice, args: argparse.Namespace, mcu_name: str,
             k: int) -> dict[str, Any]:
    kind = leg.split("@")[0]
    tag = f"{leg.replace('@', '-')}-{mcu_name}-{k}"
    prof = None if args.profile is None else args.profile / f"{tag}.prof"
    node_prof = None if args.profile is None else args.profile / f"node-{tag}.prof"
    with tempfile.TemporaryDirectory(prefix="vimu-bench-pil-plugin-") as tmp:
        if kind == "plugin":
            return run_plugin(repo, choice, args, mcu_name, Path(tmp), prof)
        return run_cli(repo, choice, args, mcu_name, Path(tmp), prof, node_prof)


def _medians(runs: list[dict[str, Any]]) -> dict[str, Any]:
    return {"steps_per_s": round(statistics.median(r["steps_per_s"] for r in runs), 1),
            "wall_s": round(statistics.median(r["wall_s"] for r in runs), 2),
            "lost": sum(r["lost"] for r in runs), "runs": [round(r["steps_per_s"], 1) for r in runs]}


def measure(choice: BusChoice, args: argparse.Namespace, mcu_name: str, say: Any) -> dict[str, Any]:
    """``--runs`` rounds of every leg, the order rotated each round; medians and the rounds' ratios."""
    repos = {"plugin": REPO, "cli": REPO}
    if args.baseline is not None:
        repos.update({"plugin@baseline": args.baseline, "cli@baseline": args.baseline})
    legs = list(repos)
    runs: dict[str, list[dict[str, Any]]] = {leg: [] for leg in legs}
    for k in range(args.runs):
        for leg in legs[k % len(legs):] + legs[:k % len(legs)]:
            r = _run_leg(leg, repos[leg], choice, args, mcu_name, k)
            runs[leg].append(r)
            say(f"    round {k + 1} {leg:<15} {r['steps_per_s']:7,.0f} steps/s  answered {r['answered']:,} lost "
                f"{r['lost']}  wall {r['wall_s']:5.1f} s")

    def ratio(a: str, b: str) -> float:
        return round(statistics.median(x["steps_per_s"] / max(1e-9, y["steps_per_s"])
                                       for x, y in zip(runs[a], runs[b])), 3)

    out: dict[str, Any] = {"legs": {leg: _medians(rs) for leg, rs in runs.items()},
                           "ratio_plugin_to_cli": ratio("plugin", "cli")}
    out["plugin_to_goal"] = round(out["legs"]["plugin"]["steps_per_s"] / GOAL_STEPS_S, 3)
    if args.baseline is not None:
        out["ratio_to_baseline"] = {"plugin": ratio("plugin", "plugin@baseline"), "cli": ratio("cli", "cli@baseline")}
        out["ratio_plugin_to_cli_baseline"] = ratio("plugin@baseline", "cli@baseline")
    return out


def _say_mcu(say: Any, name: str, r: dict[str, Any]) -> None:
    legs = r["legs"]
    say(f"  {name:<8} plugin {legs['plugin']['steps_per_s']:7,.0f} steps/s  cli {legs['cli']['steps_per_s']:7,.0f} "
        f"steps/s  plugin/cli x{r['ratio_plugin_to_cli']:.2f} (goal >= {GOAL_RATIO})  plugin x{r['plugin_to_goal']:.2f}"
        f" of {GOAL_STEPS_S:,.0f}  wall plugin {legs['plugin']['wall_s']:.1f} s, cli {legs['cli']['wall_s']:.1f} s")
    if "ratio_to_baseline" in r:
        b = r["ratio_to_baseline"]
        say(f"  {'':<8} baseline: plugin {legs['plugin@baseline']['steps_per_s']:7,.0f} steps/s  cli "
            f"{legs['cli@baseline']['steps_per_s']:7,.0f} steps/s  plugin/cli x{r['ratio_plugin_to_cli_baseline']:.2f}"
            f";  this checkout / baseline: plugin x{b['plugin']:.2f}, cli x{b['cli']:.2f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=argtypes.count(100), default=3000, help="lockstep steps per run (default 3,000)")
    p.add_argument("--runs", type=argtypes.count(1), default=3, help="rounds of every leg per MCU (default 3)")
    p.add_argument("--mcus", default="host,stm32g4", help="comma-separated MCUs of the node (default host,stm32g4)")
    p.add_argument("--scenario", default="ride", help="the session's scenario (default ride)")
    p.add_argument("--filter", default="ekf-gps", choices=list(filters.CODES))
    p.add_argument("--baseline", type=Path, metavar="CHECKOUT", help="also run both legs from this checkout")
    p.add_argument("--profile", type=Path, metavar="DIR", help="cProfile every host side and the cli legs' nodes")
    p.add_argument("--json", action="store_true", help="print JSON only")
    add_bus_arguments(p)
    args = p.parse_args(argv)
    say = (lambda *a, **k: None) if args.json else print  # --json: the JSON, nothing else
    mcus = [m.strip() for m in args.mcus.split(",") if m.strip()]
    if not mcus or any(m not in mcu.NAMES for m in mcus):
        argtypes.print_error("bench_pil_plugin", f"--mcus {args.mcus}: known are {', '.join(mcu.NAMES)}")
        return 2
    if args.baseline is not None:
        args.baseline = args.baseline.resolve()
        if not any((args.baseline / room / "pytest_plugin.py").is_file() for room in ("tools", "hil")):
            argtypes.print_error("bench_pil_plugin", f"--baseline {args.baseline}: no vimu checkout there")
            return 2
    try:
        choice = _choice(args)
    except BusSelectionError as exc:
        argtypes.print_error("bench_pil_plugin", str(exc))
        return 2
    if args.profile is not None:
        args.profile.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {"steps": args.steps, "runs": args.runs, "scenario": args.scenario, "filter": args.filter,
                           "bus": choice.describe(), "baseline": str(args.baseline) if args.baseline else None,
                           "mcus": {}}
    say(f"PIL through the pytest plugin beside vimu pil: {args.scenario}, {args.filter}, {args.steps:,} lockstep "
        f"steps, {args.runs} rounds each, bus {choice.describe()}")
    load0 = os.getloadavg()
    try:
        for name in mcus:
            say(f"  node --mcu {name}:")
            out["mcus"][name] = measure(choice, args, name, say)
            _say_mcu(say, name, out["mcus"][name])
    except (LegError, subprocess.TimeoutExpired) as exc:
        argtypes.print_error("bench_pil_plugin", str(exc))
        return 1
    load1 = os.getloadavg()
    out["loadavg"] = {"start": [round(x, 2) for x in load0], "end": [round(x, 2) for x in load1]}
    say(f"  host load average {load0[0]:.2f} at the start, {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} at the end "
        f"(2 cores, shared)")
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
