"""vimu's pytest plugin, in a project that is not vimu (pytester: a fresh directory, a separate pytest process that
finds the plugin through its pytest11 entry point, as after `pip install vimu`)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from vimu.firmware_sim.bus import udp_port

pytestmark = pytest.mark.crossprocess
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def this_checkout(monkeypatch: pytest.MonkeyPatch) -> None:
    """The pytest processes of these tests load this checkout's plugin (its entry point names
    ``vimu.tools.pytest_plugin``), not another copy an editable install points to: its directory first on their
    PYTHONPATH."""
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))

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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_virtual_bus_runs_the_node_in_process(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_user='''
def test_in_process(vimu_node, vimu_client, vimu_pil):
    assert vimu_node.node is not None and vimu_node.proc is None  # a virtual bus lives in one process
    result = vimu_pil(scenario="static", filter="cf").run(steps=100)
    assert result.answered == 100
''')
    r = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider", "--vimu-interface", "virtual")
    r.assert_outcomes(passed=1)


@pytest.mark.slow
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
    for option in ("--vimu-interface", "--vimu-pacing", "--vimu-filter", "--vimu-scenario", "--vimu-mcu"):
        assert option in r.stdout.str()
    r = pytester.runpytest_subprocess("--markers")
    assert "vimu_node(" in r.stdout.str() and "vimu_pil(" in r.stdout.str()


@pytest.mark.slow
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


# --- the API as the README gives it (issue 21, section 3): a user's file that knows nothing but the README -----------
USER_API_TEST = '''
import numpy as np
import pytest


def write_recording(path, seconds=3.0):
    rows = ["t,ax,ay,az,gx,gy,gz,roll_true,pitch_true,yaw_true"]
    for k in range(int(seconds * 100)):
        rows.append(f"{k * 0.01:.2f},0,{-np.sin(np.radians(12.5)):.6f},{-np.cos(np.radians(12.5)):.6f},0,0,0,"
                    "12.5,0,0")
    path.write_text("\\n".join(rows) + "\\n")


def test_a_fault_by_its_string(vimu_pil):
    free = vimu_pil(scenario="ride", filter="ekf-gps").run(steps=400)
    r = vimu_pil(scenario="ride", filter="ekf-gps", faults=["gyro-stuck@2+1:x=40"]).run(steps=400)
    one = vimu_pil(scenario="ride", filter="ekf-gps", faults="gyro-stuck@2+1:x=40").run(steps=400)
    assert r.answered == 400 and r.lost == 0
    before, after = r.t < 2.0, r.t > 2.1
    np.testing.assert_array_equal(r.node[before], free.node[before])
    assert np.max(np.abs(r.node[after] - free.node[after])) > 0.1  # the fault reached the node
    np.testing.assert_array_equal(one.node, r.node)
    with pytest.raises(ValueError, match="not KIND@START"):
        vimu_pil(faults=["gyro-stuck"])


def test_a_recording_replayed(vimu_pil, tmp_path):
    write_recording(tmp_path / "log.csv")
    r = vimu_pil(telemetry=str(tmp_path / "log.csv"), filter="cf").run()
    assert r.sent == r.answered == 300  # the recording's length, not a scenario's
    assert np.all(r.truth[:, 0] == 12.5)  # its truth column
    assert abs(r.node[-1, 0] - 12.5) < 1.0


def test_the_node_s_own_filter(vimu_pil, vimu_client):
    vimu_client.set("filter", "cf")
    r = vimu_pil(scenario="sine").run(steps=50)
    assert r.filter_name == "cf" and vimu_client.get("filter") == 0
    r = vimu_pil(scenario="sine", filter="ahrs").run(steps=50)
    assert r.filter_name == "ahrs" and vimu_client.get("filter") == 0  # put back as it was found
    assert vimu_client.get("mode") == 0


def test_tolerance_as_on_the_command_line(vimu_pil):
    r = vimu_pil(scenario="sine", filter="ekf-gps", tolerance=1e-3).run(steps=200)
    assert r.answered == 200 and r.ref.shape == r.node.shape
    session = vimu_pil(scenario="sine", filter="ekf-gps", tolerance=1e-12)
    with pytest.raises(AssertionError, match="beyond the tolerance of 1e-12 deg"):
        session.run(steps=200)
    assert session.result is not None and session.result.answered == 200


@pytest.mark.parametrize("vimu_filter", ["cf", "ahrs"])
def test_parametrised_filter(vimu_filter, vimu_pil, vimu_client):
    assert vimu_client.get("filter") == {"cf": 0, "ahrs": 4}[vimu_filter]  # the node started on it
    assert vimu_pil(scenario="static").run(steps=20).filter_name == vimu_filter
'''


@pytest.mark.slow
def test_a_user_file_injects_faults_by_string_replays_a_recording_and_runs_the_node_s_filter(
        pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_user=USER_API_TEST)
    r = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider", "--vimu-interface", "virtual")
    r.assert_outcomes(passed=6)


OPTIONS_TEST = '''
import pytest


def test_the_options_name_the_filter_the_scenario_and_the_processor(vimu_filter, vimu_scenario, vimu_mcu,
                                                                     vimu_pil, vimu_client):
    assert (vimu_filter, vimu_scenario, vimu_mcu) == ("cf", "static", "stm32g4")
    assert vimu_client.get("filter") == 0  # the node started on it
    session = vimu_pil()
    r = session.run(steps=30)
    assert r.filter_name == "cf" and session.node_mcu == "stm32g4" and session.source.name == "static"


@pytest.mark.vimu_pil(filter="ahrs", scenario="sine")
@pytest.mark.vimu_node(filter="ekf-gps")
def test_markers_beat_the_options(vimu_pil, vimu_client):
    assert vimu_client.get("filter") == 1
    session = vimu_pil()
    assert session.run(steps=30).filter_name == "ahrs" and session.source.name == "sine"
    assert vimu_client.get("filter") == 1  # the node's put back


@pytest.mark.vimu_pil(filter="ahrs")
@pytest.mark.parametrize("vimu_scenario", ["ride"])
@pytest.mark.parametrize("vimu_filter", ["ekf-gps"])
def test_a_parametrisation_beats_the_markers(vimu_pil):
    session = vimu_pil()
    assert session.run(steps=30).filter_name == "ekf-gps" and session.source.name == "ride"
    assert vimu_pil(filter="cf").run(steps=30).filter_name == "cf"  # and the call beats all
'''


@pytest.mark.slow
def test_the_options_markers_and_parametrisation_choose_the_session_s_settings(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_user=OPTIONS_TEST)
    r = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider", "--vimu-interface", "virtual",
                                      "--vimu-filter", "cf", "--vimu-scenario", "static", "--vimu-mcu", "stm32g4")
    r.assert_outcomes(passed=3)


def test_an_unknown_option_value_is_one_line(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_user="def test_x(): pass\n")
    r = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider", "--vimu-filter", "kalman")
    assert r.ret == pytest.ExitCode.USAGE_ERROR
    assert "--vimu-filter 'kalman': not a known filter; known: cf, ekf-gps" in r.stderr.str()
    assert "Traceback" not in r.stderr.str() + r.stdout.str()


FIXTURES = ("vimu_bus_choice", "vimu_bus", "vimu_open_bus", "vimu_node", "vimu_client", "vimu_pil", "vimu_filter",
            "vimu_scenario", "vimu_mcu")


def test_every_fixture_is_documented_in_pytest_fixtures(pytester: pytest.Pytester) -> None:
    r = pytester.runpytest_subprocess("--fixtures", "-p", "no:cacheprovider")
    lines = r.outlines
    for name in FIXTURES:
        at = next((i for i, line in enumerate(lines) if line.split(" ")[0] == name), None)
        assert at is not None, f"{name} is not in pytest --fixtures"
        assert lines[at + 1].strip() and "no docstring" not in lines[at + 1], f"{name} has no docstring"


HEADER_TEST = '''
def test_bus(vimu_bus_choice):
    print("CHOICE", vimu_bus_choice.interface, vimu_bus_choice.channel)
'''


@pytest.mark.slow
@pytest.mark.parametrize("argv", [(), ("--vimu-interface", "virtual")])
def test_the_report_header_names_the_bus_the_fixtures_use(pytester: pytest.Pytester, argv: tuple[str, ...]) -> None:
    pytester.makepyfile(test_user=HEADER_TEST)
    r = pytester.runpytest_subprocess("-s", "-p", "no:cacheprovider", *argv)
    r.assert_outcomes(passed=1)
    header = [line for line in r.outlines if line.startswith("vimu: bus ")]
    choice = next(line.partition("CHOICE ")[2].split() for line in r.outlines if "CHOICE " in line)
    assert len(header) == 1 and header[0].startswith(f"vimu: bus {choice[0]} channel {choice[1]} ")
    if not argv:  # where it came from: the run's own group, host-local
        assert "hop_limit=0" in header[0]
        assert "channel: vimu pytest plugin: a udp_multicast group of its own" in header[0]
    else:
        assert header[0].endswith("(command line)")


SHARED_MODULE_TEST = '''
import pytest

from vimu.firmware_sim.frames import Frames

pytestmark = pytest.mark.vimu_node(scope="module")
SEEN = {}


def faults_active(bus):
    """SIM_FaultStatus.FaultActiveMask of the node's next status frame."""
    frames = Frames()
    for _ in range(2000):
        msg = bus.recv(1.0)
        if msg is not None and msg.arbitration_id == frames.frame_id("SIM_FaultStatus"):
            return frames.decode(msg).signals["FaultActiveMask"]


