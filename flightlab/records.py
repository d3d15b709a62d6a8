"""Flight records: a run directory per flight, with a per-tick SQLite database (WAL).

A run directory holds ``mission.json`` (the fully resolved mission), ``records.sqlite`` (written
incrementally, committed at least every ``telemetry.commit_every_s`` seconds of wall time, so a
killed process loses at most that much) and, at the end, ``summary.json``. JSON files are written
atomically (a temporary file of a unique name, then rename); a run directory given by name is
claimed by creating its ``mission.json`` exclusively (:func:`claim_run_dir`). The schema is
documented in docs/records.md; arrays are stored as little-endian float64 blobs of the shapes
given there.

Example::

    rec = load_records("runs/20261213-101500-connectivity")
    rec.state.shape          # (T, N, 3)
    rec.executed[rec.episode == 0]
"""

from __future__ import annotations

import json
import os
import secrets
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flightlab.errors import ConfigError, DataError

FORMAT_VERSION = 1

#: Values of ``ticks.terminal``.
TERMINAL_NONE, TERMINAL_GOAL, TERMINAL_TRUNCATED, TERMINAL_ABORTED = 0, 1, 2, 3
#: An episode ended by the deadlock detector (``flightlab/deadlock.py``).
TERMINAL_DEADLOCK = 4
#: An episode ended because an agent left the workspace B (``episodes.terminate_outside``).
TERMINAL_OUTSIDE = 5

SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE ticks (
    tick INTEGER PRIMARY KEY,
    episode INTEGER NOT NULL,
    step INTEGER NOT NULL,
    t_s REAL NOT NULL,
    state BLOB NOT NULL,
    stamp BLOB NOT NULL,
    proposed BLOB,
    executed BLOB,
    reward REAL NOT NULL,
    terminal INTEGER NOT NULL,
    intervened TEXT NOT NULL,
    compute_s REAL NOT NULL,
    deadline_met INTEGER NOT NULL,
    hold INTEGER NOT NULL,
    estimate_ok BLOB
);
CREATE TABLE layer_steps (
    tick INTEGER NOT NULL,
    layer INTEGER NOT NULL,
    action BLOB NOT NULL,
    reason TEXT NOT NULL,
    details TEXT NOT NULL,
    time_s REAL NOT NULL,
    PRIMARY KEY (tick, layer)
);
CREATE TABLE events (
    id INTEGER PRIMARY KEY,
    tick INTEGER NOT NULL,
    episode INTEGER NOT NULL,
    t_s REAL NOT NULL,
    kind TEXT NOT NULL,
    response TEXT NOT NULL,
    agent INTEGER,
    message TEXT NOT NULL
);
CREATE TABLE episodes (
    episode INTEGER PRIMARY KEY,
    steps INTEGER NOT NULL,
    return REAL NOT NULL,
    success INTEGER NOT NULL,
    outcome TEXT NOT NULL
);
"""


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` atomically (a reader never sees half a file).

    The temporary file's name is unique to this call, so two writers of one path never share
    it: the last rename wins, and neither fails.
    """
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(8)}.tmp")
    try:
        with open(tmp, "x", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2, sort_keys=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def claim_run_dir(run_dir: Path, mission: dict[str, Any], flag: str = "--run-dir") -> Path:
    """Make ``run_dir`` (new, or an empty directory) this run's own, writing its ``mission.json``.

    The claim is the exclusive creation of ``mission.json`` (``O_EXCL``), so of two processes
    given one directory at once exactly one wins; the other gets a :class:`ConfigError` naming
    ``flag`` and has written nothing there (it may have created the directory the winner uses).
    """
    try:
        try:
            run_dir.mkdir(parents=True)
        except FileExistsError:
            if not run_dir.is_dir():
                raise ConfigError(flag, f"{run_dir} is a file; give a directory") from None
            if any(run_dir.iterdir()):
                raise ConfigError(
                    flag, f"{run_dir} exists and is not empty; choose a new one"
                ) from None
    except OSError as err:
        raise ConfigError(
            flag, f"cannot create {run_dir} ({err.strerror}); choose another directory"
        ) from None
    text = json.dumps(mission, indent=2, sort_keys=False) + "\n"
    try:
        fd = os.open(run_dir / "mission.json", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except FileExistsError:
        raise ConfigError(
            flag, f"{run_dir} was taken by another run at the same moment; choose a new one"
        ) from None
    except OSError as err:
        raise ConfigError(flag, f"cannot write in {run_dir} ({err.strerror})") from None
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    return run_dir


def _blob(a: np.ndarray | None) -> bytes | None:
    return None if a is None else np.ascontiguousarray(a, dtype="<f8").tobytes()


class FlightRecorder:
    """Writes one run's records incrementally. Not thread-safe; one per flight."""

    def __init__(
        self,
        run_dir: Path,
        meta: dict[str, Any],
        layer_names: tuple[str, ...],
        commit_every_s: float = 1.0,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / "records.sqlite"
        self.layer_names = layer_names
        self.commit_every_s = commit_every_s
        self._db = sqlite3.connect(self.path)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(SCHEMA)
        meta = dict(meta, format_version=FORMAT_VERSION, layers=list(layer_names))
        self._db.executemany(
            "INSERT INTO meta VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()]
        )
        self._db.commit()
        self._last_commit = time.monotonic()
        self._tick = 0

    @property
    def next_tick(self) -> int:
        """Index the next recorded tick will get."""
        return self._tick

    def tick(
        self,
        *,
        episode: int,
        step: int,
        t_s: float,
        state: np.ndarray,
        stamp: np.ndarray,
        proposed: np.ndarray | None,
        executed: np.ndarray | None,
        reward: float,
        terminal: int,
        intervened: str,
        compute_s: float,
        deadline_met: bool,
        hold: bool,
        layers: tuple[Any, ...] = (),
        estimate_ok: np.ndarray | None = None,
    ) -> int:
        """Record one tick (``layers``: the chain's :class:`~safety.layers.LayerStep` list;
        ``estimate_ok``: per agent whether its state was trusted, ``(N,)``, None: all were)."""
        k = self._tick
        trusted = None if estimate_ok is None else np.asarray(estimate_ok, float)
        self._db.execute(
            "INSERT INTO ticks VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (
                k,
                episode,
                step,
                t_s,
                _blob(state),
                _blob(stamp),
                _blob(proposed),
                _blob(executed),
                float(reward),
                terminal,
                intervened,
                compute_s,
                int(deadline_met),
                int(hold),
                _blob(trusted),
            ),
        )
        if layers:
            self._db.executemany(
                "INSERT INTO layer_steps VALUES (?,?,?,?,?,?)",
                [
                    (k, i, _blob(s.action), s.reason, json.dumps(dict(s.details)), s.time_s)
                    for i, s in enumerate(layers)
                ],
            )
        self._tick += 1
        self._maybe_commit()
        return k

    def event(
        self, *, episode: int, t_s: float, kind: str, response: str, agent: int | None, message: str
    ) -> None:
        """Record an event (a watchdog trip, a take-off, a landing, an abort)."""
        self._db.execute(
            "INSERT INTO events (tick, episode, t_s, kind, response, agent, message) "
            "VALUES (?,?,?,?,?,?,?)",
            (self._tick, episode, t_s, kind, response, agent, message),
        )
        self._maybe_commit()

    def episode(self, *, episode: int, steps: int, ret: float, success: bool, outcome: str) -> None:
        """Record the end of an episode; commits at once."""
        self._db.execute(
            "INSERT INTO episodes VALUES (?,?,?,?,?)", (episode, steps, ret, int(success), outcome)
        )
        self.commit()

    def set_meta(self, key: str, value: Any) -> None:
        """Record (or replace) one ``meta`` entry, ``value`` as JSON; commits at once."""
        self._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(value)))
        self.commit()

    def _maybe_commit(self) -> None:
        if time.monotonic() - self._last_commit >= self.commit_every_s:
            self.commit()

    def commit(self) -> None:
        """Make everything recorded so far durable."""
        self._db.commit()
        self._last_commit = time.monotonic()

    def close(self) -> None:
        """Commit and close the database."""
        self._db.commit()
        self._db.close()


