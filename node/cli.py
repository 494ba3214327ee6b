"""Command-line plumbing both nodes share: scenario, DBC, bus and log options; one-line errors.

Exit codes: 0 success, 2 bad input (scenario, DBC, bus options, log path), 3 fault at run time (a silent
peer, the safe state), 4 (``hrg-run``) the run ended but its loops did not hold lock, 130 interrupted.

Results are strict JSON (RFC 8259): a non-finite number is written as ``null`` (NaN) or the string
``"inf"`` / ``"-inf"`` (a time that never comes, e.g. ``controller.theta_hold_until_s``), never as the
``NaN``/``Infinity`` literals strict parsers refuse.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from pathlib import Path
from typing import Any, Callable, Protocol

import can
import numpy as np

from hrg_wire import headroom
from hrg_wire.contract import Contract, ContractError

from . import preflight, provenance, scenario
from .bus import BusError, add_bus_arguments, bus_config, check_bus_config, describe, open_bus_config
from .logwriters import open_writer
from .preflight import OutputError
from .scenario import ScenarioError

EXIT_OK, EXIT_USAGE, EXIT_FAULT, EXIT_UNLOCKED, EXIT_INTERRUPTED = 0, 2, 3, 4, 130
INPUT_ERRORS = (ScenarioError, ContractError, BusError, OutputError)


def add_node_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", metavar="TOML", help="scenario file (default: Table-1 defaults)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scenario key, e.g. --set plant.split_hz=0.5 (repeatable)")
    parser.add_argument("--dbc", metavar="PATH", help="DBC contract (default: the bundled hrg.dbc)")
    parser.add_argument("--results", metavar="JSON", help="write this node's results here")
    parser.add_argument("--trace", metavar="NPZ", help="write this node's decimated traces here")
    parser.add_argument("--log", metavar="FILE", help="log every frame sent and received; format by "
                        "extension as python-can's can.Logger (.asc, .blf, .csv, .log, .mf4, .trc, ...)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    parser.add_argument("--check", action="store_true", help="check the scenario, DBC, output paths, log and "
                        "bus options, then exit (0 if usable) without opening the bus")
    parser.add_argument("--check-each", action="store_true", help="read {name: {key: value}} scenarios as JSON "
                        "on stdin, check each as --check does (the first failure is the error, named), print "
                        "{name: resolved values} as JSON on stdout; opens no bus, writes nothing")
    add_bus_arguments(parser)


def open_logger(path: str | None) -> can.Listener | None:
    if not path:
        return None
    try:
        return open_writer(path)
    except Exception as exc:  # unknown suffix (ValueError), bad directory (OSError), missing extra
        raise BusError(f"--log {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None


def check_logger(path: str | None) -> None:
    """Raise :class:`BusError` unless python-can can write a log of this name there (nothing is left
    behind; :func:`hrg_node.preflight.check_log`)."""
    preflight.check_log(path)


def strict(obj: Any) -> Any:
    """``obj`` with every non-finite float made strict-JSON: NaN -> None, +-inf -> "inf" / "-inf"."""
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    if isinstance(obj, np.generic):
        return strict(obj.item())
    return obj


def dumps(obj: Any) -> str:
    return json.dumps(strict(obj), indent=2, allow_nan=False)


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as strict JSON, atomically (a reader never sees half a file); a result (a dict) gets
    its ``provenance`` block (:mod:`hrg_node.provenance`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(dumps(provenance.stamp(obj)) + "\n")
    os.replace(tmp, path)


def guarded(prog: str, body: Callable[[], int]) -> int:
    """Run ``body``; input errors become one ``prog: error: ...`` line and exit code 2."""
    try:
        return body()
    except INPUT_ERRORS as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where the program is, like SIGINT's KeyboardInterrupt."""


