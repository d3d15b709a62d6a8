"""The firmware behaviour of one virtual Crazyflie, without the radio protocol: the supervisor's
states and the setpoint watchdog, setpoint priorities, high-level trajectories, the motion and
the controllers' tracking of velocity and height, the battery, the estimator's convergence, its
fusion of external poses and its resets, the parameters and log variables, and the fault knobs.
It is over 600 lines because these are one state machine whose
parts read each other's state every update (the supervisor the setpoints, the motion the
supervisor, the estimate the motion); split, each part would reach into the others.

:class:`drivers.vcf.vehicle.VirtualCrazyflie` puts the CRTP services on top; see
:mod:`drivers.vcf` for what is modelled and why.

Example::

    fw = Firmware("cf1", auto_arm=True)
    fw.run(0.0)                     # the supervisor: pre-flight checks passed, auto-armed: READY
    fw.stream_setpoint(0.0, "hover", (0.3, 0.0, 0.0, 0.5))
    fw.run(0.01)                    # the motors follow the setpoint from here
    fw.run(0.5)
    fw.pose                         # (0.083..., 0.0, 0.48..., 0.0); fw.state is FLYING
"""

from __future__ import annotations

import cmath
import dataclasses
import enum
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from drivers.vcf.crtp import PARAM_READ_ONLY, PARAM_TYPES
from flightlab import dynamics

#: Setpoint watchdog of the firmware's commander: level out, then lock the motors, s.
WDT_LEVEL_OUT_S = 0.5
WDT_SHUTDOWN_S = 2.0
#: The firmware keeps calling a vehicle "flying" this long after its motors went to idle, s.
IS_FLYING_HYSTERESIS_S = 2.0
#: Emergency-stop keepalive timeout, s (once the first keepalive arrived).
ESTOP_WATCHDOG_S = 1.0
#: How often the supervisor runs, s.
SUPERVISOR_PERIOD_S = 0.01
#: Time constant of the estimator's convergence after a reset (the variance decays), s.
ESTIMATOR_TAU_S = 0.02
#: Share of the innovation (external position minus estimate) an external pose or position
#: corrects in the estimator, per packet (a constant-gain stand-in for the Kalman update).
EXT_POSE_GAIN = 0.5
#: Gravity, m/s^2 (a vehicle whose motors stop in the air falls).
GRAVITY = 9.81
#: What ``motor.m1..m4`` log while the motors run (the PWM ratio of a hover, roughly: the vcf has
#: no thrust model), and 0 when they are off.
HOVER_MOTOR_RATIO = 40000


class SupervisorState(enum.Enum):
    """The firmware supervisor's states (reset and free fall are passed through in one tick)."""

    PREFLIGHT = "pre-flight checks passed"
    READY = "ready to fly"
    FLYING = "flying"
    LEVEL_OUT = "warning, level out"
    LANDED = "landed"
    LOCKED = "locked"


_MOTORS_ALLOWED = (
    SupervisorState.READY,
    SupervisorState.FLYING,
    SupervisorState.LEVEL_OUT,
    SupervisorState.LANDED,
)
_IN_FLIGHT = (SupervisorState.FLYING, SupervisorState.LEVEL_OUT)

# Commander priorities: the high-level commander has the lowest, streamed setpoints more.
_PRIO_DISABLE, _PRIO_HL, _PRIO_CRTP = 0, 1, 2


