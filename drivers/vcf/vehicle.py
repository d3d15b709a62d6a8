"""One virtual Crazyflie on the wire: the CRTP services (link, platform, log, param, mem,
commander, generic and high-level setpoints, supervisor, localization) on top of its
:class:`~drivers.vcf.firmware.Firmware`, without any I/O. :class:`~drivers.vcf.server.VcfServer`
carries its packets over UDP; :mod:`drivers.vcf` tabulates what each port answers.

Example::

    v = VirtualCrazyflie("cf1")
    replies = v.receive(0.0, packet(PORT_PLATFORM, 1, bytes([0])))   # the protocol version
    telemetry = v.poll(0.01)                                          # log blocks due now
"""

from __future__ import annotations

import collections
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field

from drivers.vcf.crtp import (
    BANNER,
    E2BIG,
    EEXIST,
    ENOENT,
    ENOEXEC,
    ENOMEM,
    LOG_MAX_BLOCKS,
    LOG_MAX_PAYLOAD,
    LOG_TYPES,
    PARAM_READ_ONLY,
    PORT_COMMANDER,
    PORT_GENERIC,
    PORT_HL,
    PORT_LINK,
    PORT_LOCALIZATION,
    PORT_LOG,
    PORT_MEM,
    PORT_PARAM,
    PORT_PLATFORM,
    PORT_SUPERVISOR,
    console_packets,
    int_range,
    pack_value,
    packet,
    toc_crc,
)
from drivers.vcf.firmware import IS_FLYING_HYSTERESIS_S, Firmware, VcfFaults, VcfTracking


@dataclass
class _LogBlock:
    ident: int
    items: list[tuple[int, int]] = field(default_factory=list)  # (variable index, fetch type)
    period_s: float = 0.1
    started: bool = False
    next_s: float = 0.0


