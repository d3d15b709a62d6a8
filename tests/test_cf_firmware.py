"""The Crazyflie backend against firmware that differs from the default virtual Crazyflie: builds
whose log lacks variables, protocol version 7 with auto-arming, and how a landing stops the motors.

The flights go through the real cflib to :mod:`drivers.vcf` vehicles (as in
``test_crazyflie.py``); what the vehicles did is read from the vcf (its supervisor state, the
one-shot commands it received, where its motors stopped), not from the plant's own account.
"""

from __future__ import annotations

import struct

import pytest

from drivers.cf_log import (
    BIT_ARMED,
    BIT_FLYING,
    BIT_TUMBLED,
    POSITION,
    SIGNALS,
    SUPERVISOR,
    TELEMETRY,
    YAW,
    lacking,
    plan_log,
)
from drivers.vcf import SupervisorState, VcfFaults, VirtualCrazyflie
from drivers.vcf.crtp import LOG_MAX_PAYLOAD, PORT_GENERIC, PORT_HL, PORT_PLATFORM, PORT_SUPERVISOR
from flightlab import errors
from flightlab.cli import main
from flightlab.mission import load_mission
from tests.test_crazyflie import events, fly, start_vcf, summary, write_mission

#: A short flight: one episode of at most 30 steps (1.5 s at the mission's 20 Hz).
SHORT = {"count": 1, "max_steps": 30}
#: The commander's ways of stopping the motors (the vcf's MotorStop causes).
BY_THE_COMMANDER = {"high-level landing finished", "high-level stop"}


@pytest.fixture(autouse=True)
def _toc_cache_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))


def fly_build(tmp_path, capsys, faults=None, crazyflie=None, **vcf_options):
    """Fly a short connectivity mission on two vcfs; the exit code, the run directory, each
    vehicle's snapshot after the flight, and the lines printed as warnings."""
    path = write_mission(tmp_path, crazyflie=crazyflie, episodes=SHORT)
    vcf_options.setdefault("landed_hysteresis_s", 0.3)
    server = start_vcf(load_mission(path), faults, **vcf_options)
    try:
        capsys.readouterr()
        code, run_dir = fly(path, tmp_path, server.uris)
        snaps = [server.snapshot(k) for k in range(len(server.vehicles))]
    finally:
        server.stop()
    printed = [ln for ln in capsys.readouterr().err.splitlines() if "flightlab: warning:" in ln]
    return code, run_dir, snaps, printed


#: Warnings about the host's timing (a loaded test machine), not about the vehicle.
HOST_TIMING = ("deadline_overrun", "tick_late")


def warn_events(run_dir):
    """The flight's warnings, less the host's timing."""
    return [e for e in events(run_dir) if e["response"] == "warn" and e["kind"] not in HOST_TIMING]


# -- 1. log blocks from what the vehicle's TOC has ----------------------------------------------


def test_the_telemetry_block_fits_one_packet_with_every_choice():
    def size(fetch):
        return {"float": 4, "uint16_t": 2, "uint8_t": 1}[fetch]

    widest = sum(max(sum(size(f) for _, f in c) for c in sig.choices) for sig in TELEMETRY)
    assert widest <= LOG_MAX_PAYLOAD


def test_the_plan_takes_the_first_choice_logged_in_full_and_decodes_the_legacy_supervisor():
    full = {n for sig in SIGNALS for c in sig.choices for n, _ in c}
    assert plan_log(full.__contains__).used == {s.name: s.choices[0] for s in SIGNALS}
    legacy = full - {"supervisor.info", "stateEstimate.z", "pm.vbat"}
    plan = plan_log(legacy.__contains__)
    assert plan.used["position"] == POSITION.choices[1] and plan.legacy_supervisor
    assert "battery" not in plan.used
    sample = {"sys.armed": 1, "sys.canfly": 1, "sys.isFlying": 1, "sys.isTumbled": 0}
    assert plan.supervisor_info(sample) == BIT_ARMED | (1 << 3) | BIT_FLYING
    assert plan.supervisor_info({**sample, "sys.isTumbled": 1}) & BIT_TUMBLED
    assert lacking(YAW, set().__contains__) == (
        "stateEstimate.yaw (nor the alternative stabilizer.yaw)"
    )
    no_armed = full - {"supervisor.info", "sys.armed"}
    assert lacking(SUPERVISOR, no_armed.__contains__) == (
        "supervisor.info (nor all of the alternative sys.armed, sys.canfly, sys.isFlying, "
        "sys.isTumbled: no sys.armed)"
    )


