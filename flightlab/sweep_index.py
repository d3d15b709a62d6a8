"""A sweep's directory and its index: every run, its state, where it ran; progress and an ETA.

The sweep's directory holds a copy of the sweep file (``sweep.yaml``), the index
(``index.json``, written atomically by the driver alone), one ordinary ``flightlab train`` run
directory per run (named as the run) and, once runs are done, the results table and plots
(:mod:`flightlab.results`). A run is ``pending``, ``running`` (its task has started: the task
writes ``sweep-task.json`` in its run directory at the start and after every batch), ``done``
(its ``summary.json`` holds the episodes asked for) or ``failed`` (with the reason). A run's own
directory decides whether it is done, not the index: a sweep killed between a run's end and the
index's next write finds the run done when it starts again, and does not run it twice.

Example::

    index = SweepIndex.open(Path("runs/sweeps/paper-1000"), load_sweep(path))
    index.counts()    # {'pending': 24, 'running': 0, 'done': 0, 'failed': 0}
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import shutil
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flightlab.errors import ConfigError
from flightlab.records import write_json_atomic
from flightlab.sweep import RunSpec, Sweep

FORMAT_VERSION = 1
STATES = ("pending", "running", "done", "failed")
#: What a run's task writes in its run directory: who runs it, where, and how far it is.
HEARTBEAT = "sweep-task.json"
INDEX = "index.json"
SWEEP_FILE = "sweep.yaml"
#: Held (``flock``) by the one driver that runs the sweep.
DRIVER_LOCK = ".sweep-driver.lock"


@contextlib.contextmanager
def held_lock(path: Path, busy: Callable[[str], Exception], wait_s: float = 0.0) -> Iterator[None]:
    """Hold ``path`` (``flock``, the holder's pid and host written into it), trying for up to
    ``wait_s`` s; if another process still holds it, raise ``busy(what it wrote)``. The kernel
    lets go of a killed holder's lock."""
    with open(path, "a+", encoding="utf-8") as fh:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    fh.seek(0)
                    raise busy(fh.read()) from None
                time.sleep(0.5)
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        fh.flush()
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


@contextlib.contextmanager
def driver_lock(sweep_dir: Path) -> Iterator[None]:
    """Hold the sweep's directory for this driver, or raise :class:`ConfigError` if another
    ``flightlab sweep`` holds it (the kernel lets go of a killed driver's lock)."""
    sweep_dir.mkdir(parents=True, exist_ok=True)

    def busy(text: str) -> ConfigError:
        holder = " ".join(text.split())[:80] or "another process"
        return ConfigError(
            "--out", f"{sweep_dir} is being run by another flightlab sweep ({holder})"
        )

    with held_lock(sweep_dir / DRIVER_LOCK, busy):
        yield


def now_text() -> str:
    """The local time, to the second, with its UTC offset (ISO 8601)."""
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def finished_summary(run_dir: Path, episodes: int) -> dict[str, Any] | None:
    """The run's ``summary.json`` if it finished ``episodes`` episodes, else None."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) and summary.get("episodes") == episodes else None


def read_heartbeat(run_dir: Path) -> dict[str, Any] | None:
    """The run's ``sweep-task.json`` (None if missing or unreadable)."""
    try:
        data = json.loads((run_dir / HEARTBEAT).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


@dataclass
class RunState:
    """One run of the sweep as the index records it."""

    spec: RunSpec
    state: str = "pending"
    reason: str | None = None
    node_id: str | None = None
    host: str | None = None
    attempts: int = 0  # tasks that started it, over every session (its heartbeat counts them)
    episodes_done: int = 0
    resumed_from: int | None = None  # episodes its checkpoint held when the last task resumed it
    started: str | None = None
    finished: str | None = None
    wall_s: float | None = None  # the run's own training wall time (summary.json)

    def to_data(self) -> dict[str, Any]:
        return {
            **self.spec.to_data(),
            "state": self.state,
            "reason": self.reason,
            "node_id": self.node_id,
            "host": self.host,
            "attempts": self.attempts,
            "episodes_done": self.episodes_done,
            "resumed_from": self.resumed_from,
            "started": self.started,
            "finished": self.finished,
            "wall_s": self.wall_s,
        }

    def restore(self, data: dict[str, Any]) -> None:
        """Take the recorded fields of an earlier session."""
        for name in ("node_id", "host", "started", "finished", "wall_s", "resumed_from"):
            setattr(self, name, data.get(name))
        self.attempts = int(data.get("attempts") or 0)
        self.episodes_done = int(data.get("episodes_done") or 0)
        self.state = data.get("state") if data.get("state") in STATES else "pending"
        self.reason = data.get("reason")


@dataclass
class Eta:
    """Time left, from the episodes the runs of this session have trained per second so far.

    Counts only episodes (not a run's demonstrations, fits and final evaluation), so it is an
    estimate; None until the first batch of this session has finished.
    """

    total: int  # episodes of every run of the sweep
    start_s: float = field(default_factory=time.monotonic)
    base: int | None = None  # episodes done when this session started

    def seconds(self, done: int) -> float | None:
        if self.base is None:
            self.base = done
        gained = done - self.base
        elapsed = time.monotonic() - self.start_s
        if gained <= 0 or elapsed <= 0:
            return None
        return (self.total - done) * elapsed / gained


def duration_text(seconds: float | None) -> str:
    """``1 h 05 min``, ``4 min 10 s``, ``12 s``; ``unknown`` for None."""
    if seconds is None:
        return "unknown"
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600} h {s % 3600 // 60:02d} min"
    if s >= 60:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s} s"


class SweepIndex:
    """The index of a sweep's runs in ``sweep_dir/index.json``."""

    def __init__(self, sweep_dir: Path, sweep: Sweep, runs: dict[str, RunState]) -> None:
        self.dir = sweep_dir
        self.sweep = sweep
        self.runs = runs
        self.eta = Eta(sum(r.spec.episodes for r in runs.values()))
        self.eta_s: float | None = None

    @classmethod
    def open(cls, sweep_dir: Path, sweep: Sweep, create: bool = True) -> SweepIndex:
        """The sweep's index in ``sweep_dir``: new (every run pending), or the one there, which
        must be of the same runs; every run's state checked against its run directory (a run
        found finished is done; one that was running or failed is pending, to be resumed)."""
        sweep_dir = Path(sweep_dir)
        runs = {r.name: RunState(r) for r in sweep.runs}
        path = sweep_dir / INDEX
        if path.is_file():
            try:
                data = json.loads(path.read_text())
                recorded = {d["name"]: d for d in data["runs"]}
            except (OSError, ValueError, KeyError, TypeError) as err:
                raise ConfigError(
                    "--out", f"{path} is unreadable ({err}); give a new --out"
                ) from None
            mine = {name: _comparable(r.spec.to_data()) for name, r in runs.items()}
            theirs = {name: _comparable(d) for name, d in recorded.items()}
            if mine != theirs:
                added = sorted(set(mine) - set(theirs))
                gone = sorted(set(theirs) - set(mine))
                changed = sorted(n for n in set(mine) & set(theirs) if mine[n] != theirs[n])
                what = "; ".join(
                    f"{label} {', '.join(names[:3])}{' ...' if len(names) > 3 else ''}"
                    for label, names in (
                        ("new", added),
                        ("not in the file", gone),
                        ("changed", changed),
                    )
                    if names
                )
                raise ConfigError(
                    "--out",
                    f"{sweep_dir} holds a sweep of other runs ({what}); give a new --out, or "
                    "the sweep file it was started with",
                )
            for name, state in runs.items():
                state.restore(recorded[name])
        elif sweep_dir.exists() and (
            not sweep_dir.is_dir() or any(p.name != DRIVER_LOCK for p in sweep_dir.iterdir())
        ):
            raise ConfigError(
                "--out", f"{sweep_dir} exists and holds no sweep ({INDEX}); give a new --out"
            )
        index = cls(sweep_dir, sweep, runs)
        index.reconcile()
        if create:
            sweep_dir.mkdir(parents=True, exist_ok=True)
            if sweep.path.resolve() != (sweep_dir / SWEEP_FILE).resolve():
                shutil.copyfile(sweep.path, sweep_dir / SWEEP_FILE)
            index.write()
        return index

    def run_dir(self, name: str) -> Path:
        return self.dir / name

    def reconcile(self) -> None:
        """Runs whose directory holds their summary are done; the others not done are pending."""
        for name, r in self.runs.items():
            summary = finished_summary(self.run_dir(name), r.spec.episodes)
            if summary is not None:
                if r.state != "done":
                    r.state, r.reason = "done", None
                    r.finished = r.finished or now_text()
                r.episodes_done = r.spec.episodes
                r.wall_s = summary.get("wall_s")
            elif r.state in ("running", "failed", "done"):
                # Interrupted, failed (tried again: its reason was reported) or its summary gone.
                r.state, r.reason = "pending", None

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(STATES, 0)
        for r in self.runs.values():
            out[r.state] += 1
        return out

    def episodes_done(self) -> int:
        return sum(
            r.spec.episodes if r.state == "done" else r.episodes_done for r in self.runs.values()
        )

    def progress_line(self) -> str:
        """``sweep NAME: 3 of 24 done, 2 running, 19 pending, 0 failed; ETA 1 h 20 min``."""
        c = self.counts()
        self.eta_s = self.eta.seconds(self.episodes_done())
        eta = "done" if c["done"] == len(self.runs) else duration_text(self.eta_s)
        return (
            f"sweep {self.sweep.name}: {c['done']} of {len(self.runs)} done, {c['running']} "
            f"running, {c['pending']} pending, {c['failed']} failed; ETA {eta}"
        )

    def write(self) -> None:
        """Write ``index.json`` atomically."""
        data = {
            "format": FORMAT_VERSION,
            "sweep": self.sweep.name,
            "description": self.sweep.description,
            "sweep_file": SWEEP_FILE,
            "updated": now_text(),
            "counts": self.counts(),
            "episodes": {"done": self.episodes_done(), "total": self.eta.total},
            "eta_s": None if self.eta_s is None else round(self.eta_s, 1),
            "runs": [r.to_data() for r in self.runs.values()],
        }
        write_json_atomic(self.dir / INDEX, data)

    def done_runs(self) -> list[dict[str, Any]]:
        """The summaries of the done runs, with their directory and variant (for the table)."""
        out = []
        for name, r in self.runs.items():
            summary = finished_summary(self.run_dir(name), r.spec.episodes)
            if r.state == "done" and summary is not None:
                out.append(
                    summary
                    | {"run_dir": str(self.run_dir(name)), "variant": r.spec.variant, "run": name}
                )
        return out


def _comparable(run: dict[str, Any]) -> str:
    """What makes a run the same run: its mission, arm, seed, episodes and overrides."""
    keys = ("mission_file", "arm", "seed", "episodes", "overrides")
    return json.dumps({k: run.get(k) for k in keys}, sort_keys=True)
