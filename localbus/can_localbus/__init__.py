"""python-can-localbus: a CAN bus between the processes of one user on one Linux host, for python-can.

``can.Bus(interface="localbus", channel="NAME")`` in any number of processes: every bus opened on
``NAME`` by the same user (or a group it names) is a member of the same bus; other users' processes are
refused by the kernel's credentials.  Serverless (abstract AF_UNIX datagram sockets: no files, no
network, no root), lossless for members that keep up (frames held for a member that reads late, never
waited for; one that falls behind is reported and evicted, never dropped unnoticed), CAN FD.  With
``bitrate=`` (and ``data_bitrate=``) a real bus's timing: each frame delivered after its exact wire time, one
at a time on the channel, the lowest identifier first (one shared-memory file per channel).  Beside python-can's
``send``/``recv``, a raw API without ``can.Message`` objects: ``send_frame``, ``recv_frame``.  See README.md.
"""

from .bus import DEFAULT_CHANNEL, SEND_TIMEOUT_S, LocalBus
from .members import CHANNEL_RULE, ChannelClaimed, check_channel, claim
from .wire import FLAGS

__version__ = "0.1.0"
__all__ = ["CHANNEL_RULE", "ChannelClaimed", "DEFAULT_CHANNEL", "FLAGS", "LocalBus", "SEND_TIMEOUT_S", "check_channel",
           "claim"]
