"""The real-time control loop: observe -> policy -> safety chain -> watchdog -> command.

The loop owns timing and limits; it receives a :class:`~flightlab.plant.Plant`, a policy, a
safety chain, a watchdog, a recorder and a clock, and never imports a backend. One tick:

1. ``plant.observe()`` gives the timestamped state of every agent and their health;
2. the episode ends if every agent is at its goal (terminated), if the agents are in a deadlock
   (no progress toward the goals while the chain keeps rewriting proposals that ask for it; see
   ``flightlab/deadlock.py``) or if the step budget is spent (truncated); otherwise
3. the policy proposes an action ``(N, 2)``;
4. the safety chain's layers filter it in order, each returning an action and a reason code;
5. the watchdog checks the tick's compute time, the state's age, the geofence and the plant's
   health, and may hold a safe command (stop), land or stop the vehicles;
6. the action is sent with ``plant.command()`` and the whole tick is recorded (and handed to the
   telemetry, which shows it live and keeps a Rerun recording; see ``flightlab/telemetry``).

Pacing is ``lockstep`` (no sleeping: a simulator steps once per command, as fast as possible) or
``realtime`` (each tick starts on the period's grid of the injected clock).

Example::

    loop = ControlLoop(mission, plant, make_policy(mission), build_chain(mission),
                       Watchdog(mission), recorder, MonotonicClock())
    result = loop.run()
    result.outcome, result.summary["success_rate"]
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from flightlab.clock import Clock
from flightlab.deadlock import DeadlockDetector, goal_intent, rewritten
from flightlab.errors import FlightlabError
from flightlab.mission import Mission
from flightlab.plant import Plant, flight
from flightlab.policies import Policy
from flightlab.records import (
    TERMINAL_ABORTED,
    TERMINAL_DEADLOCK,
    TERMINAL_GOAL,
    TERMINAL_NONE,
    TERMINAL_OUTSIDE,
    TERMINAL_TRUNCATED,
    FlightRecorder,
)
from flightlab.signals import interrupt_reason
from flightlab.summary import SummaryAccumulator
from flightlab.task import GOAL, OUTSIDE, TRUNCATED, Task
from flightlab.telemetry import EventFrame, FlightTelemetry, NullTelemetry, TickFrame
from safety.layers import SafetyChain
from safety.watchdog import Response, Watchdog, worst

Outcome = Literal["completed", "aborted", "interrupted"]


@dataclass(frozen=True)
class FlightResult:
    """How a flight ended, and its summary (the content of ``summary.json``)."""

    outcome: Outcome
    reason: str
    summary: dict[str, Any]


ProgressFn = Callable[[int, int, SummaryAccumulator], None]
#: Start poses ``(N, 3)`` for an episode index (default: the mission's starts).
StartsFn = Callable[[int], np.ndarray]
#: Episode outcome of each terminal code.
_EPISODE_OUTCOMES = {
    TERMINAL_GOAL: "goal",
    TERMINAL_OUTSIDE: "outside",
    TERMINAL_DEADLOCK: "deadlock",
    TERMINAL_TRUNCATED: "truncated",
}
#: Terminal code of each of the task's reasons for ending an episode.
_TASK_TERMINALS = {GOAL: TERMINAL_GOAL, OUTSIDE: TERMINAL_OUTSIDE, TRUNCATED: TERMINAL_TRUNCATED}


class ControlLoop:
    """Flies a mission's episodes on a plant through the safety chain."""

    def __init__(
        self,
        mission: Mission,
        plant: Plant,
        policy: Policy,
        chain: SafetyChain,
        watchdog: Watchdog,
        recorder: FlightRecorder,
        clock: Clock,
        *,
        pacing: Literal["lockstep", "realtime"] = "lockstep",
        episodes: int | None = None,
        progress: ProgressFn | None = None,
        starts: StartsFn | None = None,
        telemetry: FlightTelemetry | None = None,
        warn: Callable[[str], None] | None = None,
    ) -> None:
        self.mission = mission
        self.task = Task(mission)
        self.plant = plant
        self.policy = policy
        self.chain = chain
        self.watchdog = watchdog
        self.recorder = recorder
        self.clock = clock
        self.pacing = pacing
        self.n_episodes = episodes if episodes is not None else mission.episodes.count
        self.progress = progress
        self.starts = starts
        self.telemetry = telemetry or NullTelemetry()
        self.warn = warn
        #: The plant's notices, as recorded: ``{"kind", "agent", "message"}`` (``summary.json``).
        self.warnings: list[dict[str, Any]] = []
        self.acc = SummaryAccumulator(mission, chain.names)
        w = mission.watchdog
        window = round(w.deadlock_window_s * mission.rate_hz)
        self.detector = (
            DeadlockDetector(window, w.deadlock_progress_m, mission.reward.delta_m)
            if window
            else None
        )
        self._goals = mission.goals
        self._episode = 0
        self._stopped = False

    def run(self, **summary_extra: Any) -> FlightResult:
        """Fly every episode. Always lands or stops the vehicles and closes the records."""
        outcome: Outcome = "completed"
        reason = ""
        self._stopped = False
        wall0 = time.monotonic()
        try:
            with flight(self.plant):
                self._plant_notices()
                self._event("takeoff", "none", None, "all vehicles airborne")
                for ep in range(self.n_episodes):
                    self._episode = ep
                    outcome, reason = self._fly_episode(ep)
                    if self.progress:
                        self.progress(ep + 1, self.n_episodes, self.acc)
                    if outcome != "completed":
                        break
            self._plant_notices()
            if self._stopped:
                self._event("stopped", "stop", None, "motors stopped; vehicles closed")
            else:
                self._event("landing", "none", None, "vehicles landed and closed")
        except FlightlabError as err:
            self._plant_notices()
            # after an episode's abort, landing may fail too: keep both reasons
            outcome, reason = "aborted", f"{reason}; then {err}" if reason else str(err)
            self._event("abort", "stop", None, str(err))
        except KeyboardInterrupt as err:
            # Outside the step loop (take-off, flying to the start, landing): the flight scope
            # has already landed or stopped the vehicles on its way out.
            self._plant_notices()
            outcome, reason = "interrupted", interrupt_reason(err)
            self._event("interrupted", "land", None, reason)
        finally:
            self._plant_notices()
            # The backend's own counts (for example the mocap poses received and dropped per
            # body) go into the records and the summary.
            plant_stats = self.plant.stats()
            self.recorder.set_meta("plant", plant_stats)
            summary = self.acc.summary(
                outcome=outcome,
                reason=reason,
                wall_s=time.monotonic() - wall0,
                plant=plant_stats,
                warnings=self.warnings,
                **summary_extra,
            )
            self.recorder.close()
        return FlightResult(outcome, reason, summary)

    def _plant_notices(self) -> None:
        """The plant's notices since the last call (a vehicle that does not log its battery, one
        that stays armed after landing): each a ``warn`` event, kept for the summary and passed to
        ``warn`` (the command line prints it), once."""
        for notice in self.plant.notices():
            self.warnings.append(
                {"kind": notice.kind, "agent": notice.agent, "message": notice.message}
            )
            self._event(notice.kind, "warn", notice.agent, notice.message)
            if self.warn is not None:
                self.warn(notice.message)

    def _event(self, kind: str, response: str, agent: int | None, message: str) -> None:
        t_s = self.clock.now()
        self.recorder.event(
            episode=self._episode,
            t_s=t_s,
            kind=kind,
            response=response,
            agent=agent,
            message=message,
        )
        self.telemetry.event(
            EventFrame(self.recorder.next_tick, self._episode, t_s, kind, response, agent, message)
        )

    def _fly_episode(self, ep: int) -> tuple[Outcome, str]:
        m = self.mission
        plant, rec, acc = self.plant, self.recorder, self.acc
        obs = plant.begin_episode(m.starts if self.starts is None else self.starts(ep))
        self.policy.reset(ep)
        self.chain.reset()
        self.watchdog.reset()
        period = m.dt_s
        budget = m.watchdog.overrun_factor * period
        next_tick = self.clock.now()
        due = None  # a period after the last tick's start (realtime pacing): this one's due
        ret = 0.0
        step = 0
        # What the last tick's proposals asked for and whether the chain rewrote them.
        intent = changed = None
        prev = obs.state
        try:
            while True:
                t0 = self.clock.now()
                late_s = 0.0 if due is None else t0 - due
                due = t0 + period if self.pacing == "realtime" else None
                if step > 0:
                    obs = plant.observe()
                task = self.task.outcome(obs.state, step, prev)
                prev = obs.state
                r = float(task.reward) if step > 0 else 0.0
                ret += r
                blocked = self._watch_deadlock(obs.state, intent, changed)
                terminal = TERMINAL_NONE
                if bool(task.terminated):
                    terminal = _TASK_TERMINALS[task.reason.item()]
                elif blocked:
                    terminal = TERMINAL_DEADLOCK
                    self._deadlock_event(obs.state, blocked)
                elif bool(task.truncated):
                    terminal = TERMINAL_TRUNCATED
                if terminal != TERMINAL_NONE:
                    self._terminal_row(ep, step, obs, r, terminal)
                    success = terminal == TERMINAL_GOAL
                    outcome = _EPISODE_OUTCOMES[terminal]
                    rec.episode(episode=ep, steps=step, ret=ret, success=success, outcome=outcome)
                    acc.add_episode(ep, step, ret, success, outcome)
                    return "completed", ""
                proposed = self.policy.act(obs)
                result = self.chain.apply(obs.state, proposed)
                compute_s = self.clock.now() - t0
                if self.detector is not None:
                    intent = goal_intent(obs.state, proposed, self._goals, period)
                    changed = rewritten(proposed, result.action)
                trips = self.watchdog.check(obs, compute_s, late_s)
                response = worst(trips)
                for trip in trips:
                    acc.add_trip(trip.kind)
                    self._event(trip.kind, trip.response.name.lower(), trip.agent, trip.message)
                if response >= Response.LAND:
                    message = "; ".join(t.message for t in trips if t.response == response)
                    self._terminal_row(ep, step, obs, r, TERMINAL_ABORTED)
                    rec.episode(episode=ep, steps=step, ret=ret, success=False, outcome="aborted")
                    acc.add_episode(ep, step, ret, False, "aborted")
                    if response == Response.STOP:
                        plant.emergency_stop(message)
                        self._stopped = True
                    return "aborted", message
                hold = response == Response.HOLD
                executed = np.zeros_like(result.action) if hold else result.action
                plant.command(executed)
                names = [s.name for s in result.steps if s.intervened]
                reasons = [s.reason for s in result.steps if s.intervened]
                self._record_tick(
                    ep,
                    step,
                    obs,
                    proposed,
                    executed,
                    r,
                    TERMINAL_NONE,
                    result.steps,
                    compute_s,
                    hold,
                    budget,
                )
                acc.add_state(obs.state, obs.health.estimate_ok)
                acc.add_step(
                    compute_s,
                    compute_s <= budget,
                    names,
                    reasons,
                    hold,
                    {s.name: s.time_s for s in result.steps},
                )
                step += 1
                if self.pacing == "realtime":
                    next_tick += period
                    if self.clock.now() > next_tick + period:
                        next_tick = self.clock.now()  # fell more than a period behind: re-anchor
                    self.clock.sleep_until(next_tick)
        except KeyboardInterrupt as err:  # Ctrl-C, SIGTERM or SIGHUP (flightlab.signals)
            reason = interrupt_reason(err)
            self._event("interrupted", "land", None, reason)
            rec.episode(episode=ep, steps=step, ret=ret, success=False, outcome="interrupted")
            acc.add_episode(ep, step, ret, False, "interrupted")
            return "interrupted", reason

    def _watch_deadlock(
        self, state: np.ndarray, intent: np.ndarray | None, changed: np.ndarray | None
    ) -> tuple[int, ...] | None:
        """Feed the detector this tick's distances (and the last tick's decisions, if any)."""
        if self.detector is None:
            return None
        gx, gy = (self._goals - state[:, :2]).T
        dist = np.hypot(gx, gy)
        if intent is None or changed is None:
            self.detector.reset(dist)
            return None
        return self.detector.update(dist, intent, changed)

    def _deadlock_event(self, state: np.ndarray, blocked: tuple[int, ...]) -> None:
        w = self.mission.watchdog
        dist = self.task.goal_distances(state)[list(blocked)]
        names = ", ".join(self.mission.agents[i].name for i in blocked)
        self._event(
            "deadlock",
            "warn",
            blocked[0] if len(blocked) == 1 else None,
            f"no agent got {w.deadlock_progress_m} m closer to its goal in "
            f"{w.deadlock_window_s} s while the safety chain kept rewriting the proposals of "
            f"{names} ({dist.min():.2f} to {dist.max():.2f} m from their goals); episode ended",
        )

    def _record_tick(
        self,
        ep: int,
        step: int,
        obs: Any,
        proposed: np.ndarray | None,
        executed: np.ndarray | None,
        r: float,
        terminal: int,
        steps: tuple | list,
        compute_s: float,
        hold: bool,
        budget: float | None,
    ) -> None:
        """One tick into the records and the same tick to the telemetry (``budget`` None: a
        terminal row, which has no layers and no deadline)."""
        tick = self.recorder.tick(
            episode=ep,
            step=step,
            t_s=obs.t_s,
            state=obs.state,
            stamp=obs.stamp_s,
            proposed=proposed,
            executed=executed,
            reward=r,
            terminal=terminal,
            intervened=",".join(s.name for s in steps if s.intervened),
            compute_s=compute_s,
            deadline_met=True if budget is None else compute_s <= budget,
            hold=hold,
            layers=tuple(steps),
            estimate_ok=obs.health.estimate_ok,
        )
        self.telemetry.tick(
            TickFrame(
                tick=tick,
                episode=ep,
                step=step,
                t_s=obs.t_s,
                state=obs.state,
                stamp_s=obs.stamp_s,
                proposed=proposed,
                executed=executed,
                reasons=tuple(s.reason for s in steps),
                compute_s=compute_s,
                hold=hold,
                terminal=terminal,
            )
        )

    def _terminal_row(self, ep: int, step: int, obs: Any, r: float, terminal: int) -> None:
        self._record_tick(ep, step, obs, None, None, r, terminal, (), 0.0, False, None)
        self.acc.add_state(obs.state, obs.health.estimate_ok)
