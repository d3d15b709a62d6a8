"""Everything that touches rerun: the sinks of each mode, the default layouts, and the loggers of a
flight and of a training run. Nothing else in flightlab imports rerun.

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

import importlib.util
import ipaddress
import math
import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self
from urllib.parse import urlparse

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from flightlab.errors import ConfigError
from flightlab.mission import Mission
from flightlab.records import TERMINAL_ABORTED, TERMINAL_DEADLOCK, TERMINAL_GOAL, TERMINAL_NONE
from flightlab.telemetry.protocol import Announce, EventFrame, RerunTarget, TickFrame
from safety.barriers import Barrier
from safety.constraints import CONSTRAINT_TYPES, pair_indices

APP_ID = "flightlab"
#: Trail samples per second of flight time.
TRAIL_HZ = 10.0
#: How long ``spawn`` waits for the native viewer to listen, and then watches that it stays up, s.
SPAWN_TIMEOUT_S = 5.0
SPAWN_SETTLE_S = 1.0
#: How long ``connect`` waits for the viewer to answer, s.
CONNECT_TIMEOUT_S = 1.0
#: Longest the end of a recording waits for its sinks to take what is queued, s.
FLUSH_TIMEOUT_S = 10.0
#: Recordings smaller than this are left uncompacted (compaction costs about 0.1 s).
COMPACT_MIN_BYTES = 1 << 20
#: Longest a recording's compaction may take at the end of a flight, s.
COMPACT_TIMEOUT_S = 120.0
#: Memory a ``serve`` stream keeps for viewers that connect late.
SERVE_MEMORY_LIMIT = "512MiB"

#: Agent colours (matplotlib's tab10), by agent index: the same agent keeps its colour.
PALETTE = np.array(
    [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ],
    dtype=np.uint8,
)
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
_OUTCOMES = {TERMINAL_GOAL: "goal", TERMINAL_ABORTED: "aborted", TERMINAL_DEADLOCK: "deadlock"}


def agent_colors(n: int) -> np.ndarray:
    """``(n, 3)`` uint8 RGB colours, one per agent index (stable across runs)."""
    return PALETTE[np.arange(n) % len(PALETTE)]


def circle(
    centre: Sequence[float], radius: float, z: float = 0.0, segments: int = 48
) -> np.ndarray:
    """A closed polyline ``(segments + 1, 3)`` around ``centre`` in the plane at height ``z``."""
    a = np.linspace(0.0, 2.0 * math.pi, segments + 1)
    return np.column_stack(
        [centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), np.full(len(a), z)]
    )


def link_colors(sep: np.ndarray, d_max: float) -> np.ndarray:
    """``(P, 3)`` uint8: green below 60 % of d_max, through yellow (85 %) to red at d_max;
    magenta beyond it (the link is broken)."""
    q = np.asarray(sep, float) / d_max
    stops = np.array([0.6, 0.85, 1.0])
    rgb = np.stack(
        [
            np.interp(q, stops, [40, 230, 220]),
            np.interp(q, stops, [170, 200, 30]),
            np.interp(q, stops, [40, 20, 30]),
        ],
        axis=-1,
    )
    rgb[q > 1.0] = (200, 0, 200)
    return rgb.astype(np.uint8)


# -- sinks ----------------------------------------------------------------------------------------


def free_port(host: str) -> int:
    """A TCP port on ``host`` that nothing listens on right now (the OS picks it)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _check_port_free(host: str, port: int) -> None:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as err:
            raise ConfigError(
                "--rerun-port",
                f"cannot listen on {host}:{port} ({err.strerror or err}); pass --rerun-port 0 "
                "for a free port",
            ) from None


