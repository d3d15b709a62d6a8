"""The telemetry interface the loop and the trainer call: frames, targets, protocols, null objects.

:mod:`flightlab.telemetry` re-exports everything here; :mod:`flightlab.telemetry.flight_log` and
:mod:`flightlab.telemetry.training_log` implement the protocols with rerun. This module imports neither rerun nor any other part of
flightlab's telemetry, so the implementation can import it without a cycle.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol, Self

import numpy as np

from flightlab.errors import ConfigError

#: What ``--rerun`` accepts.
RERUN_MODES = ("save", "serve", "spawn", "connect", "off")
#: rerun's customary port for a viewer's gRPC server.
DEFAULT_RERUN_PORT = 9876

Announce = Callable[[str], None]


def announce_stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class RerunTarget:
    """Where a recording goes (``--rerun MODE [URL]``, ``--rerun-bind``, ``--rerun-port``).

    ``bind`` is the address a ``serve`` stream (or a spawned viewer) listens on: loopback unless
    the operator asks for more. ``port`` 0 picks a free port.
    """

    mode: str = "save"
    url: str | None = None
    bind: str = "127.0.0.1"
    port: int = DEFAULT_RERUN_PORT

    def __post_init__(self) -> None:
        if self.mode not in RERUN_MODES:
            raise ConfigError(
                "--rerun", f"unknown mode {self.mode!r}; use one of {', '.join(RERUN_MODES)}"
            )
        if self.mode == "connect" and not self.url:
            raise ConfigError(
                "--rerun",
                "connect needs the viewer's URL, for example "
                "'--rerun connect rerun+http://127.0.0.1:9876/proxy'",
            )
        if self.mode != "connect" and self.url is not None:
            raise ConfigError(
                "--rerun", f"only 'connect' takes a URL; got {self.mode!r} with {self.url!r}"
            )
        if not 0 <= self.port <= 65535:
            raise ConfigError("--rerun-port", f"must be 0 (a free port) to 65535, got {self.port}")

    @classmethod
    def from_args(cls, values: Sequence[str] | None, bind: str, port: int) -> RerunTarget:
        """The target of the command line's ``--rerun MODE [URL]`` (default ``save``)."""
        values = list(values or ["save"])
        if len(values) > 2:
            raise ConfigError(
                "--rerun", f"takes a mode and, for connect, a URL; got {' '.join(values)!r}"
            )
        return cls(values[0], values[1] if len(values) == 2 else None, bind, port)


@dataclass(frozen=True, slots=True)
class TickFrame:
    """One recorded tick, as the loop (or a replay of the records) has it.

    ``state`` is ``(N, 3)`` (x_m, y_m, theta_rad), ``stamp_s`` ``(N,)`` the measurement times,
    ``proposed`` and ``executed`` ``(N, 2)`` (v m/s, omega rad/s) or ``None`` on a terminal row,
    ``reasons`` one reason code per chain layer (empty on a terminal row), ``compute_s`` the
    observe-to-watchdog time, s. ``terminal`` is a ``records.TERMINAL_*`` code.
    """

    tick: int
    episode: int
    step: int
    t_s: float
    state: np.ndarray
    stamp_s: np.ndarray
    proposed: np.ndarray | None
    executed: np.ndarray | None
    reasons: tuple[str, ...]
    compute_s: float
    hold: bool
    terminal: int


@dataclass(frozen=True, slots=True)
class EventFrame:
    """An event as the flight records hold it: before tick ``tick`` was recorded, at ``t_s``."""

    tick: int
    episode: int
    t_s: float
    kind: str
    response: str
    agent: int | None
    message: str


class FlightTelemetry(Protocol):
    """What the control loop calls. Calls never block on a viewer; they may batch."""

    def tick(self, frame: TickFrame) -> None:
        """Show one tick."""
        ...

    def event(self, event: EventFrame) -> None:
        """Show one event (shown with the tick it belongs to)."""
        ...

    def close(self) -> None:
        """Send what is batched and finish the recording (blocks until it is written)."""
        ...


class Recording(Protocol):
    """An open recording: a scope (leaving it closes the recording) and its file."""

    #: The ``.rrd`` file being written, or None when nothing is saved.
    path: Path | None

    def close(self) -> None:
        """Finish the recording."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


class FlightRecording(FlightTelemetry, Recording, Protocol):
    """What :func:`open_flight_telemetry` returns."""


class NullTelemetry:
    """``--rerun off``: shows nothing, records nothing."""

    path: Path | None = None

    def tick(self, frame: TickFrame) -> None:
        """Nothing."""

    def event(self, event: EventFrame) -> None:
        """Nothing."""

    def close(self) -> None:
        """Nothing."""

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class TrainingTelemetry(Protocol):
    """What ``flightlab train`` calls between flight batches."""

    def episodes(self, episodes: Sequence[Mapping[str, Any]]) -> None:
        """Show finished training episodes (the dicts of ``episodes.jsonl``), in order."""
        ...

    def barrier(self, refit: int, checkpoint: Path) -> None:
        """Show the learned barrier h of a CBF checkpoint (fit number ``refit``)."""
        ...

    def close(self) -> None:
        """Finish the recording."""
        ...


class TrainingRecording(TrainingTelemetry, Recording, Protocol):
    """What :func:`open_training_telemetry` returns."""


class NullTrainingTelemetry(NullTelemetry):
    """Training without a recording."""

    def episodes(self, episodes: Sequence[Mapping[str, Any]]) -> None:
        """Nothing."""

    def barrier(self, refit: int, checkpoint: Path) -> None:
        """Nothing."""
