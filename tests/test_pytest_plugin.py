"""The pytest plugin (fixture ``hrg_rig``, rig/hrg_rig/pytest_plugin.py) as a firmware team uses it: the
README's example run as written (copied out of README.md into a folder of its own, pytest run there), the
reference controller playing "the firmware" started by hand with the bus options the rig hands out, and the
supervised start (``rig.start_firmware``): a firmware that exits is ``res.error``, its output in the report."""

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
SECTION = "## Testing your firmware in your own pytest suite"
FAST_LOCK = {"run.duration_s": 10.0, "controller.startup_s": 1000.0, "controller.startup_gain": 30.0}


def start_firmware(rig, sets):
    """Your firmware here: anything that takes python-can's bus options (or ``can.Bus(**rig.bus_config)``)."""
    cmd = [sys.executable, "-m", "hrg_controller", "--quiet", *rig.cli_args()]
    for k, v in sets.items():
        cmd += ["--set", f"{k}={v}"]
    return subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)


def test_reference_firmware_locks_on_the_rig(hrg_rig):
    rig = hrg_rig({"run.duration_s": FAST_LOCK["run.duration_s"]})
    fw = start_firmware(rig, FAST_LOCK)
    res = rig.wait(timeout=600)
    fw.wait(timeout=60)
    assert res.error is None and res.exit_code == 0, res.stderr
    assert res.locked(E_cmd=0.1, Q_cmd=0.01, theta_cmd_deg=0.0, window_s=2.0), res.lock_reason
    assert res.final["E"] == pytest.approx(0.1, rel=5e-3)
    assert res.frames["e2e"]["HRG_FORCER"]["ok"] == 20000 and res.frames["e2e"]["HRG_FORCER"]["error"] == 0
    # every frame is in the log, time-stamped, marked as sent or received by the electronics
    frames = list(can.LogReader(str(res.log)))
    assert len(frames) == res.frames["sent"] + res.frames["received"]
    assert all(b.timestamp >= a.timestamp for a, b in zip(frames, frames[1:]))
    assert {m.is_rx for m in frames} == {True, False}
    # too early a window: not locked, and the reason says what
    assert not res.locked(E_cmd=0.1, Q_cmd=0.01, theta_cmd_deg=0.0, window_s=9.0)
    assert "out of tolerance" in res.lock_reason


def test_a_firmware_that_never_comes_is_reported(hrg_rig):
    rig = hrg_rig({"run.duration_s": 1.0, "run.startup_timeout_s": 1.0})
    res = rig.wait(timeout=120)
    assert res.exit_code == 3 and "silent" in res.error


def test_faults_are_scripted_per_rig(hrg_rig):
    rig = hrg_rig({"run.duration_s": 0.5, "faults.inject": [{"fault": "corrupt", "frame": "pickoff",
                                                             "at_cycles": [10, 20]}]})
    fw = start_firmware(rig, {})
    res = rig.wait(timeout=300)
    fw.wait(timeout=60)
    assert res.faults["inject"][0]["count"] == 2
    assert [e["cycle"] for e in res.faults["events"]] == [10, 20]
    assert res.frames["resent"] >= 2  # the reference firmware refused both frames; the rig re-sent them


def readme_example() -> str:
    """The README's pytest example, verbatim: the first python block of its section."""
    text = README.read_text()
    section = text[text.index(SECTION):]
    section = section[:section.index("\n## ", len(SECTION))]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def run_pytest(folder: Path, source: str, *extra: str) -> subprocess.CompletedProcess:
    """pytest on ``source`` in a folder of its own (no conftest of this repository), as a user's suite."""
    (folder / "test_users_suite.py").write_text(source)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *extra,
                           "test_users_suite.py"], cwd=folder, capture_output=True, text=True, timeout=600)


def test_the_readmes_example_passes_as_written(tmp_path):
    p = run_pytest(tmp_path, readme_example(), "-rA")
    assert p.returncode == 0 and "1 passed" in p.stdout, p.stdout + p.stderr
    assert "hrg_rig firmware rig0" in p.stdout and "exited with code 0" in p.stdout  # its output, reported


def test_a_supervised_firmware_that_exits_is_the_error_and_its_output_is_in_the_report(tmp_path):
    p = run_pytest(tmp_path, textwrap.dedent("""
        def test_exits(hrg_rig):
            rig = hrg_rig({"run.duration_s": 10})
            rig.start_firmware(["sh", "-c", "echo fw: no bus on $3; exit 7"])
            res = rig.wait(timeout=600)
            assert res.firmware["exit_code"] == 7 and res.exit_code == 130
            assert res.error is None, res.error

        def test_missing(hrg_rig):
            hrg_rig({"run.duration_s": 10}).start_firmware("./no_such_firmware --opt")
        """))
    assert p.returncode == 1 and "2 failed" in p.stdout, p.stdout
    # the run ended at once (not after the emulator's 30 s start-up wait), the error names the exit
    assert re.search(r"AssertionError: the firmware \(sh -c .*\) exited with code 7 before the run ended "
                     r"\(.*firmware.log\)", p.stdout)
    # the firmware's output, as a section of the failing test's report
    head = re.search(r"hrg_rig firmware rig0 \((.*firmware.log), exited with code 7\)", p.stdout)
    assert head and Path(head.group(1)).is_file(), p.stdout
    assert re.search(r"^fw: no bus on hrg-", p.stdout, re.M)
    # a missing program: one line, no traceback
    assert "\nfirmware ./no_such_firmware: no such file\n" in p.stdout
    assert "Traceback" not in p.stdout and "During handling" not in p.stdout


def test_a_rigs_results_are_junit_properties(tmp_path):
    """pytest --junitxml carries each rig's run (Rig.properties, recorded by the fixture)."""
    (tmp_path / "test_fw.py").write_text(
        "def test_fw(hrg_rig):\n"
        "    rig = hrg_rig({'run.duration_s': 1.0, 'run.startup_timeout_s': 1.0})\n"
        "    assert rig.wait(timeout=120).exit_code == 3\n")
    xml = tmp_path / "junit.xml"
    p = subprocess.run([sys.executable, "-m", "pytest", str(tmp_path / "test_fw.py"), f"--junitxml={xml}", "-q",
                        "-p", "no:cacheprovider"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    import xml.etree.ElementTree as ET
    case = ET.parse(xml).getroot().find(".//testcase")
    props = {q.get("name"): q.get("value") for q in case.find("properties")}
    assert props["hrg_rig0.exit_code"] == "3" and "silent" in props["hrg_rig0.error"]
    assert props["hrg_rig0.cycles"] == "0" and props["hrg_rig0.version"] and props["hrg_rig0.folder"].endswith("rig0")