def settings(client):
    return client.get("filter"), client.get("accel-range"), client.get("rate"), client.get("mode")


def test_1_changes_what_it_can(vimu_node, vimu_client, vimu_pil, vimu_bus):
    print("NODE a", vimu_node.proc.pid)
    SEEN["start"] = settings(vimu_client)
    vimu_client.set("accel-range", "4g")
    vimu_client.set("rate", 50)
    vimu_client.save()
    vimu_client.set("filter", "ahrs")
    vimu_pil(scenario="static", faults=["gps-outage@0+300"]).run(steps=20)
    vimu_client.set("mode", "pil-realtime")
    assert faults_active(vimu_bus) != 0


def test_2_finds_the_node_as_it_started(vimu_node, vimu_client, vimu_bus):
    print("NODE a", vimu_node.proc.pid)
    assert settings(vimu_client) == SEEN["start"]
    assert faults_active(vimu_bus) == 0


@pytest.mark.vimu_node(scope="module", filter="cf")
def test_3_its_own_filter_on_the_same_node(vimu_node, vimu_client):
    print("NODE a", vimu_node.proc.pid)
    assert vimu_client.get("filter") == 0


def test_4_a_node_that_takes_no_reset(vimu_node, vimu_client):
    print("NODE a", vimu_node.proc.pid)
    assert settings(vimu_client) == SEEN["start"]
    vimu_client.set_key(4242)  # the reset's Unlock is refused


