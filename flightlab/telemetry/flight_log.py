"""A flight's Rerun recording: gathers each tick's data and sends it in batches, one
``send_columns`` per entity. Where it goes is :mod:`flightlab.telemetry.sinks`, how it looks (the
layout, the static scene) :mod:`flightlab.telemetry.scene`.

A flight's recording (timelines ``tick``, the records' tick index, and ``flight_time``, plant time
since the first tick, s):

==========================  ===========================================================  =========
entity                      what                                                         when
==========================  ===========================================================  =========
``run``                     the mission, backend, policy and chain (markdown)           static
``world/boundary``          the workspace B (and B shrunk by the boundary margin)       static
``world/obstacles``         each obstacle's radius and its clearance ring               static
``world/goals``             each agent's goal and goal-proximity circle                 static
``world/agents``            positions with names and stable colours                     world rate
``world/headings``          heading arrows                                              world rate
``world/collision``         rings of radius d_min/2 (two touching = a collision)        world rate
``world/connectivity``      rings of radius d_max (the others must stay inside)         world rate
``world/links``             agent pairs, green -> yellow -> red towards d_max           world rate
``world/trails``            the last ``telemetry.rerun_trail_s`` of each path           10 Hz
``series/separation``       pairwise separations, then d_min and d_max, m               tick
``series/barrier``          every barrier row's h (labels as the CBF layer's)           tick
``series/action/v|omega``   per agent: proposed, executed (m/s, rad/s)                  tick
``series/timing``           tick compute time, oldest state age, budget, ms             tick
``layers/<layer>``          each layer's reason code (StateChange, on change)           on change
``events``                  take-off, watchdog trips, landing, shield fallbacks, QP     on event
                            infeasibility, episode ends (TextLog)
==========================  ===========================================================  =========

Terminal rows (no action taken) carry separations and h but no action or timing. Per-tick data is
gathered for ``telemetry.rerun_batch_s`` and sent with one ``send_columns`` per entity; the world
is sampled at ``telemetry.rerun_world_hz`` (at most the control rate). Events are shown on the
tick they were recorded before, at that tick's flight time, so a replay of the records is equal to
the live recording. The entities' sends are spread over the ticks of a batch period, so no tick
pays for all of them (``bench/bench_telemetry.py`` measures the cost).

Use it through :func:`flightlab.telemetry.open_flight_telemetry`, or directly::

    log = RerunFlightLog.open(RerunTarget("save"), Path("run/recording.rrd"), mission,
                              chain.names, barrier_for(mission, chain), info={}, announce=print)
    with log:
        log.tick(frame)          # per tick: gathers, and sends one group of entities
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from flightlab.mission import Mission
from flightlab.records import (
    TERMINAL_ABORTED,
    TERMINAL_DEADLOCK,
    TERMINAL_GOAL,
    TERMINAL_NONE,
    TERMINAL_OUTSIDE,
)
from flightlab.telemetry.protocol import Announce, EventFrame, RerunTarget, TickFrame
from flightlab.telemetry.scene import flight_blueprint, link_colors, log_flight_scene
from flightlab.telemetry.sinks import ClosingLog, finish, open_stream
from safety.barriers import Barrier
from safety.constraints import pair_indices

#: Trail samples per second of flight time.
TRAIL_HZ = 10.0
#: Reason codes worth a text line when a layer starts giving them: level and meaning.
NOTABLE_REASONS = {
    "fallback_stop": ("WARN", "no safe candidate within the horizon: every agent stopped"),
    "infeasible_relaxed": ("WARN", "CBF-QP infeasible: solved with slack (a constraint gives)"),
    "hard_failed_relaxed": ("WARN", "hard CBF-QP failed: solved with slack"),
    "solver_failed": ("ERROR", "QP solver failed: every agent stopped"),
    "non_finite_input": ("ERROR", "non-finite state or action: every agent stopped"),
    "non_finite_barrier": ("ERROR", "non-finite barrier value: every agent stopped"),
    "non_finite": ("ERROR", "non-finite action: replaced by a stop"),
}
_LEVELS = {"none": "INFO", "warn": "WARN", "hold": "WARN", "land": "ERROR", "stop": "CRITICAL"}
_OUTCOMES = {
    TERMINAL_GOAL: "goal",
    TERMINAL_OUTSIDE: "outside",
    TERMINAL_ABORTED: "aborted",
    TERMINAL_DEADLOCK: "deadlock",
}


class _Rows:
    """Rows of one kind gathered between two sends: ticks, flight times and values."""

    __slots__ = ("ticks", "times", "values")

    def __init__(self) -> None:
        self.ticks: list[int] = []
        self.times: list[float] = []
        self.values: list[Any] = []

    def add(self, tick: int, time_s: float, value: Any) -> None:
        self.ticks.append(tick)
        self.times.append(time_s)
        self.values.append(value)

    def indexes(self) -> list[rr.TimeColumn]:
        return [
            rr.TimeColumn("tick", sequence=np.asarray(self.ticks, dtype=np.int64)),
            rr.TimeColumn("flight_time", duration=np.asarray(self.times, dtype=np.float64)),
        ]

    def clear(self) -> None:
        self.ticks.clear()
        self.times.clear()
        self.values.clear()


class RerunFlightLog(ClosingLog):
    """A flight's recording (see the module docstring for what it holds). One per flight."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        path: Path,
        mission: Mission,
        layer_names: Sequence[str],
        barrier: tuple[Barrier, str],
        info: Mapping[str, Any],
        announce: Announce,
    ) -> None:
        self.rec: rr.RecordingStream | None = rec
        self.path = path
        self.announce = announce
        m = mission
        t = m.telemetry
        self.n = m.n_agents
        self.names = [a.name for a in m.agents]
        self.layer_names = tuple(layer_names)
        self.barrier, barrier_note = barrier
        c = m.constraints
        self.d_min = c.collision.min_separation_m if c.collision else None
        self.d_max = c.connectivity.max_separation_m if c.connectivity else None
        self.pi, self.pj = pair_indices(self.n)
        self.limits = np.array([d for d in (self.d_min, self.d_max) if d is not None])
        self.budget_ms = m.watchdog.overrun_factor * m.dt_s * 1e3
        self.world_every = max(1, math.ceil(m.rate_hz / t.rerun_world_hz - 1e-9))
        self.batch_ticks = max(1, round(t.rerun_batch_s * m.rate_hz))
        self.trail_every = max(1, math.ceil(m.rate_hz / TRAIL_HZ - 1e-9))
        self.trail_len = max(1, round(t.rerun_trail_s * m.rate_hz / self.trail_every)) + 1
        self.heading_m = 0.12
        self._t0: float | None = None
        self._flight_time = 0.0
        self._pending: list[EventFrame] = []
        self._reasons = [""] * len(self.layer_names)
        self._trail = np.zeros((self.n, self.trail_len, 3))
        self.failed: str | None = None
        self.ticks = 0
        self._rings = log_flight_scene(
            rec, m, self.layer_names, self.barrier, barrier_note, info, self.world_every
        )
        self._rows = {
            k: _Rows()
            for k in ("sep", "h", "act", "world", "rings", "links", "trails", "text")
            + self.layer_names
        }
        # Each group of entities is sent on its own tick of the batch period, so that no tick
        # pays for every send_columns at once (a tick's cost stays flat; see bench_telemetry).
        self._groups = [
            ("sep",),
            ("h",),
            ("act",),
            ("world",),
            ("rings",),
            ("links",),
            ("trails",),
            ("text", *self.layer_names),
        ]
        g = len(self._groups)
        self._phase = [(i * self.batch_ticks) // g for i in range(g)]
        rec.send_blueprint(flight_blueprint(m), make_active=True)

    @classmethod
    def open(
        cls,
        target: RerunTarget,
        path: Path,
        mission: Mission,
        layer_names: Sequence[str],
        barrier: tuple[Barrier, str],
        *,
        info: Mapping[str, Any],
        announce: Announce,
    ) -> RerunFlightLog:
        """Open the sinks for ``target`` and log the static scene."""
        name = str(info.get("run_dir", mission.name))
        rec, _ = open_stream(target, path, Path(name).name, announce)
        return cls(rec, path, mission, layer_names, barrier, info, announce)

    # -- per tick -----------------------------------------------------------------------------------
    def event(self, event: EventFrame) -> None:
        """Keep the event until the tick it belongs to is shown (or the recording closes)."""
        self._pending.append(event)

    def tick(self, frame: TickFrame) -> None:
        """Gather one tick; send the batch when it is full or an episode ends.

        Never raises: a rerun failure is reported once and turns the recording off (the flight
        records stay complete; ``flightlab replay`` rebuilds the recording from them)."""
        if self.rec is None:
            return
        try:
            self._tick(frame)
        except Exception as err:  # noqa: BLE001 - telemetry must not end a flight; reported
            self._fail(err)

    def _fail(self, err: Exception) -> None:
        self.failed = f"{type(err).__name__}: {err}"
        self.announce(
            f"rerun: recording stopped ({self.failed}); the flight goes on and its records are "
            f"complete: rebuild the recording with 'flightlab replay'"
        )
        rec, self.rec = self.rec, None
        if rec is not None:
            try:
                rec.disconnect()
            except Exception:  # noqa: BLE001, S110 - already reported above
                pass

    def _tick(self, f: TickFrame) -> None:
        if self._t0 is None:
            self._t0 = f.t_s
        ft = f.t_s - self._t0
        self._flight_time = ft
        self._take_events(f.tick, ft)
        k = f.tick
        rows = self._rows
        state = f.state
        pos = np.zeros((self.n, 3))
        pos[:, :2] = state[:, :2]
        if self.n > 1:
            sep = np.hypot(
                state[self.pi, 0] - state[self.pj, 0], state[self.pi, 1] - state[self.pj, 1]
            )
            rows["sep"].add(k, ft, np.concatenate([sep, self.limits]))
        if self.barrier.n_rows:
            h, _ = self.barrier.evaluate(state)
            rows["h"].add(k, ft, np.array(h, dtype=np.float64))
        if f.proposed is not None and f.executed is not None:
            age_ms = float(np.max(f.t_s - f.stamp_s)) * 1e3
            rows["act"].add(
                k,
                ft,
                (
                    np.column_stack([f.proposed[:, 0], f.executed[:, 0]]).ravel(),
                    np.column_stack([f.proposed[:, 1], f.executed[:, 1]]).ravel(),
                    np.array([f.compute_s * 1e3, age_ms, self.budget_ms]),
                ),
            )
        if f.step % self.world_every == 0 or f.terminal != TERMINAL_NONE:
            heading = np.zeros((self.n, 3))
            heading[:, 0] = self.heading_m * np.cos(state[:, 2])
            heading[:, 1] = self.heading_m * np.sin(state[:, 2])
            rows["world"].add(k, ft, (pos, heading))
            if self.d_max is not None and self.n > 1:
                strips = np.stack([pos[self.pi], pos[self.pj]], axis=1)
                rows["links"].add(k, ft, (strips, link_colors(sep, self.d_max)))
            if self._rings:
                rows["rings"].add(k, ft, pos)
        if f.step == 0:  # a new episode: the trail starts here (all samples at the start)
            self._trail[:] = pos[:, None, :]
        if f.step % self.trail_every == 0 or f.terminal != TERMINAL_NONE:
            self._trail[:, :-1] = self._trail[:, 1:]
            self._trail[:, -1] = pos
            rows["trails"].add(k, ft, self._trail.copy())
        reasons = f.reasons or ("",) * len(self.layer_names)
        for name, prev, now in zip(self.layer_names, self._reasons, reasons):
            if now != prev:
                rows[name].add(k, ft, now)
                if now in NOTABLE_REASONS:
                    level, meaning = NOTABLE_REASONS[now]
                    rows["text"].add(k, ft, (f"{name}: {now} - {meaning}", level))
                elif prev in NOTABLE_REASONS and now:
                    rows["text"].add(k, ft, (f"{name}: {prev} ended ({now} now)", "INFO"))
        self._reasons = list(reasons)
        if f.terminal != TERMINAL_NONE:
            outcome = _OUTCOMES.get(f.terminal, "truncated")
            level = (
                "WARN"
                if f.terminal in (TERMINAL_ABORTED, TERMINAL_DEADLOCK, TERMINAL_OUTSIDE)
                else "INFO"
            )
            rows["text"].add(
                k, ft, (f"episode {f.episode} ended: {outcome} after {f.step} steps", level)
            )
        self.ticks += 1
        if f.terminal != TERMINAL_NONE:
            self._send(self._groups)  # an episode's end: everything, at once
        else:
            phase = self.ticks % self.batch_ticks
            self._send([grp for grp, at in zip(self._groups, self._phase) if at == phase])

    def _take_events(self, tick: int, ft: float) -> None:
        keep = []
        for ev in self._pending:
            if ev.tick > tick:
                keep.append(ev)
                continue
            who = f" (agent {self.names[ev.agent]})" if ev.agent is not None else ""
            self._rows["text"].add(
                ev.tick,
                ft,
                (
                    f"{ev.kind}{who}: {ev.message} [response {ev.response}]",
                    _LEVELS.get(ev.response, "INFO"),
                ),
            )
        self._pending = keep

    def _send(self, groups: Sequence[tuple[str, ...]]) -> None:
        """One ``send_columns`` per entity of ``groups`` with the rows gathered since its last."""
        for group in groups:
            for key in group:
                rows = self._rows[key]
                if rows.ticks:
                    self._send_rows(key, rows)
                    rows.clear()

    def _send_rows(self, key: str, r: _Rows) -> None:
        rec = self.rec
        assert rec is not None
        idx = r.indexes()
        frames = len(r.ticks)
        if key == "sep":
            rec.send_columns(
                "series/separation",
                indexes=idx,
                columns=rr.Scalars.columns(scalars=np.stack(r.values)),
            )
        elif key == "h":
            rec.send_columns(
                "series/barrier",
                indexes=idx,
                columns=rr.Scalars.columns(scalars=np.stack(r.values)),
            )
        elif key == "act":
            v, w, timing = (np.stack(x) for x in zip(*r.values))
            for entity, values in (
                ("series/action/v", v),
                ("series/action/omega", w),
                ("series/timing", timing),
            ):
                rec.send_columns(entity, indexes=idx, columns=rr.Scalars.columns(scalars=values))
        elif key == "world":
            pos = np.concatenate([p for p, _ in r.values])
            vec = np.concatenate([h for _, h in r.values])
            parts = [self.n] * frames
            rec.send_columns(
                "world/agents",
                indexes=idx,
                columns=rr.Points3D.columns(positions=pos).partition(parts),
            )
            rec.send_columns(
                "world/headings",
                indexes=idx,
                columns=rr.Arrows3D.columns(origins=pos, vectors=vec).partition(parts),
            )
        elif key == "rings":
            centres = np.concatenate(r.values)
            for entity in self._rings:
                rec.send_columns(
                    entity,
                    indexes=idx,
                    columns=rr.Cylinders3D.columns(centers=centres).partition([self.n] * frames),
                )
        elif key == "links":
            # Strips as one (K, 2, 3) array: rerun converts it in one go, not strip by strip.
            strips = np.concatenate([s for s, _ in r.values])
            cols = np.concatenate([c for _, c in r.values])
            rec.send_columns(
                "world/links",
                indexes=idx,
                columns=rr.LineStrips3D.columns(strips=strips, colors=cols).partition(
                    [len(self.pi)] * frames
                ),
            )
        elif key == "trails":
            rec.send_columns(
                "world/trails",
                indexes=idx,
                columns=rr.LineStrips3D.columns(strips=np.concatenate(r.values)).partition(
                    [self.n] * frames
                ),
            )
        elif key == "text":
            text, level = zip(*r.values)
            rec.send_columns(
                "events",
                indexes=idx,
                columns=rr.TextLog.columns(text=list(text), level=list(level)),
            )
        else:  # a layer's reason codes
            rec.send_columns(
                f"layers/{key}", indexes=idx, columns=rr.StateChange.columns(state=r.values)
            )

    def close(self) -> None:
        """Show the events left (landing), send the last batch and write the file's footer."""
        if self.rec is None:
            return
        try:
            self._take_events(2**62, self._flight_time)
            self._send(self._groups)
        except Exception as err:  # noqa: BLE001 - reported; the records are complete
            self._fail(err)
            return
        rec, self.rec = self.rec, None
        finish(rec, self.path, self.announce)
