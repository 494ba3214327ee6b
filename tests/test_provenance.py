"""Provenance (hrg_node.provenance): --version on every console script, and the provenance block in every
JSON result a run writes."""

import json
import subprocess
import sys

import pytest

from hrg_node import provenance

KEYS = {"package", "version", "git_commit", "git_dirty", "utc", "host", "python", "python_can", "cantools",
        "numpy", "load_avg", "cpus"}


@pytest.mark.parametrize("module, prog", [("hrg_rig.harness", "hrg-run"), ("hrg_emulator", "hrg-emulator"),
                                          ("hrg_controller", "hrg-controller")])
def test_every_console_script_says_its_version(module, prog):
    p = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    assert p.stdout.startswith(f"{prog} (hrg-hil {provenance.version()}") and p.stdout.count("\n") == 1


def check_block(block):
    assert set(block) == KEYS, block
    assert block["package"] == "hrg-hil" and block["version"] == provenance.version()
    assert block["utc"].endswith("Z") and len(block["load_avg"]) == 3 and block["cpus"] >= 1
    assert block["numpy"] and block["python_can"] and block["cantools"]


def harness(*argv):
    p = subprocess.run([sys.executable, "-m", "hrg_rig.harness", *map(str, argv)], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr


def test_every_json_result_of_a_run_carries_its_provenance(tmp_path):
    """A loop run (with its bus log), the log replayed to the reference controller, a short latency run."""
    harness("loop", "--set", "run.duration_s=0.2", "--set", "run.require_lock=false", "--log", "bus.blf",
            "--out", tmp_path / "run")
    harness("replay", tmp_path / "run" / "bus.blf", "--firmware", f"{sys.executable} -m hrg_controller.__main__ --quiet",
            "--out", tmp_path / "replay")
    harness("latency", "--rates", "1000", "--duration-s", "0.5", "--rtt-count", "20", "--out", tmp_path / "latency")
    written = sorted(str(f.relative_to(tmp_path)) for f in tmp_path.glob("*/*.json"))
    assert {"run/controller.json", "run/emulator.json", "run/summary.json", "replay/replay.json",
            "latency/latency.json"} <= set(written), written
    for name in written:
        check_block(json.loads((tmp_path / name).read_text())["provenance"])


def test_a_checkout_names_its_commit_and_an_installed_copy_none(tmp_path, monkeypatch):
    commit, _ = provenance.git_commit()
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=provenance.Path(provenance.__file__).parents[2],
                          capture_output=True, text=True)
    assert commit == (head.stdout.strip() if head.returncode == 0 else None)
    # a copy outside any checkout (an installed package): no commit, no failure
    fake = tmp_path / "site" / "hrg_node" / "provenance.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("")
    monkeypatch.setattr(provenance, "__file__", str(fake))
    provenance.git_commit.cache_clear()
    try:
        assert provenance.git_commit() == (None, None)
    finally:
        provenance.git_commit.cache_clear()
