"""Bad input through the real console entry points: one clear line on stderr, exit code 2, no traceback.

Every case runs the program in a subprocess (``python -m hrg_emulator.__main__`` = ``hrg-emulator``,
``python -m hrg_controller.__main__`` = ``hrg-controller``, ``python -m hrg_rig.harness`` = ``hrg-run``).
All of these errors are meant to be caught before any bus opens; to be safe anyway, every command that
could open a bus gets a localbus channel of its own (``-c <random>``) and a 60 s timeout.  The longest run the
keys allow (1e5 s at 40 kHz, just under the 2**32 cycles of the 32-bit cycle counter) passes validation, a
longer one is refused up front in one line (issue 20).

And :func:`hrg_node.cli.add_scenario_arguments`: --scenario, --set, --dbc declared once, the same names, dests
and defaults in every command that takes them; scenario_from_namespace and scenario_argv read and give them back.
"""

from __future__ import annotations

import argparse
import os
import random
import re
import subprocess
import sys
from pathlib import Path

import pytest

from hrg_node import scenario
from hrg_node.cli import add_node_arguments, add_scenario_arguments, scenario_argv, scenario_from_namespace
from hrg_rig.harness import build_parser

REPO = Path(__file__).resolve().parents[1]
BUNDLED_DBC = REPO / "dbc" / "hrg.dbc"
TIMEOUT_S = 60

EMULATOR = ("hrg_emulator", "hrg-emulator")
CONTROLLER = ("hrg_controller", "hrg-controller")
HARNESS = ("hrg_rig.harness", "hrg-run")

EXIT_USAGE = 2


@pytest.fixture
def bus_kwargs() -> list[str]:
    """A localbus channel of its own, in case anything does open a bus."""
    return ["--channel", f"bad-input-{random.SystemRandom().getrandbits(32):08x}"]


def _env() -> dict[str, str]:
    # python-can reads CAN_* variables; keep the caller's environment from choosing a bus for us.
    return {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}


def run(module: str, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=_env(), capture_output=True,
                          text=True, timeout=TIMEOUT_S)


def nonempty_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def assert_input_error(proc: subprocess.CompletedProcess, prog: str, *names: str,
                       one_line: bool = True) -> str:
    """Exit 2, no traceback, last stderr line ``prog: error: ...`` naming every one of ``names``.

    one_line: the whole of stderr is that one line (our own errors); False for argparse errors, which
    print a usage block before their ``prog: error:`` line.
    """
    detail = f"\nexit code: {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr, "traceback on stderr" + detail
    assert "Traceback" not in proc.stdout, "traceback on stdout" + detail
    assert proc.returncode == EXIT_USAGE, f"expected exit code {EXIT_USAGE}" + detail
    lines = nonempty_lines(proc.stderr)
    assert lines, "nothing on stderr" + detail
    last = lines[-1]
    # argparse names a subcommand's parser "hrg-run loop", so its error line is "hrg-run loop: error: ..."
    pattern = rf"{re.escape(prog)}: error: " if one_line else rf"{re.escape(prog)}( [\w-]+)?: error: "
    assert re.match(pattern, last), f"last stderr line does not start with '{prog}: error:'" + detail
    if one_line:
        assert len(lines) == 1, "expected exactly one line on stderr" + detail
    for name in names:
        assert name in last, f"error line does not name {name!r}" + detail
    return last


