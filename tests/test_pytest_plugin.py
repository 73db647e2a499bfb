"""vimu's pytest plugin, in a project that is not vimu (pytester: a fresh directory, a separate pytest process that
finds the plugin through its pytest11 entry point, as after `pip install vimu`)."""
from __future__ import annotations

import pytest

from firmware_sim.bus import udp_port

pytestmark = pytest.mark.crossprocess

PIL_TEST = '''
import pytest

@pytest.mark.vimu_node(filter="ekf-gps")
def test_pil_session(vimu_pil, vimu_client, vimu_bus_choice):
    print("BUS", vimu_bus_choice.interface, vimu_bus_choice.channel, vimu_bus_choice.options.get("port"),
          vimu_bus_choice.options.get("hop_limit"))
    assert vimu_client.get("filter") == 1
    result = vimu_pil(scenario="sine").run(steps=300)
    assert result.answered == 300 and result.lost == 0
    assert max(v["max"] for v in result.deviation().values()) < 1e-5
    assert vimu_client.get("mode") == 0  # the session left the node in normal mode

def test_node_frames(vimu_node, vimu_bus):
    ids = set()
    for _ in range(200):
        msg = vimu_bus.recv(1.0)
        assert msg is not None
        ids.add(msg.arbitration_id)
    assert {0x100, 0x101, 0x102} <= ids
'''


def test_the_fixtures_work_in_another_project(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_user=PIL_TEST)
    r = pytester.runpytest_subprocess("-q", "-s", "-p", "no:cacheprovider")
    r.assert_outcomes(passed=2)
    bus = [line for line in r.outlines if line.startswith("BUS ")]
    # nothing configured: a udp_multicast group of the run's own, host-local, never the machine-wide default
    assert bus and bus[0].startswith("BUS udp_multicast 239.74.") and bus[0].endswith(" 0")
    assert "239.74.163.2 " not in bus[0]
    # and the group's own port, the one every vimu program (the node too) and a python-can tool is given for it
    _, _, group, port, _ = bus[0].split()
    assert int(port) == udp_port(group) != 43113


def test_a_failing_test_shows_the_node_log(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_user='''
def test_fails(vimu_node, vimu_client):
    vimu_client.set("accel-range", "4g")
    assert False, "the user's check"
''')
    r = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider")
    r.assert_outcomes(failed=1)
    text = r.stdout.str()
    assert "vimu node log" in text and "vimu run: bus udp_multicast" in text and "configuration store" in text


def test_a_virtual_bus_runs_the_node_in_process(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_user='''
def test_in_process(vimu_node, vimu_client, vimu_pil):
    assert vimu_node.node is not None and vimu_node.proc is None  # a virtual bus lives in one process
    result = vimu_pil(scenario="static", filter="cf").run(steps=100)
    assert result.answered == 100
''')
    r = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider", "--vimu-interface", "virtual")
    r.assert_outcomes(passed=1)


def test_the_in_process_node_takes_the_options_vimu_run_takes(pytester: pytest.Pytester) -> None:
    """The marker's args go through the same node builder as `vimu run`: --set and --role apply in process too."""
    pytester.makepyfile(test_user='''
import pytest

@pytest.mark.vimu_node(args=["--set", "rate=50", "--set", "filter=ahrs", "--role", "sensor"])
def test_in_process(vimu_node, vimu_client):
    node = vimu_node.node
    assert node is not None and node.role == "sensor"
    assert node.scheduler.period_ns == 20_000_000 and vimu_client.get("filter") == 4
''')
    r = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider", "--vimu-interface", "virtual")
    r.assert_outcomes(passed=1)


def test_the_options_and_the_markers_are_registered(pytester: pytest.Pytester) -> None:
    r = pytester.runpytest_subprocess("--help")
    assert "--vimu-interface" in r.stdout.str() and "--vimu-pacing" in r.stdout.str()
    r = pytester.runpytest_subprocess("--markers")
    assert "vimu_node(" in r.stdout.str() and "vimu_pil(" in r.stdout.str()


@pytest.mark.parametrize("how", ["SIGINT", "SIGKILL"])
def test_no_node_outlives_its_test_run(pytester: pytest.Pytester, how: str) -> None:
    """Ctrl-C runs the teardown; a pytest killed outright (a CI timeout: SIGKILL, no teardown, no atexit) takes
    its node with it (Linux: the node dies with its parent)."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    pytester.makepyfile(test_user='''
import time
def test_long(vimu_node):
    print("NODE", vimu_node.proc.pid, flush=True)
    time.sleep(60)
''')
    proc = subprocess.Popen([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", "test_user.py"],
                            cwd=pytester.path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    pid = None
    end = time.monotonic() + 60
    while pid is None and time.monotonic() < end:
        line = proc.stdout.readline()
        if line.startswith("NODE "):
            pid = int(line.split()[1])
        elif not line and proc.poll() is not None:
            break
    assert pid is not None, "the node did not start"
    assert Path(f"/proc/{pid}").exists()
    proc.send_signal(getattr(signal, how))
    proc.communicate(timeout=30)
    end = time.monotonic() + 10
    while Path(f"/proc/{pid}").exists() and time.monotonic() < end:
        try:
            if Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z":
                break  # a zombie of the dead parent: it has exited
        except OSError:
            break
        time.sleep(0.05)
    alive = Path(f"/proc/{pid}").exists() and Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    if alive:
        os_kill(pid)
    assert not alive, f"the node {pid} outlived pytest after {how}"


def os_kill(pid: int) -> None:
    import os
    import signal

    try:
        os.kill(pid, signal.SIGKILL)
    except OSError:
        pass
