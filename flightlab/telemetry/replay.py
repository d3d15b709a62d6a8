"""Rebuild a flight's recording from its records (``flightlab replay RUN_DIR``).

The flight records are the source of truth: the ticks and events of ``records.sqlite`` become the
same :class:`~flightlab.telemetry.TickFrame` and :class:`~flightlab.telemetry.EventFrame` values
the control loop handed to the telemetry, in the same order, so the rebuilt recording holds the
same data as one saved live (for example after a flight flown with ``--rerun off``).

Example::

    path = replay_run(Path("runs/20261213-101500-connectivity"), RerunTarget("save"))
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from flightlab.errors import ConfigError, DataError, FlightlabError
from flightlab.mission import Mission, mission_from_data
from flightlab.records import FlightRecords, load_records
from flightlab.telemetry import (
    Announce,
    EventFrame,
    RerunTarget,
    TickFrame,
    announce_stderr,
    barrier_for,
    open_flight_telemetry,
)


def frames_from_records(rec: FlightRecords) -> Iterator[TickFrame]:
    """Every recorded tick as the loop handed it to the telemetry."""
    n_layers = rec.layer_reasons.shape[1]
    for k in range(len(rec.tick)):
        acted = bool(np.isfinite(rec.executed[k]).all())
        yield TickFrame(
            int(rec.tick[k]),
            int(rec.episode[k]),
            int(rec.step[k]),
            float(rec.t_s[k]),
            rec.state[k],
            rec.stamp[k],
            rec.proposed[k] if acted else None,
            rec.executed[k] if acted else None,
            tuple(str(rec.layer_reasons[k, i]) for i in range(n_layers)) if acted else (),
            float(rec.compute_s[k]),
            bool(rec.hold[k]),
            int(rec.terminal[k]),
        )


def events_from_records(rec: FlightRecords) -> list[EventFrame]:
    """Every recorded event, in the order it was recorded."""
    return [
        EventFrame(
            int(e["tick"]),
            int(e["episode"]),
            float(e["t_s"]),
            str(e["kind"]),
            str(e["response"]),
            None if e["agent"] is None else int(e["agent"]),
            str(e["message"]),
        )
        for e in rec.events
    ]


def _mission(run_dir: Path, rec: FlightRecords) -> Mission:
    try:
        return mission_from_data(rec.meta["mission"], f"{run_dir}/records.sqlite:meta.mission")
    except (KeyError, ConfigError) as err:
        raise DataError(f"{run_dir}: the records' mission is unusable ({err})") from None


def replay_run(
    run_dir: Path,
    target: RerunTarget,
    out: Path | None = None,
    *,
    announce: Announce = announce_stderr,
) -> dict[str, Any]:
    """Rebuild the recording of the flight in ``run_dir`` (default file: ``run_dir/replay.rrd``).

    Returns what was replayed (``ticks``, ``events``, ``path``). With ``serve`` it blocks until
    Ctrl-C, so that viewers can connect to the stream. Raises
    :class:`~flightlab.errors.DataError` for a missing or unreadable run directory. A learned
    barrier whose checkpoint is gone is replaced by the safe zone Z (said in one line).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise DataError(f"{run_dir}: no such run directory; pass one made by 'flightlab fly'")
    rec = load_records(run_dir)
    mission = _mission(run_dir, rec)
    layer_names = tuple(rec.meta.get("layers", ()))
    if rec.layer_reasons.shape[1] != len(layer_names):
        raise DataError(f"{run_dir}: the records' layers do not match their meta.layers")
    from safety.chain import build_chain

    try:
        barrier = barrier_for(mission, build_chain(mission))
    except FlightlabError as err:
        barrier = barrier_for(mission, None)
        announce(f"replay: the chain cannot be rebuilt ({err}); series/barrier shows Z instead")
    path = Path(out) if out is not None else run_dir / "replay.rrd"
    info = {
        "run_dir": str(run_dir),
        "backend": rec.meta.get("backend"),
        "policy": rec.meta.get("policy"),
        "started": rec.meta.get("started"),
        "rebuilt": "from records.sqlite by flightlab replay",
    }
    events = events_from_records(rec)
    tel = open_flight_telemetry(
        target, path, mission, layer_names, barrier, info=info, announce=announce
    )
    with tel:
        e = 0
        for frame in frames_from_records(rec):
            while e < len(events) and events[e].tick <= frame.tick:
                tel.event(events[e])
                e += 1
            tel.tick(frame)
        for event in events[e:]:
            tel.event(event)
        if target.mode == "serve":
            # The stream lives as long as the recording: hold it open for viewers to connect.
            announce("replay: serving until Ctrl-C")
            try:
                while True:
                    time.sleep(3600.0)
            except KeyboardInterrupt:
                pass
    return {"ticks": len(rec.tick), "events": len(events), "path": path}