@dataclass
class VcfFaults:
    """Fault knobs of one virtual Crazyflie. Times are seconds after it first took off."""

    #: Probability that a packet of a high-rate stream is lost: streamed setpoints and external
    #: poses coming in, log data and link echoes going out. Connection set-up (TOC, params,
    #: platform), high-level and supervisor commands are spared: cflib's UDP driver never
    #: resends, so one lost set-up reply would stall the connect (the radio driver resends).
    loss: float = 0.0
    #: One-way latency added to every packet in both directions, s.
    latency_s: float = 0.0
    #: Power off at this time: no more packets either way, motors off (it falls), socket closed.
    die_at_s: float | None = None
    #: The downlink goes silent at this time; the vehicle still receives and obeys.
    silent_at_s: float | None = None
    #: The supervisor locks at this time (as after a crash: tumbled, motors off).
    lock_at_s: float | None = None
    #: Never answer anything (a bound but silent peer).
    mute: bool = False
    #: The supervisor is locked from power-on (as after a crash or an emergency stop that the
    #: vehicle was not rebooted from): it refuses to arm.
    locked: bool = False
    #: No positioning system: the estimator's position variance grows without bound.
    no_positioning: bool = False
    #: While the motors run, the on-board position estimate drifts along +x at this speed, m/s,
    #: except as external poses correct it (a vehicle with no positioning deck of its own).
    estimate_drift_m_s: float = 0.0
    #: Battery voltage at power-on, V, and its drain while the motors run, V/s.
    battery_start_v: float = 4.15
    battery_drain_v_per_s: float = 0.001
    #: The rate of the clock that stamps the log packets against the host's (0.983: 1.7 % slow,
    #: as measured on the firmware's SITL); the firmware's own timing stays on the host's.
    clock_rate: float = 1.0
    #: The estimator resets itself at this time, as the Kalman filter does when its state leaves
    #: its bounds (after a flip): the estimate jumps to ``kalman.initialX/Y/Z`` and stays offset
    #: from the truth (but for external poses); the supervisor notices nothing (no tumble).
    estimator_reset_at_s: float | None = None
    #: Seed of the loss draws.
    seed: int = 0
    #: Log groups (``"pm"``) or variables (``"pm.vbat"``) this firmware build does not have: they
    #: are left out of its log TOC (the firmware's SITL build has no ``pm`` group, for example).
    missing_log: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {self.loss}")
        if self.latency_s < 0.0:
            raise ValueError(f"latency_s must be >= 0, got {self.latency_s}")
        if not 0.5 <= self.clock_rate <= 2.0:
            raise ValueError(f"clock_rate must be in [0.5, 2], got {self.clock_rate}")
        self.missing_log = tuple(self.missing_log)
        for entry in self.missing_log:
            if not isinstance(entry, str) or not re.fullmatch(r"\w+(\.\w+)?", entry):
                raise ValueError(
                    f"missing_log: {entry!r} is not a log group or group.name (pm, pm.vbat)"
                )

    def logs(self, group: str, name: str) -> bool:
        """Whether this build has log variable ``group.name`` (see ``missing_log``)."""
        return group not in self.missing_log and f"{group}.{name}" not in self.missing_log


@dataclass(frozen=True)
class MotorStop:
    """The last time a vehicle's motors stopped: when (s, its owner's clock), the true height
    (m) and vertical speed (m/s, negative downwards) at that instant, and what stopped them
    (``"high-level landing finished"``, ``"high-level stop"``, ``"stop setpoint"``,
    ``"zero-thrust setpoint"`` (what cflib's ``close_link`` sends), ``"supervisor: locked"``,
    ``"power off"``, ...). Stopped in the air, the vehicle falls from ``z_m``."""

    t_s: float
    z_m: float
    vz_m_s: float
    cause: str


@dataclass(frozen=True)
class VcfTracking:
    """How a virtual Crazyflie's controllers track streamed setpoints. The defaults are fitted to
    the firmware (SITL) flying the shipped missions: 0.9 of a commanded horizontal velocity
    (0.27 m/s for 0.3), reached with a first-order lag. :data:`EXACT_TRACKING` flies the sim's
    unicycle exactly.

    The horizontal velocity (world frame) follows ``gain x`` the commanded one (a hover setpoint's
    body-frame velocity turned by the yaw, or a world-frame velocity) with time constant
    ``velocity_tau_s``; the yaw rate is tracked exactly; the height follows a hover setpoint's
    ``z`` with time constant ``height_tau_s``. Both loops act on the estimate, so the truth ends
    off by the estimate's error. High-level trajectories are tracked exactly (on the estimate).
    """

    velocity_gain: float = 0.9
    velocity_tau_s: float = 0.2
    height_tau_s: float = 0.15

    def __post_init__(self) -> None:
        if not 0.0 < self.velocity_gain <= 2.0:
            raise ValueError(f"velocity_gain must be in (0, 2], got {self.velocity_gain}")
        if not 0.0 <= self.velocity_tau_s <= 5.0:
            raise ValueError(f"velocity_tau_s must be in [0, 5] s, got {self.velocity_tau_s}")
        if not 0.0 <= self.height_tau_s <= 5.0:
            raise ValueError(f"height_tau_s must be in [0, 5] s, got {self.height_tau_s}")


#: The sim's unicycle, exactly: the commanded velocity at once (the height keeps its lag).
EXACT_TRACKING = VcfTracking(velocity_gain=1.0, velocity_tau_s=0.0)


def _arc(omega: float, t: float) -> complex:
    """``integral_0^t exp(i omega s) ds``, also for ``omega`` near 0."""
    a = omega * t
    if abs(a) < 1e-4:
        return t * complex(1.0 - a * a / 6.0, a / 2.0)
    return (cmath.exp(1j * a) - 1.0) / (1j * omega)


@dataclass(frozen=True)
class _Setpoint:
    """The commander's current setpoint: its kind, values, arrival time and priority."""

    kind: str  # "null", "hover", "velocity", "position", "hl"
    values: tuple[float, ...] = ()
    stamp_s: float = -math.inf
    priority: int = _PRIO_DISABLE
    source: str = ""  # what sent a "null" setpoint: the motors' stop cause


