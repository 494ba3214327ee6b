"""python-can-localbus: a CAN bus between the processes of one Linux host, for python-can.

``can.Bus(interface="localbus", channel="NAME")`` in any number of processes: every bus opened on
``NAME`` is a member of the same bus.  Serverless (abstract AF_UNIX datagram sockets: no files, no
network, no root), lossless (back-pressure; a frame a member could not take is reported, never dropped
unnoticed), CAN FD.  See README.md.
"""

from .bus import DEFAULT_CHANNEL, SEND_TIMEOUT_S, LocalBus
from .members import CHANNEL_RULE, check_channel

__version__ = "0.1.0"
__all__ = ["CHANNEL_RULE", "DEFAULT_CHANNEL", "LocalBus", "SEND_TIMEOUT_S", "check_channel"]
