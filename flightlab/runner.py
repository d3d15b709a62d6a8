"""One flight, from a validated mission to a finished run directory.

Used by ``flightlab fly`` and by tests (which inject a clock, a policy or a plant)::

    result = run_flight(mission, plant, policy, run_dir, clock=MonotonicClock())
"""

from __future__ import annotations

import datetime as _dt
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Literal

from flightlab.clock import Clock, MonotonicClock
from flightlab.loop import ControlLoop, FlightResult, ProgressFn, StartsFn
from flightlab.mission import Mission
from flightlab.plant import Plant
from flightlab.policies import Policy
from flightlab.records import FlightRecorder, write_json_atomic
from flightlab.telemetry import FlightTelemetry
from safety.chain import build_chain
from safety.layers import SafetyChain
from safety.watchdog import Watchdog


def run_flight(
    mission: Mission,
    plant: Plant,
    policy: Policy,
    run_dir: Path,
    *,
    clock: Clock | None = None,
    chain: SafetyChain | None = None,
    backend: str = "sim",
    policy_name: str = "goto",
    pacing: Literal["lockstep", "realtime"] = "lockstep",
    progress: ProgressFn | None = None,
    starts: StartsFn | None = None,
    telemetry: FlightTelemetry | None = None,
    preflight: dict | None = None,
    warn: Callable[[str], None] | None = None,
) -> FlightResult:
    """Fly ``mission`` on ``plant`` and leave ``mission.json``, records and ``summary.json``.

    ``telemetry`` (default: none) is shown every tick; the caller opens and closes it
    (:func:`flightlab.telemetry.open_flight_telemetry`). ``preflight`` (the checklist that
    cleared the flight, or that it was skipped) goes into the records' meta, an event and the
    summary. ``warn`` gets each of the plant's notices once, as it is recorded (the command
    line prints them).
    """
    clock = clock or MonotonicClock()
    chain = chain or build_chain(mission)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_dir / "mission.json", mission.to_data())
    meta = {
        "mission": mission.to_data(),
        "backend": backend,
        "policy": policy_name,
        "n_agents": mission.n_agents,
        "dt_s": mission.dt_s,
        "started": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "argv": sys.argv[1:],
    }
    if preflight is not None:
        meta["preflight"] = preflight
    recorder = FlightRecorder(run_dir, meta, chain.names, mission.telemetry.commit_every_s)
    if preflight is not None:
        recorder.event(
            episode=0,
            t_s=0.0,
            kind="preflight",
            response="none",
            agent=None,
            message=preflight["message"],
        )
    loop = ControlLoop(
        mission,
        plant,
        policy,
        chain,
        Watchdog(mission),
        recorder,
        clock,
        pacing=pacing,
        progress=progress,
        starts=starts,
        telemetry=telemetry,
        warn=warn,
    )
    try:
        extra = {} if preflight is None else {"preflight": preflight}
        result = loop.run(backend=backend, policy=policy_name, run_dir=str(run_dir), **extra)
    except BaseException as err:
        # A bug escaped the loop (the vehicles were already brought down by the flight scope):
        # the summary still records what was flown.
        summary = loop.acc.summary(
            outcome="aborted",
            reason=f"{type(err).__name__}: {err}",
            backend=backend,
            policy=policy_name,
            run_dir=str(run_dir),
            plant=plant.stats(),
            **({} if preflight is None else {"preflight": preflight}),
            warnings=loop.warnings,
        )
        write_json_atomic(run_dir / "summary.json", summary)
        raise
    write_json_atomic(run_dir / "summary.json", result.summary)
    return result