@dataclass(frozen=True)
class FlightRecords:
    """A run's per-tick records as numpy arrays (T ticks, N agents, L layers).

    ``proposed`` and ``executed`` are NaN on terminal rows, where no action was taken.
    ``estimate_ok`` is ``(T, N)``: whether each agent's state was trusted (True where the records
    do not say).
    ``layer_actions`` is ``(T, L, N, 2)`` and ``layer_reasons`` ``(T, L)`` (empty strings where a
    tick has no layer row).
    """

    meta: dict[str, Any]
    tick: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    t_s: np.ndarray
    state: np.ndarray
    stamp: np.ndarray
    proposed: np.ndarray
    executed: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    intervened: np.ndarray
    compute_s: np.ndarray
    deadline_met: np.ndarray
    hold: np.ndarray
    estimate_ok: np.ndarray
    layer_actions: np.ndarray
    layer_reasons: np.ndarray
    events: list[dict[str, Any]]
    episodes: list[dict[str, Any]]


def _stack(blobs: list[bytes | None], shape: tuple[int, ...]) -> np.ndarray:
    size = int(np.prod(shape))
    out = np.full((len(blobs), size), np.nan)
    for i, b in enumerate(blobs):
        if b is not None:
            out[i] = np.frombuffer(b, dtype="<f8")
    return out.reshape((len(blobs),) + shape)


def load_records(run_dir: str | Path) -> FlightRecords:
    """Load a run's ``records.sqlite`` into numpy arrays in one call (read-only)."""
    path = Path(run_dir) / "records.sqlite"
    if not path.is_file():
        raise DataError(f"{path}: no flight records here; pass a run directory of 'flightlab fly'")
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        meta = {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM meta")}
        n = int(meta["n_agents"])
        rows = db.execute("SELECT * FROM ticks ORDER BY tick").fetchall()
        cols = list(zip(*rows)) if rows else [()] * 15
        trust = list(cols[14]) if len(cols) > 14 else [None] * len(rows)  # older records: none
        layers = meta.get("layers", [])
        n_layers = len(layers)
        t = len(rows)
        layer_actions = np.full((t, n_layers, n, 2), np.nan)
        layer_reasons = np.full((t, n_layers), "", dtype=object)
        for tick, layer, action, reason in db.execute(
            "SELECT tick, layer, action, reason FROM layer_steps"
        ):
            layer_actions[tick, layer] = np.frombuffer(action, dtype="<f8").reshape(n, 2)
            layer_reasons[tick, layer] = reason
        events = [
            dict(zip(("tick", "episode", "t_s", "kind", "response", "agent", "message"), r))
            for r in db.execute(
                "SELECT tick, episode, t_s, kind, response, agent, message FROM events ORDER BY id"
            )
        ]
        episodes = [
            dict(zip(("episode", "steps", "return", "success", "outcome"), r))
            for r in db.execute("SELECT * FROM episodes ORDER BY episode")
        ]
    except (sqlite3.DatabaseError, KeyError) as err:
        raise DataError(f"{path}: unreadable flight records ({err})") from None
    finally:
        db.close()
    return FlightRecords(
        meta=meta,
        tick=np.array(cols[0], dtype=int),
        episode=np.array(cols[1], dtype=int),
        step=np.array(cols[2], dtype=int),
        t_s=np.array(cols[3], dtype=float),
        state=_stack(list(cols[4]), (n, 3)),
        stamp=_stack(list(cols[5]), (n,)),
        proposed=_stack(list(cols[6]), (n, 2)),
        executed=_stack(list(cols[7]), (n, 2)),
        reward=np.array(cols[8], dtype=float),
        terminal=np.array(cols[9], dtype=int),
        intervened=np.array(cols[10], dtype=object),
        compute_s=np.array(cols[11], dtype=float),
        deadline_met=np.array(cols[12], dtype=bool),
        hold=np.array(cols[13], dtype=bool),
        estimate_ok=np.nan_to_num(_stack(trust, (n,)), nan=1.0) > 0.5,
        layer_actions=layer_actions,
        layer_reasons=layer_reasons,
        events=events,
        episodes=episodes,
    )
