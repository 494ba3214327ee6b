"""Another user's process on a localbus channel, with nothing but the standard library (as in issue #20: user
``nobody``, the system's Python, no python-can): ``python intruder.py CHANNEL VICTIM``.

It binds a data socket and a control socket under the channel with valid member names, hints every bus of
the channel (HELLO), writes one valid frame (id 0x666) to the victim's data socket, prints ``ready``, then
counts the datagrams it receives for 1 s and prints that count."""

import os
import select
import socket
import struct
import sys
import time

channel, victim = sys.argv[1], sys.argv[2]
me = f"{os.getpid()}.deadbeef"
data = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
data.bind(f"\0can_localbus/{channel}/{me}".encode())
ctl = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
ctl.bind(f"\0can_localbus.ctl/{channel}/{me}".encode())
with open("/proc/net/unix") as f:
    names = [line.split()[-1] for line in f if f"@can_localbus.ctl/{channel}/" in line]
for name in names:
    try:
        ctl.sendto(bytes((0x4C, 1)) + me.encode(), b"\0" + name[1:].encode())
    except OSError:
        pass
frame = struct.pack("!BBBBId", 0x4C, 0, 1, 0, 0x666, time.time()) + b"\x01"
data.sendto(frame, f"\0can_localbus/{channel}/{victim}".encode())
print("ready", flush=True)
heard, end = 0, time.monotonic() + 1.0
while (left := end - time.monotonic()) > 0:
    if select.select([data], [], [], left)[0]:
        data.recv(256)
        heard += 1
print(heard, flush=True)