def _answers(host: str, port: int, timeout_s: float) -> OSError | None:
    """None if something accepts TCP connections on ``host:port``, else the error."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as err:
        return err


def _host_for_url(bind: str) -> str:
    return "127.0.0.1" if bind in ("0.0.0.0", "::") else bind  # noqa: S104 - naming, not binding


def check_target(target: RerunTarget) -> None:
    """Fail before anything is flown or written if ``target`` cannot work: a malformed or
    silent ``connect`` URL, a bad bind address, a ``serve`` port in use."""
    if target.mode in ("serve", "spawn"):
        try:
            ipaddress.ip_address(target.bind)
        except ValueError:
            raise ConfigError(
                "--rerun-bind",
                f"{target.bind!r} is not an IP address; use 127.0.0.1 (this machine only) or "
                "0.0.0.0 (every interface)",
            ) from None
    if target.mode == "serve" and target.port != 0:
        _check_port_free(target.bind, target.port)
    if target.mode == "connect":
        url = str(target.url)
        try:
            rr.GrpcSink(url)
        except (RuntimeError, ValueError) as err:
            raise ConfigError(
                "--rerun",
                f"{url!r} is not a viewer URL ({err}); it looks like rerun+http://HOST:PORT/proxy",
            ) from None
        parsed = urlparse(url)
        port = parsed.port or (80 if parsed.scheme == "rerun+http" else 443)
        err = _answers(parsed.hostname or "127.0.0.1", port, CONNECT_TIMEOUT_S)
        if err is not None:
            raise ConfigError(
                "--rerun",
                f"no viewer answers at {url} ({err.strerror or err}); start one with 'rerun' "
                "(it listens on rerun+http://127.0.0.1:9876/proxy), or use --rerun serve",
            )


def _rerun_executable() -> str | None:
    """The rerun CLI/viewer binary that rerun-sdk ships (package ``rerun_cli``), called directly
    rather than through its Python wrapper script (one interpreter start less)."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        binary = Path(spec.origin).with_name("rerun.exe" if os.name == "nt" else "rerun")
        if binary.is_file():
            return str(binary)
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() else shutil.which("rerun")


