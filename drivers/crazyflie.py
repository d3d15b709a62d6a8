"""The Crazyflie plant: N real (or virtual) Crazyflies through cflib, one URI per agent.

The lifecycle of :class:`~flightlab.plant.Plant` maps onto the vehicles like this (the module is
over 600 lines because these steps, each confirmed from telemetry with its deadline, its resends
and its failure message, are one sequence over the same links and flags; the links, the log, the
state sources, the clock map and the estimate's checks live in modules of their own):

============  ===================================================================================
phase step    what the vehicles are told (every step confirmed from telemetry, with a deadline)
============  ===================================================================================
connect       open every link at once with cflib's asynchronous ``Crazyflie.open_link`` and wait
              for all of them (link, log and param TOCs through the TOC cache, parameter values)
              up to ``crazyflie.connect_timeout_s``; a failure closes every link and names the URI,
              the stage it stalled in and what to check. Then check what each vehicle logs (a
              required variable missing refuses it, naming the variable; an optional one is a
              warning naming what goes without it: :mod:`drivers.cf_link`), set the parameters
              (Kalman estimator, an estimator reset, the mission's ``crazyflie.params``) and start
              one log block per vehicle at ``crazyflie.log_period_ms`` (and the motor block).
arm           the supervisor's arming request (cflib falls back to the legacy platform request on
              protocol versions below 12), until the supervisor reports armed (at once on a vehicle
              that arms itself)
takeoff       high-level commander take-off to ``flight_height_m`` over ``takeoff_duration_s``
begin_episode notify-setpoint-stop, then a high-level go-to to each agent's start pose (skipped
              when every agent is already there)
command       one streamed setpoint per agent per tick (the loop's rate), see below
land          notify-setpoint-stop, then a high-level land to z = 0 over ``land_duration_s``,
              down once the supervisor no longer counts the vehicle as flying and a trusted
              estimate is on the floor (else ``LandingUnconfirmed``); once the landing trajectory
              has ended, the high-level stop (the motors stop by the commander, on the ground),
              confirmed from the motor log where there is one; a second Ctrl-C while landing
              stops the motors at once
disarm        after the supervisor stops counting the vehicle as flying (the firmware's 2 s
              hysteresis: disarming earlier locks it), a disarm request; a vehicle that stays armed
              (auto-arming firmware arms itself again) is a warning: its motors are stopped
emergency     the supervisor's emergency stop (locks the vehicle until it is rebooted); not after a
              landing whose stop was confirmed: the motors are already off
close         every link closed (after a zero setpoint cflib sends itself, to stopped motors)
============  ===================================================================================

**The unicycle command.** ``(v_m_s, omega_rad_s)`` becomes, with ``setpoint_mode: hover``, a hover
setpoint: body-frame forward speed ``vx = v`` m/s, ``vy = 0``, yaw rate ``degrees(omega)`` deg/s
(counter-clockwise positive, as ``stateEstimate.yaw``) and the absolute height
``flight_height_m``; heading is the vehicle's yaw. With ``setpoint_mode: velocity_world``, a
world-frame velocity whose direction is the mid-step heading ``theta + omega dt / 2`` and whose
length is ``v sinc(omega dt / 2)`` (``dt`` the control period), so that holding it for one period
ends where the exact unicycle arc ends; ``vz`` steers the height back to ``flight_height_m``.

**State and health.** One log block per vehicle carries ``stateEstimate.x/y/z/yaw``, ``pm.vbat``
and ``supervisor.info`` (or the alternatives its firmware logs; without ``pm.vbat`` the battery is
NaN: no battery checks). The pose comes from a :class:`StateSource`: :class:`OnboardEstimate` (the
vehicle's own estimate from that block) is the default; :class:`drivers.mocap.MocapSource`
(motion capture over zenoh, ``--mocap``) replaces it and forwards every pose to the vehicle.
Log timestamps are mapped onto the plant clock by :mod:`drivers.cf_timing` (offset and rate,
less half cflib's ping round trip, so ``age_s`` includes the latency; a rate off by more than
``crazyflie.clock_rate_tolerance`` is a ``clock_rate`` report). ``link_ok`` is false once cflib
reports the link lost or no telemetry came for ``link_timeout_s``; ``link_quality`` is the share
of the expected log packets received in the last second; ``locked`` is the supervisor's locked,
crashed or tumbled bit; ``estimate_ok`` is false where the source distrusts its pose or the
vehicle's own estimate (which the firmware flies on) fails :mod:`drivers.cf_integrity`'s checks.
The links themselves (connect, parameters, the log block, close) are :mod:`drivers.cf_link`.

Example::

    plant = CrazyfliePlant.from_mission(mission, uris=["radio://0/80/2M/E7E7E7E701"])
    with flight(plant):
        obs = plant.begin_episode(mission.starts)
        plant.command(np.zeros((mission.n_agents, 2)))
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from drivers.cf_integrity import EstimateIntegrity, check_links, limits_for
from drivers.cf_link import Fleet, Link
from drivers.cf_log import (
    BIT_ARMED,
    BIT_AUTO_ARMED,
    BIT_CRASHED,
    BIT_FLYING,
    BIT_HL_ACTIVE,
    BIT_HL_DISABLED,
    BIT_HL_FINISHED,
    BIT_LOCKED,
    BIT_TUMBLED,
    MOTOR_STOP_SETTLE_S,
    describe_supervisor,
)
from drivers.cf_state import OnboardEstimate, StateSource
from drivers.cf_timing import rate_report
from flightlab import dynamics
from flightlab.clock import Clock, MonotonicClock
from flightlab.errors import ConfigError, LandingUnconfirmed, PlantError
from flightlab.mission import Mission
from flightlab.plant import Health, HealthReport, Observation, Plant
from flightlab.settings.plant import CrazyflieConfig

# cflib reports link errors through logging; the plant turns them into health and errors, so keep
# them off stderr unless the application configures logging itself.
logging.getLogger("cflib").addHandler(logging.NullHandler())

#: How long the last streamed setpoint stays valid after notify-setpoint-stop, ms.
NOTIFY_STOP_VALID_MS = 500
#: A landed vehicle is below this height, m.
LANDED_Z_M = 0.05
#: How long the motors have to stop after the high-level stop at the end of a landing, s.
MOTOR_STOP_TIMEOUT_S = 1.0
#: How long a disarm request has to take effect before the vehicle counts as staying armed, s.
DISARM_TIMEOUT_S = 2.0
#: How long an auto-arming firmware's supervisor takes to settle: after a landing it resets and
#: arms itself again (four 40 ms passes), after a disarm request it arms itself again (two). The
#: disarm is asked this long after the landing, and its outcome read this long after, s.
DISARM_SETTLE_S = 0.25


def velocity_world_setpoint(
    v_m_s: float, omega_rad_s: float, theta_rad: float, dt_s: float
) -> tuple[float, float]:
    """World-frame velocity ``(vx, vy)`` m/s that, held for ``dt_s`` while the yaw turns at
    ``omega_rad_s``, ends where the unicycle's exact arc from heading ``theta_rad`` ends.

    The arc's chord points along the mid-step heading ``theta + omega dt / 2`` and is
    ``v dt sinc(omega dt / 2)`` long (``sinc(a) = sin(a) / a``).
    """
    half = 0.5 * omega_rad_s * dt_s
    sinc = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
    speed = v_m_s * sinc
    return speed * math.cos(theta_rad + half), speed * math.sin(theta_rad + half)


class CrazyfliePlant(Plant):
    """Crazyflies behind the :class:`Plant` interface (see the module docstring)."""

    def __init__(
        self,
        n_agents: int,
        low: np.ndarray,
        high: np.ndarray,
        uris: Sequence[str],
        names: Sequence[str],
        config: CrazyflieConfig,
        dt_s: float,
        clock: Clock | None = None,
        state_source: StateSource | None = None,
        battery_min_v: float = 0.0,
    ) -> None:
        super().__init__(n_agents, low, high)
        self.battery_min_v = float(battery_min_v)
        if len(uris) != n_agents or len(names) != n_agents:
            raise ConfigError("--uri", f"{len(uris)} URI(s) for {n_agents} agent(s)")
        self.cfg = config
        self.dt_s = float(dt_s)
        self._clock = clock or MonotonicClock()
        self.fleet = Fleet(
            uris,
            names,
            config,
            self._clock,
            notify=lambda n: self._notice(n.kind, n.agent, n.message),
        )
        self.links = self.fleet.links
        self.source: StateSource = state_source or OnboardEstimate()
        limits = limits_for(float(max(abs(self.low[0]), abs(self.high[0]))), config)
        self.integrity = [EstimateIntegrity(lk.label(), lk.index, limits) for lk in self.links]
        self._clock_reported = [False] * n_agents
        self._unconfirmed: dict[str, str] = {}  # landings not confirmed, by vehicle: why
        self._airborne = False
        self._may_spin = False  # armed (or arming): an emergency stop has something to stop
        self._streaming = False
        self._keepalive_stop = threading.Event()
        self._keepalive: threading.Thread | None = None

    @classmethod
    def from_mission(
        cls,
        mission: Mission,
        clock: Clock | None = None,
        uris: Sequence[str] | None = None,
        state_source: StateSource | None = None,
    ) -> CrazyfliePlant:
        """A plant for ``mission``: URIs from ``uris`` (in agent order) or ``agents[i].uri``."""
        if uris is None:
            missing = [a.name for a in mission.agents if not a.uri]
            if missing:
                raise ConfigError(
                    "agents",
                    f"agent(s) {', '.join(missing)} have no uri; add one per agent to the "
                    "mission or pass --uri URI1,URI2,... (one per agent, in order)",
                )
            uris = [a.uri for a in mission.agents]  # type: ignore[misc]
        uris = [u.strip() for u in uris]
        if len(uris) != mission.n_agents:
            raise ConfigError(
                "--uri",
                f"{len(uris)} URI(s) for {mission.n_agents} agent(s); give one per agent, in "
                "the mission's agent order",
            )
        for u in uris:
            if "://" not in u:
                raise ConfigError(
                    "--uri",
                    f"{u!r} is not a URI; use radio://0/80/2M/E7E7E7E7E7 or udp://HOST:PORT",
                )
        if len(set(uris)) != len(uris):
            raise ConfigError("--uri", "two agents share a URI; every vehicle needs its own")
        return cls(
            mission.n_agents,
            mission.actions.low,
            mission.actions.high,
            uris,
            [a.name for a in mission.agents],
            mission.crazyflie,
            mission.dt_s,
            clock,
            state_source,
            battery_min_v=mission.watchdog.battery_warn_v,
        )

    # -- small helpers ------------------------------------------------------------------------
    def _now(self) -> float:
        return self._clock.now()

    # -- connect ------------------------------------------------------------------------------
    def _do_connect(self) -> None:
        self.fleet.create()
        try:
            self.fleet.connect()
            self.source.start(self)
        except BaseException:
            self._close_links()
            raise

    # -- arm, take off, fly, land -------------------------------------------------------------
    def _do_arm(self) -> None:
        for link in self.links:
            _, info = self.fleet.telemetry(link)
            if info & (BIT_LOCKED | BIT_CRASHED | BIT_TUMBLED):
                raise PlantError(
                    f"{link.label()} is locked or crashed (supervisor {describe_supervisor(info)}); "
                    "reboot it and check it stands level"
                )
            with link.lock:
                vbat = link.vbat
            if vbat < self.battery_min_v:
                raise PlantError(
                    f"{link.label()} battery {vbat:.2f} V is below {self.battery_min_v:.2f} V "
                    "(watchdog.battery_warn_v) before take-off; charge or swap it"
                )
        self._may_spin = True
        if not self.cfg.arm:
            return
        self._until(
            "arm",
            self.links,
            lambda lk: lk.cf.supervisor.send_arming_request(True),
            lambda lk: bool(self.fleet.telemetry(lk)[1] & BIT_ARMED),
            0.3,
            2.0,
            "refused to arm (supervisor {state}); check it stands level and is not locked",
        )
        if self.cfg.estop_watchdog:
            self._keepalive_stop.clear()
            self._keepalive = threading.Thread(
                target=self._keepalive_loop, name="cf-estop-keepalive", daemon=True
            )
            self._keepalive.start()

    def _keepalive_loop(self) -> None:
        while not self._keepalive_stop.wait(0.2):
            for link in self.links:
                if link.cf is not None:
                    link.cf.supervisor.send_emergency_stop_watchdog()

    def _until(
        self,
        what: str,
        links: Sequence[Link],
        send: Callable[[Link], None],
        done: Callable[[Link], bool],
        resend_s: float,
        timeout_s: float,
        failure: str | None,
        tries: int = 3,
    ) -> list[Link]:
        """Send to every link, wait until ``done`` for all, resend to laggards every ``resend_s``.
        At the timeout, raise a PlantError with ``failure`` about the first laggard, or (``failure``
        None) return the laggards; ``[]`` when all are done."""
        for lk in links:
            send(lk)
        start = self._now()
        sent = dict.fromkeys((lk.index for lk in links), start)
        count = dict.fromkeys((lk.index for lk in links), 1)
        while True:
            waiting = [lk for lk in links if not done(lk)]
            if not waiting:
                return []
            now = self._now()
            lost = [lk for lk in waiting if not self.fleet.link_ok(lk, now)]
            if lost:
                raise PlantError(
                    f"link to {lost[0].label()} lost during {what} ({lost[0].lost_message or 'no telemetry'})"
                )
            locked = [
                lk for lk in waiting if self.fleet.telemetry(lk)[1] & (BIT_LOCKED | BIT_CRASHED)
            ]
            if locked and what != "landing":  # a locked vehicle is down: landing is done
                info = self.fleet.telemetry(locked[0])[1]
                raise PlantError(
                    f"{locked[0].label()} locked during {what} (supervisor "
                    f"{describe_supervisor(info)}); reboot it"
                )
            if now - start >= timeout_s:
                if failure is None:
                    return waiting
                lk = waiting[0]
                pose, info = self.fleet.telemetry(lk)
                state = describe_supervisor(info)
                raise PlantError(
                    f"{lk.label()} " + failure.format(state=state, z=pose[2], x=pose[0], y=pose[1])
                )
            for lk in waiting:
                if now - sent[lk.index] >= resend_s and count[lk.index] < tries:
                    send(lk)
                    sent[lk.index] = now
                    count[lk.index] += 1
            self._clock.sleep_until(now + 0.01)

    def _do_takeoff(self) -> None:
        h = self.cfg.flight_height_m
        duration = self.cfg.takeoff_duration_s
        self._airborne = True  # from the first command on, landing is the way down
        self._until(
            "take-off",
            self.links,
            lambda lk: lk.cf.high_level_commander.takeoff(h, duration, yaw=None),
            lambda lk: self.fleet.telemetry(lk)[0][2] >= 0.9 * h,
            duration + 0.5,
            2.0 * duration + 2.0,
            "did not reach the flight height (z {z:.2f} m, supervisor {state})",
        )
        self._clock.sleep_until(self._now() + 0.1 * duration)  # the last tenth of the climb

    def _notify_stop(self) -> None:
        if self._streaming:
            for link in self.links:
                link.cf.commander.send_notify_setpoint_stop(NOTIFY_STOP_VALID_MS)
                self.integrity[link.index].stop_commands()
            self._streaming = False

    def _at(self, link: Link, target: np.ndarray) -> bool:
        (x, y, _z, yaw), _ = self.fleet.telemetry(link)
        dist = math.hypot(x - target[0], y - target[1])
        dyaw = abs(float(dynamics.wrap_angle(yaw - target[2])))
        return dist <= self.cfg.start_tolerance_m and dyaw <= self.cfg.start_tolerance_rad

    def _do_begin_episode(self, starts: np.ndarray) -> Observation:
        cfg = self.cfg
        if not all(self._at(lk, starts[lk.index]) for lk in self.links):
            self._notify_stop()
            duration = 1.0
            for lk in self.links:
                (x, y, _z, yaw), _ = self.fleet.telemetry(lk)
                t = starts[lk.index]
                dist = math.hypot(x - t[0], y - t[1])
                dyaw = abs(float(dynamics.wrap_angle(yaw - t[2])))
                duration = max(
                    duration, dist / cfg.transit_speed_m_s, dyaw / cfg.transit_yaw_rate_rad_s
                )
            h = cfg.flight_height_m

            def go(lk: Link) -> None:
                x, y, th = (float(v) for v in starts[lk.index])
                lk.cf.high_level_commander.go_to(x, y, h, th, duration)

            self._until(
                "the flight to the start",
                self.links,
                go,
                lambda lk: self._at(lk, starts[lk.index]),
                duration + 1.0,
                2.0 * duration + 3.0,
                "did not reach its start (at x {x:.2f}, y {y:.2f} m; supervisor {state})",
            )
        return self._do_observe()

    def _do_observe(self) -> Observation:
        state, stamp = self.source.latest()
        now = self._now()
        n = self.n_agents
        link_ok = np.zeros(n, bool)
        quality = np.zeros(n)
        battery = np.full(n, np.nan)
        locked = np.zeros(n, bool)
        expected = 1000.0 / self.cfg.log_period_ms  # packets in the last second
        for lk in self.links:
            i = lk.index
            with lk.lock:
                link_ok[i] = not lk.lost and now - lk.rx_s <= self.cfg.link_timeout_s
                recent = sum(1 for t in lk.rx_times if now - t <= 1.0)
                quality[i] = min(1.0, recent / expected, lk.radio_quality) if link_ok[i] else 0.0
                battery[i] = lk.vbat
                locked[i] = bool(lk.info & (BIT_LOCKED | BIT_CRASHED | BIT_TUMBLED))
        trusted, reports = self.source.status(now)
        own_ok, own_reports = check_links(self.links, self.integrity, now)
        estimate_ok = np.all(np.isfinite(state), axis=1) & trusted & own_ok
        reports = (*reports, *own_reports, *self._clock_reports())
        stamp = np.minimum(stamp, now)
        health = Health(link_ok, quality, battery, estimate_ok, locked, reports)
        return Observation(now, state, stamp, health)

    def _clock_reports(self) -> list[HealthReport]:
        """A vehicle clock whose rate is outside ``crazyflie.clock_rate_tolerance`` (once)."""
        out = []
        for lk in self.links:
            with lk.lock:
                found = rate_report(
                    lk.log_clock, lk.label(), lk.index, self.cfg.clock_rate_tolerance
                )
            if found is not None and not self._clock_reported[lk.index]:
                self._clock_reported[lk.index] = True
                out.append(found)
        return out

    def _do_command(self, action: np.ndarray) -> None:
        h = self.cfg.flight_height_m
        world = self.cfg.setpoint_mode == "velocity_world"
        if world:
            state, _ = self.source.latest()
        now = self._now()
        for lk in self.links:
            v, w = (float(a) for a in action[lk.index])
            self.integrity[lk.index].command(now, v, w)
            yawrate_deg_s = math.degrees(w)
            if world:
                vx, vy = velocity_world_setpoint(v, w, float(state[lk.index, 2]), self.dt_s)
                z = self.fleet.telemetry(lk)[0][2]
                vz = max(-0.2, min(0.2, h - z)) if math.isfinite(z) else 0.0  # back to height
                lk.cf.commander.send_velocity_world_setpoint(vx, vy, vz, yawrate_deg_s)
            else:
                lk.cf.commander.send_hover_setpoint(v, 0.0, yawrate_deg_s, h)
        self._streaming = True

    def _do_land(self) -> None:
        if not self._airborne:
            return
        try:
            self._notify_stop()
            duration = self.cfg.land_duration_s
            reachable = self.fleet.reachable()
            ends: dict[int, float] = {}  # when each landing trajectory ends (its last land)

            def land(lk: Link) -> None:
                lk.cf.high_level_commander.land(0.0, duration, yaw=None)
                ends[lk.index] = self._now() + duration

            for lk in self.links:
                if lk not in reachable:  # may still hear us: tell it too, but do not wait for it
                    land(lk)
            self._until(
                "landing",
                reachable,
                lambda lk: None if self._land_ran(lk) else land(lk),
                lambda lk: self._landed(lk),
                duration + 1.0,
                2.0 * duration + 3.0,
                "did not land (z {z:.2f} m, supervisor {state})",
            )
            self._stop_on_ground(reachable, ends)
            self._airborne = False
            # down and stopped by the commander: an emergency stop has nothing left to stop
            self._may_spin = len(reachable) < len(self.links)
        except KeyboardInterrupt:
            self._stop_motors()  # a second Ctrl-C while landing: stop now
            raise
        check_links(self.links, self.integrity, self._now())
        doubtful = [lk for lk in reachable if not self.integrity[lk.index].trusted]
        for lk in doubtful:
            z = self.fleet.telemetry(lk)[0][2]
            self._unconfirmed[lk.name] = self.integrity[lk.index].unconfirmed_landing(z)
        if doubtful:
            raise LandingUnconfirmed("; ".join(self._unconfirmed[lk.name] for lk in doubtful))

    def _land_ran(self, lk: Link) -> bool:
        """The vehicle is down or its land has run: no land is sent again (to a vehicle whose
        motors stopped, it would spin them up again)."""
        (_, _, z, _), info = self.fleet.telemetry(lk)
        planner_idle = not info & (BIT_HL_ACTIVE | BIT_HL_DISABLED)
        return z <= LANDED_Z_M or bool(info & BIT_HL_FINISHED and planner_idle)

    def _stop_on_ground(self, links: Sequence[Link], ends: dict[int, float]) -> None:
        """Stop the motors of landed vehicles by the commander, before anything closes the link.

        Waits until each landing trajectory has ended (the vehicle is on the ground: its last
        setpoint is z = 0), then sends the high-level stop (the planner goes idle and the firmware's
        setpoints become null ones: the motors stop, no setpoint times out, nothing locks), resent
        until the motor log shows every motor at or below idle; without a motor log, waits
        ``MOTOR_STOP_SETTLE_S``. Raises PlantError if a vehicle's motors still run after
        ``MOTOR_STOP_TIMEOUT_S``.
        """
        down = [lk for lk in links if not self.fleet.telemetry(lk)[1] & (BIT_LOCKED | BIT_CRASHED)]
        if not down:
            return
        self._clock.sleep_until(max(ends.get(lk.index, -math.inf) for lk in down))
        since = self._now()

        def stopped(lk: Link) -> bool:
            if self.fleet.telemetry(lk)[1] & (BIT_LOCKED | BIT_CRASHED):
                return True  # locked: the firmware holds its motors off
            running, heard_s = self.fleet.motors(lk)
            if running is None:
                return self._now() >= since + MOTOR_STOP_SETTLE_S
            return heard_s > since and not running

        self._until(
            "the stop after landing",
            down,
            lambda lk: lk.cf.high_level_commander.stop(),
            stopped,
            0.3,
            MOTOR_STOP_TIMEOUT_S,
            "still runs its motors after landing (supervisor {state}); stop it by hand "
            "(its battery)",
        )

    def _landed(self, lk: Link) -> bool:
        """Locked, or no longer flying (motors idle for the hysteresis) and, trusted, on the floor;
        an untrusted estimate's height is not waited for (the landing is not confirmed)."""
        (_, _, z, _), info = self.fleet.telemetry(lk)
        if info & (BIT_LOCKED | BIT_CRASHED):
            return True
        if info & BIT_FLYING:
            return False
        check_links(self.links, self.integrity, self._now())
        return z <= LANDED_Z_M or not self.integrity[lk.index].trusted

    def _do_disarm(self) -> None:
        if not self.cfg.arm:
            return
        links = self.fleet.reachable()
        # Disarming while the supervisor still counts the vehicle as flying (2 s after its motors
        # went to idle) locks it: wait for the supervisor's own verdict first.
        self.fleet.wait(
            lambda: all(not self.fleet.telemetry(lk)[1] & BIT_FLYING for lk in links), 4.0
        )
        links = [lk for lk in links if not self.fleet.telemetry(lk)[1] & BIT_FLYING]

        def info(lk: Link) -> int:
            return self.fleet.telemetry(lk)[1]

        def send(lk: Link) -> None:
            lk.cf.supervisor.send_arming_request(False)

        # A vehicle that arms itself (auto-arming firmware) takes the request and arms itself
        # again at once: tell it, but do not wait for it. Its supervisor first resets after the
        # landing (which disarms, and it arms itself again): ask once that is over, so that the
        # answer is not a race with it.
        auto = [lk for lk in links if info(lk) & BIT_AUTO_ARMED]
        if auto:
            self._clock.sleep_until(self._now() + DISARM_SETTLE_S)
        for lk in auto:
            send(lk)
        others = [lk for lk in links if lk not in auto]
        self._until(
            "disarm", others, send, lambda lk: not info(lk) & BIT_ARMED, 0.3, DISARM_TIMEOUT_S, None
        )
        if auto or any(lk.log_plan.legacy_supervisor for lk in others):
            self._clock.sleep_until(self._now() + DISARM_SETTLE_S)  # re-armed by itself?
        for lk in links:
            if info(lk) & BIT_ARMED:
                why = (
                    "its firmware arms itself (auto-arm) and armed again after the disarm request"
                    if info(lk) & BIT_AUTO_ARMED
                    else f"it did not take the disarm request within {DISARM_TIMEOUT_S:g} s"
                )
                self._notice(
                    "still_armed",
                    lk.index,
                    f"{lk.label()} stays armed after landing (supervisor "
                    f"{describe_supervisor(info(lk))}): {why}; its motors are stopped and "
                    "flightlab sends it no more setpoints, but any setpoint would start them: take "
                    "its battery out before handling it",
                )
        self._may_spin = False

    def _stop_motors(self) -> None:
        for _ in range(3):  # no resend on udp://, and the radio may drop one: say it thrice
            for lk in self.links:
                if lk.cf is not None and lk.cf.link is not None:
                    lk.cf.supervisor.send_emergency_stop()
        self._streaming = False
        self._airborne = False

    def _do_emergency_stop(self, reason: str) -> None:
        # Never armed: the motors cannot run, and an emergency stop would lock a vehicle standing
        # on the floor until it is rebooted.
        if self._may_spin:
            self._stop_motors()
        self._streaming = False

    def stats(self) -> dict[str, Any]:
        """Per vehicle, its clock (:meth:`~drivers.cf_timing.LogClock.summary`) and estimate
        checks' counts, the landings not confirmed, and the source's counts (on mocap,
        ``{"mocap": {body: {...}}}``, :meth:`drivers.mocap.MocapSource.stats`)."""
        out: dict[str, Any] = {
            "clock": {lk.name: lk.log_clock.summary() for lk in self.links},
            "estimate": {lk.name: self.integrity[lk.index].counts() for lk in self.links},
        }
        if self._unconfirmed:
            out["landing_unconfirmed"] = dict(self._unconfirmed)
        counts = self.source.stats()
        if counts:
            out["mocap"] = counts
        return out

    def _do_close(self) -> None:
        self._close_links()

    def _close_links(self) -> None:
        self._keepalive_stop.set()
        self.source.stop()
        self.fleet.close()