# -- scenario keys and files ---------------------------------------------------------------------------
NODE_SCENARIO_CASES = [
    # (program, --set overrides, strings the error line must contain)
    pytest.param(EMULATOR, ["plant.bogus=1"], ["plant.bogus", "unknown key"], id="emu-unknown-key"),
    pytest.param(EMULATOR, ["nosuch.x=1"], ["nosuch", "unknown section"], id="emu-unknown-section"),
    pytest.param(EMULATOR, ['plant.q_factor="abc"'], ["plant.q_factor", "abc"], id="emu-wrong-type-string"),
    pytest.param(EMULATOR, ["plant.q_factor=abc"], ["plant.q_factor", "abc"], id="emu-wrong-type-bare-word"),
    pytest.param(EMULATOR, ["run.cycle_hz=0"], ["run.cycle_hz", "0"], id="emu-cycle-hz-zero"),
    pytest.param(EMULATOR, ["plant.q_factor=-5"], ["plant.q_factor", "-5"], id="emu-q-factor-negative"),
    pytest.param(EMULATOR, ["run.mode=fast"], ["run.mode", "fast", "lockstep", "realtime"], id="emu-bad-choice"),
    pytest.param(EMULATOR, ["novalue"], ["novalue", "key=value"], id="emu-malformed-override"),
    pytest.param(EMULATOR, ["plant.initial.Q=0.5"], ["plant.initial.Q", "plant.initial.E", "0.5"],
                 id="emu-initial-Q-exceeds-E"),
    pytest.param(EMULATOR, ["plant.model=exact"], ["plant.model", "exact", "averaged", "carrier"],
                 id="emu-unknown-plant-model"),
    pytest.param(EMULATOR, ["plant.model=carrier", "electronics.adc_rate_hz=101000"],
                 ["electronics.adc_rate_hz", "integer multiple", "2000"], id="emu-adc-rate-not-multiple"),
    pytest.param(EMULATOR, ["plant.model=carrier", "electronics.adc_rate_hz=20000"],
                 ["electronics.adc_rate_hz", "4 samples per carrier period", "20000"], id="emu-adc-rate-too-low"),
    pytest.param(CONTROLLER, ["controller.Q_cmd=0.2"], ["controller.Q_cmd", "E_cmd", "0.2"],
                 id="ctl-Q-cmd-not-below-E-cmd"),
    pytest.param(CONTROLLER, ["controller.E_cmd=-1"], ["controller.E_cmd", "-1"], id="ctl-E-cmd-negative"),
    pytest.param(CONTROLLER, ["controller.nope=1"], ["controller.nope", "unknown key"], id="ctl-unknown-key"),
    pytest.param(CONTROLLER, ["nosuch.x=1"], ["nosuch", "unknown section"], id="ctl-unknown-section"),
    pytest.param(CONTROLLER, ["run.cycle_hz=0"], ["run.cycle_hz"], id="ctl-cycle-hz-zero"),
    pytest.param(CONTROLLER, ["run.mode=fast"], ["run.mode", "fast"], id="ctl-bad-choice"),
    pytest.param(CONTROLLER, ["novalue"], ["novalue", "key=value"], id="ctl-malformed-override"),
]


@pytest.mark.parametrize("program, overrides, names", NODE_SCENARIO_CASES)
def test_node_bad_override(program, overrides, names, tmp_path, bus_kwargs):
    module, prog = program
    args = [a for o in overrides for a in ("--set", o)] + bus_kwargs
    assert_input_error(run(module, args, tmp_path), prog, *names)


@pytest.mark.parametrize("program", [EMULATOR, CONTROLLER], ids=["emulator", "controller"])
def test_missing_scenario_file(program, tmp_path, bus_kwargs):
    module, prog = program
    missing = tmp_path / "no_such_scenario.toml"
    proc = run(module, ["--scenario", str(missing), *bus_kwargs], tmp_path)
    assert_input_error(proc, prog, str(missing))


@pytest.mark.parametrize("program", [EMULATOR, CONTROLLER], ids=["emulator", "controller"])
def test_scenario_file_invalid_toml(program, tmp_path, bus_kwargs):
    module, prog = program
    bad = tmp_path / "broken.toml"
    bad.write_text("[plant\nsplit_hz = 1.0\n")
    proc = run(module, ["--scenario", str(bad), *bus_kwargs], tmp_path)
    assert_input_error(proc, prog, str(bad), "TOML")


def test_scenario_file_bad_value_emulator(tmp_path, bus_kwargs):
    scen = tmp_path / "scen.toml"
    scen.write_text("[run]\nmode = \"fast\"\n")
    proc = run(EMULATOR[0], ["--scenario", str(scen), *bus_kwargs], tmp_path)
    assert_input_error(proc, EMULATOR[1], "run.mode", "fast")


def test_type_error_message_has_no_empty_unit(tmp_path, bus_kwargs):
    proc = run(EMULATOR[0], ["--set", "plant.q_factor=abc", *bus_kwargs], tmp_path)
    last = assert_input_error(proc, EMULATOR[1], "plant.q_factor", "abc")
    assert "[]" not in last, last