def raise_on_signals() -> None:
    """SIGTERM and SIGHUP interrupt the program as SIGINT does (so ``timeout N prog`` and a closed terminal
    stop it through the same clean-up: children stopped, results written, exit 130)."""
    def handler(signum, frame):
        raise Interrupted(signal.Signals(signum).name)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)


class Node(Protocol):
    def run(self) -> dict[str, Any]: ...
    def traces(self) -> dict[str, np.ndarray]: ...


NodeFactory = Callable[[can.BusABC, Contract, dict, "can.Listener | None", bool], Node]


def node_main(prog: str, description: str, schema: scenario.Schema,
              resolve_cfg: Callable[[dict[str, Any]], dict[str, Any]], make_node: NodeFactory,
              argv: list[str] | None = None) -> int:
    """The command line of a bus node: parse, check the scenario and DBC, open bus and log, run the node,
    write its results (with the configuration used) and traces."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    provenance.add_version_argument(parser, prog)
    add_node_arguments(parser)
    parser.add_argument("--help-keys", action="store_true", help="list the scenario keys this node reads")
    args = parser.parse_args(argv)
    if args.help_keys:
        print(scenario.describe(schema))
        return EXIT_OK
    raise_on_signals()
    return guarded(prog, lambda: _run_node(prog, args, resolve_cfg, make_node))


def check_each(resolve_cfg: Callable[[dict[str, Any]], dict[str, Any]], text: str) -> dict[str, Any]:
    """Resolve every scenario of ``{name: flat}`` (JSON); the first failure is one line naming its run
    (none for the name ""), as :class:`ScenarioError`."""
    try:
        runs = json.loads(text)
    except ValueError as exc:
        raise ScenarioError(f"--check-each: stdin is not JSON: {exc}") from None
    if not isinstance(runs, dict) or not all(isinstance(v, dict) for v in runs.values()):
        raise ScenarioError("--check-each: expected {name: {key: value}} on stdin")
    return scenario.resolve_each(resolve_cfg, runs)


def _run_node(prog: str, args: argparse.Namespace, resolve_cfg, make_node: NodeFactory) -> int:
    if args.check_each:
        print(json.dumps(check_each(resolve_cfg, sys.stdin.read())))
        return EXIT_OK
    cfg = resolve_cfg(scenario.load(args.scenario, args.overrides))
    contract = Contract.load(args.dbc)
    headroom.check(contract, cfg)
    if args.results:
        preflight.check_output_file(args.results, "--results")
    if args.trace:
        preflight.check_output_file(args.trace, "--trace")
    check_logger(args.log)
    check_bus_config(bus_config(args))
    if args.check:
        return EXIT_OK
    logger = open_logger(args.log)
    bus_cfg = bus_config(args)
    bus = open_bus_config(bus_cfg)
    bus_text = f"bus {describe(bus_cfg)}"
    if not args.quiet:
        print(f"{prog}: {bus_text}", file=sys.stderr, flush=True)
    node = make_node(bus, contract, cfg, logger, args.quiet)
    interrupted = None
    try:
        results = node.run()
    except KeyboardInterrupt as exc:  # SIGINT, or SIGTERM/SIGHUP (raise_on_signals): results all the same
        interrupted = str(exc) or "SIGINT"
        results = node.results()
        results["error"] = f"interrupted ({interrupted})"
        results["interrupted"] = interrupted
    finally:
        bus.shutdown()
        if logger is not None:
            logger.stop()
    results["config"] = cfg
    results["bus"] = {k: v for k, v in bus_cfg.items() if k != "can_filters"}
    if args.results:
        write_json(args.results, results)
    if args.trace:
        Path(args.trace).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(args.trace, **node.traces())
    if interrupted:
        print(f"{prog}: interrupted ({interrupted})", file=sys.stderr)
        return EXIT_INTERRUPTED
    if results["error"]:
        print(f"{prog}: error: {results['error']}", file=sys.stderr)
        return EXIT_FAULT
    return EXIT_OK
