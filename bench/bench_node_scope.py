"""The pytest plugin's node per test or per module: the wall time of one test file run each way.

    python bench/bench_node_scope.py [--tests 10] [--steps 200] [--runs 3] [--json]
    python bench/bench_node_scope.py --vimu-interface virtual        # the node in pytest's process

A file of ``--tests`` tests, each a client read and a lockstep PIL session of ``--steps`` steps (sine, the node's
filter), run by ``python -m pytest`` in a fresh directory, alternately with a node per test (the default) and with
one node for the module (``pytestmark = pytest.mark.vimu_node(scope="module")``, reset between the tests), this
checkout's plugin first on the path. The bus is the plugin's choice (without options: a udp_multicast group of the
run's own, hop_limit=0); ``--vimu-*`` options go to pytest as they are. Prints per scope the median wall time of
``--runs`` runs, the time per test, and the ratio; figures only, nothing asserted; ``--json`` prints JSON only.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCOPES = ("function", "module")

TEST = '''
import pytest
{mark}

@pytest.mark.parametrize("k", range({tests}))
def test_one(k, vimu_client, vimu_pil):
    assert vimu_client.get("mode") == 0
    assert vimu_pil(scenario="sine").run(steps={steps}).answered == {steps}
'''


def run_once(directory: Path, scope: str, tests: int, steps: int, extra: list[str]) -> float:
    mark = "" if scope == "function" else f'pytestmark = pytest.mark.vimu_node(scope="{scope}")'
    (directory / "test_scope.py").write_text(TEST.format(mark=mark, tests=tests, steps=steps))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_scope.py", *extra],
                       cwd=directory, env=env, capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"bench_node_scope: the {scope} run failed ({r.returncode}):\n{r.stdout[-3000:]}")
    return wall


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tests", type=int, default=10, help="tests in the file (default 10)")
    p.add_argument("--steps", type=int, default=200, help="lockstep steps per test (default 200)")
    p.add_argument("--runs", type=int, default=3, help="runs per scope, alternating (default 3)")
    p.add_argument("--json", action="store_true", help="print JSON only")
    args, extra = p.parse_known_args(argv)
    walls: dict[str, list[float]] = {s: [] for s in SCOPES}
    with tempfile.TemporaryDirectory(prefix="vimu-scope-") as tmp:
        for _ in range(max(1, args.runs)):
            for scope in SCOPES:
                walls[scope].append(run_once(Path(tmp), scope, args.tests, args.steps, extra))
    median = {s: statistics.median(w) for s, w in walls.items()}
    doc = {"tests": args.tests, "steps": args.steps, "runs": args.runs, "options": extra,
           "load_1min": round(os.getloadavg()[0], 2),
           "wall_s": {s: [round(x, 2) for x in w] for s, w in walls.items()},
           "median_s": {s: round(m, 2) for s, m in median.items()},
           "per_test_s": {s: round(m / args.tests, 3) for s, m in median.items()},
           "ratio_function_to_module": round(median["function"] / median["module"], 2)}
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"{args.tests} tests of {args.steps} lockstep steps each, {args.runs} runs per scope (load "
          f"{doc['load_1min']}), options {' '.join(extra) or '(none)'}:")
    for s in SCOPES:
        print(f"  node per {s:8s}: median {median[s]:6.2f} s ({median[s] / args.tests:.2f} s per test; runs "
              f"{', '.join(f'{x:.2f}' for x in walls[s])})")
    print(f"  function / module: {doc['ratio_function_to_module']:.2f}x; "
          f"{(median['function'] - median['module']) / max(1, args.tests - 1):.2f} s saved per test after the first")
    return 0


if __name__ == "__main__":
    sys.exit(main())
