"""Running a sweep on Ray: every run one Ray task, an ordinary training run with its checkpoints.

Ray core tasks, not Ray Tune: a run is a ``flightlab train`` run that checkpoints every batch
and resumes itself (``Trainer.run(resume=True)``), and a sweep is a fixed list of runs, so what
Tune adds (trial directories and checkpoints of its own, search algorithms, schedulers that stop
trials early, its own experiment state to restore) would duplicate or fight the run directory's.
A task asks for one CPU (``num_cpus=1``), runs one thread (``torch.set_num_threads(1)`` and
``OMP/MKL/OPENBLAS_NUM_THREADS=1``, set for the job's workers before they start), and gets a
fresh worker process (``max_calls=1``: the replay buffer's memory goes back to the machine
when the run ends). Ray retries a task whose worker process died (killed, out of memory, its node
lost) twice, and each retry resumes from the run's checkpoint; an exception in a run fails that
run alone, with its reason, and the other runs go on.

By default the sweep starts a Ray instance of its own on this machine, sized to its cores
(``address="local"``: never a cluster that happens to be running); ``address`` joins an existing
cluster (``"auto"`` or ``HOST:PORT``). Every node then needs flightlab installed, and the sweep's
directory and the mission files at the same paths (a shared file system), since a run resumes
on whichever node Ray gives it.

Example::

    index = run_sweep(load_sweep(Path("sweeps/paper-1000.yaml")), Path("runs/sweeps/paper-1000"))
    index.counts()["done"]
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from flightlab.config import short_text
from flightlab.errors import ConfigError, DataError
from flightlab.records import write_json_atomic
from flightlab.sweep import RunSpec, Sweep
from flightlab.sweep_index import (
    HEARTBEAT,
    SweepIndex,
    driver_lock,
    finished_summary,
    held_lock,
    now_text,
    read_heartbeat,
)

#: The environment of every task's worker: one thread per run (two runs on two cores would
#: otherwise each start a thread per core, and both slow down).
THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
#: Ray's tries of a task whose worker died, beyond the first.
TASK_RETRIES = 2
#: How long a task waits for another process to let go of its run directory, s.
LOCK_WAIT_S = 60.0
INSTALL_HINT = "pip install 'flightlab[sweep]' (in a clone: pip install -e '.[sweep]')"


def import_ray() -> Any:
    """The ``ray`` module, or a :class:`ConfigError` that says how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError("sweep", f"needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


def machine_cpus() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


# -- the task ------------------------------------------------------------------------------------
@contextlib.contextmanager
def _run_lock(run_dir: Path, wait_s: float = LOCK_WAIT_S) -> Iterator[None]:
    """Hold ``run_dir/.sweep.lock`` (``flock``) while a run trains: a task of an earlier session
    still alive (its driver killed, its worker not yet stopped) and a new one never write one
    run directory at once."""

    def busy(text: str) -> DataError:
        holder = short_text(text, 80) or "another process"
        return DataError(
            f"{run_dir}: in use by {holder} for more than {wait_s:.0f} s; stop it, "
            "then start the sweep again"
        )

    with held_lock(run_dir / ".sweep.lock", busy, wait_s):
        yield


def _node_id() -> str | None:
    """The Ray node this process runs on (None outside Ray)."""
    try:
        import ray

        return ray.get_runtime_context().get_node_id() if ray.is_initialized() else None
    except Exception:  # noqa: BLE001 - only a label for the index
        return None


def train_run(run: RunSpec, sweep_dir: str, session: str) -> dict[str, Any]:
    """Train one run of the sweep in ``sweep_dir/run.name`` (the body of its Ray task).

    Resumes the run from its checkpoint if it has one; returns at once if it already finished.
    An exception in the run comes back as ``{"error": reason}`` (the traceback goes to the run's
    ``train.log``), so a failure is reported the same way whatever the exception's type.
    """
    for key, value in THREAD_ENV.items():
        os.environ[key] = value
    import torch

    torch.set_num_threads(1)
    run_dir = Path(sweep_dir) / run.name
    run_dir.mkdir(parents=True, exist_ok=True)
    where = {"node_id": _node_id(), "host": socket.gethostname(), "pid": os.getpid()}
    with _run_lock(run_dir), open(run_dir / "train.log", "a", encoding="utf-8") as log:
        summary = finished_summary(run_dir, run.episodes)
        if summary is not None:
            return {"summary": summary, "skipped": True, **where}
        attempt = int((read_heartbeat(run_dir) or {}).get("attempt") or 0) + 1
        beat = {
            "session": session,
            "attempt": attempt,
            **where,
            "started": now_text(),
            "episodes_done": 0,
        }
        write_json_atomic(run_dir / HEARTBEAT, beat)
        try:
            from flightlab.train import Trainer
            from safety.chain import check_starts

            mission = run.load_mission(check_starts)
            trainer: Trainer | None = None

            def progress(line: str) -> None:
                log.write(line + "\n")
                log.flush()
                if trainer is not None:
                    beat.update(
                        episodes_done=len(trainer.episodes),
                        resumed_from=trainer.resumed_from,
                        updated=now_text(),
                    )
                    write_json_atomic(run_dir / HEARTBEAT, beat)

            trainer = Trainer(mission, run.arm, run.seed, run_dir, progress=progress)
            result = trainer.run(run.episodes, resume=True)
        except Exception as err:  # noqa: BLE001 - recorded as the run's failure, with its reason
            log.write(traceback.format_exc())
            return {"error": f"{type(err).__name__}: {short_text(str(err), 300)}", **where}
        return {"summary": result.summary, "resumed_from": trainer.resumed_from, **where}


# -- the driver ----------------------------------------------------------------------------------
def connect(
    ray: Any, address: str | None, num_cpus: int | None, temp_dir: str | None
) -> dict[str, Any]:
    """Start a local Ray instance (``address`` None) or join a cluster; returns what it is."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network reports
    common = {
        "runtime_env": {"env_vars": dict(THREAD_ENV)},
        "include_dashboard": False,
        "log_to_driver": False,
        "logging_level": logging.WARNING,
    }
    # ray.init replaces the SIGTERM handler with one that exits at once; the CLI's (SIGTERM as
    # Ctrl-C: the index written, Ray stopped) comes back after it.
    previous = signal.getsignal(signal.SIGTERM)
    try:
        if address is None:
            ray.init(
                address="local",
                num_cpus=num_cpus or machine_cpus(),
                _temp_dir=temp_dir,
                **common,
            )
        else:
            ray.init(address=address, **common)
    except (ConnectionError, ValueError, RuntimeError) as err:
        flag = "--address" if address else "--ray-temp-dir"
        raise ConfigError(
            flag, f"cannot start or reach Ray ({short_text(str(err), 200)})"
        ) from None
    finally:
        if previous is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous)
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    cpus = int(ray.cluster_resources().get("CPU", 0))
    return {"nodes": len(nodes), "cpus": cpus}


def _reason(ray: Any, err: BaseException) -> str:
    """One line for a task that Ray could not finish (its worker or node died)."""
    cause = getattr(err, "cause", None)
    if isinstance(err, ray.exceptions.RayTaskError) and cause is not None:
        err = cause
    first = str(err).strip().splitlines()[0] if str(err).strip() else ""
    return f"{type(err).__name__}: {short_text(first, 300)}"


def run_sweep(
    sweep: Sweep,
    sweep_dir: Path,
    address: str | None = None,
    num_cpus: int | None = None,
    temp_dir: str | None = None,
    say: Callable[[str], None] = lambda line: print(line, file=sys.stderr),
    poll_s: float = 2.0,
    status_every_s: float = 60.0,
) -> SweepIndex:
    """Run every run of ``sweep`` that is not done, as Ray tasks; returns the index.

    Blocks until every run is done or failed. ``say`` gets the progress: a line per run that
    starts, finishes or fails, and the counts with an ETA on every change and every
    ``status_every_s`` seconds. A KeyboardInterrupt (Ctrl-C, SIGTERM in the CLI) stops the
    driver: the index records the runs it interrupted as pending, and each loses at most its
    batch in flight.
    """
    if sweep_dir.exists() and not sweep_dir.is_dir():
        raise ConfigError("--out", f"{sweep_dir} is a file; give a directory")
    with driver_lock(sweep_dir):
        return _run(sweep, sweep_dir, address, num_cpus, temp_dir, say, poll_s, status_every_s)


def _run(
    sweep: Sweep,
    sweep_dir: Path,
    address: str | None,
    num_cpus: int | None,
    temp_dir: str | None,
    say: Callable[[str], None],
    poll_s: float,
    status_every_s: float,
) -> SweepIndex:
    index = SweepIndex.open(sweep_dir, sweep)
    todo = [r for r in index.runs.values() if r.state != "done"]
    if not todo:
        say(index.progress_line())
        return index
    ray = import_ray()
    where = connect(ray, address, num_cpus, temp_dir)
    session = secrets.token_hex(6)
    say(
        f"sweep {sweep.name}: {len(todo)} of {len(index.runs)} runs to train on {where['nodes']} "
        f"Ray node(s), {where['cpus']} CPU(s); directory {sweep_dir}"
    )
    task = ray.remote(num_cpus=1, max_calls=1, max_retries=TASK_RETRIES)(train_run)
    refs = {task.remote(r.spec, str(sweep_dir), session): r for r in todo}
    try:
        _drive(ray, index, refs, session, say, poll_s, status_every_s)
    except KeyboardInterrupt:
        # A run that started since the last poll has a heartbeat the index has not read yet.
        _read_heartbeats(index, refs, session, lambda line: None)
        for r in refs.values():
            if r.state == "running":
                r.state = "pending"
        index.write()
        raise
    finally:
        ray.shutdown()
    return index


def _drive(
    ray: Any,
    index: SweepIndex,
    refs: dict[Any, Any],
    session: str,
    say: Callable[[str], None],
    poll_s: float,
    status_every_s: float,
) -> None:
    last_status = time.monotonic()
    last_write = 0.0
    while refs:
        ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=poll_s)
        changed = False
        for ref in ready:
            r = refs.pop(ref)
            try:
                out = ray.get(ref)
            except ray.exceptions.RayError as err:
                out = {"error": _reason(ray, err)}
            beat = read_heartbeat(index.run_dir(r.spec.name)) or {}
            if beat.get("session") == session:  # (it may have ended between two looks)
                r.attempts, r.started = int(beat.get("attempt") or 1), beat.get("started")
            r.finished = now_text()
            r.node_id = out.get("node_id") or r.node_id
            r.host = out.get("host") or r.host
            if "error" in out:
                r.state, r.reason = "failed", out["error"]
                say(
                    f"failed {r.spec.name}: {r.reason} (log: {index.run_dir(r.spec.name)}/train.log)"
                )
            else:
                s = out["summary"]
                r.state, r.reason = "done", None
                r.episodes_done, r.wall_s = s["episodes"], s.get("wall_s")
                r.resumed_from = out.get("resumed_from", r.resumed_from)
                say(
                    f"done {r.spec.name} on node {(r.node_id or '?')[:8]}: evaluation success "
                    f"{s['final_success_rate']:.0%}, {s.get('wall_s', 0):.0f} s of training"
                )
            changed = True
        changed = _read_heartbeats(index, refs, session, say) or changed
        now = time.monotonic()
        if changed or now - last_status >= status_every_s:
            say(index.progress_line())
            last_status = now
        if changed or now - last_write >= 10.0:
            index.write()
            last_write = now
    index.write()


def _read_heartbeats(
    index: SweepIndex, refs: dict[Any, Any], session: str, say: Callable[[str], None]
) -> bool:
    """Take the runs in flight's heartbeats of this ``session`` into the index; whether a run
    started (or started again) since the last look."""
    changed = False
    for r in refs.values():
        beat = read_heartbeat(index.run_dir(r.spec.name))
        if beat is None or beat.get("session") != session:
            continue
        if r.state != "running" or beat.get("started") != r.started:
            r.state, r.started = "running", beat.get("started")
            r.node_id, r.host = beat.get("node_id"), beat.get("host")
            r.attempts = int(beat.get("attempt") or 1)
            say(f"running {r.spec.name} on node {(r.node_id or '?')[:8]} ({r.host})")
            changed = True
        r.episodes_done = int(beat.get("episodes_done") or 0)
        r.resumed_from = beat.get("resumed_from", r.resumed_from)
    return changed
