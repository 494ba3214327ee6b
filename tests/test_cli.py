"""hrg_node.cli.add_scenario_arguments: --scenario, --set, --dbc declared once, the same names, dests and defaults
in every command that takes them; scenario_from_namespace and scenario_argv read and give them back."""

from __future__ import annotations

import argparse

import pytest

from hrg_node import scenario
from hrg_node.cli import add_node_arguments, add_scenario_arguments, scenario_argv, scenario_from_namespace
from hrg_rig.harness import build_parser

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