# -- DBC -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("program", [EMULATOR, CONTROLLER], ids=["emulator", "controller"])
def test_missing_dbc(program, tmp_path, bus_kwargs):
    module, prog = program
    missing = tmp_path / "no_such.dbc"
    proc = run(module, ["--dbc", str(missing), *bus_kwargs], tmp_path)
    assert_input_error(proc, prog, str(missing), "DBC")


@pytest.mark.parametrize("program", [EMULATOR, CONTROLLER], ids=["emulator", "controller"])
def test_not_a_dbc(program, tmp_path, bus_kwargs):
    module, prog = program
    junk = tmp_path / "junk.dbc"
    junk.write_text("this is not a DBC file\njust some random text 12345 !@#\n")
    proc = run(module, ["--dbc", str(junk), *bus_kwargs], tmp_path)
    assert_input_error(proc, prog, str(junk), "DBC")


@pytest.mark.parametrize("program", [EMULATOR, CONTROLLER], ids=["emulator", "controller"])
def test_dbc_lacking_forcer(program, tmp_path, bus_kwargs):
    module, prog = program
    text = BUNDLED_DBC.read_text()
    assert "HRG_FORCER" in text
    dbc = tmp_path / "no_forcer.dbc"
    dbc.write_text(text.replace("HRG_FORCER", "HRG_FORCEX"))
    proc = run(module, ["--dbc", str(dbc), *bus_kwargs], tmp_path)
    assert_input_error(proc, prog, str(dbc), "HRG_FORCER")


def test_dbc_report_missing_dbc(tmp_path):
    missing = tmp_path / "no_such.dbc"
    proc = run(HARNESS[0], ["dbc-report", str(missing)], tmp_path)
    assert_input_error(proc, HARNESS[1], str(missing))


def test_dbc_report_dbc_lacking_forcer(tmp_path):
    dbc = tmp_path / "no_forcer.dbc"
    dbc.write_text(BUNDLED_DBC.read_text().replace("HRG_FORCER", "HRG_FORCEX"))
    proc = run(HARNESS[0], ["dbc-report", str(dbc)], tmp_path)
    assert_input_error(proc, HARNESS[1], str(dbc), "HRG_FORCER")


# -- command line --------------------------------------------------------------------------------------
@pytest.mark.parametrize("program", [EMULATOR, CONTROLLER], ids=["emulator", "controller"])
def test_unknown_interface(program, tmp_path, bus_kwargs):
    module, prog = program
    proc = run(module, ["--interface", "nosuch", *bus_kwargs], tmp_path)
    assert_input_error(proc, prog, "--interface", "nosuch", one_line=False)


def test_harness_unknown_interface(tmp_path, bus_kwargs):
    proc = run(HARNESS[0], ["loop", "--interface", "nosuch", "--out", str(tmp_path / "out"), *bus_kwargs],
               tmp_path)
    assert_input_error(proc, HARNESS[1], "--interface", "nosuch", one_line=False)


def test_harness_loop_virtual_is_in_process_only(tmp_path):
    proc = run(HARNESS[0], ["loop", "--interface", "virtual", "--out", str(tmp_path / "out")], tmp_path)
    last = assert_input_error(proc, HARNESS[1], "virtual")
    assert "process" in last, last


def test_harness_dbc_report_negative_cycle_hz(tmp_path):
    proc = run(HARNESS[0], ["dbc-report", "--cycle-hz", "-1"], tmp_path)
    assert_input_error(proc, HARNESS[1], "--cycle-hz", "-1")


def test_harness_unknown_command(tmp_path):
    proc = run(HARNESS[0], ["nosuchcommand"], tmp_path)
    assert_input_error(proc, HARNESS[1], "nosuchcommand", one_line=False)


def test_harness_bad_emulator_key_fails_fast(tmp_path, bus_kwargs):
    out = tmp_path / "out"
    proc = run(HARNESS[0], ["loop", "--set", "plant.bogus=1", "--out", str(out), *bus_kwargs], tmp_path)
    assert_input_error(proc, HARNESS[1], "plant.bogus")
    assert not out.exists(), "output folder created for a run that never started"


