"""The plant sections of a mission: ``sim`` (the simulator's fidelity and fault knobs) and
``crazyflie`` (how the Crazyflie backend flies).

Example::

    parse(Sim, {"lag_tau_s": 0.05, "faults": {"link_lost_at_s": 3.0}}, "sim")
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from flightlab.config import short_repr, spec
from flightlab.errors import ConfigError


@dataclass(frozen=True)
class SimFaults:
    """Fault knobs of the simulated plant, for exercising the watchdog. Times are sim seconds."""

    #: Agent the link and state faults apply to (the battery knobs apply to every agent).
    agent: int = spec(0, lo=0)
    #: From this time on the agent's link is reported lost and its observations stop.
    link_lost_at_s: float | None = None
    #: From this time on the agent's state stops updating (stale estimate), the link stays up.
    state_frozen_at_s: float | None = None
    #: Battery voltage at take-off, V.
    battery_start_v: float = spec(4.1, lo=0.0)
    #: Battery drain while flying, V/s.
    battery_drain_v_per_s: float = spec(0.0, lo=0.0)


@dataclass(frozen=True)
class Sim:
    """The simulated plant. Every fidelity knob is off by default."""

    #: ``lockstep``: step once per command, as fast as possible; ``realtime``: paced by the clock.
    mode: Literal["lockstep", "realtime"] = "lockstep"
    #: Time constant of a first-order lag on the tracking of (v, omega), s; 0 = none.
    lag_tau_s: float = spec(0.0, lo=0.0)
    #: Standard deviation of position noise on observations, m.
    pos_noise_m: float = spec(0.0, lo=0.0)
    #: Standard deviation of heading noise on observations, rad.
    heading_noise_rad: float = spec(0.0, lo=0.0)
    #: Observation latency, s (rounded to whole steps).
    latency_s: float = spec(0.0, lo=0.0, hi=10.0)
    #: Probability that an agent's observation is not refreshed in a step.
    dropout_prob: float = spec(0.0, lo=0.0, hi=0.99)
    faults: SimFaults = SimFaults()


@dataclass(frozen=True)
class CrazyflieConfig:
    """How the Crazyflie backend flies (``drivers/crazyflie.py``); the sim ignores it.

    The unicycle command ``(v, omega)`` becomes, per ``setpoint_mode``: ``hover``, a hover
    setpoint (body-frame forward speed ``vx = v`` m/s, ``vy = 0``, yaw rate ``degrees(omega)``
    deg/s counter-clockwise, height ``flight_height_m``); or ``velocity_world``, a world-frame
    velocity ``v`` along the heading at mid-step (see the backend), the same yaw rate, ``vz = 0``.
    """

    #: Height of flight above the floor, m (take-off target and every setpoint's height).
    flight_height_m: float = spec(0.5, lo=0.05, hi=3.0)
    #: Duration of the high-level commander's take-off and landing, s.
    takeoff_duration_s: float = spec(2.0, lo=0.1, hi=20.0)
    land_duration_s: float = spec(2.0, lo=0.1, hi=20.0)
    #: Speed of the high-level moves that bring the vehicles to their starts, m/s and rad/s.
    transit_speed_m_s: float = spec(0.3, lo=0.0, lo_open=True, hi=2.0)
    transit_yaw_rate_rad_s: float = spec(1.0, lo=0.0, lo_open=True, hi=6.0)
    #: A vehicle this close to its start (m, rad) counts as there.
    start_tolerance_m: float = spec(0.05, lo=0.0, lo_open=True)
    start_tolerance_rad: float = spec(0.1, lo=0.0, lo_open=True)
    #: ``hover`` (body-frame velocity at a fixed height) or ``velocity_world``.
    setpoint_mode: Literal["hover", "velocity_world"] = "hover"
    #: Period of the telemetry log block (state estimate, battery, supervisor), ms; the firmware
    #: counts in units of 10 ms.
    log_period_ms: int = spec(10, lo=10, hi=2550)
    #: Connecting every vehicle (link, TOCs, parameter values) must finish within this, s.
    connect_timeout_s: float = spec(10.0, lo=0.1, hi=120.0)
    #: After the estimator reset, the position estimate must settle within this, s.
    estimate_timeout_s: float = spec(10.0, lo=0.1, hi=120.0)
    #: No telemetry for this long (s) and the link counts as lost.
    link_timeout_s: float = spec(0.5, lo=0.02, hi=10.0)
    #: A vehicle clock whose rate against the host's is off by more than this share (0.05: 5 %)
    #: is reported and lands the vehicles (the timestamp map follows any rate within 20 %).
    clock_rate_tolerance: float = spec(0.05, lo=0.0, lo_open=True, hi=0.15)
    #: Directory of cflib's TOC cache (``~`` expands; relative paths from the working directory;
    #: null: no cache).
    cache_dir: str | None = "~/.cache/flightlab/cflib-toc"
    #: Arm through the supervisor before take-off (firmware with CRTP protocol 12 or later;
    #: older firmware gets cflib's legacy arming request).
    arm: bool = True
    #: Send the supervisor's emergency-stop keepalive (the firmware then stops the motors 1 s
    #: after the keepalives stop, also after a clean landing: reboot before the next flight).
    estop_watchdog: bool = False
    #: Extra parameters set after connecting: a list of ``[group.name, value]``.
    params: tuple[tuple[str, float], ...] = ()
    #: The pre-flight checklist's thresholds (``flightlab checklist``), a YAML file relative to
    #: the working directory; null: the defaults (``checklists/default.yaml``).
    checklist: str | None = spec(None, max_len=500)

    def __post_init__(self) -> None:
        if self.log_period_ms % 10:
            raise ConfigError(
                "log_period_ms",
                f"must be a multiple of 10 ms (the firmware's unit), got {self.log_period_ms}",
            )
        if self.link_timeout_s < 2e-3 * self.log_period_ms:
            raise ConfigError(
                "link_timeout_s",
                f"{self.link_timeout_s} s is less than two log periods "
                f"({2e-3 * self.log_period_ms} s); raise it or shorten log_period_ms",
            )
        for k, (name, _) in enumerate(self.params):
            if name.count(".") != 1 or not all(name.split(".")):
                raise ConfigError(
                    f"params[{k}]",
                    f"{short_repr(name)} must be a parameter name like 'group.name'",
                )
