"""Telemetry: what a flight (or a training run) shows live and leaves behind as a Rerun recording.

The control loop knows only the small interface here: once per tick it hands a
:class:`TickFrame` (what it already has: the observation, the proposed and executed actions, each
layer's reason code, the tick's compute time) to :meth:`FlightTelemetry.tick`, and every event
(take-off, watchdog trips, landing, ...) to :meth:`FlightTelemetry.event`. Rerun itself is imported
only by the modules that implement the recordings (:mod:`~flightlab.telemetry.sinks`,
:mod:`~flightlab.telemetry.scene`, :mod:`~flightlab.telemetry.flight_log`,
:mod:`~flightlab.telemetry.training_log`), and only when telemetry is on; ``--rerun off`` uses
:class:`NullTelemetry`, which costs one method call per tick.

Where the recording goes is a :class:`RerunTarget`: ``save`` (an ``.rrd`` file), ``serve`` (the
file, plus a live gRPC stream on ``bind:port``), ``spawn`` (the file, plus a native viewer when a
display exists; otherwise the file only), ``connect`` (the file, plus a stream to a running viewer
at ``url``) or ``off``.

Example::

    target = RerunTarget("save")
    tel = open_flight_telemetry(
        target, run_dir / "recording.rrd", mission, chain.names, barrier_for(mission, chain)
    )
    with tel:
        result = run_flight(mission, plant, policy, run_dir, chain=chain, telemetry=tel)

The flight records (``records.sqlite``) stay the source of truth: ``flightlab replay RUN_DIR``
rebuilds the same recording from them (:mod:`flightlab.telemetry.replay`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from flightlab.mission import Mission
    from safety.barriers import Barrier
    from safety.layers import SafetyChain

from flightlab.telemetry.protocol import (  # noqa: F401 - the package's interface
    DEFAULT_RERUN_PORT,
    RERUN_MODES,
    Announce,
    EventFrame,
    FlightRecording,
    FlightTelemetry,
    NullTelemetry,
    NullTrainingTelemetry,
    Recording,
    RerunTarget,
    TickFrame,
    TrainingRecording,
    TrainingTelemetry,
    announce_stderr,
)


def barrier_for(mission: Mission, chain: SafetyChain | None) -> tuple[Barrier, str]:
    """The barrier whose values h the recording shows, and a line saying which it is.

    The first CBF layer's barrier (what the filter enforces: analytic look-ahead rows or the
    learned h); without a CBF layer, the mission's safe zone Z itself (look-ahead 0).
    """
    from safety.barriers import LookaheadBarriers

    for name, layer in zip(chain.names if chain else (), chain.layers if chain else ()):
        barrier = getattr(layer, "barrier", None)
        if barrier is not None:
            return barrier, f"h of the barrier of layer {name!r} ({type(barrier).__name__})"
    return LookaheadBarriers(mission.zone, 0.0), "h of the safe zone Z (no CBF layer in the chain)"


def check_target(target: RerunTarget) -> None:
    """Raise :class:`~flightlab.errors.ConfigError` now if ``target`` cannot work (a malformed
    or silent ``connect`` URL, a bad ``--rerun-bind``, a ``serve`` port in use), before anything
    is flown or written. Blocks for at most about a second (``connect`` asks the viewer)."""
    if target.mode == "off":
        return
    from flightlab.telemetry.sinks import check_target as check

    check(target)


def open_flight_telemetry(
    target: RerunTarget,
    path: Path,
    mission: Mission,
    layer_names: Sequence[str],
    barrier: tuple[Barrier, str],
    *,
    info: Mapping[str, Any] | None = None,
    announce: Announce = announce_stderr,
) -> FlightRecording:
    """Open the recording of one flight (``path``: the ``.rrd`` file) for ``target``.

    ``layer_names`` are the chain's (``SafetyChain.names``), ``barrier`` what
    :func:`barrier_for` returns. Returns a :class:`FlightRecording`: a telemetry that is also a
    context manager (leaving it closes the recording) and has ``path`` (None when nothing is saved).
    ``off`` returns :class:`NullTelemetry` without importing rerun. Blocks for at most a few
    seconds (``spawn`` waits for the viewer to come up, or falls back to ``save``). Raises
    :class:`~flightlab.errors.ConfigError` as :func:`check_target` does. ``announce`` receives
    the lines an operator needs (the URL to open, a fallback).
    """
    if target.mode == "off":
        return NullTelemetry()
    from flightlab.telemetry.flight_log import RerunFlightLog

    return RerunFlightLog.open(
        target,
        Path(path),
        mission,
        layer_names,
        barrier,
        info=dict(info or {}),
        announce=announce,
    )


def open_training_telemetry(
    target: RerunTarget,
    path: Path,
    mission: Mission,
    *,
    announce: Announce = announce_stderr,
) -> TrainingRecording:
    """Open a training run's recording (per-episode metrics, learned h per refit)."""
    if target.mode == "off":
        return NullTrainingTelemetry()
    from flightlab.telemetry.training_log import RerunTrainingLog

    return RerunTrainingLog.open(target, Path(path), mission, announce=announce)