def test_harness_bad_controller_key_fails_before_starting_nodes(tmp_path, bus_kwargs):
    out = tmp_path / "out"
    proc = run(HARNESS[0], ["loop", "--set", "controller.nope=1", "--set", "run.duration_s=1",
                            "--out", str(out), *bus_kwargs], tmp_path)
    assert_input_error(proc, HARNESS[1], "controller.nope")  # its one line: no node started (none printed its bus)
    assert not out.exists(), "output folder created: the nodes were started before the key was checked"


# -- bus log -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("program", [EMULATOR, CONTROLLER], ids=["emulator", "controller"])
def test_log_unknown_extension(program, tmp_path, bus_kwargs):
    module, prog = program
    proc = run(module, ["--log", "out.unknownext", *bus_kwargs], tmp_path)
    assert_input_error(proc, prog, "--log", "out.unknownext")
    assert not (tmp_path / "out.unknownext").exists()


def test_harness_log_unknown_extension(tmp_path, bus_kwargs):
    out = tmp_path / "out"
    proc = run(HARNESS[0], ["loop", "--log", "out.unknownext", "--set", "run.duration_s=1", "--out", str(out),
                            *bus_kwargs], tmp_path)
    assert_input_error(proc, HARNESS[1], "--log", "out.unknownext")  # its one line: no node started
    assert not out.exists(), "output folder created: the nodes were started before --log was checked"


