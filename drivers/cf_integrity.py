"""Integrity of a Crazyflie's own state estimate: jumps no vehicle can make, and an estimate that
disagrees with the motion it was commanded. Pure bookkeeping on given times (no I/O), so every
rule is tested with exact times.

The firmware flies on its estimate whatever the plant's state source (its height loop, the
high-level commander's take-off, moves and landing), so the plant checks that estimate always,
from the telemetry's samples.

==================  =====================================================  ===================
finding             when                                                   report (response)
==================  =====================================================  ===================
``estimate_jump``   a sample further from the last trusted one than the    ``warn`` once; the
                    fastest motion allows: horizontally ``max_speed_m_s``  estimate untrusted
                    x their time apart + ``jump_slack_m``, vertically      (``estimate_bad``:
                    ``max_climb_m_s`` x the time + ``jump_slack_m`` (a     hold, then land
                    Kalman filter that reset itself after a flip jumps     after
                    by metres); untrusted until back within                ``watchdog.
                    ``jump_slack_m`` of the last trusted sample            estimate_land_s``)
                    (or of a fresh external pose)
``correction``      a sample that would be a jump went toward an external  counted only
                    pose the vehicle was sent and no further (on the way
                    from the last trusted sample to the pose, within the
                    bounds above for their time apart; the pose measured
                    within ``reference_age_s``, :meth:`EstimateIntegrity.
                    reference`): the estimator fusing it after a gap
``estimate_motion`` over the last ``motion_window_s`` of streamed          ``warn`` once; the
                    commands, the estimate moved further from where the    estimate untrusted
                    commands lead than ``motion_slack_m`` +                while it disagrees
                    ``motion_share`` x the commanded path (a frozen or
                    drifting estimate); the commands are followed along
                    the estimate's own heading
==================  =====================================================  ===================

The bounds come from the mission (:func:`limits_for`): the fastest command (the action bounds) or
high-level move (``crazyflie.transit_speed_m_s``, take-off and landing), times ``SPEED_MARGIN``.
The motion check allows for the firmware's tracking, which reaches about 0.9 of a commanded
velocity with a lag of a few tenths of a second (``docs/hardware.md``).

Example::

    mon = EstimateIntegrity("cf1 (udp://127.0.0.1:40123)", 0, limits_for(0.5, mission.crazyflie))
    mon.sample(t_s, x_m, y_m, z_m, yaw_rad)     # every telemetry sample
    mon.command(t_s, v_m_s, omega_rad_s)        # every streamed command
    mon.reference(t_s, x_m, y_m, z_m)           # every external pose sent (mocap.forward)
    ok, reports = mon.status(now)               # once a tick
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.cf_link import Link
from flightlab.plant import HealthReport
from flightlab.settings.plant import CrazyflieConfig

#: The fastest a vehicle may move, as a multiple of the fastest it is told to move.
SPEED_MARGIN = 1.5
#: A sample may be this much further than the speed bounds allow, m (noise, a fused pose).
JUMP_SLACK_M = 0.1
#: The window of streamed commands the motion check compares the estimate with, s ...
MOTION_WINDOW_S = 2.0
#: ... and how far apart the estimate's and the commands' displacements may be over it: this,
#: m, plus MOTION_SHARE of the commanded path (the firmware's tracking lag and gain, turns).
MOTION_SLACK_M = 0.3
MOTION_SHARE = 0.4
#: An external pose measured this long before or after a sample may vouch for it, s.
REFERENCE_AGE_S = 0.2


@dataclass(frozen=True)
class IntegrityLimits:
    """The bounds an estimate is held to (see the module docstring)."""

    max_speed_m_s: float
    max_climb_m_s: float
    jump_slack_m: float = JUMP_SLACK_M
    motion_window_s: float = MOTION_WINDOW_S
    motion_slack_m: float = MOTION_SLACK_M
    motion_share: float = MOTION_SHARE
    reference_age_s: float = REFERENCE_AGE_S


def limits_for(max_command_m_s: float, cfg: CrazyflieConfig) -> IntegrityLimits:
    """The bounds for a mission whose fastest command is ``max_command_m_s`` (m/s), flown with
    ``cfg``: its high-level moves peak at 1.5 times their mean speed (a cubic profile)."""
    horizontal = max(max_command_m_s, 1.5 * cfg.transit_speed_m_s)
    shortest = min(cfg.takeoff_duration_s, cfg.land_duration_s)
    vertical = 1.5 * cfg.flight_height_m / shortest
    return IntegrityLimits(SPEED_MARGIN * horizontal, SPEED_MARGIN * vertical)


class EstimateIntegrity:
    """One vehicle's estimate: the last trusted sample, the recent samples and commands, and what
    was found. ``label`` names the vehicle in messages; times are the plant clock, s."""

    def __init__(self, label: str, agent: int, limits: IntegrityLimits) -> None:
        self.label = label
        self.agent = agent
        self.limits = limits
        #: Jumps and motion disagreements found; jumps onto an external pose (corrections).
        self.jumps = 0
        self.disagreements = 0
        self.corrections = 0
        #: What made the estimate untrusted last (for messages; empty while never).
        self.why = ""
        self._anchor: tuple[float, float, float, float] | None = None  # t, x, y, z
        self._jump_s: float | None = None
        self._reference: tuple[float, float, float, float] | None = None  # t, x, y, z
        self._motion_bad = False
        self._samples: collections.deque[tuple[float, float, float, float]] = collections.deque()
        self._commands: collections.deque[tuple[float, float, float, float]] = collections.deque()
        self._yaw = math.nan
        self._pending: list[HealthReport] = []

    @property
    def trusted(self) -> bool:
        """False from a jump until the estimate is back, and while it disagrees with the
        commanded motion."""
        return self._jump_s is None and not self._motion_bad

    # -- as samples and commands come -----------------------------------------------------------
    def sample(self, t_s: float, x_m: float, y_m: float, z_m: float, yaw_rad: float) -> None:
        """One telemetry sample of the estimate, measured at ``t_s``."""
        if not all(math.isfinite(v) for v in (x_m, y_m, z_m)):
            return
        lim = self.limits
        anchor = self._anchor
        if anchor is not None and self._jump_s is None:
            dt = max(t_s - anchor[0], 0.0)
            flat = math.hypot(x_m - anchor[1], y_m - anchor[2])
            up = abs(z_m - anchor[3])
            jumped = not self._within_motion(dt, flat, up)
            if jumped and self._toward_reference(t_s, (x_m, y_m, z_m)):
                self.corrections += 1
            elif jumped:
                self._jump_s = t_s
                self.jumps += 1
                allowed = lim.max_speed_m_s * dt + lim.jump_slack_m
                allowed_up = lim.max_climb_m_s * dt + lim.jump_slack_m
                self.why = (
                    f"its estimate jumped {flat:.2f} m sideways and {up:.2f} m in height in "
                    f"{dt * 1e3:.0f} ms (it can move at most {allowed:.2f} m and "
                    f"{allowed_up:.2f} m)"
                )
                self._pending.append(
                    HealthReport(
                        "estimate_jump",
                        "warn",
                        self.agent,
                        f"{self.label}: {self.why}, as after an estimator reset; untrusted until "
                        f"it is back within {lim.jump_slack_m:g} m of ({anchor[1]:.2f}, "
                        f"{anchor[2]:.2f}, {anchor[3]:.2f})",
                    )
                )
        elif anchor is not None:
            back = math.dist((x_m, y_m, z_m), anchor[1:])
            if back <= lim.jump_slack_m or self._on_reference(t_s, (x_m, y_m, z_m)):
                self._jump_s = None
        if self._jump_s is None:
            self._anchor = (t_s, x_m, y_m, z_m)
        self._yaw = yaw_rad
        self._samples.append((t_s, x_m, y_m, yaw_rad))
        while len(self._samples) > 2 and self._samples[1][0] < t_s - 2.0 * lim.motion_window_s:
            self._samples.popleft()

    def reference(self, t_s: float, x_m: float, y_m: float, z_m: float) -> None:
        """An external pose the vehicle was sent (its estimator fuses it), measured at ``t_s``:
        an estimate that lands on it is corrected, not reset. Safe from another thread."""
        if all(math.isfinite(v) for v in (t_s, x_m, y_m, z_m)):
            self._reference = (t_s, x_m, y_m, z_m)  # one assignment: read whole or not at all

    def _within_motion(self, dt_s: float, flat_m: float, up_m: float) -> bool:
        """Whether ``flat_m`` sideways and ``up_m`` in height fit the fastest motion in
        ``dt_s``, plus ``jump_slack_m``."""
        lim = self.limits
        return (
            flat_m <= lim.max_speed_m_s * dt_s + lim.jump_slack_m
            and up_m <= lim.max_climb_m_s * dt_s + lim.jump_slack_m
        )

    def _fresh_reference(self, t_s: float) -> tuple[float, tuple[float, float, float]] | None:
        """The latest external pose, if measured at most ``reference_age_s`` from ``t_s``: the
        time between them, s, and its ``(x, y, z)``."""
        ref = self._reference
        if ref is None or abs(t_s - ref[0]) > self.limits.reference_age_s:
            return None
        return abs(t_s - ref[0]), ref[1:]

    def _toward_reference(self, t_s: float, sample: tuple[float, float, float]) -> bool:
        """Whether the step from the last trusted sample to ``sample`` (at ``t_s``) went toward
        a fresh external pose and no further: the way last trusted sample -> sample -> pose is
        longer than the straight one by no more than the motion bounds allow."""
        fresh, anchor = self._fresh_reference(t_s), self._anchor
        if fresh is None or anchor is None:
            return False
        dt, r = fresh
        a = anchor[1:]

        def via(k: slice) -> float:
            return math.dist(a[k], sample[k]) + math.dist(sample[k], r[k]) - math.dist(a[k], r[k])

        return self._within_motion(dt, via(slice(0, 2)), via(slice(2, 3)))

    def _on_reference(self, t_s: float, sample: tuple[float, float, float]) -> bool:
        """Whether ``sample`` (at ``t_s``) is within the motion bounds of a fresh external pose."""
        fresh = self._fresh_reference(t_s)
        if fresh is None:
            return False
        dt, r = fresh
        return self._within_motion(dt, math.dist(sample[:2], r[:2]), abs(sample[2] - r[2]))

    def command(self, t_s: float, v_m_s: float, omega_rad_s: float) -> None:
        """A streamed command sent at ``t_s``, flown along the estimate's heading then."""
        if math.isfinite(self._yaw):
            self._commands.append((t_s, v_m_s, omega_rad_s, self._yaw))
        cutoff = t_s - 2.0 * self.limits.motion_window_s
        while len(self._commands) > 2 and self._commands[1][0] < cutoff:
            self._commands.popleft()

    def counts(self) -> dict[str, int]:
        """What was found, for the records: ``jumps``, ``disagreements``, ``corrections``."""
        return {
            "jumps": self.jumps,
            "disagreements": self.disagreements,
            "corrections": self.corrections,
        }

    def unconfirmed_landing(self, z_m: float) -> str:
        """Why a landing with this estimate (its height ``z_m`` now) is not confirmed."""
        return (
            f"{self.label} landing not confirmed: {self.why}, so its estimated height "
            f"({z_m:.2f} m) says nothing; its motors are idle, but it may have come down from the "
            "air: inspect it before the next flight"
        )

    def stop_commands(self) -> None:
        """Streaming stopped (high-level moves follow): the motion check starts afresh."""
        self._commands.clear()
        self._motion_bad = False

    # -- once a tick ----------------------------------------------------------------------------
    def status(self, now: float) -> tuple[bool, list[HealthReport]]:
        """Whether the estimate is trusted now, and what to report this tick."""
        self._check_motion()
        reports, self._pending = self._pending, []
        return self.trusted, reports

    def _check_motion(self) -> None:
        lim = self.limits
        if not self._samples or not self._commands or self._jump_s is not None:
            return  # nothing to compare, or a jump already says it
        t1, x1, y1, _ = self._samples[-1]
        t0 = t1 - lim.motion_window_s
        if self._commands[0][0] > t0 or self._samples[0][0] > t0:
            return  # not streaming (or not heard) for a whole window yet
        x0, y0 = _position_at(self._samples, t0)
        dx = dy = path = 0.0
        cmds = list(self._commands)
        for k, (tc, v, w, yaw) in enumerate(cmds):
            end = cmds[k + 1][0] if k + 1 < len(cmds) else t1
            a, b = max(tc, t0), min(end, t1)
            if b <= a:
                continue
            heading = yaw + w * (a - tc + 0.5 * (b - a))  # mid-segment
            dx += v * (b - a) * math.cos(heading)
            dy += v * (b - a) * math.sin(heading)
            path += abs(v) * (b - a)
        off = math.hypot(x1 - x0 - dx, y1 - y0 - dy)
        allowed = lim.motion_slack_m + lim.motion_share * path
        if off <= allowed:
            self._motion_bad = False
            return
        if not self._motion_bad:
            self._motion_bad = True
            self.disagreements += 1
            self.why = (
                f"its estimate moved {math.hypot(x1 - x0, y1 - y0):.2f} m in "
                f"{lim.motion_window_s:g} s, {off:.2f} m from where the commands lead "
                f"({math.hypot(dx, dy):.2f} m; at most {allowed:.2f} m off)"
            )
            self._pending.append(
                HealthReport(
                    "estimate_motion",
                    "warn",
                    self.agent,
                    f"{self.label}: {self.why}; untrusted while it disagrees",
                )
            )


def check_links(
    links: Sequence[Link], monitors: Sequence[EstimateIntegrity], now: float
) -> tuple[np.ndarray, list[HealthReport]]:
    """Each link's estimate samples not yet checked (``Link.estimates``) through its monitor;
    per link whether its estimate is trusted ``(N,)``, and the findings to report."""
    ok = np.ones(len(links), bool)
    reports: list[HealthReport] = []
    for k, (lk, mon) in enumerate(zip(links, monitors)):
        with lk.lock:
            samples = list(lk.estimates)
            lk.estimates.clear()
        for t_s, x, y, z, yaw in samples:
            mon.sample(t_s, x, y, z, yaw)
        ok[k], found = mon.status(now)
        reports.extend(found)
    return ok, reports


def _position_at(samples: collections.deque, t_s: float) -> tuple[float, float]:
    """The estimate's ``(x, y)`` at ``t_s``, interpolated between the samples around it."""
    before = samples[0]
    for s in samples:
        if s[0] >= t_s:
            span = s[0] - before[0]
            f = (t_s - before[0]) / span if span > 0.0 else 1.0
            return before[1] + f * (s[1] - before[1]), before[2] + f * (s[2] - before[2])
        before = s
    return before[1], before[2]
