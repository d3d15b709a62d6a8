"""Log timestamps onto the plant clock: the vehicle stamps each log packet with its own 24-bit
millisecond counter; this maps those stamps onto the host's (plant) clock.

The map is a line, host time = offset + slope x vehicle time, fitted online to the lower envelope
of the samples (a sample arrives one transport delay after it was stamped, and the delay is never
negative):

* the samples fall into buckets of ``BUCKET_S`` of vehicle time, and each bucket keeps its
  lowest-delay sample (the least disturbed by the link's jitter);
* once the buckets of the last ``WINDOW_S`` span ``FIT_SPAN_S``, the slope is their
  least-squares fit (bounded to ``RATE_BOUND`` around 1, so that no fit can run away), and the
  offset puts the line through the lowest of them, under all others; a sample below the line
  lowers it at once; the rate is judged (:attr:`LogClock.confident`) once they span
  ``MIN_SPAN_S``;
* before that (the first half second), the slope is 1 and the offset follows the lowest delay
  seen, allowed to rise by up to ``RATE_BOUND`` s per s (a clock that far off still keeps the
  ages right meanwhile).

Half the link's round-trip time is taken off, so a sample's age includes the latency,
conservatively. The counter's wrap (every 4.7 h) is followed. :attr:`LogClock.rate` is the
vehicle clock's rate against the host's (0.983: 1.7 % slow); the plant reports a rate outside
``crazyflie.clock_rate_tolerance``.

Example::

    clock = LogClock()
    stamp_s = clock.stamp(timestamp_ms=1234, rx_s=10.003, last_rx_s=-math.inf, rtt_s=0.004)
    clock.rate, clock.confident       # 1.0, False until the samples span MIN_SPAN_S
"""

from __future__ import annotations

import collections
import math

from flightlab.plant import HealthReport

#: Width of the buckets whose lowest-delay sample the fit uses, vehicle s.
BUCKET_S = 0.25
#: The fit uses the buckets of the last this many vehicle seconds.
WINDOW_S = 20.0
#: The slope is fitted once the window's buckets span this, s ...
FIT_SPAN_S = 0.5
#: ... and the fitted rate is judged once they span this, s.
MIN_SPAN_S = 2.0
#: The rate estimate stays within this of 1 (and the early offset may drift this much per s).
RATE_BOUND = 0.2


class LogClock:
    """The mapping of one vehicle's log timestamps: the fitted line, the counter's wraps and the
    buckets of lowest-delay samples the fit is made from."""

    def __init__(self) -> None:
        #: Host time of vehicle time 0 on the lower envelope, s (None before the first sample).
        self.offset_s: float | None = None
        #: Host seconds per vehicle second.
        self.slope = 1.0
        #: Whether the slope is fitted (the buckets span ``FIT_SPAN_S``).
        self.fitted = False
        self.raw_ms: int | None = None
        self.wraps_ms = 0
        self._buckets: collections.deque[tuple[float, float]] = collections.deque()
        self._key: int | None = None
        self._best: tuple[float, float] | None = None

    @property
    def rate(self) -> float:
        """The vehicle clock's rate against the host's (1: the same; 0.983: 1.7 % slow)."""
        return 1.0 / self.slope

    @property
    def confident(self) -> bool:
        """Whether the rate is known well enough to be judged (the buckets span
        ``MIN_SPAN_S``)."""
        return self.fitted and self.span_s >= MIN_SPAN_S

    @property
    def span_s(self) -> float:
        """Vehicle time spanned by the buckets the fit uses, s."""
        if len(self._buckets) < 2:
            return 0.0
        return self._buckets[-1][0] - self._buckets[0][0]

    def summary(self) -> dict[str, float | bool]:
        """The map for the records: ``rate``, whether it was ``fitted``, its ``span_s``."""
        return {"rate": self.rate, "fitted": self.fitted, "span_s": self.span_s}

    def stamp(self, timestamp_ms: int, rx_s: float, last_rx_s: float, rtt_s: float) -> float:
        """The plant-clock time a sample stamped ``timestamp_ms`` was measured at, s (never after
        ``rx_s``, when it arrived; ``last_rx_s`` is when the one before arrived)."""
        if self.raw_ms is not None and timestamp_ms < self.raw_ms - (1 << 23):
            self.wraps_ms += 1 << 24  # the 24-bit ms counter wrapped (every 4.7 h)
        self.raw_ms = timestamp_ms
        t_vehicle = (timestamp_ms + self.wraps_ms) / 1000.0
        self._collect(t_vehicle, rx_s)
        sample = rx_s - self.slope * t_vehicle
        if self.offset_s is None:
            self.offset_s = sample
        elif self.fitted:
            self.offset_s = min(self.offset_s, sample)
        else:
            gap = rx_s - last_rx_s if math.isfinite(last_rx_s) else 0.0
            self.offset_s = min(self.offset_s + RATE_BOUND * gap, sample)
        return min(self.offset_s + self.slope * t_vehicle - 0.5 * rtt_s, rx_s)

    def _collect(self, t_vehicle: float, rx_s: float) -> None:
        """Keep the bucket's lowest-delay sample; a new bucket closes the last one and refits."""
        key = math.floor(t_vehicle / BUCKET_S)
        if key != self._key:
            if self._best is not None:
                self._buckets.append(self._best)
                while self._buckets and self._buckets[0][0] < t_vehicle - WINDOW_S:
                    self._buckets.popleft()
                self._refit()
            self._key, self._best = key, (t_vehicle, rx_s)
            return
        best = self._best
        if best is None or rx_s - self.slope * t_vehicle < best[1] - self.slope * best[0]:
            self._best = (t_vehicle, rx_s)

    def _refit(self) -> None:
        points = self._buckets
        if len(points) < 3 or self.span_s < FIT_SPAN_S:
            return
        n = len(points)
        t_mean = sum(t for t, _ in points) / n
        r_mean = sum(r for _, r in points) / n
        stt = sum((t - t_mean) ** 2 for t, _ in points)
        str_ = sum((t - t_mean) * (r - r_mean) for t, r in points)
        slope = str_ / stt
        self.slope = min(max(slope, 1.0 / (1.0 + RATE_BOUND)), 1.0 / (1.0 - RATE_BOUND))
        self.offset_s = min(r - self.slope * t for t, r in points)
        self.fitted = True


def rate_report(clock: LogClock, label: str, agent: int, tolerance: float) -> HealthReport | None:
    """The ``clock_rate`` report (land) for a vehicle (``label``, ``agent``) whose clock's known
    rate is off the host's by more than ``tolerance`` (a share); None while it is not."""
    rate = clock.rate
    if not clock.confident or abs(rate - 1.0) <= tolerance:
        return None
    pace = "slow" if rate < 1.0 else "fast"
    return HealthReport(
        "clock_rate",
        "land",
        agent,
        f"{label}: its clock runs {abs(rate - 1.0) * 100:.1f} % {pace} against the host's (rate "
        f"{rate:.4f}, crazyflie.clock_rate_tolerance {tolerance * 100:g} %); its timing cannot "
        "be trusted: check its firmware (a simulation slower than real time?) or the host's clock",
    )
