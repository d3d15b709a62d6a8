"""Health of a motion-capture stream, body by body: rate and jitter, jumps no vehicle could make,
and the payloads that were not poses. Pure bookkeeping on an injected clock (no I/O), so every
rule is tested with exact times.

==================  ======================================================  ==================
finding             when                                                    report (response)
==================  ======================================================  ==================
``mocap_rate``      a body's rate over ``rate_window_s`` outside            ``warn`` once;
                    ``rate_warn_hz``; still low after ``low_rate_grace_s``  then
                                                                            ``low_rate_response``
``mocap_jump``      a pose further from the last trusted one than           ``warn`` once; the
                    ``max_speed_m_s`` x their time apart + ``jump_slack_m``  estimate untrusted
                    (untrusted until back within ``jump_slack_m`` of it)    (``estimate_bad``:
                                                                            hold, not forwarded);
                                                                            ``land`` after
                                                                            ``jump_land_s``
``mocap_payload``   a payload of another version or length (dropped,        ``warn`` once per
                    counted)                                                body and kind
==================  ======================================================  ==================

Example::

    mon = BodyHealth("cf1", 0, mission.mocap)
    mon.feed(pose, rx_s=clock.now())
    ok, reports = mon.status(clock.now())
"""

from __future__ import annotations

import collections
import math

import numpy as np

from drivers.mocap_payload import Pose
from flightlab.plant import HealthReport
from flightlab.settings.mocap import Mocap