# -- positive control ----------------------------------------------------------------------------------
def test_help_keys_lists_scenario_keys(tmp_path):
    proc = run(EMULATOR[0], ["--help-keys"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "plant.split_hz" in proc.stdout
    assert "run.cycle_hz" in proc.stdout


def test_controller_help_keys_lists_controller_keys(tmp_path):
    proc = run(CONTROLLER[0], ["--help-keys"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "controller.Q_cmd" in proc.stdout
    assert "plant.split_hz" not in proc.stdout


def test_shipped_scenarios_are_valid():
    """Every file in scenarios/ passes both nodes' checks; a campaign spec (a [campaign] table) passes the
    campaign's, every gyro of it."""
    from pathlib import Path

    from hrg_controller.config import resolve_controller
    from hrg_rig.commands import campaign as campaign_cli
    from hrg_rig.campaign import spec as campaign_spec
    from hrg_emulator.config import resolve_emulator
    from hrg_node import scenario as scen
    files = sorted((Path(__file__).resolve().parents[1] / "scenarios").glob("*.toml"))
    assert files
    campaigns = 0
    for f in files:
        flat = scen.load(f)
        if any(k.startswith("campaign.") for k in flat):
            campaign_cli.validate(campaign_spec.load(f))
            campaigns += 1
            continue
        if any(k.startswith("characterise.") for k in flat):   # a characterisation spec: every run of it
            from hrg_rig.characterise import backends, procedures, spec as characterise_spec
            cs = characterise_spec.load(f)
            backends.KernelBackend().check({n: r for runs in procedures.plan(cs, False).values() for n, r in runs.items()})
            campaigns += 1
            continue
        resolve_emulator(flat)
        resolve_controller(flat)
    assert 0 < campaigns < len(files)


# -- issue 20: bad input that used to get past validation ----------------------------------------------
def _limited_memory() -> None:
    """In the child: at most 3 GB of address space, so that an unbounded read fails fast (MemoryError),
    never takes the host's memory."""
    import resource
    resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))


def run_env(module: str, args: list[str], cwd: Path, **extra_env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env={**_env(), **extra_env},
                          capture_output=True, text=True, timeout=TIMEOUT_S, preexec_fn=_limited_memory)


def _deep_toml(path: Path) -> str:
    path.write_text("[run]\nx = " + "[" * 5000 + "]" * 5000 + "\n")
    return str(path)


def _dbc(path: Path, old: str, new: str) -> str:
    text = BUNDLED_DBC.read_text()
    assert old in text
    path.write_text(text.replace(old, new))
    return str(path)


ISSUE_20_CASES = [
    # (program, args (callable of tmp_path), extra environment, strings the error line must contain)
    pytest.param(EMULATOR, lambda d: ["--scenario", _deep_toml(d / "deep.toml")], {}, ["deep.toml", "nested"],
                 id="emu-5000-deep-toml"),
    pytest.param(HARNESS, lambda d: ["loop", "--scenario", _deep_toml(d / "deep.toml"), "--out", str(d / "o")], {},
                 ["deep.toml", "nested"], id="loop-5000-deep-toml"),
    pytest.param(CONTROLLER, lambda d: ["--set", "controller.x=" + "[" * 5000 + "]" * 5000], {},
                 ["controller.x", "nested"], id="ctl-5000-deep-set"),
    pytest.param(EMULATOR, lambda d: ["--scenario", "/dev/zero"], {}, ["/dev/zero", "not a regular file"],
                 id="emu-scenario-dev-zero"),
    pytest.param(HARNESS, lambda d: ["loop", "--scenario", "/dev/urandom", "--out", str(d / "o")], {},
                 ["/dev/urandom", "not a regular file"], id="loop-scenario-dev-urandom"),
    pytest.param(EMULATOR, lambda d: ["--dbc", "/dev/zero"], {}, ["/dev/zero", "not a regular file"],
                 id="emu-dbc-dev-zero"),
    pytest.param(EMULATOR, lambda d: ["--dbc", _dbc(d / "len65.dbc", "HRG_STATUS: 48", "HRG_STATUS: 65")], {},
                 ["HRG_STATUS", "65 bytes", "CAN FD"], id="emu-dbc-65-byte-frame"),
    pytest.param(HARNESS, lambda d: ["loop", "--dbc", _dbc(d / "len65.dbc", "HRG_STATUS: 48", "HRG_STATUS: 65"),
                                     "--out", str(d / "o")], {}, ["HRG_STATUS", "65 bytes"], id="loop-dbc-65-byte-frame"),
    pytest.param(CONTROLLER, lambda d: ["--dbc", _dbc(d / "classic.dbc", 'BA_ "VFrameFormat" BO_ 272 14;',
                                                      'BA_ "VFrameFormat" BO_ 272 0;')], {},
                 ["HRG_FORCER", "classic CAN"], id="ctl-dbc-forcer-classic-can"),
    pytest.param(HARNESS, lambda d: ["dbc-report", _dbc(d / "classic.dbc", 'BA_ "VFrameFormat" BO_ 272 14;',
                                                        'BA_ "VFrameFormat" BO_ 272 0;')], {},
                 ["HRG_FORCER", "classic CAN"], id="dbc-report-forcer-classic-can"),
    pytest.param(EMULATOR, lambda d: ["--log", "/nonexistent/dir/bus.blf"], {}, ["--log", "/nonexistent/dir",
                                                                                  "does not exist"],
                 id="emu-log-folder-missing"),
    pytest.param(HARNESS, lambda d: ["loop", "--log", "/nonexistent/dir/bus.blf", "--out", str(d / "o")], {},
                 ["--log", "/nonexistent/dir", "does not exist"], id="loop-log-folder-missing"),
    pytest.param(EMULATOR, lambda d: ["-c", "bench70000", "--log", "bus.blf"], {},
                 ["--log", "bus.blf", "bench70000"], id="emu-blf-channel-70000"),
    pytest.param(HARNESS, lambda d: ["loop", "-c", "bench70000", "--log", "bus.blf", "--out", str(d / "o")], {},
                 ["--log", "bus.blf", "bench70000"], id="loop-blf-channel-70000"),
    pytest.param(EMULATOR, lambda d: [], {"CAN_CONFIG": "{x"}, ["CAN_CONFIG"], id="emu-can-config-not-json"),
    pytest.param(HARNESS, lambda d: ["loop", "--out", str(d / "o")], {"CAN_CONFIG": "{x"}, ["CAN_CONFIG"],
                 id="loop-can-config-not-json"),
    pytest.param(HARNESS, lambda d: ["dbc-report", "--cycle-hz", "1e9"], {}, ["--cycle-hz", "1e+09"],
                 id="dbc-report-cycle-hz-1e9"),
    pytest.param(HARNESS, lambda d: ["dbc-report", "--cycle-hz", "1e-300"], {}, ["--cycle-hz", "1e-300"],
                 id="dbc-report-cycle-hz-1e-300"),
]


@pytest.mark.parametrize("program, args, env, names", ISSUE_20_CASES)
def test_issue_20_bad_input_refused_before_the_nodes_start(program, args, env, names, tmp_path):
    module, prog = program
    bus = [] if "-c" in args(tmp_path) or module == HARNESS[0] else ["-c", f"bad-{os.getpid()}"]
    proc = run_env(module, [*args(tmp_path), *bus], tmp_path, **env)   # a hang: TimeoutExpired after TIMEOUT_S
    assert_input_error(proc, prog, *names)
    assert not (tmp_path / "o" / "emulator.json").exists(), "a node ran"


def test_scenario_file_size_bounded(tmp_path, bus_kwargs):
    from hrg_node.scenario import MAX_INPUT_BYTES
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * MAX_INPUT_BYTES + "\n")
    assert_input_error(run(EMULATOR[0], ["--scenario", str(big), *bus_kwargs], tmp_path), EMULATOR[1],
                       "big.toml", "larger than")


def test_scenario_fifo_refused_without_waiting(tmp_path, bus_kwargs):
    fifo = tmp_path / "scenario.toml"
    os.mkfifo(fifo)
    assert_input_error(run(EMULATOR[0], ["--scenario", str(fifo), *bus_kwargs], tmp_path), EMULATOR[1],
                       "scenario.toml", "not a regular file")


@pytest.mark.parametrize("cycle_hz, code", [(40_000.0, 0), (1e5, 2)], ids=["longest", "too_long"])
def test_the_longest_run_passes_validation_and_a_longer_one_is_refused(tmp_path, cycle_hz, code):
    p = subprocess.run([sys.executable, "-m", "hrg_emulator", "--check", "--set", "run.duration_s=1e5",
                        "--set", f"run.cycle_hz={cycle_hz}", "-c", "memcheck"], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path)
    assert p.returncode == code, p.stderr
    if code:
        assert len(p.stderr.strip().splitlines()) == 1 and "32-bit cycle counter" in p.stderr, p.stderr


# command -> which of --scenario, --set, --dbc it takes (dbc-report's DBC is its positional argument)
TAKES = {"loop": {"scenario", "overrides", "dbc"}, "paper": {"scenario", "overrides"},
         "conformance": {"overrides", "dbc"}, "dbc-report": {"scenario", "overrides"},
         "latency": {"overrides", "dbc"}, "decode": {"dbc"}, "replay": {"dbc"}}
ARGV = {"loop": [], "paper": [], "conformance": [], "dbc-report": [], "latency": [], "decode": ["x.blf"],
        "replay": ["x.blf"]}


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {a.option_strings[0]: a for a in parser._actions if a.option_strings}


@pytest.mark.parametrize("command", sorted(TAKES))
def test_every_command_declares_the_options_alike(command):
    parser = build_parser()
    args = parser.parse_args([command, *ARGV[command]])
    for dest, flag, default in (("scenario", "--scenario", None), ("overrides", "--set", []), ("dbc", "--dbc", None)):
        if dest in TAKES[command]:
            assert getattr(args, dest) == default, (command, dest)
        elif not (command == "dbc-report" and dest == "dbc"):
            assert not hasattr(args, dest), (command, dest)
    sets = ["--set", "run.duration_s=2", "--set", "plant.split_hz=0.5"] if "overrides" in TAKES[command] else []
    args = parser.parse_args([command, *ARGV[command], *sets])
    assert scenario_from_namespace(args) == ({"run.duration_s": 2, "plant.split_hz": 0.5} if sets else {})


def test_node_options_and_their_reader(tmp_path):
    parser = argparse.ArgumentParser()
    add_node_arguments(parser)
    opts = _options(parser)
    assert opts["--set"].dest == "overrides" and opts["--set"].default == [] and opts["--set"].metavar == "KEY=VALUE"
    assert opts["--scenario"].metavar == "TOML" and opts["--dbc"].metavar == "PATH"
    path = tmp_path / "s.toml"
    path.write_text(scenario.to_toml({"run.duration_s": 3.0, "plant.split_hz": 0.1}))
    args = parser.parse_args([*scenario_argv(path, "my.dbc"), "--set", "run.duration_s=4"])
    assert args.dbc == "my.dbc"
    assert scenario_from_namespace(args) == {"run.duration_s": 4, "plant.split_hz": 0.1}  # --set over the file


def test_options_left_out():
    parser = argparse.ArgumentParser()
    add_scenario_arguments(parser, scenario=None, overrides=None)
    assert set(_options(parser)) == {"-h", "--dbc"}
    assert scenario_argv("s.toml") == ["--scenario", "s.toml"]