@pytest.mark.parametrize(
    ("missing", "variable", "disables"),
    [
        ("pm.vbat", "pm.vbat", "no battery monitoring"),
        ("kalman", "kalman.varPX", "the estimate-settled check after the estimator reset is"),
    ],
    ids=["no pm.vbat", "no kalman variances"],
)
def test_a_build_without_an_optional_variable_flies_with_one_warning(
    tmp_path, capsys, missing, variable, disables
):
    code, run_dir, snaps, printed = fly_build(tmp_path, capsys, VcfFaults(missing_log=(missing,)))
    assert code == errors.EXIT_OK, summary(run_dir)["reason"]
    (warning,) = warn_events(run_dir)  # one for both vehicles, not one per tick or vehicle
    assert warning["kind"] == "log_missing" and warning["agent"] is None
    assert f"do not log {variable}" in warning["message"] and disables in warning["message"]
    assert [w["message"] for w in summary(run_dir)["warnings"]] == [warning["message"]]
    assert len(printed) == 1 and variable in printed[0] and disables in printed[0]
    for snap in snaps:  # flown and landed
        assert snap["battery_v"] < 4.15 and snap["pose"][2] == 0.0
        assert snap["state"] is SupervisorState.PREFLIGHT


@pytest.mark.parametrize(
    ("missing", "named"),
    [
        (("stateEstimate.yaw", "stabilizer"), "does not log stateEstimate.yaw"),
        (("supervisor", "sys.armed"), "does not log supervisor.info"),
    ],
    ids=["no yaw", "no supervisor state"],
)
def test_a_build_without_a_required_variable_is_refused_at_connect_naming_it(
    tmp_path, capsys, missing, named
):
    faults = VcfFaults(missing_log=missing)
    code, run_dir, snaps, _ = fly_build(tmp_path, capsys, faults, fault_agent=1)
    assert code == errors.EXIT_ABORTED
    reason = summary(run_dir)["reason"]
    assert named in reason and "cf2" in reason and "cf1" not in reason, reason
    assert "update its firmware" not in reason and "2025" not in reason  # no version guessed
    for snap in snaps:  # refused before anything was sent to fly
        assert not snap["armed"] and snap["state"] is SupervisorState.PREFLIGHT
        assert not [what for _, what in snap["received"] if what != "zero-thrust setpoint"]


@pytest.mark.parametrize(
    ("missing", "warned"),
    [(("stateEstimate",), []), (("supervisor",), ["log_fallback"])],
    ids=["kalman.state and stabilizer.yaw", "legacy sys.* supervisor"],
)
def test_legacy_equivalents_stand_in_for_missing_variables(tmp_path, capsys, missing, warned):
    code, run_dir, snaps, _ = fly_build(tmp_path, capsys, VcfFaults(missing_log=missing))
    assert code == errors.EXIT_OK, summary(run_dir)["reason"]
    assert [e["kind"] for e in warn_events(run_dir)] == warned
    for snap in snaps:  # armed, flown, landed and disarmed through the legacy variables
        assert snap["pose"][2] == 0.0 and not snap["armed"]
        assert snap["state"] is SupervisorState.PREFLIGHT
        assert "high-level take-off" in [what for _, what in snap["received"]]


def test_the_vcf_leaves_missing_log_variables_out_of_its_toc_and_rejects_unknown_ones():
    names = {f"{g}.{n}" for g, n, _ in VirtualCrazyflie()._log_vars}
    v = VirtualCrazyflie(faults=VcfFaults(missing_log=("pm", "kalman.varPX")))
    left = {f"{g}.{n}" for g, n, _ in v._log_vars}
    assert names - left == {"pm.vbat", "pm.state", "kalman.varPX"}
    with pytest.raises(ValueError, match="'pm.nothing' is no log group or variable"):
        VirtualCrazyflie(faults=VcfFaults(missing_log=("pm.nothing",)))
    with pytest.raises(ValueError, match="not a log group or group.name"):
        VcfFaults(missing_log=("pm vbat",))
    assert main(["vcf", "--no-log", "pm.vbat,nosuch", "--port", "0"]) == errors.EXIT_BAD_INPUT


# -- 2. arming and disarming on every protocol version, auto-arming firmware ----------------------


def pk(port, channel, payload=b""):
    return bytes([port << 4 | 0x0C | channel]) + payload


def test_protocol_7_auto_arming_firmware_takes_a_disarm_and_arms_itself_again():
    """As the firmware's supervisor does: the platform port's arming request is answered
    ``[1, success]``; disarmed, an auto-arming supervisor goes back through its pre-flight state
    and arms itself at the next pass (it arms itself on entering that state: a disarm while in it
    sticks, which is why the plant asks only once the supervisor has settled). Protocol 7 has no
    supervisor port."""
    v = VirtualCrazyflie(protocol_version=7, auto_arm=True)
    v.reboot(0.0)
    v.poll(0.0)
    v.poll(0.01)
    assert v.armed and v.state is SupervisorState.READY
    assert v.receive(0.02, pk(PORT_PLATFORM, 0, bytes([1, 0]))) == [
        pk(PORT_PLATFORM, 0, bytes([1, 1]))
    ]
    assert not v.armed  # taken ...
    v.poll(0.03)
    v.poll(0.04)
    assert v.armed and v.state is SupervisorState.READY  # ... and undone
    assert v.receive(0.05, pk(PORT_SUPERVISOR, 1, bytes([1, 0]))) == []  # no supervisor port
    assert v.armed and [w for _, w in v.received] == ["disarm (platform)"]
    v.reboot(1.0)  # pre-flight checks passed, armed by itself; ready at the next pass ...
    v.receive(1.0, pk(PORT_PLATFORM, 0, bytes([1, 0])))  # ... unless disarmed before it
    v.poll(1.01)
    v.poll(1.02)
    assert not v.armed and v.state is SupervisorState.PREFLIGHT