class BodyHealth:
    """One body's stream: what arrived when, the last trusted pose, and what was reported.

    ``feed`` and ``bad_payload`` are called as payloads arrive (the subscriber's thread, under the
    caller's lock), ``status`` once a tick; times are the plant clock, s.
    """

    def __init__(self, body: str, agent: int, config: Mocap) -> None:
        self.body = body
        self.agent = agent
        self.cfg = config
        self.arrivals: collections.deque[float] = collections.deque(maxlen=4096)
        self.first_rx_s = math.nan
        self.last: Pose | None = None
        self.received = 0
        self.used = 0
        self.invalid = 0
        #: Payloads dropped, by kind (``version``, ``length``).
        self.dropped: dict[str, int] = {}
        self._payload_reported: set[str] = set()
        self._pending: list[HealthReport] = []
        self._anchor: Pose | None = None
        self._jump_s: float | None = None
        self._low_since_s: float | None = None
        self._rate_warned = False
        self._since_t_s = -math.inf

    # -- as payloads arrive -------------------------------------------------------------------
    def feed(self, pose: Pose, rx_s: float) -> bool:
        """A decoded pose that arrived at ``rx_s``; True if it is to be used (tracked, good
        enough, not older than the last one). A jump is noted here; see :meth:`trusted`."""
        self.received += 1
        if not pose.valid or pose.quality < self.cfg.min_quality:
            self.invalid += 1
            return False
        last = self.last
        if last is not None and pose.t_s < last.t_s:
            return False  # out of order: the newer one is already in
        if pose.t_s < self._since_t_s:
            return False  # measured before the vehicle was moved on purpose
        self.arrivals.append(rx_s)
        if math.isnan(self.first_rx_s):
            self.first_rx_s = rx_s
        anchor = self._anchor
        if anchor is not None and self._jump_s is None:
            dt = pose.t_s - anchor.t_s
            dist = math.dist(pose.position[:2], anchor.position[:2])
            allowed = self.cfg.max_speed_m_s * max(dt, 0.0) + self.cfg.jump_slack_m
            if dist > allowed:
                self._jump_s = rx_s
                self._pending.append(
                    HealthReport(
                        "mocap_jump",
                        "warn",
                        self.agent,
                        f"body {self.body} jumped {dist:.2f} m in {dt * 1e3:.0f} ms (a vehicle "
                        f"moves at most {allowed:.2f} m); untrusted until it is back within "
                        f"{self.cfg.jump_slack_m:g} m of ({anchor.position[0]:.2f}, "
                        f"{anchor.position[1]:.2f})",
                    )
                )
        elif anchor is not None:
            # Untrusted since a jump: trusted again once back where the body last was trusted
            # (the vehicles hold still meanwhile).
            if math.dist(pose.position[:2], anchor.position[:2]) <= self.cfg.jump_slack_m:
                self._jump_s = None
        if self._jump_s is None:
            self._anchor = pose
        self.last = pose
        self.used += 1
        return True

    @property
    def trusted(self) -> bool:
        """False from a jump until the body is back where it was last trusted."""
        return self._jump_s is None

    def bad_payload(self, kind: str, message: str) -> None:
        """A payload that is not a pose (dropped): counted, reported once per kind."""
        self.dropped[kind] = self.dropped.get(kind, 0) + 1
        if kind not in self._payload_reported:
            self._payload_reported.add(kind)
            self._pending.append(
                HealthReport(
                    "mocap_payload",
                    "warn",
                    self.agent,
                    f"body {self.body}: {message}; dropped (further ones are counted, not "
                    "reported)",
                )
            )

    def rebase(self, since_t_s: float = -math.inf) -> None:
        """The vehicle was moved on purpose at ``since_t_s`` (the poses' time, Unix s): forget
        the last pose for the jump check, and use no pose measured before then (one still in
        flight shows where the vehicle was, and would look like a jump)."""
        self.last = None
        self._anchor = None
        self._jump_s = None
        self._since_t_s = since_t_s

    # -- once a tick --------------------------------------------------------------------------
    def rate(self, now: float) -> tuple[float, float]:
        """Poses used per second over the last ``rate_window_s``, and the jitter (standard
        deviation of their intervals), s."""
        w = self.cfg.rate_window_s
        arrivals = self.arrivals
        while arrivals and now - arrivals[0] > w:
            arrivals.popleft()  # out of the window for good (``now`` only moves forward)
        times = [t for t in arrivals if now - t <= w]
        if len(times) < 2:
            return len(times) / w, math.nan
        return len(times) / w, float(np.std(np.diff(times)))

    def status(self, now: float) -> tuple[bool, list[HealthReport]]:
        """Whether the body's estimate is trusted now, and what to report this tick."""
        cfg = self.cfg
        reports, self._pending = self._pending, []
        ok = self._jump_s is None
        if not ok and now - self._jump_s >= cfg.jump_land_s:
            reports.append(
                HealthReport(
                    "mocap_jump",
                    "land",
                    self.agent,
                    f"body {self.body} untrusted for {now - self._jump_s:.1f} s since a jump "
                    f"(mocap.jump_land_s {cfg.jump_land_s:g} s)",
                )
            )
        reports.extend(self._rate_reports(now))
        return ok, reports

    def _rate_reports(self, now: float) -> list[HealthReport]:
        cfg = self.cfg
        if math.isnan(self.first_rx_s) or now - self.first_rx_s < cfg.rate_window_s:
            return []  # not streaming for a whole window yet (a silent body goes stale instead)
        hz, jitter = self.rate(now)
        lo, hi = cfg.rate_warn_hz
        if lo <= hz <= hi:
            self._low_since_s = None
            self._rate_warned = False
            return []
        jit = "n/a" if math.isnan(jitter) else f"{jitter * 1e3:.1f} ms"
        what = f"body {self.body} at {hz:.0f} Hz (jitter {jit}), outside {lo:g}-{hi:g} Hz"
        out = []
        if not self._rate_warned:
            self._rate_warned = True
            out.append(HealthReport("mocap_rate", "warn", self.agent, what))
        if hz < lo:
            if self._low_since_s is None:
                self._low_since_s = now
            low_s = now - self._low_since_s
            if low_s >= cfg.low_rate_grace_s and cfg.low_rate_response != "warn":
                out.append(
                    HealthReport(
                        "mocap_rate",
                        cfg.low_rate_response,
                        self.agent,
                        f"{what} for {low_s:.1f} s (mocap.low_rate_grace_s "
                        f"{cfg.low_rate_grace_s:g} s)",
                    )
                )
        return out
