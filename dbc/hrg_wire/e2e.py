"""AUTOSAR E2E protection, profile 5: the pure core (no I/O), used by both nodes through the contract.

Profile 5 (AUTOSAR Classic Platform, E2E Library SWS / E2E Protocol PRS, "E2E Profile 5") protects one
CAN (FD) frame of fixed length with a 3-byte header at a byte-aligned bit ``offset``:

- ``Data[offset/8 + 0..1]``: CRC-16, **little endian** (low byte first);
- ``Data[offset/8 + 2]``: an 8-bit sequence counter, incremented by the sender after each protected frame
  (0xFF wraps to 0x00);
- the CRC is CRC-16/CCITT-FALSE (polynomial 0x1021, start value 0xFFFF, not reflected, no final XOR; the
  AUTOSAR ``Crc_CalculateCRC16``), computed over the frame's bytes *before* the CRC
  (``Data[0 : offset/8]``), then the bytes *after* it (``Data[offset/8 + 2 : length]``, the counter
  included), then the 16-bit Data ID as two implicit bytes, low byte first, high byte second.  The Data
  ID is never sent: a frame of another message (another Data ID) fails the check (masquerade).
  ``binascii.crc_hqx(data, crc)`` is exactly this CRC, continued from ``crc``.
- **Run-bound** (this contract's extension, docs/firmware.md section 2): where a run nonce is given, the CRC
  continues after the Data ID over the nonce's four bytes, least significant first, so that a frame of
  another run (another nonce: an old log replayed, a second emulator) fails the check.  With no nonce it is
  plain profile 5.

The receiver's check (``E2E_P05Check``) classifies each received frame against the counter of the last
frame whose CRC was right (initially 0xFF, so that a first counter of 0 is OK):

============== ============================================================================
ERROR          the CRC is wrong (the stored counter is left as it was)
REPEATED       CRC right, counter equal to the stored one (delta 0): no new data
OK             CRC right, delta 1
OKSOMELOST     CRC right, 1 < delta <= max_delta_counter: frames were lost, data usable
WRONGSEQUENCE  CRC right, delta > max_delta_counter (an old, replayed or far-out frame)
NONEWDATA      no frame arrived when one was due (the caller reports it: :meth:`Receiver.no_new_data`)
============== ============================================================================

and stores the received counter on every frame whose CRC is right (delta counted modulo 256).

On top of the check, a receiver takes a frame as **new data** (:meth:`Receiver.fresh`) only if its CRC is
right and its counter is not that of the frame it took last, and either

- the counter is ahead of the last frame it *took* by 1..max_delta_counter, or
- the check says OK or OKSOMELOST (two CRC-valid frames in sequence: how a receiver that starts late, or
  after a gap longer than max_delta_counter frames, takes up the stream again).

The check alone would not do: it stores the counter of every CRC-valid frame, so one replayed old frame
rewinds it, the genuine frame after it comes out WRONGSEQUENCE, and a copy of the last frame taken would
then come out OK.  What E2E cannot tell apart is a node that builds valid frames with the next counter on
purpose (that takes authentication, e.g. AUTOSAR SecOC); the nodes' own cycle counters (``Counter``,
``CounterEcho``) then still reject frames for other cycles.

The test vectors in ``docs/firmware.md`` and the C reference in ``examples/e2e/`` are checked against
this module and against cantools' independent profile-5 CRC (``cantools.autosar.end_to_end``).
"""

from __future__ import annotations

from binascii import crc_hqx

CRC_START = 0xFFFF           # AUTOSAR Crc_CalculateCRC16 start value
COUNTER_MODULO = 0x100       # profile 5: 8-bit counter
INITIAL_RX_COUNTER = 0xFF    # E2E_P05CheckInit: so that a first counter of 0 is OK
HEADER_BYTES = 3             # CRC (2) + counter (1)

OK, REPEATED, OK_SOME_LOST, WRONG_SEQUENCE, ERROR, NO_NEW_DATA = (
    "ok", "repeated", "ok_some_lost", "wrong_sequence", "error", "no_new_data")