@dataclass
class _Trajectory:
    """A high-level commander move: straight line with a smooth (cubic) time profile."""

    kind: str  # "takeoff", "goto", "land"
    start: tuple[float, float, float, float]  # x, y, z, yaw
    end: tuple[float, float, float, float]
    t0_s: float
    duration_s: float

    def at(self, t_s: float) -> tuple[float, float, float, float]:
        if self.duration_s <= 0.0:
            return self.end
        tau = min(max((t_s - self.t0_s) / self.duration_s, 0.0), 1.0)
        s = tau * tau * (3.0 - 2.0 * tau)
        x0, y0, z0, yaw0 = self.start
        x1, y1, z1, yaw1 = self.end
        dyaw = float(dynamics.wrap_angle(yaw1 - yaw0))
        return (
            x0 + s * (x1 - x0),
            y0 + s * (y1 - y0),
            z0 + s * (z1 - z0),
            float(dynamics.wrap_angle(yaw0 + s * dyaw)),
        )

    def vz(self, t_s: float) -> float:
        """The vertical speed at ``t_s``, m/s (the time profile's derivative; 0 outside it)."""
        tau = (t_s - self.t0_s) / self.duration_s if self.duration_s > 0.0 else 1.0
        if not 0.0 < tau < 1.0:
            return 0.0
        return (self.end[2] - self.start[2]) * 6.0 * tau * (1.0 - tau) / self.duration_s

    def finished(self, t_s: float) -> bool:
        return t_s >= self.t0_s + self.duration_s