def spawn_viewer(bind: str) -> tuple[str | None, str]:
    """Start the native viewer, detached, listening on ``bind`` at a free port.

    Returns ``(url, "")`` once it listens and stays up for ``SPAWN_SETTLE_S``, or
    ``(None, why)`` at once when there is no display, and within ``SPAWN_TIMEOUT_S`` +
    ``SPAWN_SETTLE_S`` when it exits or never listens. Never raises.
    """
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return None, "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    exe = _rerun_executable()
    if exe is None:
        return None, "the rerun viewer executable is not installed beside this Python"
    port = free_port(bind)
    host = _host_for_url(bind)
    try:
        proc = subprocess.Popen(
            [exe, "--port", str(port), "--bind", bind, "--expect-data-soon"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # the viewer outlives the flight
            env=dict(os.environ, RERUN_APP_ONLY="true"),
        )
    except OSError as err:
        return None, f"the viewer did not start ({err})"
    deadline = time.monotonic() + SPAWN_TIMEOUT_S
    listening_since = None
    while time.monotonic() < deadline + SPAWN_SETTLE_S:
        code = proc.poll()
        if code is not None:
            return None, f"the viewer exited at once (code {code}); is the display usable?"
        if listening_since is None and _answers(host, port, 0.2) is None:
            listening_since = time.monotonic()
        if listening_since is not None and time.monotonic() - listening_since >= SPAWN_SETTLE_S:
            return f"rerun+http://{host}:{port}/proxy", ""
        if listening_since is None and time.monotonic() >= deadline:
            break
        time.sleep(0.05)
    proc.kill()
    return None, f"the viewer did not listen within {SPAWN_TIMEOUT_S:.0f} s"


def open_stream(
    target: RerunTarget, path: Path, name: str, announce: Announce
) -> tuple[rr.RecordingStream, str]:
    """A recording stream that saves to ``path`` and, per ``target``, streams live.

    Returns the stream and the mode actually used (``spawn`` falls back to ``save``).
    """
    check_target(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    sinks: list[Any] = [rr.FileSink(str(path))]
    mode = target.mode
    if mode == "spawn":
        t0 = time.monotonic()
        url, why = spawn_viewer(target.bind)
        if url is None:
            announce(
                f"rerun: cannot spawn a viewer: {why}; saving to {path} instead "
                f"(after {time.monotonic() - t0:.1f} s)"
            )
            mode = "save"
        else:
            sinks.append(rr.GrpcSink(url))
            announce(f"rerun: streaming to a new viewer at {url}; saving to {path}")
    elif mode == "connect":
        sinks.append(rr.GrpcSink(str(target.url)))
        announce(f"rerun: streaming to {target.url}; saving to {path}")
    elif mode == "serve":
        port = target.port or free_port(target.bind)
        sinks.append(rr.GrpcServerSink(target.bind, port, server_memory_limit=SERVE_MEMORY_LIMIT))
        url = f"rerun+http://{_host_for_url(target.bind)}:{port}/proxy"
        announce(
            f"rerun: serving live on {url} (bound to {target.bind}; ends with the process); "
            f"open it with: rerun {url}   or in a browser: "
            f"rerun --serve-web --bind 127.0.0.1 {url}; saving to {path}"
        )
    rec = rr.RecordingStream(APP_ID, recording_id=uuid.uuid4())
    rec.set_sinks(*sinks)
    rec.send_recording_name(name)
    return rec, mode


def compact(path: Path, announce: Announce) -> None:
    """Rewrite the finished recording at ``path`` with ``rerun rrd optimize`` (blocks, about
    0.2 s per MB): a flight sends small batches to keep a live viewer current, and each is a
    chunk with its own schema, which inflates the file about eight times. On any failure the
    file stays as it is (complete, just larger) and one line says why."""
    if path.stat().st_size < COMPACT_MIN_BYTES:
        return
    exe = _rerun_executable()
    tmp = path.with_name(f".{path.name}.optimized")
    try:
        if exe is None:
            raise OSError("the rerun executable (package rerun_cli) is not installed")
        proc = subprocess.run(
            [exe, "rrd", "optimize", str(path), "-o", str(tmp)],
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=COMPACT_TIMEOUT_S,
            env=dict(os.environ, RERUN_APP_ONLY="true"),
        )
        if proc.returncode != 0 or not tmp.is_file():
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise OSError(f"rerun rrd optimize failed ({last})")
        os.replace(tmp, path)
    except (OSError, subprocess.SubprocessError) as err:
        tmp.unlink(missing_ok=True)
        announce(f"rerun: kept {path} uncompacted ({err})")


def finish(rec: rr.RecordingStream, path: Path, announce: Announce) -> None:
    """Flush every sink, write the file's footer and compact it (blocks; a few seconds at most
    when a live viewer went away: rerun then waits for it before giving up)."""
    try:
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
    except Exception as err:  # noqa: BLE001 - a live sink failed; the file is still written
        announce(f"rerun: the live stream did not take everything ({err}); {path} is complete")
    finally:
        rec.disconnect()
    compact(path, announce)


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


class _Closing:
    """Context-manager plumbing shared by the loggers."""

    rec: rr.RecordingStream | None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


# -- a flight ---------------------------------------------------------------------------------------


def flight_blueprint(mission: Mission) -> rrb.Blueprint:
    """World on the left (seen from above, a little tilted), key series on the right, events
    below the world."""
    ws = mission.workspace
    cx, cy = (ws.x[0] + ws.x[1]) / 2, (ws.y[0] + ws.y[1]) / 2
    span = max(ws.x[1] - ws.x[0], ws.y[1] - ws.y[0])
    world = rrb.Spatial3DView(
        origin="world",
        name="World (drag to orbit, scroll to zoom)",
        eye_controls=rrb.EyeControls3D(
            position=(cx, cy - 0.3 * span, 1.15 * span),
            look_target=(cx, cy, 0.0),
            eye_up=(0, 0, 1),
        ),
    )
    series = [
        rrb.TimeSeriesView(origin="series/separation", name="Separation and limits (m)"),
        rrb.TimeSeriesView(origin="series/barrier", name="Barrier h"),
        rrb.Tabs(
            rrb.TimeSeriesView(origin="series/action/v", name="v proposed / executed (m/s)"),
            rrb.TimeSeriesView(origin="series/action/omega", name="ω proposed / executed (rad/s)"),
        ),
        rrb.StateTimelineView(origin="layers", name="Layer reasons"),
        rrb.TimeSeriesView(origin="series/timing", name="Tick compute, state age, budget (ms)"),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(world, rrb.TextLogView(origin="events", name="Events"), row_shares=[4, 1]),
            rrb.Vertical(*series, row_shares=[1, 1, 1, 0.6, 0.8]),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="flight_time", state="collapsed"),
    )


class RerunFlightLog(_Closing):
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
        self._log_static(m, barrier_note, info)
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

    # -- static -------------------------------------------------------------------------------------
    def _log_static(self, m: Mission, barrier_note: str, info: Mapping[str, Any]) -> None:
        rec = self.rec
        assert rec is not None
        colors = agent_colors(self.n)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        ws = m.workspace
        box = [[ws.x[0], ws.y[0], 0], [ws.x[1], ws.y[0], 0], [ws.x[1], ws.y[1], 0]]
        box += [[ws.x[0], ws.y[1], 0], [ws.x[0], ws.y[0], 0]]
        strips, strip_colors = [np.array(box, float)], [(200, 200, 200)]
        c = m.constraints
        if c.boundary and c.boundary.margin_m > 0.0:
            g = c.boundary.margin_m
            inner = [[ws.x[0] + g, ws.y[0] + g, 0], [ws.x[1] - g, ws.y[0] + g, 0]]
            inner += [[ws.x[1] - g, ws.y[1] - g, 0], [ws.x[0] + g, ws.y[1] - g, 0]]
            strips.append(np.array(inner + inner[:1], float))
            strip_colors.append((140, 140, 140))
        rec.log(
            "world/boundary",
            rr.LineStrips3D(strips, colors=strip_colors, radii=0.008),
            static=True,
        )
        if m.obstacles:
            clearance = c.obstacle.clearance_m if c.obstacle else 0.0
            rec.log(
                "world/obstacles",
                rr.Cylinders3D(
                    centers=[(o.centre[0], o.centre[1], 0.1) for o in m.obstacles],
                    radii=[o.radius_m for o in m.obstacles],
                    lengths=[0.2] * len(m.obstacles),
                    colors=[(120, 120, 120, 200)] * len(m.obstacles),
                    labels=[f"obstacle {k}" for k in range(len(m.obstacles))],
                    fill_mode="solid",
                ),
                static=True,
            )
            rec.log(
                "world/obstacles/clearance",
                rr.LineStrips3D(
                    [circle(o.centre, o.radius_m + clearance) for o in m.obstacles],
                    colors=(170, 60, 60),
                    radii=0.005,
                ),
                static=True,
            )
        goals = m.goals
        rec.log(
            "world/goals",
            rr.Points3D(
                np.column_stack([goals, np.zeros(self.n)]),
                colors=colors,
                radii=0.025,
                labels=[f"{a} goal" for a in self.names],
            ),
            static=True,
        )
        rec.log(
            "world/goals/proximity",
            rr.LineStrips3D(
                [circle(g, m.reward.delta_m) for g in goals], colors=colors, radii=0.004
            ),
            static=True,
        )
        rec.log(
            "world/agents",
            rr.Points3D.from_fields(colors=colors, labels=self.names, radii=0.04, show_labels=True),
            static=True,
        )
        rec.log("world/headings", rr.Arrows3D.from_fields(colors=colors, radii=0.012), static=True)
        rec.log(
            "world/trails", rr.LineStrips3D.from_fields(colors=colors, radii=0.006), static=True
        )
        # Rings are flat wireframe cylinders, one instance per agent: per frame only the
        # centres change, and all agents' rings go in one send.
        rings = [("world/collision", d / 2, 0.008, 255) for d in [self.d_min] if d is not None]
        rings += [("world/connectivity", d, 0.004, 120) for d in [self.d_max] if d is not None]
        for entity, r, width, alpha in rings:
            rec.log(
                entity,
                rr.Cylinders3D.from_fields(
                    radii=[r] * self.n,
                    lengths=[0.002] * self.n,
                    colors=np.column_stack([colors, np.full(self.n, alpha)]),
                    fill_mode="majorwireframe",
                    line_radii=width,
                ),
                static=True,
            )
        if self.d_max is not None and self.n > 1:
            rec.log("world/links", rr.LineStrips3D.from_fields(radii=0.01), static=True)
        self._rings = [entity for entity, _, _, _ in rings]
        if self.n > 1:
            labels = [f"{self.names[i]}-{self.names[j]}" for i, j in zip(self.pi, self.pj)]
            sep_colors = [
                tuple((colors[i].astype(int) + colors[j]) // 2) for i, j in zip(self.pi, self.pj)
            ]
            widths = [2.0] * len(labels)
            if self.d_min is not None:
                labels.append("d_min")
                sep_colors.append((220, 30, 30))
                widths.append(1.0)
            if self.d_max is not None:
                labels.append("d_max")
                sep_colors.append((240, 150, 0))
                widths.append(1.0)
            rec.log(
                "series/separation",
                rr.SeriesLines(names=labels, colors=sep_colors, widths=widths),
                static=True,
            )
        if self.barrier.n_rows:
            rec.log("series/barrier", rr.SeriesLines(names=list(self.barrier.labels)), static=True)
        for q in ("v", "omega"):
            names, cols, widths = [], [], []
            for k, a in enumerate(self.names):
                names += [f"{a} proposed", f"{a} executed"]
                cols += [tuple(colors[k] // 2 + 110), tuple(colors[k])]
                widths += [1.0, 2.5]
            rec.log(
                f"series/action/{q}",
                rr.SeriesLines(names=names, colors=cols, widths=widths),
                static=True,
            )
        rec.log(
            "series/timing",
            rr.SeriesLines(
                names=["tick compute", "state age (oldest)", "budget"],
                colors=[(31, 119, 180), (255, 127, 14), (220, 30, 30)],
            ),
            static=True,
        )
        lines = [f"# {m.name}", "", m.description, ""]
        lines += [f"* **{k}**: {v}" for k, v in info.items()]
        lines += [
            f"* **agents**: {', '.join(self.names)}",
            f"* **chain**: {', '.join(self.layer_names) or '(none)'}",
            f"* **rate**: {m.rate_hz:g} Hz; world shown every {self.world_every} tick(s)",
            f"* **series/barrier**: {barrier_note}",
        ]
        rec.log("run", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)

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
            level = "WARN" if f.terminal in (TERMINAL_ABORTED, TERMINAL_DEADLOCK) else "INFO"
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


# -- a training run -------------------------------------------------------------------------------


def training_blueprint() -> rrb.Blueprint:
    """Episode metrics on the left, the learned h per refit on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="train/return", name="Return per episode"),
                rrb.TimeSeriesView(origin="train/success", name="Success"),
                rrb.TimeSeriesView(origin="train/violations", name="Violation ticks per episode"),
                rrb.TimeSeriesView(origin="train/interventions", name="Interventions per episode"),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(
                    origin="train/barrier", name="Learned h over z = p̃_j − p̃_i (blue safe)"
                ),
                rrb.TextLogView(origin="train/log", name="Refits"),
                row_shares=[4, 1],
            ),
            column_shares=[1, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="episode", state="collapsed"),
    )


class RerunTrainingLog(_Closing):
    """A training run's recording: timelines ``episode`` and ``refit``.

    ``train/return``, ``train/success`` (the episode's and the rate over the last
    ``training.success_window``), ``train/violations`` (ticks per constraint type),
    ``train/interventions`` (layer interventions per episode), and per fit of the learned CBF
    ``train/barrier/h`` (an image of h over the pair feature z on a ``GRID`` x ``GRID`` grid,
    red h < 0, blue h > 0, white h = 0), ``train/barrier/zero`` (the h = 0 level set),
    ``train/barrier/limits`` (the true d_min and d_max circles) and ``train/barrier/pairs``
    (the expert and runtime pairs the fit used), in the image's pixel coordinates.
    """

    GRID = 161

    def __init__(
        self, rec: rr.RecordingStream, path: Path, mission: Mission, announce: Announce
    ) -> None:
        self.rec: rr.RecordingStream | None = rec
        self.path = path
        self.announce = announce
        self.window = mission.training.success_window
        c = mission.constraints
        self.circles = [
            (r, name, col)
            for r, name, col in (
                (c.collision.min_separation_m if c.collision else None, "d_min", (220, 30, 30)),
                (
                    c.connectivity.max_separation_m if c.connectivity else None,
                    "d_max",
                    (240, 150, 0),
                ),
            )
            if r is not None
        ]
        self.extent_m = 1.2 * max((r for r, _, _ in self.circles), default=2.0)
        self._success: deque = deque(maxlen=self.window)
        self._episode = 0
        rec.log(
            "train/success",
            rr.SeriesLines(names=["episode", f"rate (last {self.window})"], widths=[1.0, 2.5]),
            static=True,
        )
        rec.log("train/violations", rr.SeriesLines(names=list(CONSTRAINT_TYPES)), static=True)
        rec.send_blueprint(training_blueprint(), make_active=True)

    @classmethod
    def open(
        cls, target: RerunTarget, path: Path, mission: Mission, *, announce: Announce
    ) -> RerunTrainingLog:
        """Open the sinks for ``target``."""
        rec, _ = open_stream(target, path, f"{mission.name} training", announce)
        return cls(rec, path, mission, announce)

    def episodes(self, episodes: Sequence[Mapping[str, Any]]) -> None:
        """Log each episode's return, success, violations and interventions."""
        rec = self.rec
        if rec is None:
            return
        for ep in episodes:
            k = int(ep["episode"])
            self._episode = k
            self._success.append(float(bool(ep["success"])))
            rec.set_time("episode", sequence=k)
            rec.log("train/return", rr.Scalars(float(ep["return"])))
            rate = sum(self._success) / len(self._success)
            rec.log("train/success", rr.Scalars([self._success[-1], rate]))
            rec.log(
                "train/violations",
                rr.Scalars([float(ep["violations"].get(t, 0)) for t in CONSTRAINT_TYPES]),
            )
            rec.log(
                "train/interventions",
                rr.Scalars(float(sum(ep.get("interventions", {}).values()))),
            )

    def barrier(self, refit: int, checkpoint: Path) -> None:
        """Log the learned h of ``checkpoint`` over z in [-E, E]^2 (E = 1.2 max(d_min, d_max))."""
        rec = self.rec
        if rec is None:
            return
        import contourpy
        import matplotlib

        from safety.learned_checkpoint import load_checkpoint

        ck = load_checkpoint(str(checkpoint))
        e, g = self.extent_m, self.GRID
        axis = np.linspace(-e, e, g)
        zx, zy = np.meshgrid(axis, axis[::-1])  # row 0 is +E: up is +y
        h, _ = ck.model_numpy()(np.column_stack([zx.ravel(), zy.ravel()]))
        h = np.asarray(h, float).reshape(g, g)
        scale = max(float(np.abs(h).max()), 1e-9)
        rgb = matplotlib.colormaps["RdBu"](0.5 + 0.5 * h / scale)[..., :3]

        def px(z: np.ndarray) -> np.ndarray:
            """Pixel coordinates of feature points ``(K, 2)``, m."""
            z = np.asarray(z, float).reshape(-1, 2)
            return np.column_stack([(z[:, 0] + e) / (2 * e) * g, (e - z[:, 1]) / (2 * e) * g])

        rec.set_time("episode", sequence=self._episode)
        rec.set_time("refit", sequence=int(refit))
        rec.log("train/barrier/h", rr.Image((rgb * 255).astype(np.uint8)))
        zero = contourpy.contour_generator(axis, axis[::-1], h).lines(0.0)
        rec.log(
            "train/barrier/zero",
            rr.LineStrips2D([px(line) for line in zero], colors=(0, 0, 0), radii=0.6),
        )
        rec.log(
            "train/barrier/limits",
            rr.LineStrips2D(
                [px(circle((0.0, 0.0), r)[:, :2]) for r, _, _ in self.circles],
                colors=[col for _, _, col in self.circles],
                labels=[name for _, name, _ in self.circles],
                radii=0.5,
            ),
        )
        pairs = [(np.asarray(ck.dem.z).reshape(-1, 2), (20, 20, 20))]
        pairs.append((np.asarray(ck.rl.z).reshape(-1, 2), (0, 160, 0)))
        pts = np.concatenate([px(z) for z, _ in pairs])
        cols = np.concatenate([np.tile(col, (len(z), 1)) for z, col in pairs]).astype(np.uint8)
        inside = np.flatnonzero(np.all((pts >= 0) & (pts <= g), axis=1))  # pairs on the image
        keep = inside[np.random.default_rng(0).permutation(len(inside))[:3000]]
        rec.log("train/barrier/pairs", rr.Points2D(pts[keep], colors=cols[keep], radii=0.4))
        rec.log(
            "train/log",
            rr.TextLog(
                f"fit {refit}: {len(ck.dem.z)} expert pairs + {len(ck.rl.z)} runtime pairs; "
                f"h in [{h.min():.3f}, {h.max():.3f}] on the grid"
            ),
        )

    def close(self) -> None:
        """Write the file's footer."""
        rec, self.rec = self.rec, None
        if rec is not None:
            finish(rec, self.path, self.announce)