def test_5_gets_a_fresh_one(vimu_node, vimu_client):
    print("NODE a-fresh", vimu_node.proc.pid)
    assert settings(vimu_client) == SEEN["start"]


@pytest.mark.vimu_node(scope="function")
def test_6_a_node_of_its_own_stops_the_shared_one(vimu_node, vimu_pil):
    print("NODE own", vimu_node.proc.pid)
    assert vimu_pil().run(steps=20).answered == 20  # it alone answers
'''

OWN_NODE_TEST = '''
def test_own_node(vimu_node, vimu_client):
    print("NODE b", vimu_node.proc.pid)
    assert vimu_client.get("mode") == 0
'''

SESSION_NODE_TEST = '''
import pytest

pytestmark = pytest.mark.vimu_node(scope="session")


def test_session_node(vimu_node, vimu_client):
    print("NODE session", vimu_node.proc.pid)
    assert vimu_client.get("mode") == 0
'''


@pytest.mark.slow
def test_a_node_shared_by_a_module_or_the_session_is_reset_between_the_tests(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_a=SHARED_MODULE_TEST, test_b=OWN_NODE_TEST, test_c=SESSION_NODE_TEST,
                        test_d=SESSION_NODE_TEST)
    r = pytester.runpytest_subprocess("-q", "-s", "-p", "no:cacheprovider")
    r.assert_outcomes(passed=9)
    nodes: dict[str, list[int]] = {}
    for line in r.outlines:
        if "NODE " in line:
            who, pid = line.partition("NODE ")[2].split()
            nodes.setdefault(who, []).append(int(pid))
    assert len(set(nodes["a"])) == 1 and len(nodes["a"]) == 4  # one process for the module's tests
    assert nodes["a-fresh"][0] != nodes["a"][0]  # the dead one replaced
    assert len(set(nodes["session"])) == 1 and len(nodes["session"]) == 2  # one for both modules
    assert len({nodes["a"][0], nodes["a-fresh"][0], nodes["own"][0], nodes["b"][0], nodes["session"][0]}) == 5


def readme_example() -> str:
    """The docs' example of the plugin: the first python block of "PIL tests in pytest" (docs/in-the-loop.md)."""
    page = (REPO / "docs" / "in-the-loop.md").read_text()
    section = page.split("## PIL tests in pytest\n", 1)[1].split("\n## ", 1)[0]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


@pytest.mark.slow
def test_the_readme_example_runs_as_written(pytester: pytest.Pytester) -> None:
    """The example as a user copies it, with a recording at the path it names (5 s leaning 11.5 deg, at rest).
    Nothing is imported here: pytester takes back the modules a test imports (numpy cannot load twice)."""
    (pytester.path / "rides").mkdir()
    rows = [f"{k * 0.01:.2f},0,-0.2,-0.98,0,0,0" for k in range(500)]
    (pytester.path / "rides" / "mugello.csv").write_text("t,ax,ay,az,gx,gy,gz\n" + "\n".join(rows) + "\n")
    pytester.makepyfile(test_user=readme_example())
    r = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider")
    r.assert_outcomes(passed=3)


PIL_ASSERT_TEST = '''
def test_within_the_float32_bound(vimu_pil, tmp_path):
    result = vimu_pil(scenario="sine", filter="ekf-gps").run(steps=300)
    result.assert_deviation()  # lockstep: the float32 bound; its figures noted, no files
    assert not list(tmp_path.iterdir())