class VirtualCrazyflie(Firmware):
    """One virtual vehicle: the CRTP protocol and the firmware model, without any I/O.

    ``start`` is the pose on the floor at power-on ``(x_m, y_m, yaw_rad)``. ``protocol_version``
    is what the platform service reports (cflib uses the supervisor port from 12 on, legacy
    fallbacks below; below 12 the vehicle has no supervisor port, as that firmware had none).
    ``auto_arm`` arms the vehicle by itself after the pre-flight checks (as brushed Crazyflie 2.x
    firmware does); off, arming must be requested. An auto-arming vehicle accepts a disarm and
    arms itself again at the supervisor's next pass, as the firmware's supervisor does: it stays
    armed. ``faults.missing_log`` leaves log groups or variables out of its TOC.
    ``landed_hysteresis_s`` is the firmware's 2 s before a vehicle with idle motors is no longer
    "flying"; tests may shorten it. ``tracking`` is how its controllers track setpoints
    (:class:`~drivers.vcf.firmware.VcfTracking`; ``EXACT_TRACKING``: the sim's unicycle). The vehicle is driven by :meth:`receive` and :meth:`poll`
    with a time ``now`` (s, monotonic) from its server, which also owns the lock.
    """

    def __init__(
        self,
        name: str = "vcf",
        start: Sequence[float] = (0.0, 0.0, 0.0),
        faults: VcfFaults | None = None,
        *,
        protocol_version: int = 12,
        auto_arm: bool = False,
        landed_hysteresis_s: float = IS_FLYING_HYSTERESIS_S,
        tracking: VcfTracking | None = None,
    ) -> None:
        self.protocol_version = int(protocol_version)
        super().__init__(
            name,
            start,
            faults,
            auto_arm=auto_arm,
            landed_hysteresis_s=landed_hysteresis_s,
            tracking=tracking,
        )
        full = self.log_variables()
        for entry in self.faults.missing_log:
            if not any(entry in (g, f"{g}.{n}") for g, n, *_ in full):
                raise ValueError(
                    f"missing_log: {entry!r} is no log group or variable of the vcf (it logs "
                    f"{', '.join(sorted({g for g, *_ in full}))})"
                )
        table = [row for row in full if self.faults.logs(row[0], row[1])]
        self._log_vars = [(g, n, t) for g, n, t, _ in table]
        self._log_getters = [f for *_, f in table]
        self._log_crc = toc_crc(b"log", [(t, g, n) for (g, n, t) in self._log_vars])
        self._param_crc = toc_crc(b"param", [(p[2], p[0], p[1]) for p in self._params])

    def reboot(self, now: float) -> None:
        """Power-cycle: back on the floor at the start pose, unlocked, battery as configured;
        no log blocks, the packet counts from zero."""
        super().reboot(now)
        self._blocks: dict[int, _LogBlock] = {}
        self.packets_in = 0
        self.packets_out = 0
        #: The one-shot commands received, ``(time_s, what)``, oldest first (the last 256): arming
        #: requests, emergency stops, high-level commands, stop and zero-thrust setpoints,
        #: notify-setpoint-stop; not the streamed setpoints, poses or keepalives.
        self.received: collections.deque[tuple[float, str]] = collections.deque(maxlen=256)

    def _heard(self, now: float, what: str) -> None:
        self.received.append((now, what))

    # -- I/O with the server ------------------------------------------------------------------
    def poll(self, now: float) -> list[bytes]:
        """Run the supervisor when due and return the log packets due at ``now``."""
        self.run(now)
        out: list[bytes] = []
        for line in self.take_console():
            out.extend(console_packets(line))
        for block in self._blocks.values():
            if not block.started or now + 1e-9 < block.next_s:
                continue
            out.append(self._log_packet(block, now))
            block.next_s += block.period_s
            if block.next_s < now:
                block.next_s = now + block.period_s  # fell behind: re-anchor
        if not self.transmitting(now):
            return []
        self.packets_out += len(out)
        return out

    def next_due(self) -> float:
        """The next time :meth:`poll` has something to do, s."""
        due = super().next_due()
        for b in self._blocks.values():
            if b.started:
                due = min(due, b.next_s)
        return due

    def receive(self, now: float, datagram: bytes) -> list[bytes]:
        """Handle one incoming datagram; returns the replies (empty when silent)."""
        if self.dead or self.faults.mute or not datagram:
            return []
        self.packets_in += 1
        self.advance(now)
        header, data = datagram[0], datagram[1:]
        port, channel = header >> 4, header & 0x03
        replies = self._dispatch(now, port, channel, data, header)
        self._set_motion(now)
        if not self.transmitting(now):
            return []
        self.packets_out += len(replies)
        return replies

    # -- the protocol -------------------------------------------------------------------------
    def _dispatch(self, now: float, port: int, ch: int, data: bytes, header: int) -> list[bytes]:
        if header & 0xF3 == 0xF3 and not data:
            return [bytes([0xFF])]  # null packet (a scan probe)
        handler = {
            PORT_LINK: self._on_link,
            PORT_PLATFORM: self._on_platform,
            PORT_LOG: self._on_log,
            PORT_PARAM: self._on_param,
            PORT_MEM: self._on_mem,
            PORT_COMMANDER: self._on_rpyt,
            PORT_GENERIC: self._on_generic,
            PORT_HL: self._on_hl,
            PORT_SUPERVISOR: self._on_supervisor,
            PORT_LOCALIZATION: self._on_localization,
        }.get(port)
        if handler is None:
            return []
        try:
            return handler(now, ch, data)
        except (struct.error, IndexError):
            return []  # a malformed packet is dropped, as the firmware does

    def _on_link(self, now: float, ch: int, data: bytes) -> list[bytes]:
        if ch == 0:
            return [packet(PORT_LINK, 0, data)]  # echo
        if ch == 1:
            return [packet(PORT_LINK, 1, BANNER)]  # source
        return []

    def _on_platform(self, now: float, ch: int, data: bytes) -> list[bytes]:
        if ch == 1 and data[0] == 0:
            return [packet(PORT_PLATFORM, 1, bytes([0, self.protocol_version]))]
        if ch == 1 and data[0] == 1:
            return [packet(PORT_PLATFORM, 1, b"\x01vcf-flightlab")]
        if ch == 0 and data[0] == 1:  # legacy arming request, answered [command, success]
            self._heard(now, "arm (platform)" if data[1] else "disarm (platform)")
            ok = self.request_arming(bool(data[1]))
            return [packet(PORT_PLATFORM, 0, bytes([1, ok]))]
        if ch == 0 and data[0] == 2:
            self._heard(now, "crash recovery (platform)")
            return [packet(PORT_PLATFORM, 0, bytes([2, self.recover()]))]
        return []

    def _on_mem(self, now: float, ch: int, data: bytes) -> list[bytes]:
        if ch == 0 and data[0] == 1:
            return [packet(PORT_MEM, 0, bytes([1, 0]))]  # no memories
        return []

    # log ------------------------------------------------------------------------------------
    def _on_log(self, now: float, ch: int, data: bytes) -> list[bytes]:
        cmd = data[0]
        if ch == 0:
            if cmd == 3:  # TOC info v2
                n = len(self._log_vars)
                payload = struct.pack("<BHIBB", 3, n, self._log_crc, LOG_MAX_BLOCKS, 128)
                return [packet(PORT_LOG, 0, payload)]
            if cmd == 2:  # TOC item v2
                ident = struct.unpack("<H", data[1:3])[0]
                if ident >= len(self._log_vars):
                    return []
                g, n, t = self._log_vars[ident]
                payload = struct.pack("<BHB", 2, ident, t) + g.encode() + b"\0" + n.encode() + b"\0"
                return [packet(PORT_LOG, 0, payload)]
            return []
        if ch != 1:
            return []
        if cmd == 5:  # reset
            self._blocks.clear()
            return [packet(PORT_LOG, 1, bytes([5, 0, 0]))]
        block_id = data[1]
        if cmd in (6, 7):  # create / append (v2)
            if cmd == 6 and block_id in self._blocks:
                return [packet(PORT_LOG, 1, bytes([cmd, block_id, EEXIST]))]
            if cmd == 6 and len(self._blocks) >= LOG_MAX_BLOCKS:
                return [packet(PORT_LOG, 1, bytes([cmd, block_id, ENOMEM]))]
            if cmd == 7 and block_id not in self._blocks:
                return [packet(PORT_LOG, 1, bytes([cmd, block_id, ENOENT]))]
            items = []
            for k in range(2, len(data), 3):
                type_byte, ident = data[k], struct.unpack("<H", data[k + 1 : k + 3])[0]
                if ident >= len(self._log_vars) or (type_byte & 0x0F) not in LOG_TYPES:
                    return [packet(PORT_LOG, 1, bytes([cmd, block_id, ENOENT]))]
                items.append((ident, type_byte & 0x0F))
            block = self._blocks.get(block_id) or _LogBlock(block_id)
            size = sum(struct.calcsize(LOG_TYPES[t]) for _, t in block.items + items)
            if size > LOG_MAX_PAYLOAD:
                return [packet(PORT_LOG, 1, bytes([cmd, block_id, E2BIG]))]
            block.items.extend(items)
            self._blocks[block_id] = block
            return [packet(PORT_LOG, 1, bytes([cmd, block_id, 0]))]
        block = self._blocks.get(block_id)
        if cmd == 3:  # start, period in 10 ms units
            if block is None:
                return [packet(PORT_LOG, 1, bytes([3, block_id, ENOENT]))]
            block.period_s = max(1, data[2]) * 0.01
            block.started = True
            block.next_s = now
            return [packet(PORT_LOG, 1, bytes([3, block_id, 0]))]
        if cmd in (4, 2):  # stop / delete
            if block is None:
                return [packet(PORT_LOG, 1, bytes([cmd, block_id, ENOENT]))]
            block.started = False
            if cmd == 2:
                del self._blocks[block_id]
            return [packet(PORT_LOG, 1, bytes([cmd, block_id, 0]))]
        return [packet(PORT_LOG, 1, bytes([cmd, block_id, ENOEXEC]))]

    def _log_packet(self, block: _LogBlock, now: float) -> bytes:
        ms = self.clock_ms(now)
        body = bytearray([block.ident, ms & 0xFF, (ms >> 8) & 0xFF, (ms >> 16) & 0xFF])
        for ident, t in block.items:
            value = self._log_getters[ident]()
            fmt = LOG_TYPES[t]
            if fmt in ("<f", "<e"):
                body += struct.pack(fmt, value)
            else:
                lo, hi = int_range(fmt)
                v = 0 if math.isnan(value) else int(round(value))
                body += struct.pack(fmt, min(max(v, lo), hi))
        return packet(PORT_LOG, 2, bytes(body))

    # param ----------------------------------------------------------------------------------
    def _on_param(self, now: float, ch: int, data: bytes) -> list[bytes]:
        if ch == 0:
            cmd = data[0]
            if cmd == 3:  # TOC info v2
                return [
                    packet(
                        PORT_PARAM, 0, struct.pack("<BHI", 3, len(self._params), self._param_crc)
                    )
                ]
            if cmd == 2:  # TOC item v2
                ident = struct.unpack("<H", data[1:3])[0]
                if ident >= len(self._params):
                    return []
                g, n, t = self._params[ident][:3]
                payload = struct.pack("<BHB", 2, ident, t) + g.encode() + b"\0" + n.encode() + b"\0"
                return [packet(PORT_PARAM, 0, payload)]
            return []
        if ch == 1:  # read: id, status, value
            ident = struct.unpack("<H", data[0:2])[0]
            if ident >= len(self._params):
                return [packet(PORT_PARAM, 1, struct.pack("<HB", ident, ENOENT))]
            p = self._params[ident]
            return [packet(PORT_PARAM, 1, struct.pack("<HB", ident, 0) + pack_value(p[3], p[4]))]
        if ch == 2:  # write: id, value; echoed back
            ident = struct.unpack("<H", data[0:2])[0]
            if ident >= len(self._params) or self._params[ident][2] & PARAM_READ_ONLY:
                return []
            p = self._params[ident]
            self.set_param(now, ident, struct.unpack(p[3], data[2 : 2 + struct.calcsize(p[3])])[0])
            return [packet(PORT_PARAM, 2, struct.pack("<H", ident) + pack_value(p[3], p[4]))]
        return []

    # setpoints ------------------------------------------------------------------------------
    def _on_rpyt(self, now: float, ch: int, data: bytes) -> list[bytes]:
        _roll, _pitch, _yawrate, thrust = struct.unpack("<fffH", data[:14])
        if thrust == 0:
            self._heard(now, "zero-thrust setpoint")
            self.stream_setpoint(now, "null", (), source="zero-thrust setpoint")
        return []

    def _on_generic(self, now: float, ch: int, data: bytes) -> list[bytes]:
        kind = data[0]
        if ch == 1:
            if kind == 0:  # notify setpoint stop
                self._heard(now, "notify setpoint stop")
                self.notify_setpoint_stop(now, struct.unpack("<I", data[1:5])[0] / 1000.0)
            return []
        if kind == 0:  # stop
            self._heard(now, "stop setpoint")
            self.stream_setpoint(now, "null", (), source="stop setpoint")
        elif kind in (10, 5):  # hover, legacy hover (yaw rate negated)
            vx, vy, yawrate, z = struct.unpack("<ffff", data[1:17])
            sign = 1.0 if kind == 10 else -1.0
            self.stream_setpoint(now, "hover", (vx, vy, sign * math.radians(yawrate), z))
        elif kind in (8, 1):  # world velocity, legacy world velocity
            vx, vy, vz, yawrate = struct.unpack("<ffff", data[1:17])
            sign = 1.0 if kind == 8 else -1.0
            self.stream_setpoint(now, "velocity", (vx, vy, vz, sign * math.radians(yawrate)))
        elif kind == 7:  # position, yaw in degrees
            x, y, z, yaw = struct.unpack("<ffff", data[1:17])
            self.stream_setpoint(now, "position", (x, y, z, math.radians(yaw)))
        return []

    def _on_hl(self, now: float, ch: int, data: bytes) -> list[bytes]:
        cmd = data[0]
        if cmd == 0:  # set group mask
            self.hl_group_mask = data[1]
            return []
        if not self.hl_addressed(data[1]):
            return []
        here = self.estimate_pose  # the planner starts from where the vehicle thinks it is
        if cmd == 3:  # stop: the planner goes idle, the motors stop
            self._heard(now, "high-level stop")
            self.hl_stop(now)
        elif cmd in (7, 8):  # take-off 2, land 2: height, yaw, use current yaw, duration
            height, yaw, use_current, duration = struct.unpack("<ff?f", data[2:15])
            target_yaw = here[3] if use_current else yaw
            end = (here[0], here[1], height, target_yaw)
            self._heard(now, "high-level take-off" if cmd == 7 else "high-level land")
            self.hl_fly(now, "takeoff" if cmd == 7 else "land", end, duration)
        elif cmd in (4, 12):  # go to (legacy, 2): relative, [linear], x, y, z, yaw, duration
            if cmd == 4:
                relative = bool(data[2])
                x, y, z, yaw, duration = struct.unpack("<fffff", data[3:23])
            else:
                relative = bool(data[2])
                x, y, z, yaw, duration = struct.unpack("<fffff", data[4:24])
            if relative:
                x, y, z, yaw = here[0] + x, here[1] + y, here[2] + z, here[3] + yaw
            self._heard(now, "high-level go-to")
            self.hl_fly(now, "goto", (x, y, z, yaw), duration)
        else:
            self.console(f"HL: command {cmd} not supported by the vcf")
        return []

    # supervisor, localization ---------------------------------------------------------------
    def _on_supervisor(self, now: float, ch: int, data: bytes) -> list[bytes]:
        if self.protocol_version < 12:
            return []  # the firmware got its supervisor port with protocol version 12
        cmd = data[0]
        if ch == 0:
            if cmd == 0x0C:
                bits = struct.pack("<H", self.info_bitfield)
                return [packet(PORT_SUPERVISOR, 0, bytes([0x80 | cmd]) + bits)]
            if 1 <= cmd <= 11:
                bit = (self.info_bitfield >> (cmd - 1)) & 1
                return [packet(PORT_SUPERVISOR, 0, bytes([0x80 | cmd, bit]))]
            return []
        if ch != 1:
            return []
        if cmd == 0x01:
            self._heard(now, "arm" if data[1] else "disarm")
            ok = self.request_arming(bool(data[1]))
            self._supervise(now)
            return [packet(PORT_SUPERVISOR, 1, bytes([0x81, ok, self.armed]))]
        if cmd == 0x02:
            self._heard(now, "crash recovery")
            ok = self.recover()
            return [packet(PORT_SUPERVISOR, 1, bytes([0x82, ok, not self.crashed]))]
        if cmd == 0x03:
            self._heard(now, "emergency stop")
            self.emergency_stop(now)
        elif cmd == 0x04:
            self.estop_keepalive(now)
        return []

    def _on_localization(self, now: float, ch: int, data: bytes) -> list[bytes]:
        if ch == 0:
            self.external_position(struct.unpack("<fff", data[:12]))
            return []
        kind = data[0]
        if kind == 8:  # external pose
            self.external_pose(struct.unpack("<fffffff", data[1:29]))
        elif kind == 3 and self.protocol_version < 12:
            self._heard(now, "emergency stop (localization)")
            self.emergency_stop(now)
        elif kind == 4 and self.protocol_version < 12:
            self.estop_keepalive(now)
        return []


def vehicles_for(
    count: int,
    starts: Sequence[Sequence[float]] | None = None,
    names: Sequence[str] | None = None,
    faults: VcfFaults | None = None,
    fault_agent: int | None = None,
    **options: object,
) -> list[VirtualCrazyflie]:
    """``count`` vehicles; ``faults`` go to every vehicle, or only to ``fault_agent`` if given."""
    out = []
    for k in range(count):
        start = starts[k] if starts is not None else (0.0, 0.5 * k, 0.0)
        name = names[k] if names is not None else f"vcf{k}"
        f = faults if (faults is not None and fault_agent in (None, k)) else None
        f = VcfFaults(**vars(f)) if f is not None else VcfFaults(seed=k)
        out.append(VirtualCrazyflie(name, start, f, **options))  # type: ignore[arg-type]
    return out
