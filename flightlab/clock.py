"""Clocks for the control loop: the monotonic wall clock, and a manual one for tests.

The loop and the plant read time only through a :class:`Clock`, so a test can inject a
:class:`ManualClock` and make deadline overruns, stale states and time-outs happen exactly when it
wants, without sleeping.

Example::

    clock = ManualClock()
    clock.advance(0.05)
    clock.now()            # 0.05
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """A monotonic clock, seconds."""

    def now(self) -> float:
        """Current time, s (monotonic, arbitrary origin)."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Block until ``now() >= t_s`` (returns at once if already past)."""
        ...


class MonotonicClock:
    """The wall clock (``time.monotonic``), with a sleep that does not overshoot much."""

    def now(self) -> float:
        """Current monotonic time, s."""
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        """Sleep until ``t_s``; the last half millisecond is spun for precision."""
        while True:
            remaining = t_s - time.monotonic()
            if remaining <= 0:
                return
            if remaining > 0.0015:
                time.sleep(remaining - 0.001)


class ManualClock:
    """A clock that moves only when told to: ``advance()`` or ``sleep_until()``."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)

    def now(self) -> float:
        """Current manual time, s."""
        return self._t

    def advance(self, dt_s: float) -> None:
        """Move time forward by ``dt_s`` seconds."""
        if dt_s < 0:
            raise ValueError(f"a clock cannot go back (dt_s={dt_s})")
        self._t += dt_s

    def sleep_until(self, t_s: float) -> None:
        """Jump to ``t_s`` if it lies ahead."""
        self._t = max(self._t, t_s)
