"""The mocap pose payload, version 1: one rigid body's pose in a fixed little-endian layout of
48 bytes, so that a bridge in any language can write it (C: a packed struct; Python: ``struct``).

======  =====  =========  ===================================================================
offset  bytes  type       field
======  =====  =========  ===================================================================
0       1      uint8      version, 1
1       1      uint8      flags: bit 0 set when the body is tracked (the pose is valid)
2       2      uint16     reserved, 0
4       4      uint32     frame number of the mocap system (wraps; for counting lost frames)
8       8      uint64     time of the measurement, microseconds since the Unix epoch (UTC)
16      12     float32x3  position x, y, z, m (the mission's world frame)
28      16     float32x4  orientation quaternion qx, qy, qz, qw (body to world)
44      4      float32    tracking quality, 0..1 (1: best; 1 where the system has none)
======  =====  =========  ===================================================================

A payload of another version or another length is not a pose: :func:`decode` raises
:class:`PayloadError` saying which.

Example::

    raw = encode(Pose(frame=7, t_s=1.7e9, position=(0.1, 0.2, 0.5), quat=(0, 0, 0, 1)))
    decode(raw).position          # (0.1, 0.2, 0.5) to float32 precision
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

#: The payload version this module writes and reads.
VERSION = 1
#: The layout, little-endian: version, flags, reserved, frame, t_us, x y z, qx qy qz qw, quality.
LAYOUT = struct.Struct("<BBHIQ3f4ff")
#: Bytes of one payload.
SIZE = LAYOUT.size
#: Flag bit: the body is tracked and the pose valid.
FLAG_VALID = 0x01


class PayloadError(ValueError):
    """A payload that is not a version-1 pose; ``kind`` is ``"version"`` or ``"length"``."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class Pose:
    """One rigid body's pose as a mocap system measured it.

    ``t_s``: time of the measurement, s since the Unix epoch (microsecond resolution on the wire).
    ``position``: ``(x_m, y_m, z_m)``. ``quat``: ``(qx, qy, qz, qw)``, body to world.
    ``quality``: 0..1. ``valid``: the body was tracked in this frame.
    """

    frame: int
    t_s: float
    position: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    quality: float = 1.0
    valid: bool = True

    @property
    def yaw_rad(self) -> float:
        """Heading about z, rad in (-pi, pi] (from the quaternion, z-y-x convention)."""
        return yaw_of(self.quat)


def yaw_of(quat: tuple[float, float, float, float]) -> float:
    """Yaw about z of the quaternion ``(qx, qy, qz, qw)``, rad (z-y-x Euler convention)."""
    qx, qy, qz, qw = quat
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def quat_of_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    """The quaternion ``(qx, qy, qz, qw)`` of a rotation by ``yaw_rad`` about z."""
    return (0.0, 0.0, math.sin(0.5 * yaw_rad), math.cos(0.5 * yaw_rad))


def encode(pose: Pose) -> bytes:
    """The version-1 payload of ``pose`` (48 bytes)."""
    t_us = max(0, int(round(pose.t_s * 1e6)))
    flags = FLAG_VALID if pose.valid else 0
    return LAYOUT.pack(
        VERSION, flags, 0, pose.frame & 0xFFFFFFFF, t_us, *pose.position, *pose.quat, pose.quality
    )


def decode(raw: bytes) -> Pose:
    """The pose in ``raw``; :class:`PayloadError` if it is not a version-1 payload of 48 bytes."""
    if len(raw) >= 1 and raw[0] != VERSION:
        raise PayloadError(
            "version", f"payload version {raw[0]}, this reader knows version {VERSION}"
        )
    if len(raw) != SIZE:
        raise PayloadError("length", f"payload of {len(raw)} bytes, version {VERSION} has {SIZE}")
    _v, flags, _r, frame, t_us, x, y, z, qx, qy, qz, qw, quality = LAYOUT.unpack(raw)
    return Pose(frame, t_us * 1e-6, (x, y, z), (qx, qy, qz, qw), quality, bool(flags & FLAG_VALID))