def test_too_strict(vimu_pil):
    result = vimu_pil(scenario="sine", filter="ekf-gps").run(steps=300)
    result.assert_accuracy(rms_deg=1e-9, after_s=1.0, angles=["roll"])
'''


@pytest.mark.slow
def test_a_failed_pil_assertion_reports_its_angle_step_and_files(pytester: pytest.Pytester) -> None:
    """Issue 21: the message names the angle, the worst step, the bound, the PNG and the CSV saved in the test's
    tmp_path; the report attaches the files, JUnit XML carries the figures as the test's properties."""
    import re
    import xml.etree.ElementTree as ET

    pytester.makepyfile(test_user=PIL_ASSERT_TEST)
    r = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider", "--vimu-interface", "virtual",
                                      "--junitxml=report.xml")
    r.assert_outcomes(passed=1, failed=1)
    text = r.stdout.str()
    m = re.search(r"AssertionError: roll deviates [0-9.e-]+ deg rms from the truth over 201 steps from t=1 s "
                  r"\(bound 1e-09 deg; max [0-9.e-]+ deg at t=\d\.\d\d s\); plots: (\S+), data: (\S+)", text)
    assert m is not None, text
    png, data = Path(m.group(1)), Path(m.group(2))
    assert png.parent == data.parent and png.parent.name.startswith("test_too_strict")  # the test's tmp_path
    assert png.stat().st_size > 10_000 and len(data.read_text().splitlines()) == 301
    assert "vimu PIL files" in text and f"{data}" in text.split("vimu PIL files")[1]
    props = {case.get("name"): {p.get("name"): p.get("value") for p in case.iter("property")}
             for case in ET.parse(pytester.path / "report.xml").iter("testcase")}
    ok, bad = props["test_within_the_float32_bound"], props["test_too_strict"]
    assert 0 < float(ok["vimu.deviation.roll.max_deg"]) <= float(ok["vimu.deviation.roll.max_bound_deg"]) < 1e-4
    assert ok["vimu.steps_lost"] == "0" and "vimu.plots" not in ok
    assert float(bad["vimu.accuracy.roll.rms_deg"]) > 1e-9 and bad["vimu.plots"] == str(png)
    assert bad["vimu.data"] == str(data)
