"""CRTP, the Crazyflie's radio protocol, as the virtual Crazyflie speaks it: port numbers, the log
and parameter value types, error codes, and the packet helpers (header byte, console text, the
high-rate streams, value packing, TOC checksums).

A packet is a header byte ``port << 4 | 0x0C | channel`` and up to 30 bytes of payload (one
datagram on cflib's ``udp://`` driver).

Example::

    pk = packet(PORT_LINK, 1, BANNER)          # the link service's source reply
    assert is_stream(pk[0], outgoing=True) is False
"""

from __future__ import annotations

import struct
import zlib

# -- CRTP ports and channels (the firmware's numbering) ----------------------------------------
PORT_CONSOLE = 0
PORT_PARAM = 2
PORT_COMMANDER = 3
PORT_MEM = 4
PORT_LOG = 5
PORT_LOCALIZATION = 6
PORT_GENERIC = 7
PORT_HL = 8
PORT_SUPERVISOR = 9
PORT_PLATFORM = 13
PORT_LINK = 15

#: The banner of the link service's source channel (cflib asks for the protocol version on it).
BANNER = b"Bitcraze Crazyflie"

# Log and param value types: code -> struct format (the firmware's numbering).
LOG_TYPES = {1: "<B", 2: "<H", 3: "<I", 4: "<b", 5: "<h", 6: "<i", 7: "<f", 8: "<e"}
PARAM_TYPES = {
    0x08: "<B",
    0x09: "<H",
    0x0A: "<I",
    0x0B: "<Q",
    0x00: "<b",
    0x01: "<h",
    0x02: "<i",
    0x03: "<q",
    0x05: "<e",
    0x06: "<f",
    0x07: "<d",
}
PARAM_READ_ONLY = 0x40
LOG_MAX_PAYLOAD = 26
LOG_MAX_BLOCKS = 16
ENOENT, E2BIG, ENOMEM, EEXIST, ENOEXEC = 2, 7, 12, 17, 8

#: Payload bytes of one packet.
MAX_PAYLOAD = 30


def packet(port: int, channel: int, payload: bytes) -> bytes:
    """One packet: the header byte (``port``, ``channel``, the link bits) and ``payload``."""
    return bytes([(port & 0x0F) << 4 | 0x0C | (channel & 0x03)]) + payload


def console_packets(text: str) -> list[bytes]:
    """A console line (``text`` and a newline) in packets of at most ``MAX_PAYLOAD`` bytes."""
    raw = (text + "\n").encode()
    return [
        packet(PORT_CONSOLE, 0, raw[k : k + MAX_PAYLOAD]) for k in range(0, len(raw), MAX_PAYLOAD)
    ]


def is_stream(header: int, outgoing: bool) -> bool:
    """Whether a packet belongs to a high-rate stream (subject to the loss knob)."""
    port, channel = header >> 4, header & 0x03
    if outgoing:
        return (port == PORT_LOG and channel == 2) or (port == PORT_LINK and channel == 0)
    return (
        port == PORT_COMMANDER
        or (port == PORT_GENERIC and channel == 0)
        or port == PORT_LOCALIZATION
        or (port == PORT_LINK and channel == 0)
    )


def int_range(fmt: str) -> tuple[int, int]:
    """The values an integer struct format ``fmt`` holds, ``(lowest, highest)``."""
    bits = 8 * struct.calcsize(fmt)
    if fmt[-1].isupper():
        return 0, (1 << bits) - 1
    return -(1 << (bits - 1)), (1 << (bits - 1)) - 1


def pack_value(fmt: str, value: float) -> bytes:
    """``value`` packed as struct format ``fmt`` (a float format, or an integer one)."""
    if fmt in ("<f", "<d", "<e"):
        return struct.pack(fmt, float(value))
    return struct.pack(fmt, int(value))


def toc_crc(kind: bytes, items: list[tuple[int, str, str]]) -> int:
    """The checksum of a table of contents (``(type, group, name)`` items): cflib's TOC cache key."""
    blob = kind + b"".join(bytes([t]) + f"{g}.{n};".encode() for t, g, n in items)
    return zlib.crc32(blob) & 0xFFFFFFFF
