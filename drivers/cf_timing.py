"""Log timestamps onto the plant clock: the vehicle stamps each log packet with its own 24-bit
millisecond counter; this maps those stamps onto the host's (plant) clock.

The offset between the two clocks is the lowest transport delay seen (allowed to drift by
100 ppm), and half the link's round-trip time is taken off, so a sample's age includes the
latency, conservatively. The counter's wrap (every 4.7 h) is followed.

Example::

    clock = LogClock()
    stamp_s = clock.stamp(timestamp_ms=1234, rx_s=10.003, last_rx_s=-math.inf, rtt_s=0.004)
"""

from __future__ import annotations


class LogClock:
    """The mapping of one vehicle's log timestamps (keeps the offset and the counter's wraps)."""

    def __init__(self) -> None:
        self.offset_s: float | None = None
        self.raw_ms: int | None = None
        self.wraps_ms = 0

    def stamp(self, timestamp_ms: int, rx_s: float, last_rx_s: float, rtt_s: float) -> float:
        """The plant-clock time a sample stamped ``timestamp_ms`` was measured at, s (never after
        ``rx_s``, when it arrived; ``last_rx_s`` is when the one before arrived)."""
        if self.raw_ms is not None and timestamp_ms < self.raw_ms - (1 << 23):
            self.wraps_ms += 1 << 24  # the 24-bit ms counter wrapped (every 4.7 h)
        self.raw_ms = timestamp_ms
        t_vehicle = (timestamp_ms + self.wraps_ms) / 1000.0
        sample = rx_s - t_vehicle
        if self.offset_s is None:
            self.offset_s = sample
        else:
            # the lowest delay seen, allowed to drift by 100 ppm between the two clocks
            self.offset_s = min(self.offset_s + 1e-4 * (rx_s - last_rx_s), sample)
        return min(t_vehicle + self.offset_s - 0.5 * rtt_s, rx_s)
