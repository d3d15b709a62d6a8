"""What the Crazyflie plant reads from a vehicle's log, and the supervisor bitfield it decodes.

Each :class:`LogSignal` (position, yaw, supervisor, battery, variances, motors) has the sets of
variables that carry it, in order of preference; :func:`plan_log` picks, from a vehicle's log TOC,
the first set it logs in full, and the :class:`LogPlan` decodes the telemetry samples. The
connect (:mod:`drivers.cf_link`) and the pre-flight checklist (:mod:`drivers.cf_checks`) read the
same signals.

Example::

    plan = plan_log(lambda name: toc.get_element_by_complete_name(name) is not None)
    plan.variables(TELEMETRY)        # [("stateEstimate.x", "float"), ...]
    describe_supervisor(0x001A)      # "0x001a (armed, can fly, flying)"
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from cflib.crazyflie.supervisor import BIT_CAN_FLY, BIT_IS_ARMED, BIT_IS_FLYING, BIT_IS_TUMBLED

#: Supervisor bitfield bits (``supervisor.info``).
BIT_ARMED = 1 << 1
BIT_AUTO_ARMED = 1 << 2
BIT_FLYING = 1 << 4
BIT_TUMBLED = 1 << 5
BIT_LOCKED = 1 << 6
BIT_CRASHED = 1 << 7
BIT_HL_ACTIVE = 1 << 8
BIT_HL_FINISHED = 1 << 9
BIT_HL_DISABLED = 1 << 10
BIT_NAMES = (
    "can be armed",
    "armed",
    "auto-armed",
    "can fly",
    "flying",
    "tumbled",
    "locked",
    "crashed",
    "high-level commander active",
    "trajectory finished",
    "high-level commander disabled",
)
#: Without a motor log: how long after the stop at the end of a landing the plant waits before it
#: goes on (a few of the firmware's 40 ms supervisor passes and the radio's latency), s.
MOTOR_STOP_SETTLE_S = 0.15

#: The variables of one choice of a :class:`LogSignal`, with the types they are fetched as.
Choice = tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class LogSignal:
    """Something the plant reads from a vehicle's log. ``choices``: the sets of variables that
    carry it, in order of preference (the first one the vehicle's log TOC has in full is used).
    ``required``: a vehicle that logs none of them is refused at connect; ``use`` then says what
    flightlab needs it for, else what goes without it. ``fallback``: when non-empty, what is lost
    with a later choice (a warning)."""

    name: str
    choices: tuple[Choice, ...]
    required: bool
    use: str
    fallback: str = ""


def _floats(*names: str) -> Choice:
    return tuple((n, "float") for n in names)


POSITION = LogSignal(
    "position",
    (
        _floats("stateEstimate.x", "stateEstimate.y", "stateEstimate.z"),
        _floats("kalman.stateX", "kalman.stateY", "kalman.stateZ"),
    ),
    True,
    "its position estimate (the agent's state)",
)
YAW = LogSignal(
    "yaw", (_floats("stateEstimate.yaw"), _floats("stabilizer.yaw")), True, "its heading"
)
SUPERVISOR = LogSignal(
    "supervisor",
    (
        (("supervisor.info", "uint16_t"),),
        tuple((n, "uint8_t") for n in ("sys.armed", "sys.canfly", "sys.isFlying", "sys.isTumbled")),
    ),
    True,
    "its supervisor's state (arming, disarming, a lock or a crash)",
    fallback="a locked vehicle (an emergency stop, a setpoint timeout) is seen only when it is "
    "also tumbled, and whether it arms itself is not known",
)
BATTERY = LogSignal(
    "battery",
    (_floats("pm.vbat"),),
    False,
    "no battery monitoring: the pre-flight battery check and the watchdog's battery_warn_v and "
    "battery_critical_v limits are inactive; watch the battery by hand",
)
VARIANCES = LogSignal(
    "variances",
    (_floats("kalman.varPX", "kalman.varPY", "kalman.varPZ"),),
    False,
    "the estimate-settled check after the estimator reset is skipped; check by hand that the "
    "position estimate is still before take-off",
)
MOTORS = LogSignal(
    "motors",
    (tuple((f"motor.m{k}", "uint16_t") for k in range(1, 5)),),
    False,
    "the motors' stop at the end of a landing is not confirmed from telemetry; flightlab waits "
    f"{MOTOR_STOP_SETTLE_S:g} s after the stop instead",
)
#: The signals of the telemetry block (one per vehicle, at ``crazyflie.log_period_ms``); the
#: variances (while the estimate settles) and the motors have blocks of their own.
TELEMETRY = (POSITION, YAW, BATTERY, SUPERVISOR)
SIGNALS = (*TELEMETRY, VARIANCES, MOTORS)


@dataclass(frozen=True)
class LogPlan:
    """What one vehicle's log TOC offers: per signal name, the choice used (a signal it logs none
    of is absent). Built by :func:`plan_log`; decodes the telemetry block's samples."""

    used: dict[str, Choice]

    def variables(self, signals: Sequence[LogSignal]) -> list[tuple[str, str]]:
        """The variables to log for ``signals`` (those it has), with their fetch types."""
        return [v for sig in signals for v in self.used.get(sig.name, ())]

    @property
    def legacy_supervisor(self) -> bool:
        """True when the supervisor's state comes from the legacy ``sys.*`` variables."""
        return self.used.get("supervisor", SUPERVISOR.choices[0]) != SUPERVISOR.choices[0]

    def pose(self, data: dict) -> tuple[float, float, float, float]:
        """``(x_m, y_m, z_m, yaw_deg)`` of a telemetry sample."""
        x, y, z = (float(data[n]) for n, _ in self.used["position"])
        return x, y, z, float(data[self.used["yaw"][0][0]])

    def battery_v(self, data: dict) -> float:
        """The battery voltage of a telemetry sample, V (NaN: not logged)."""
        return float(data["pm.vbat"]) if "battery" in self.used else math.nan

    def supervisor_info(self, data: dict) -> int:
        """The supervisor bitfield of a telemetry sample (built from ``sys.*`` on firmware that
        logs only those: armed, can fly, flying, tumbled)."""
        if not self.legacy_supervisor:
            return int(data["supervisor.info"])
        bits = (BIT_IS_ARMED, BIT_CAN_FLY, BIT_IS_FLYING, BIT_IS_TUMBLED)
        values = (data[n] for n, _ in self.used["supervisor"])
        return sum(1 << bit for bit, v in zip(bits, values) if v)


