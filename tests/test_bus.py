"""hrg_node.bus: a bus configuration checked through python-can's public API (load_config, BACKENDS, signatures)."""

from __future__ import annotations

import pytest

from hrg_node import bus
from hrg_node.bus import BusError, check_bus_config, effective_bus_config

GROUP = "239.74.163.2"


@pytest.fixture(autouse=True)
def no_can_configuration(monkeypatch, tmp_path):
    """No CAN_* variable and no config file of the caller's (python-can reads ~/.canrc and the like)."""
    import os
    for name in [n for n in os.environ if n.startswith("CAN_")]:
        monkeypatch.delenv(name)
    monkeypatch.setenv("HOME", str(tmp_path))


def test_configuration_is_python_cans_merge(monkeypatch):
    """The given keys first, then the CAN_* environment; strings cast as python-can casts them."""
    monkeypatch.setenv("CAN_CONFIG", '{"port": "47001", "hop_limit": "0", "receive_own_messages": "true"}')
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    eff = effective_bus_config({"channel": GROUP, "hop_limit": 1})
    assert eff["interface"] == "udp_multicast"
    assert eff["port"] == 47001 and eff["hop_limit"] == 1 and eff["receive_own_messages"] is True


def test_config_file_key_is_named_as_such(tmp_path):
    (tmp_path / ".canrc").write_text("[default]\ninterface = udp_multicast\nbogus = 1\n")
    assert bus.names_interface()
    with pytest.raises(BusError, match="'bogus' \\(from python-can's configuration"):
        check_bus_config({"channel": GROUP})


def test_unknown_key_refused_on_a_strict_interface():
    with pytest.raises(BusError, match="'bogus' is not accepted by interface udp_multicast \\(known: .*hop_limit"):
        check_bus_config({"interface": "udp_multicast", "channel": GROUP, "bogus": 1})


def test_other_interfaces_check_named_parameters_and_pass_the_rest():
    """slcan (importable without its driver) takes **kwargs its signature does not list: passed on unchecked;
    its named parameters are checked for the type the signature states."""
    assert "slcan" not in bus.STRICT_INTERFACES
    eff = check_bus_config({"interface": "slcan", "channel": "/dev/nosuchtty", "bogus": 1, "tty_baudrate": "9600"})
    assert eff["bogus"] == 1 and eff["tty_baudrate"] == 9600
    with pytest.raises(BusError, match="tty_baudrate: expected an integer"):
        check_bus_config({"interface": "slcan", "channel": "/dev/nosuchtty", "tty_baudrate": "fast"})


def test_backend_class_from_the_registry():
    from can.interfaces import BACKENDS
    from can_localbus import LocalBus
    assert BACKENDS["localbus"] == ("can_localbus", "LocalBus")  # the can.interface entry point
    assert bus.bus_class("localbus") is LocalBus
    with pytest.raises(BusError, match="not one of python-can's"):
        bus.bus_class("nosuch")