STATUSES = (OK, OK_SOME_LOST, REPEATED, WRONG_SEQUENCE, ERROR, NO_NEW_DATA)
# The statuses as numbers (their index in STATUSES), for the sequence's cores, which compiled code calls too
OK_CODE, OK_SOME_LOST_CODE, REPEATED_CODE, WRONG_SEQUENCE_CODE, ERROR_CODE, NO_NEW_DATA_CODE = range(6)
STATUS_CODES = {status: code for code, status in enumerate(STATUSES)}
# E2E_P05CheckStatusType values, for reports that want AUTOSAR's numbers
AUTOSAR_STATUS_CODE = {OK: 0x00, NO_NEW_DATA: 0x01, ERROR: 0x07, REPEATED: 0x08, OK_SOME_LOST: 0x20,
                       WRONG_SEQUENCE: 0x40}


def implicit_bytes(data_id: int, nonce: int | None = None) -> bytes:
    """The bytes the CRC covers after the frame's own.

    :param data_id: the message's E2E Data ID (16 bit)
    :param nonce: the run nonce (32 bit), or None for plain profile 5
    :returns: the Data ID, low byte first, then the nonce's four bytes, least significant first, where there is one
    """
    tail = bytes((data_id & 0xFF, (data_id >> 8) & 0xFF))
    return tail if nonce is None else tail + (nonce & 0xFFFFFFFF).to_bytes(4, "little")


def crc(data: bytes | bytearray, offset_byte: int, data_id: int, nonce: int | None = None) -> int:
    """The profile-5 CRC of a frame (E2E_P05ComputeCRC), bound to a run if a nonce is given.

    :param data: the frame's data bytes
    :param offset_byte: where the E2E header starts [byte]
    :param data_id: the message's E2E Data ID
    :param nonce: the run nonce, or None for plain profile 5
    :returns: the CRC-16/CCITT-FALSE over the bytes before the header, those after its CRC and the implicit bytes
    """
    value = crc_hqx(data[:offset_byte], CRC_START) if offset_byte else CRC_START
    value = crc_hqx(data[offset_byte + 2:], value)
    return crc_hqx(implicit_bytes(data_id, nonce), value)


def protect(data: bytearray, offset_byte: int, data_id: int, counter: int, nonce: int | None = None) -> bytearray:
    """Write a counter and then the CRC into a frame's E2E header (E2E_P05Protect without its state).

    :param data: the frame's data bytes, changed in place
    :param offset_byte: where the E2E header starts [byte]
    :param data_id: the message's E2E Data ID
    :param counter: the sequence counter (taken modulo 256)
    :param nonce: the run nonce, or None for plain profile 5
    :returns: ``data``
    """
    data[offset_byte + 2] = counter & 0xFF
    value = crc(data, offset_byte, data_id, nonce)
    data[offset_byte] = value & 0xFF
    data[offset_byte + 1] = value >> 8
    return data


def received_crc(data: bytes | bytearray, offset_byte: int) -> int:
    """The CRC a frame carries.

    :param data: the frame's data bytes
    :param offset_byte: where the E2E header starts [byte]
    :returns: the header's CRC (little endian)
    """
    return data[offset_byte] | (data[offset_byte + 1] << 8)


def status_code(crc_right: bool, received: int, counter: int, max_delta: int) -> int:
    """E2E_P05Check's verdict on one frame (:meth:`Receiver.check`), on numbers: the plain-Python core that
    compiled code calls too (:class:`hrg_wire.compiled.Unpacker`).

    :param crc_right: whether the frame's CRC is right
    :param received: its counter
    :param counter: the stored counter (of the last frame whose CRC was right)
    :param max_delta: the largest counter step still OKSOMELOST
    :returns: the status's code (its index in :data:`STATUSES`); the stored counter becomes ``received`` unless
        it is :data:`ERROR_CODE`
    """
    if not crc_right:
        return ERROR_CODE
    delta = (received - counter) % COUNTER_MODULO
    if delta > max_delta:
        return WRONG_SEQUENCE_CODE
    if delta == 0:
        return REPEATED_CODE
    if delta == 1:
        return OK_CODE
    return OK_SOME_LOST_CODE


