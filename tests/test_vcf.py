"""The virtual Crazyflie's firmware model, driven packet by packet at chosen times.

These tests feed raw CRTP packets (the wire format, built here from the protocol) to one
:class:`VirtualCrazyflie` with a manual time, so the firmware's timing rules (setpoint watchdog,
landed hysteresis, keepalive) are checked exactly and fast. Flights through cflib are in
``test_crazyflie.py``.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from drivers.vcf import EXACT_TRACKING, SupervisorState, VcfFaults, VirtualCrazyflie
from drivers.vcf.crtp import (
    PORT_GENERIC,
    PORT_HL,
    PORT_LINK,
    PORT_LOCALIZATION,
    PORT_LOG,
    PORT_PARAM,
    PORT_PLATFORM,
    PORT_SUPERVISOR,
    is_stream,
)
from flightlab import dynamics

S = SupervisorState


def pk(port, channel, payload=b""):
    return bytes([port << 4 | 0x0C | channel]) + payload


def hover(vx, vy, yawrate_deg_s, z):
    return pk(PORT_GENERIC, 0, struct.pack("<Bffff", 10, vx, vy, yawrate_deg_s, z))


def takeoff(height, duration):
    return pk(PORT_HL, 0, struct.pack("<BBff?f", 7, 0, height, 0.0, True, duration))


def land(duration):
    return pk(PORT_HL, 0, struct.pack("<BBff?f", 8, 0, 0.0, 0.0, True, duration))


def arm(on=True):
    return pk(PORT_SUPERVISOR, 1, bytes([1, int(on)]))


def notify_stop(ms):
    return pk(PORT_GENERIC, 1, struct.pack("<BI", 0, ms))


class Drive:
    """A vehicle and a manual clock: ``to(t)`` polls every 10 ms up to time ``t``."""

    def __init__(self, vehicle=None, **kw):
        self.v = vehicle or VirtualCrazyflie("t", **kw)
        self.t = 0.0
        self.v.reboot(0.0)
        self.out = []

    def send(self, data):
        self.out += self.v.receive(self.t, data)

    def to(self, t, every=None):
        """Advance to ``t`` s; ``every``: a packet sent at each 10 ms poll."""
        while self.t < t - 1e-12:
            self.t = min(t, round(self.t + 0.01, 9))
            if every is not None:
                self.send(every)
            self.out += self.v.poll(self.t)

    def airborne(self, height=0.5):
        self.send(arm())
        self.to(self.t + 0.02)
        assert self.v.state is S.READY and self.v.armed
        self.send(takeoff(height, 1.0))
        self.to(self.t + 1.1)
        assert self.v.state is S.FLYING
        assert self.v.pose[2] == pytest.approx(height)


def test_exact_tracking_flies_the_sims_unicycle_exactly():
    d = Drive(start=(0.3, -0.2, 0.4), tracking=EXACT_TRACKING)
    d.airborne()
    x = list(d.v.pose[:2]) + [d.v.pose[3]]
    dt = 0.05
    rng = np.random.default_rng(0)
    for _ in range(40):
        v, w_deg = float(np.float32(rng.uniform(0, 0.5))), float(np.float32(rng.uniform(-80, 80)))
        d.send(hover(v, 0.0, w_deg, 0.5))
        d.to(round(d.t + dt, 9))
        x = dynamics.step_reference(*x, v, math.radians(w_deg), dt)
    got = d.v.pose
    assert got[0] == pytest.approx(x[0], abs=1e-9) and got[1] == pytest.approx(x[1], abs=1e-9)
    assert got[3] == pytest.approx(x[2], abs=1e-9)


def test_setpoint_watchdog_levels_out_at_half_a_second_and_locks_at_two():
    d = Drive()
    d.airborne()
    d.send(hover(0.3, 0.0, 0.0, 0.5))
    t0 = d.t
    d.to(t0 + 0.49)
    assert d.v.state is S.FLYING
    moving = d.v.pose[0]
    d.to(t0 + 0.52)
    assert d.v.state is S.LEVEL_OUT
    held = d.v.pose[0]
    assert held > moving
    d.to(t0 + 1.9)
    assert d.v.pose[0] == held and d.v.motors_running  # level, hovering in place
    d.to(t0 + 2.02)
    assert d.v.state is S.LOCKED and not d.v.motors_running
    d.to(t0 + 2.4)
    assert d.v.pose[2] == 0.0  # it fell


def test_fresh_setpoints_end_the_level_out():
    d = Drive()
    d.airborne()
    d.send(hover(0.0, 0.0, 0.0, 0.5))
    d.to(d.t + 1.0)
    assert d.v.state is S.LEVEL_OUT
    d.send(hover(0.2, 0.0, 0.0, 0.5))
    d.to(d.t + 0.02)
    assert d.v.state is S.FLYING


def test_landing_after_streaming_needs_notify_setpoint_stop():
    d = Drive()
    d.airborne()
    d.to(d.t + 0.5, every=hover(0.1, 0.0, 0.0, 0.5))
    d.send(land(1.0))  # without notify-setpoint-stop: the streamed setpoint keeps priority ...
    d.to(d.t + 0.45)
    assert d.v.pose[2] == pytest.approx(0.5)  # ... so the land waits
    # commander.c: 0.5 s after the last setpoint it loses its priority (the vehicle levels
    # out), and the high-level commander's land, planned when it arrived, takes over.
    d.to(d.t + 0.1)
    assert d.v.state is S.LEVEL_OUT or d.v.pose[2] < 0.5
    d.to(d.t + 1.0)
    assert d.v.pose[2] == 0.0 and d.v.state is not S.LOCKED

    d = Drive()
    d.airborne()
    d.to(d.t + 0.5, every=hover(0.1, 0.0, 0.0, 0.5))
    d.send(notify_stop(500))
    d.send(land(1.0))
    d.to(d.t + 1.05)
    assert d.v.pose[2] == 0.0 and not d.v.motors_running and d.v.state is S.FLYING
    d.to(d.t + 2.0)  # the firmware's 2 s before it stops counting the vehicle as flying
    assert d.v.state is S.PREFLIGHT and not d.v.armed  # landed, reset, disarmed


def test_notify_setpoint_stop_without_a_high_level_command_locks_after_remain_valid():
    d = Drive()
    d.to(3.0)  # the firmware cannot age a setpoint to before its boot: start well after it
    d.airborne()
    d.to(d.t + 0.2, every=hover(0.1, 0.0, 0.0, 0.5))
    d.send(notify_stop(300))
    d.to(d.t + 0.28)
    assert d.v.state is S.LEVEL_OUT
    d.to(d.t + 0.05)
    assert d.v.state is S.LOCKED


def test_disarming_before_the_supervisor_counts_the_vehicle_landed_locks_it():
    d = Drive()
    d.airborne()
    d.send(land(0.5))
    d.to(d.t + 0.6)
    assert d.v.pose[2] == 0.0 and d.v.state is S.FLYING
    d.send(arm(False))
    d.to(d.t + 0.02)
    assert d.v.state is S.LOCKED


def test_emergency_stop_locks_until_a_reboot():
    d = Drive()
    d.airborne()
    d.send(pk(PORT_SUPERVISOR, 1, bytes([3])))
    d.to(d.t + 0.02)
    assert d.v.state is S.LOCKED and not d.v.motors_running
    d.to(d.t + 0.5)
    d.send(arm())
    d.send(takeoff(0.5, 1.0))
    d.to(d.t + 1.0)
    assert d.v.state is S.LOCKED and d.v.pose[2] == 0.0
    d.v.reboot(d.t)
    assert d.v.state is S.PREFLIGHT


def test_emergency_stop_keepalive_stops_the_motors_a_second_after_the_last_one():
    d = Drive()
    d.airborne()
    keepalive = pk(PORT_SUPERVISOR, 1, bytes([4]))
    for _ in range(5):
        d.send(keepalive)
        d.to(d.t + 0.2, every=hover(0.0, 0.0, 0.0, 0.5))
    last = d.t - 0.2
    d.to(last + 0.98, every=hover(0.0, 0.0, 0.0, 0.5))
    assert d.v.state is S.FLYING
    d.to(last + 1.03, every=hover(0.0, 0.0, 0.0, 0.5))
    assert d.v.state is S.LOCKED


def test_take_off_needs_arming_unless_auto_armed():
    d = Drive()
    d.send(takeoff(0.5, 0.5))
    d.to(1.0)
    assert d.v.state is S.PREFLIGHT and d.v.pose[2] == 0.0
    d = Drive(auto_arm=True)
    d.to(0.02)
    d.send(takeoff(0.5, 0.5))
    d.to(1.0)
    assert d.v.state is S.FLYING and d.v.pose[2] == pytest.approx(0.5)


def test_battery_drains_while_the_motors_run():
    d = Drive(faults=VcfFaults(battery_start_v=4.0, battery_drain_v_per_s=0.1))
    d.to(1.0)
    assert d.v.battery_v == 4.0
    d.airborne()  # 1.1 s, motors on from the take-off command
    d.to(d.t + 0.9, every=hover(0.0, 0.0, 0.0, 0.5))
    assert d.v.battery_v == pytest.approx(4.0 - 0.1 * 2.0, abs=0.002)


def test_fault_knobs_act_after_take_off():
    d = Drive(faults=VcfFaults(silent_at_s=0.5))
    d.airborne()  # took off 1.1 s ago: already silent
    assert d.v.receive(d.t, pk(PORT_LINK, 0, b"ping")) == []
    d.send(notify_stop(500))
    d.send(land(0.5))
    d.to(d.t + 0.6)
    assert d.v.pose[2] == 0.0  # still obeys
    d = Drive(faults=VcfFaults(die_at_s=0.3))
    d.send(arm())
    d.send(takeoff(0.5, 0.2))
    d.to(0.25)
    assert d.v.pose[2] > 0.2 and not d.v.dead
    d.to(0.9)
    assert d.v.dead and not d.v.motors_running and d.v.pose[2] == 0.0  # fell
    assert d.v.receive(d.t, pk(PORT_LINK, 0, b"ping")) == []
    d = Drive(faults=VcfFaults(lock_at_s=1.5))
    d.airborne()
    d.to(d.t + 0.5, every=hover(0.0, 0.0, 0.0, 0.5))
    assert d.v.state is S.LOCKED and d.v.info_bitfield & (1 << 5)  # tumbled
    assert not d.v.motors_running
    d = Drive(faults=VcfFaults(mute=True))
    assert d.v.receive(0.0, pk(PORT_LINK, 1)) == []


def test_legacy_protocol_paths():
    d = Drive(protocol_version=11)
    d.send(pk(PORT_PLATFORM, 1, bytes([0])))
    assert d.out[-1] == pk(PORT_PLATFORM, 1, bytes([0, 11]))
    d.send(pk(PORT_PLATFORM, 0, bytes([1, 1])))  # legacy arming
    d.to(0.02)
    assert d.v.armed and d.v.state is S.READY
    d.send(pk(PORT_LOCALIZATION, 1, bytes([3])))  # legacy emergency stop
    d.to(0.04)
    assert d.v.state is S.LOCKED


def test_link_echo_and_banner():
    d = Drive()
    d.send(pk(PORT_LINK, 0, b"\x00abcdefgh"))
    d.send(pk(PORT_LINK, 1, b"\x00"))
    assert d.out == [pk(PORT_LINK, 0, b"\x00abcdefgh"), pk(PORT_LINK, 1, b"Bitcraze Crazyflie")]


def test_log_toc_blocks_and_periods():
    d = Drive()
    d.send(pk(PORT_LOG, 0, bytes([3])))
    _, n, crc = struct.unpack("<BHI", d.out[-1][1:8])
    names = []
    for i in range(n):
        d.send(pk(PORT_LOG, 0, struct.pack("<BH", 2, i)))
        body = d.out[-1][1:]
        assert struct.unpack("<H", body[1:3])[0] == i
        group, name = body[4:-1].split(b"\0")
        names.append(f"{group.decode()}.{name.decode()}")
    assert {"stateEstimate.x", "stateEstimate.yaw", "pm.vbat", "supervisor.info"} <= set(names)
    x = names.index("stateEstimate.x")
    too_big = b"".join(struct.pack("<BH", 7, x) for _ in range(7))  # 28 bytes of floats
    d.send(pk(PORT_LOG, 1, bytes([6, 1]) + too_big))
    assert d.out[-1] == pk(PORT_LOG, 1, bytes([6, 1, 7]))  # E2BIG
    d.send(pk(PORT_LOG, 1, bytes([6, 2]) + struct.pack("<BH", 7, x)))
    d.send(pk(PORT_LOG, 1, bytes([3, 2, 5])))  # start, every 50 ms
    assert d.out[-1] == pk(PORT_LOG, 1, bytes([3, 2, 0]))
    d.out.clear()
    d.to(1.0)
    data = [p for p in d.out if p[0] == pk(PORT_LOG, 2)[0]]
    stamps = [p[2] | p[3] << 8 | p[4] << 16 for p in data]
    assert len(data) == 21 and np.all(np.diff(stamps[1:]) == 50)  # 10 ms, then every 50
    assert struct.unpack("<f", data[0][5:9])[0] == 0.0
    d.send(pk(PORT_LOG, 1, bytes([4, 2])))  # stop
    d.out.clear()
    d.to(1.5)
    assert not [p for p in d.out if p[0] == pk(PORT_LOG, 2)[0]]


def test_params_read_write_and_read_only():
    d = Drive()
    d.send(pk(PORT_PARAM, 0, bytes([3])))
    n = struct.unpack("<H", d.out[-1][2:4])[0]
    ids = {}
    for i in range(n):
        d.send(pk(PORT_PARAM, 0, struct.pack("<BH", 2, i)))
        body = d.out[-1][1:]
        group, name = body[4:-1].split(b"\0")
        ids[f"{group.decode()}.{name.decode()}"] = (i, body[3])
    i, _ = ids["stabilizer.estimator"]
    d.send(pk(PORT_PARAM, 2, struct.pack("<HB", i, 1)))
    assert d.out[-1] == pk(PORT_PARAM, 2, struct.pack("<HB", i, 1))  # echoed
    d.send(pk(PORT_PARAM, 1, struct.pack("<H", i)))
    assert d.out[-1] == pk(PORT_PARAM, 1, struct.pack("<HBB", i, 0, 1))
    j, flags = ids["firmware.modified"]
    assert flags & 0x40
    d.out.clear()
    d.send(pk(PORT_PARAM, 2, struct.pack("<HB", j, 1)))
    assert d.out == [] and d.v.param_values["firmware.modified"] == 0


def test_only_high_rate_streams_are_subject_to_loss():
    stream_in = [hover(0, 0, 0, 0.5), pk(PORT_LINK, 0, b"x"), pk(PORT_LOCALIZATION, 0)]
    spared_in = [takeoff(0.5, 1), arm(), notify_stop(0), pk(PORT_LOG, 1), pk(PORT_PARAM, 1)]
    assert all(is_stream(p[0], outgoing=False) for p in stream_in)
    assert not any(is_stream(p[0], outgoing=False) for p in spared_in)
    assert is_stream(pk(PORT_LOG, 2)[0], outgoing=True)
    assert not is_stream(pk(PORT_LOG, 0)[0], outgoing=True)


def test_external_position_and_pose_are_kept_and_logged():
    d = Drive()
    d.send(pk(PORT_LOG, 0, bytes([3])))
    n = struct.unpack("<H", d.out[-1][2:4])[0]
    names = []
    for i in range(n):
        d.send(pk(PORT_LOG, 0, struct.pack("<BH", 2, i)))
        group, name = d.out[-1][5:-1].split(b"\0")
        names.append(f"{group.decode()}.{name.decode()}")
    wanted = ["locSrv.x", "locSrv.y", "locSrv.z", "locSrv.qw"]
    items = b"".join(struct.pack("<BH", 7, names.index(w)) for w in wanted)
    d.send(pk(PORT_LOG, 1, bytes([6, 1]) + items))
    d.send(pk(PORT_LOG, 1, bytes([3, 1, 1])))
    d.send(pk(PORT_LOCALIZATION, 0, struct.pack("<fff", 0.5, -0.25, 0.75)))  # position
    d.out.clear()
    d.to(0.02)
    logged = struct.unpack("<ffff", d.out[-1][5:21])
    assert logged[:3] == (0.5, -0.25, 0.75) and math.isnan(logged[3])
    pose = struct.pack("<Bfffffff", 8, 1.0, 2.0, 0.5, 0.0, 0.0, 0.0, 1.0)  # pose, quaternion
    d.send(pk(PORT_LOCALIZATION, 1, pose))
    d.out.clear()
    d.to(0.04)
    assert struct.unpack("<ffff", d.out[-1][5:21]) == (1.0, 2.0, 0.5, 1.0)
