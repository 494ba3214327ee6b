"""Fixtures: buses on a channel of their own, for the interface under test and python-can's ``virtual``.

Imported by the test modules (``from localbus_fixtures import ...``), not a conftest.py: these tests run
alone (``pytest localbus/tests``) and beside another project's tests, whose conftest.py they must not
shadow."""

from __future__ import annotations

import itertools
import os

import can
import pytest

_channels = itertools.count()


def fresh_channel(tag: str = "t") -> str:
    return f"{tag}-{os.getpid()}-{next(_channels)}"


class Buses:
    """Opens buses of one interface on one channel of the test's own, with ``options`` unless a call gives
    its own; all are shut down after the test."""

    def __init__(self, interface: str, **options):
        self.interface, self.options = interface, options
        self.channel = fresh_channel(interface)
        self.opened: list[can.BusABC] = []

    def __call__(self, **kwargs) -> can.BusABC:
        bus = can.Bus(interface=self.interface, channel=kwargs.pop("channel", self.channel),
                      **{**self.options, **kwargs})
        self.opened.append(bus)
        return bus

    def close(self) -> None:
        for bus in self.opened:
            bus.shutdown()


@pytest.fixture(params=["virtual", "localbus", "localbus-polling"])
def buses(request):
    """The conformance fixture: the same test against python-can's ``virtual`` (the reference), ``localbus``
    and ``localbus`` with ``poll_us`` (receives poll before they sleep)."""
    interface, _, polling = request.param.partition("-")
    b = Buses(interface, **({"poll_us": 300} if polling else {}))
    yield b
    b.close()


@pytest.fixture
def localbuses():
    b = Buses("localbus")
    yield b
    b.close()