def plan_log(logged: Callable[[str], bool], signals: Sequence[LogSignal] = SIGNALS) -> LogPlan:
    """The :class:`LogPlan` of a vehicle whose log TOC has ``group.name`` when
    ``logged(group.name)``: for each signal, its first choice logged in full."""
    used: dict[str, Choice] = {}
    for sig in signals:
        for choice in sig.choices:
            if all(logged(n) for n, _ in choice):
                used[sig.name] = choice
                break
    return LogPlan(used)


def lacking(sig: LogSignal, logged: Callable[[str], bool]) -> str:
    """The variables of ``sig`` a vehicle does not log, for messages: ``pm.vbat``, or
    ``stateEstimate.yaw (nor the alternative stabilizer.yaw)``."""
    first = ", ".join(n for n, _ in sig.choices[0] if not logged(n))
    others = []
    for choice in sig.choices[1:]:
        names = [n for n, _ in choice]
        absent = [n for n in names if not logged(n)]
        if absent == names:
            others.append(f"nor the alternative {', '.join(names)}")
        else:
            others.append(f"nor all of the alternative {', '.join(names)}: no {', '.join(absent)}")
    return first + (f" ({'; '.join(others)})" if others else "")


def describe_supervisor(info: int) -> str:
    """The supervisor bitfield in words, for messages: ``0x001a (armed, can fly, flying)``."""
    words = [name for bit, name in enumerate(BIT_NAMES) if info >> bit & 1]
    return f"0x{info:04x} ({', '.join(words) or 'nothing set'})"
