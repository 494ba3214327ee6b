"""Opening the bus, the python-can way, with the project's safe embedded default.

Bus options come from python-can's own ``can.cli.add_bus_arguments`` (``-i/--interface``, ``-c/--channel``,
``--bus-kwargs``...), then from python-can's configuration files and ``CAN_*`` environment variables, as
``can.Bus`` reads them.  Only when none of those names an interface is the embedded default used:
``udp_multicast`` on the IPv4 group below with ``hop_limit=0``, so no frame leaves the machine and no root
or kernel module is needed.  Whatever names ``udp_multicast``, a missing hop limit is set to 0, never left
at python-can's default of 1 (which sends every frame onto the network).
"""

from __future__ import annotations

import argparse
import random
import socket
from typing import Any

import can
import can.cli
from can.interfaces.udp_multicast import UdpMulticastBus

EMBEDDED_INTERFACE = "udp_multicast"
EMBEDDED_CHANNEL = UdpMulticastBus.DEFAULT_GROUP_IPv4
SAFE_HOP_LIMIT = 0  # datagrams stay on this host


class BusError(Exception):
    """The bus could not be opened; the message is one line."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """python-can's bus options (same flags as ``python -m can.logger`` and ``cantools monitor``)."""
    can.cli.add_bus_arguments(parser, group_title="bus (python-can options; default: embedded "
                                                  "udp_multicast, hop_limit=0)")


def bus_config(namespace: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments ``can.Bus`` will get, after defaults; config files still fill the rest."""
    explicit: dict[str, Any] = {}
    for key in ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing", "can_filters"):
        if key in namespace:
            explicit[key] = getattr(namespace, key)
    explicit.update(getattr(namespace, "bus_kwargs", {}) or {})
    file_config = configured()
    cfg: dict[str, Any] = {"fd": True}  # the contract is CAN FD
    if "interface" not in explicit and not file_config.get("interface"):
        cfg.update(interface=EMBEDDED_INTERFACE, channel=EMBEDDED_CHANNEL)
    cfg.update(explicit)
    interface = cfg.get("interface") or file_config.get("interface")
    if interface == EMBEDDED_INTERFACE and "hop_limit" not in cfg and "hop_limit" not in file_config:
        cfg["hop_limit"] = SAFE_HOP_LIMIT
    return cfg


def configured() -> dict[str, Any]:
    """What python-can's own configuration gives (``can.rc``, ``CAN_*`` environment, config files), in its
    order of precedence, without the defaults ``can.Bus`` adds."""
    merged: dict[str, Any] = {}
    for source in (can.rc, can.util.load_environment_config(), can.util.load_file_config()):
        source = dict(source)
        if "bustype" in source and not source.get("interface"):
            source["interface"] = source.pop("bustype")
        for key, value in source.items():
            merged.setdefault(key, value)
    return merged


def open_bus(namespace: argparse.Namespace) -> can.BusABC:
    """Open the bus described by the parsed python-can options (see :func:`bus_config`)."""
    cfg = bus_config(namespace)
    try:
        return can.Bus(**cfg)
    except Exception as exc:  # python-can raises many types (CanError, OSError, ImportError, ValueError)
        raise BusError(f"cannot open bus {describe(cfg)}: {_one_line(exc)}") from None


def describe(cfg: dict[str, Any]) -> str:
    parts = [f"{k}={v}" for k, v in cfg.items() if k not in ("can_filters",)]
    return "(" + ", ".join(parts) + ")"


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def free_udp_port() -> int:
    """A UDP port no socket on this host is bound to right now, for a run's private multicast bus."""
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randint(20000, 60999)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("", port))
            except OSError:
                continue
            return port
    raise BusError("no free UDP port found for the run's bus")