class Firmware:
    """One vehicle's firmware model, driven with a time ``now`` (s, monotonic) by its owner.

    ``start`` is the pose on the floor at power-on ``(x_m, y_m, yaw_rad)``. ``auto_arm`` arms the
    vehicle by itself after the pre-flight checks (as brushed Crazyflie 2.x firmware does); off,
    arming must be requested. ``landed_hysteresis_s`` is the firmware's 2 s before a vehicle with
    idle motors is no longer "flying"; tests may shorten it. ``tracking`` is how the controllers
    track setpoints (default: :class:`VcfTracking`, fitted to the firmware).
    """

    def __init__(
        self,
        name: str = "vcf",
        start: Sequence[float] = (0.0, 0.0, 0.0),
        faults: VcfFaults | None = None,
        *,
        auto_arm: bool = False,
        landed_hysteresis_s: float = IS_FLYING_HYSTERESIS_S,
        tracking: VcfTracking | None = None,
    ) -> None:
        self.name = name
        self.faults = faults or VcfFaults()
        self.tracking = tracking or VcfTracking()
        self.auto_arm = bool(auto_arm)
        self.landed_hysteresis_s = float(landed_hysteresis_s)
        #: The pose on the floor at power-on ``(x_m, y_m, yaw_rad)``.
        self.start_pose = (float(start[0]), float(start[1]), float(start[2]))
        #: The parameters: ``[group, name, type code | access flag, format, value, default]``.
        self._params = self._build_params()
        self.reboot(0.0)

    # -- power ------------------------------------------------------------------------------
    def reboot(self, now: float) -> None:
        """Power-cycle: back on the floor at the start pose, unlocked, battery as configured."""
        self.boot_s = now
        x, y, yaw = self.start_pose
        self._pose = [x, y, float(dynamics.wrap_angle(yaw))]
        self._z = 0.0
        self._vz = 0.0  # vertical speed at the last update, m/s
        #: The horizontal velocity being flown, world frame, m/s (x + iy).
        self._vel = 0j
        self._t_ref = now
        self._motion: tuple = ("rest",)
        #: When, where and why the motors last stopped (None: they have not run since power-on).
        self.motor_stop: MotorStop | None = None
        self._state = SupervisorState.LOCKED if self.faults.locked else SupervisorState.PREFLIGHT
        self._armed = self.auto_arm and not self.faults.locked
        self._tumbled = False
        self._crashed = False
        self._estop = False
        self._estop_keepalive_s: float | None = None
        self._sp = _Setpoint("null", (), now, _PRIO_DISABLE)
        self._hl: _Trajectory | None = None
        self._hl_mode = "idle"  # "idle" (motors off), "flying", "disabled"
        self.hl_group_mask = 0
        self._last_thrust_s = -math.inf
        self._motor_s = 0.0
        self._first_flight_s: float | None = None
        self._dead = False
        self._next_supervisor_s = now
        self._ext_pose = [math.nan] * 7
        #: The estimate's error (estimate minus truth), x, y and z, m; external poses correct x, y.
        self._est_err = [0.0, 0.0, 0.0]
        #: External poses (or positions) received and fused by the estimator.
        self.ext_poses_used = 0
        self._estimator_reset_s = now
        #: When the ``estimator_reset_at_s`` fault reset the estimate (None: not yet).
        self.estimator_fault_s: float | None = None
        self._console: list[str] = []
        for p in self._params:
            p[4] = p[5]  # back to the default value

    # -- the firmware's tables ------------------------------------------------------------------
    def log_variables(self) -> list[tuple[str, str, int, Callable[[], float]]]:
        """What the firmware logs: ``(group, name, log type code, getter of the value now)``."""
        s = self
        table: list[tuple[str, str, int, Callable[[], float]]] = [
            ("stateEstimate", "x", 7, lambda: s._pose[0] + s._est_err[0]),
            ("stateEstimate", "y", 7, lambda: s._pose[1] + s._est_err[1]),
            ("stateEstimate", "z", 7, lambda: s._z + s._est_err[2]),
            ("stateEstimate", "yaw", 7, lambda: math.degrees(s._pose[2])),
            ("stateEstimate", "roll", 7, lambda: 0.0),
            ("stateEstimate", "pitch", 7, lambda: 0.0),
            ("pm", "vbat", 7, lambda: s.battery_v),
            ("kalman", "varPX", 7, lambda: s.position_variance),
            ("kalman", "varPY", 7, lambda: s.position_variance),
            ("kalman", "varPZ", 7, lambda: s.position_variance),
            ("pm", "state", 4, lambda: 3.0 if s.battery_v < 3.2 else 0.0),
            ("supervisor", "info", 2, lambda: float(s.info_bitfield)),
            ("sys", "canfly", 1, lambda: float(s._state in _MOTORS_ALLOWED)),
            ("sys", "isFlying", 1, lambda: float(s._state in _IN_FLIGHT)),
            ("sys", "isTumbled", 1, lambda: float(s._tumbled)),
            ("radio", "isConnected", 1, lambda: 1.0),
            ("radio", "rssi", 1, lambda: 40.0),
            ("locSrv", "x", 7, lambda: s._ext_pose[0]),
            ("locSrv", "y", 7, lambda: s._ext_pose[1]),
            ("locSrv", "z", 7, lambda: s._ext_pose[2]),
            ("locSrv", "qx", 7, lambda: s._ext_pose[3]),
            ("locSrv", "qy", 7, lambda: s._ext_pose[4]),
            ("locSrv", "qz", 7, lambda: s._ext_pose[5]),
            ("locSrv", "qw", 7, lambda: s._ext_pose[6]),
            # the legacy arming flag (firmware before supervisor.info), the Kalman filter's own
            # position, the attitude's yaw (degrees) and the motors' PWM ratios
            ("sys", "armed", 4, lambda: float(s._armed)),
            ("kalman", "stateX", 7, lambda: s._pose[0] + s._est_err[0]),
            ("kalman", "stateY", 7, lambda: s._pose[1] + s._est_err[1]),
            ("kalman", "stateZ", 7, lambda: s._z),
            ("stabilizer", "yaw", 7, lambda: math.degrees(s._pose[2])),
            *(("motor", f"m{k}", 3, s._motor_ratio) for k in range(1, 5)),
        ]
        return table

    def _motor_ratio(self) -> float:
        return float(HOVER_MOTOR_RATIO) if self.motors_running else 0.0

    @staticmethod
    def _build_params() -> list[list]:
        # [group, name, type code | access flag, format, value, default]
        rows = [
            ("stabilizer", "estimator", 0x08, 2),
            ("stabilizer", "controller", 0x08, 1),
            ("stabilizer", "stop", 0x08, 0),
            ("commander", "enHighLevel", 0x08, 1),
            ("kalman", "resetEstimation", 0x08, 0),
            ("kalman", "initialX", 0x06, 0.0),
            ("kalman", "initialY", 0x06, 0.0),
            ("kalman", "initialZ", 0x06, 0.0),
            ("supervisor", "infdmp", 0x08, 0),
            ("pm", "lowVoltage", 0x06, 3.2),
            ("pm", "criticalLowVoltage", 0x06, 3.0),
            ("locSrv", "extQuatStdDev", 0x06, 0.05),
            ("firmware", "modified", 0x08 | PARAM_READ_ONLY, 0),
        ]
        return [[g, n, t, PARAM_TYPES[t & 0x0F], v, v] for g, n, t, v in rows]

    # -- what tests (and the protocol) may look at ------------------------------------------------------------
    @property
    def state(self) -> SupervisorState:
        """The supervisor's state."""
        return self._state

    @property
    def battery_v(self) -> float:
        """Battery voltage now, V."""
        f = self.faults
        return f.battery_start_v - f.battery_drain_v_per_s * self._motor_s

    @property
    def position_variance(self) -> float:
        """The estimator's position variance, m^2: large after a reset, settling in ~0.1 s."""
        since = self._t_ref - self._estimator_reset_s
        if self.faults.no_positioning:
            return 1e-4 + 0.1 * since
        return 1e-4 + math.exp(-since / ESTIMATOR_TAU_S)

    @property
    def motors_running(self) -> bool:
        """True while the motors are above idle."""
        return not self._dead and self._effective_motion()[0] not in ("off",)

    @property
    def pose(self) -> tuple[float, float, float, float]:
        """The true pose at the last update ``(x_m, y_m, z_m, yaw_rad)``."""
        return (self._pose[0], self._pose[1], self._z, self._pose[2])

    @property
    def ext_pose(self) -> tuple[float, ...]:
        """The last external pose ``(x, y, z, qx, qy, qz, qw)`` (NaN before the first)."""
        return tuple(self._ext_pose)

    @property
    def estimate(self) -> tuple[float, float]:
        """The on-board position estimate ``(x_m, y_m)`` (the truth plus the estimator's error)."""
        return (self._pose[0] + self._est_err[0], self._pose[1] + self._est_err[1])

    @property
    def estimate_pose(self) -> tuple[float, float, float, float]:
        """The on-board estimate ``(x_m, y_m, z_m, yaw_rad)``: what the controllers fly on."""
        e = self._est_err
        return (self._pose[0] + e[0], self._pose[1] + e[1], self._z + e[2], self._pose[2])

    @property
    def velocity(self) -> tuple[float, float]:
        """The horizontal velocity being flown, world frame ``(vx, vy)``, m/s."""
        return (self._vel.real, self._vel.imag)

    def clock_ms(self, now: float) -> int:
        """The 24-bit millisecond counter that stamps log packets (``faults.clock_rate``)."""
        return int(round((now - self.boot_s) * self.faults.clock_rate * 1000.0)) & 0xFFFFFF

    @property
    def param_values(self) -> dict[str, float]:
        """Every parameter's current value, by ``group.name``."""
        return {f"{p[0]}.{p[1]}": p[4] for p in self._params}

    @property
    def armed(self) -> bool:
        """The supervisor's arming flag."""
        return self._armed

    @property
    def crashed(self) -> bool:
        """The supervisor's crashed flag (cleared by a recovery once the vehicle is upright)."""
        return self._crashed

    @property
    def dead(self) -> bool:
        """True after the ``die_at_s`` fault struck."""
        return self._dead

    @property
    def info_bitfield(self) -> int:
        """The supervisor's state bitfield (bit 0 can be armed ... bit 10 HL disabled)."""
        st = self._state
        bits = 0
        if st is SupervisorState.PREFLIGHT and not self._tumbled:
            bits |= 1 << 0
        if self._armed:
            bits |= 1 << 1
        if self.auto_arm:
            bits |= 1 << 2
        if st in _MOTORS_ALLOWED:
            bits |= 1 << 3
        if st in _IN_FLIGHT:
            bits |= 1 << 4
        if self._tumbled:
            bits |= 1 << 5
        if st is SupervisorState.LOCKED:
            bits |= 1 << 6
        if self._crashed:
            bits |= 1 << 7
        if self._hl_mode == "flying":
            bits |= 1 << 8
        if self._hl is not None and self._hl.finished(self._t_ref):
            bits |= 1 << 9
        if self._hl_mode == "disabled":
            bits |= 1 << 10
        return bits

    def since_takeoff(self, now: float) -> float | None:
        """Seconds since the vehicle first took off (None before)."""
        return None if self._first_flight_s is None else now - self._first_flight_s

    def transmitting(self, now: float) -> bool:
        """Whether the downlink works now (the fault knobs)."""
        f = self.faults
        if f.mute or self._dead:
            return False
        since = self.since_takeoff(now)
        return not (f.silent_at_s is not None and since is not None and since >= f.silent_at_s)

    # -- motion -------------------------------------------------------------------------------
    def _effective_motion(self) -> tuple:
        """What the motors do under the current state and setpoint."""
        if self._dead or self._state not in _MOTORS_ALLOWED:
            return ("off",)
        if self._state is SupervisorState.LEVEL_OUT:
            return ("level",)
        sp = self._sp
        if sp.kind == "hl":
            if self._hl_mode != "flying" or self._hl is None:
                return ("off",)
            return ("hl", self._hl)
        if sp.kind in ("hover", "velocity", "position"):
            return (sp.kind, *sp.values)
        return ("off",)

    def advance(self, now: float) -> None:
        """Integrate the current motion from the last update to ``now`` (exactly)."""
        dt = now - self._t_ref
        if dt <= 0.0:
            return
        if self.faults.estimate_drift_m_s and self.motors_running:
            self._est_err[0] += self.faults.estimate_drift_m_s * dt
        m = self._motion
        kind = m[0]
        ex, ey, ez = self._est_err
        if kind == "hover":
            vx, vy, yawrate, z_sp = m[1:]
            self._fly(complex(vx, vy), yawrate, True, dt)
            tau = self.tracking.height_tau_s
            target = z_sp - ez  # the height loop flies the estimate to z_sp
            decay = math.exp(-dt / tau) if tau > 0.0 else 0.0
            self._z = max(0.0, target + (self._z - target) * decay)
            self._vz = (target - self._z) / tau if tau > 0.0 and self._z > 0.0 else 0.0
        elif kind == "velocity":
            vx, vy, vz, yawrate = m[1:]
            self._fly(complex(vx, vy), yawrate, False, dt)
            self._z = max(0.0, self._z + vz * dt)
            self._vz = vz if self._z > 0.0 else 0.0
        elif kind in ("position", "hl"):
            if kind == "hl":
                traj: _Trajectory = m[1]
                px, py, pz, pyaw = traj.at(now)
                self._vz = traj.vz(now)
            else:
                px, py, pz, pyaw = m[1:]
                self._vz = 0.0
            self._pose = [px - ex, py - ey, pyaw]  # tracked exactly, on the estimate
            self._z = max(0.0, pz - ez)
            self._vel = 0j
        else:  # "rest", "level" and "fall" hold x, y and the yaw
            self._vz = 0.0
            if kind == "fall":
                z0, t0 = m[1], m[2]
                self._z = max(0.0, z0 - 0.5 * GRAVITY * (now - t0) ** 2)
                self._vz = -GRAVITY * (now - t0) if self._z > 0.0 else 0.0
            self._vel = 0j
        if kind not in ("rest", "fall"):
            self._motor_s += dt
        self._t_ref = now

    def _fly(self, commanded: complex, yawrate: float, body: bool, dt: float) -> None:
        """Integrate the horizontal motion over ``dt`` exactly: the velocity follows ``gain x``
        the commanded one (``body``: a body-frame velocity, turning with the yaw) with a
        first-order lag, and the yaw turns at ``yawrate``."""
        x, y, yaw = self._pose
        g, tau = self.tracking.velocity_gain, self.tracking.velocity_tau_s
        if tau <= 0.0 and g == 1.0 and body:
            # the sim's unicycle, through the sim's own integrator
            speed = abs(commanded)
            phi = cmath.phase(commanded) if speed > 0.0 else 0.0
            nx, ny, nth = dynamics.step_reference(x, y, yaw + phi, speed, yawrate, dt)
            self._pose = [nx, ny, float(dynamics.wrap_angle(nth - phi))]
            self._vel = speed * cmath.exp(1j * nth)
            return
        # The target velocity is c exp(i w t) (w = 0 for a world-frame one); the lag's solution
        # is A exp(i w t) + (v0 - A) exp(-t / tau), with A = c / (1 + i w tau).
        c = g * commanded * (cmath.exp(1j * yaw) if body else 1.0)
        w = yawrate if body else 0.0
        if tau <= 0.0:
            shift, vel = c * _arc(w, dt), c * cmath.exp(1j * w * dt)
        else:
            a = c / (1.0 + 1j * w * tau)
            decay = math.exp(-dt / tau)
            shift = a * _arc(w, dt) + (self._vel - a) * tau * (1.0 - decay)
            vel = a * cmath.exp(1j * w * dt) + (self._vel - a) * decay
        yaw = float(dynamics.wrap_angle(yaw + yawrate * dt))
        self._pose = [x + shift.real, y + shift.imag, yaw]
        self._vel = vel

    def _set_motion(self, now: float) -> None:
        """Re-derive the motion after a change of state or setpoint (after advancing)."""
        eff = self._effective_motion()
        if eff[0] == "off":
            if self._motion[0] not in ("rest", "fall"):  # they ran until now
                self.motor_stop = MotorStop(now, self._z, self._vz, self._stop_cause())
            if self._z > 0.0:
                new: tuple = self._motion if self._motion[0] == "fall" else ("fall", self._z, now)
            else:
                new = ("rest",)
        elif eff[0] == "level":
            new = ("level",)
        else:
            new = eff
        self._motion = new
        if eff[0] != "off":
            self._last_thrust_s = now

    def _stop_cause(self) -> str:
        """What turns the motors off now (for :class:`MotorStop`)."""
        if self._dead:
            return "power off"
        if self._state not in _MOTORS_ALLOWED:
            return f"supervisor: {self._state.value}"
        if self._sp.kind == "hl":
            landed = self._hl is not None and self._hl.kind == "land"
            return "high-level landing finished" if landed else "high-level stop"
        return self._sp.source or "stop setpoint"

    # -- the supervisor ------------------------------------------------------------------------
    def _supervise(self, now: float) -> None:
        """One supervisor pass: faults, the setpoint watchdog and the state machine."""
        f = self.faults
        since = self.since_takeoff(now)
        if since is not None:
            if f.die_at_s is not None and since >= f.die_at_s and not self._dead:
                self._dead = True
            if f.lock_at_s is not None and since >= f.lock_at_s and not self._tumbled:
                self._tumbled = True
                self._crashed = True
            reset_due = f.estimator_reset_at_s is not None and since >= f.estimator_reset_at_s
            if reset_due and self.estimator_fault_s is None and not self._dead:
                self.estimator_fault_s = now
                self._reset_estimate_to_initial()
        if self._dead:
            return
        # The high-level commander feeds fresh setpoints while it is not disabled.
        if self._hl_mode != "disabled" and self._sp.priority <= _PRIO_HL and self._hl is not None:
            self._sp = _Setpoint("hl", (), now, _PRIO_HL)
        age = now - self._sp.stamp_s
        if age > WDT_LEVEL_OUT_S and self._sp.priority > _PRIO_DISABLE:
            # commander.c: a setpoint older than COMMANDER_WDT_TIMEOUT_STABILIZE loses its
            # priority, so the high-level commander's next command counts again.
            self._sp = dataclasses.replace(self._sp, priority=_PRIO_DISABLE)
        warn = age > WDT_LEVEL_OUT_S
        timeout = age > WDT_SHUTDOWN_S
        keepalive_lost = (
            self._estop_keepalive_s is not None and now > self._estop_keepalive_s + ESTOP_WATCHDOG_S
        )
        stop_param = self._param("stabilizer", "stop")[4] != 0
        estop = self._estop or keepalive_lost or stop_param
        flying = now - self._last_thrust_s < self.landed_hysteresis_s
        st = self._state
        S = SupervisorState
        new = st
        if st is S.PREFLIGHT:
            if estop:
                new = S.LOCKED
            elif self._armed and not self._tumbled:
                new = S.READY
        elif st is S.READY:
            if estop:
                new = S.LOCKED
            elif self._tumbled or not self._armed:
                new = S.PREFLIGHT
            elif flying:
                new = S.FLYING
        elif st in _IN_FLIGHT:
            if timeout or self._tumbled or estop or not self._armed:
                new = S.LOCKED
            elif st is S.FLYING and warn:
                new = S.LEVEL_OUT
            elif st is S.LEVEL_OUT and not warn:
                new = S.FLYING
            elif st is S.FLYING and not flying:
                new = S.LANDED
        elif st is S.LANDED:
            new = S.PREFLIGHT  # through the firmware's reset state, which disarms
        if new is not st:
            self._state = new
            if new not in _MOTORS_ALLOWED or st is S.LANDED:
                self._armed = False
            if new is S.PREFLIGHT and self.auto_arm:
                self._armed = True
            if new is S.FLYING and self._first_flight_s is None:
                self._first_flight_s = now
            if new is S.LOCKED:
                self.console("SUP: Locked, reboot required")

    def _reset_estimate_to_initial(self) -> None:
        """The Kalman filter's own reset in flight: the estimate jumps to ``kalman.initialX/Y/Z``
        (the yaw is kept), and with nothing absolute to pull it back it stays there."""
        init = [self._param("kalman", n)[4] for n in ("initialX", "initialY", "initialZ")]
        truth = (self._pose[0], self._pose[1], self._z)
        self._est_err = [float(i) - t for i, t in zip(init, truth)]
        self.console("ESTKALMAN: State out of bounds, resetting")

    def _param(self, group: str, name: str) -> list:
        for p in self._params:
            if p[0] == group and p[1] == name:
                return p
        raise KeyError(f"{group}.{name}")

    def _update(self, now: float) -> None:
        """Advance the motion, run the supervisor, re-derive the motion."""
        self.advance(now)
        self._poll_hl(now)
        self._supervise(now)
        self._set_motion(now)

    def run(self, now: float) -> None:
        """Run the supervisor when due (every ``SUPERVISOR_PERIOD_S``); else only integrate."""
        if now >= self._next_supervisor_s:
            self._update(now)
            self._next_supervisor_s = now + SUPERVISOR_PERIOD_S
        else:
            self.advance(now)

    def next_due(self) -> float:
        """The next time the supervisor runs, s."""
        return self._next_supervisor_s

    # -- the commander ------------------------------------------------------------------------
    def stream_setpoint(
        self, now: float, kind: str, values: tuple[float, ...], source: str = ""
    ) -> None:
        """A streamed setpoint: highest priority among ours, disables the high-level commander.
        ``source`` names what sent a ``"null"`` one (the stop cause of :class:`MotorStop`)."""
        self._sp = _Setpoint(kind, values, now, _PRIO_CRTP, source)
        if self._hl_mode != "disabled" and self._hl is not None:
            self._hl_mode = "disabled"

    def notify_setpoint_stop(self, now: float, remain_s: float) -> None:
        """Relax the streamed setpoint's priority and age it so that it expires in ``remain_s``."""
        setback = min(WDT_SHUTDOWN_S - remain_s, now - self.boot_s)
        self._sp = dataclasses.replace(
            self._sp, stamp_s=now - setback, priority=min(self._sp.priority, _PRIO_HL)
        )

    def hl_addressed(self, group: int) -> bool:
        """Whether a high-level command to ``group`` (0: every vehicle) is for this vehicle."""
        return not (group and not (group & self.hl_group_mask))

    def hl_stop(self, now: float) -> None:
        """The high-level stop: the planner goes idle, the motors stop."""
        here = self.estimate_pose
        self._hl_mode = "idle"
        self._hl = _Trajectory("stop", here, here, now, 0.0)
        self._hl_take_priority(now)

    def hl_fly(
        self, now: float, kind: str, end: tuple[float, float, float, float], duration_s: float
    ) -> None:
        """A high-level move (``takeoff``, ``land``, ``goto``) from the estimate to ``end``
        (x, y, z, yaw), planned and flown on the estimate."""
        self._hl = _Trajectory(kind, self.estimate_pose, end, now, duration_s)
        self._hl_mode = "flying"
        self._hl_take_priority(now)

    def _hl_take_priority(self, now: float) -> None:
        """High-level setpoints count only while no streamed setpoint holds a higher priority."""
        if self._sp.priority <= _PRIO_HL:
            self._sp = _Setpoint("hl", (), now, _PRIO_HL)

    def _poll_hl(self, now: float) -> None:
        if self._hl is not None and self._hl_mode == "flying" and self._hl.kind == "land":
            if self._hl.finished(now):
                self._hl_mode = "idle"  # landed: the planner stops the motors

    # -- supervisor requests ------------------------------------------------------------------
    def request_arming(self, do_arm: bool) -> bool:
        """Arm or disarm; False if the supervisor refuses (arming outside pre-flight)."""
        if do_arm == self._armed:
            return True
        if do_arm and not (self._state is SupervisorState.PREFLIGHT and not self._tumbled):
            return False
        self._armed = do_arm
        return True

    def recover(self) -> bool:
        """Crash recovery: clears the crashed flag unless the vehicle is tumbled."""
        if not self._crashed:
            return True
        if not self._tumbled:
            self._crashed = False
            return True
        return False

    def emergency_stop(self, now: float) -> None:
        """The emergency stop: locks until a reboot."""
        self._estop = True
        self._supervise(now)

    def estop_keepalive(self, now: float) -> None:
        """An emergency-stop keepalive: from the first on, their absence for 1 s stops."""
        self._estop_keepalive_s = now

    # -- parameters, positioning, console -------------------------------------------------------
    def set_param(self, now: float, ident: int, value: float) -> None:
        """Write parameter ``ident`` (a write of ``kalman.resetEstimation`` resets the estimator)."""
        p = self._params[ident]
        p[4] = value
        if (p[0], p[1]) == ("kalman", "resetEstimation") and p[4]:
            self._estimator_reset_s = now

    def external_position(self, xyz: tuple[float, float, float]) -> None:
        """An external position (kept for ``locSrv.x/y/z``), fused into the estimate."""
        self._ext_pose[:3] = list(xyz)
        self._fuse(xyz[0], xyz[1])

    def external_pose(self, pose: tuple[float, ...]) -> None:
        """An external pose ``(x, y, z, qx, qy, qz, qw)`` (kept for ``locSrv.*``), its position
        fused into the estimate."""
        self._ext_pose = list(pose)
        self._fuse(pose[0], pose[1])

    def _fuse(self, x_m: float, y_m: float) -> None:
        """The estimator's update on an external position: the estimate moves
        ``EXT_POSE_GAIN`` of the way to it, in x and y."""
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            return
        ex, ey = self.estimate
        self._est_err[0] += EXT_POSE_GAIN * (x_m - ex)
        self._est_err[1] += EXT_POSE_GAIN * (y_m - ey)
        self.ext_poses_used += 1

    def console(self, text: str) -> None:
        """A line for the console port (sent with the next poll)."""
        self._console.append(text)

    def take_console(self) -> list[str]:
        """The console lines since the last call."""
        lines, self._console = self._console, []
        return lines
