"""Benchmark: where a training run's process time goes, phase by phase, beside training's own
clock (``summary.json``'s ``wall_s``).

Runs ``flightlab ARGS...`` in this process with a timer around each phase of
:class:`flightlab.train.Trainer` (the demonstrations and first fit, the batches' episodes and
updates, the evaluations, the refits, the checkpoints, the telemetry, the go-to-goal checks) and
prints, at exit, the process's time from start to exit, training's clock, and each phase's
seconds and calls. Phases nest (the updates run inside the episodes they follow; the
checkpoint inside the commit of a batch), so the rows do not add up.

Run: ``python bench/train_phases.py train missions/obstacles.yaml --arm cbf+shield --seed 0
--episodes 2000 --out DIR``
"""

from __future__ import annotations

import atexit
import collections
import sys
import time
from collections.abc import Callable
from typing import Any

T0 = time.perf_counter()

from flightlab import cli, train, train_checkpoint  # noqa: E402 - timed from the start

PHASES = {
    "_demonstrations": "demonstrations and first fit",
    "fly_episodes": "episodes (with their updates)",
    "_updates": "updates",
    "_evaluate": "evaluations",
    "_refit": "refits",
    "_commit_batch": "commits (episodes and checkpoint)",
    "_check_chain": "go-to-goal checks",
    "_chain": "chain builds",
    "finish": "finish (final evaluations)",
}

seconds: dict[str, float] = collections.defaultdict(float)
calls: collections.Counter[str] = collections.Counter()
summary: dict[str, Any] = {}


def timed(f: Callable, label: str) -> Callable:
    def run(*args: Any, **kwargs: Any) -> Any:
        t = time.perf_counter()
        try:
            return f(*args, **kwargs)
        finally:
            seconds[label] += time.perf_counter() - t
            calls[label] += 1

    return run


def report() -> None:
    total = time.perf_counter() - T0
    wall = summary.get("wall_s")
    clock = f"{wall:.1f} s" if wall is not None else "none (no summary.json written)"
    print(f"[phases] process {total:.1f} s; training's clock (wall_s) {clock}", file=sys.stderr)
    for label in seconds:
        print(f"  {label:36s} {seconds[label]:8.1f} s  {calls[label]:6d} calls", file=sys.stderr)


def main() -> None:
    for name, label in PHASES.items():
        setattr(train.Trainer, name, timed(getattr(train.Trainer, name), label))
    train_checkpoint.save = timed(train_checkpoint.save, "checkpoints")
    run = train.Trainer.run

    def run_timed(self: train.Trainer, *args: Any, **kwargs: Any) -> train.TrainResult:
        seconds["start-up (imports, set-up)"] = time.perf_counter() - T0
        self.telemetry.episodes = timed(self.telemetry.episodes, "telemetry: episodes")
        self.telemetry.barrier = timed(self.telemetry.barrier, "telemetry: barrier")
        result = run(self, *args, **kwargs)
        summary.update(result.summary)
        return result

    train.Trainer.run = run_timed
    atexit.register(report)
    raise SystemExit(cli.main(sys.argv[1:]))


if __name__ == "__main__":
    main()