def fresh_code(code: int, received: int, taken: int, max_delta: int) -> bool:
    """Whether a checked frame may be taken as new data (:meth:`Receiver.fresh`, the module doc's rule), on
    numbers: the plain-Python core that compiled code calls too.

    :param code: :func:`status_code`'s verdict on it
    :param received: its counter
    :param taken: the counter of the last frame taken, -1 for none yet
    :param max_delta: the largest counter step still OKSOMELOST
    :returns: True if its CRC is right, its counter not the last taken one's, and it is ahead of that by at most
        max_delta or in sequence by the check
    """
    if code == ERROR_CODE:
        return False
    if taken >= 0:
        ahead = (received - taken) % COUNTER_MODULO
        if ahead == 0:
            return False
        if ahead <= max_delta:
            return True
    return code == OK_CODE or code == OK_SOME_LOST_CODE


class Sender:
    """E2E_P05Protect's state: the next counter to send, and the run nonce the frames are bound to.

    :param offset_byte: where the E2E header starts [byte]
    :param data_id: the message's E2E Data ID
    :param nonce: the run nonce, or None for plain profile 5
    """

    __slots__ = ("offset_byte", "data_id", "counter", "nonce")

    def __init__(self, offset_byte: int, data_id: int, nonce: int | None = None):
        self.offset_byte = offset_byte
        self.data_id = data_id
        self.counter = 0
        self.nonce = nonce

    def protect(self, data: bytearray) -> bytearray:
        """Protect a frame with the next counter, and count on.

        :param data: the frame's data bytes, changed in place
        :returns: ``data``
        """
        protect(data, self.offset_byte, self.data_id, self.counter, self.nonce)
        self.counter = (self.counter + 1) % COUNTER_MODULO
        return data


class Receiver:
    """E2E_P05Check's state and the count of each status it returned.

    :param offset_byte: where the E2E header starts [byte]
    :param data_id: the message's E2E Data ID
    :param max_delta_counter: the largest counter step still OKSOMELOST (the message's ``E2EMaxDeltaCounter``)
    :param nonce: the run nonce, or None for plain profile 5
    """

    __slots__ = ("offset_byte", "data_id", "max_delta", "nonce", "counter", "taken", "counts")

    def __init__(self, offset_byte: int, data_id: int, max_delta_counter: int, nonce: int | None = None):
        self.offset_byte = offset_byte
        self.data_id = data_id
        self.max_delta = max_delta_counter
        self.nonce = nonce
        self.counter = INITIAL_RX_COUNTER
        self.taken: int | None = None   # counter of the last frame taken as new data
        self.counts = dict.fromkeys(STATUSES, 0)

    def check(self, data: bytes | bytearray) -> str:
        """The status of one received frame (E2E_P05Check), counted; the stored counter follows every right CRC.

        :param data: the frame's data bytes (the caller has checked its length)
        :returns: one of :data:`STATUSES` but :data:`NO_NEW_DATA`
        """
        o = self.offset_byte
        received = data[o + 2]
        return self.book(status_code(received_crc(data, o) == crc(data, o, self.data_id, self.nonce), received,
                                     self.counter, self.max_delta), received)

    def book(self, code: int, received: int) -> str:
        """Keep one frame's verdict as :meth:`check` does: the stored counter follows a right CRC, the status counted.

        :param code: the frame's :func:`status_code`
        :param received: its counter
        :returns: the status, one of :data:`STATUSES`
        """
        if code != ERROR_CODE:
            self.counter = received
        status = STATUSES[code]
        self.counts[status] += 1
        return status

    def fresh(self, data: bytes | bytearray, status: str) -> bool:
        """Whether a checked frame may be taken as new data (the rule of the module's doc: :func:`fresh_code`).

        :param data: the frame's data bytes
        :param status: what :meth:`check` returned for it
        :returns: True if its CRC is right, its counter not the last taken one's, and it is ahead of that by at most
            max_delta_counter or in sequence by the check
        """
        return fresh_code(STATUS_CODES[status], data[self.offset_byte + 2], -1 if self.taken is None else self.taken,
                          self.max_delta)

    def take(self, data: bytes | bytearray) -> None:
        """Record that this frame was taken as new data.

        :param data: the frame's data bytes
        """
        self.taken = data[self.offset_byte + 2]

    def no_new_data(self) -> str:
        """A frame was due and none arrived (E2E_P05Check with NewDataAvailable = FALSE), counted.

        :returns: :data:`NO_NEW_DATA`
        """
        self.counts[NO_NEW_DATA] += 1
        return NO_NEW_DATA