def test_protocol_7_auto_arm_and_an_ignored_disarm_complete_with_a_warning_and_no_stop(
    tmp_path, capsys
):
    code, run_dir, snaps, printed = fly_build(tmp_path, capsys, protocol_version=7, auto_arm=True)
    assert code == errors.EXIT_OK, summary(run_dir)["reason"]
    warnings = warn_events(run_dir)
    assert sorted(w["agent"] for w in warnings) == [0, 1]
    for w in warnings:
        assert w["kind"] == "still_armed" and "stays armed after landing" in w["message"]
        assert "arms itself" in w["message"]
    assert len(printed) == 2
    for snap in snaps:  # on the vehicle: landed, motors off, armed, never emergency-stopped
        received = [what for _, what in snap["received"]]
        assert "disarm (platform)" in received
        assert not [w for w in received if "emergency stop" in w], received
        assert snap["state"] is SupervisorState.READY and snap["armed"]
        assert not snap["motors_running"] and snap["pose"][2] == 0.0


# -- 3. the motors stop on the ground, by the commander, before the link closes ---------------------


def test_the_vcf_records_where_its_motors_stopped_and_a_cut_in_the_air_drops_it():
    v = VirtualCrazyflie(auto_arm=True)
    v.reboot(0.0)
    t = 0.0
    for t in (0.0, 0.01, 0.02):
        v.poll(t)
    v.receive(t, pk(PORT_HL, 0, struct.pack("<BBff?f", 7, 0, 0.5, 0.0, True, 0.5)))  # take-off
    v.poll(0.6)
    v.receive(0.6, pk(PORT_HL, 0, struct.pack("<BBff?f", 8, 0, 0.0, 0.0, True, 1.0)))  # land
    for k in range(1, 51):
        v.poll(0.6 + 0.01 * k)  # half way down
    z_mid = v.pose[2]
    v.receive(1.105, bytes([3 << 4 | 0x0C]) + struct.pack("<fffH", 0, 0, 0, 0))  # zero thrust
    stop = v.motor_stop
    assert stop.cause == "zero-thrust setpoint" and stop.t_s == 1.105
    assert stop.z_m == pytest.approx(z_mid, abs=0.02) and stop.vz_m_s < -0.5  # cubic: -0.75 m/s
    v.poll(1.5)
    assert v.pose[2] == 0.0  # it fell

    v = VirtualCrazyflie(auto_arm=True)
    v.reboot(0.0)
    for t in (0.0, 0.01, 0.02):
        v.poll(t)
    v.receive(t, pk(PORT_HL, 0, struct.pack("<BBff?f", 7, 0, 0.5, 0.0, True, 0.5)))
    v.poll(0.6)
    v.receive(0.6, pk(PORT_HL, 0, struct.pack("<BBff?f", 8, 0, 0.0, 0.0, True, 0.5)))
    for k in range(1, 61):
        v.poll(0.6 + 0.01 * k)
    stop = v.motor_stop
    assert stop.cause == "high-level landing finished" and stop.z_m == 0.0
    assert abs(stop.vz_m_s) < 0.05
    v.receive(1.3, pk(PORT_GENERIC, 0, bytes([0])))  # stopped already: nothing new recorded
    assert v.motor_stop is stop


@pytest.mark.parametrize(
    ("crazyflie", "vcf_options"),
    [({}, {}), ({"arm": False}, {"auto_arm": True})],
    ids=["armed by the plant", "auto-armed, arm: false"],
)
def test_the_motors_stop_on_the_ground_by_the_commander_before_the_link_closes(
    tmp_path, capsys, crazyflie, vcf_options
):
    """A landing of 1 s: the estimate is below 5 cm for its last 0.2 s, still descending at up to
    0.5 m/s; closing the link then would cut the motors in the air."""
    crazyflie = {"land_duration_s": 1.0, **crazyflie}
    code, run_dir, snaps, _ = fly_build(tmp_path, capsys, crazyflie=crazyflie, **vcf_options)
    assert code == errors.EXIT_OK, summary(run_dir)["reason"]
    for snap in snaps:
        stop = snap["motor_stop"]
        received = snap["received"]
        closed_s = min(t for t, what in received if what == "zero-thrust setpoint")
        assert stop.cause in BY_THE_COMMANDER and stop.t_s < closed_s, (stop, received)
        assert abs(stop.z_m) <= 0.01 and abs(stop.vz_m_s) <= 0.05, stop
        assert "high-level stop" in [what for _, what in received]
        assert not [w for _, w in received if "emergency stop" in w]
        assert snap["state"] is not SupervisorState.LOCKED and not snap["motors_running"]
