"""Benchmark: a training checkpoint's cost with the replay's rows kept apart
(:class:`flightlab.train_checkpoint.ReplayFiles`, what training writes) against the same
checkpoint with the rows inside ``checkpoint.pt`` (format 1), measured in this run.

The replay is full (the obstacles mission's 200,000 transitions, random rows), and before each
checkpoint a batch's worth of rows is added (``--rows``, 4,400 by default: 20 episodes of about
220 steps). The two are alternated, one checkpoint each per round; medians are reported.

Run: ``python bench/bench_checkpoint.py``
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from flightlab import train_checkpoint
from flightlab.learned_policy import torch_save_atomic
from flightlab.mission import load_mission
from flightlab.train import Trainer

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=4400, help="rows added per checkpoint (4400)")
    parser.add_argument("--rounds", type=int, default=15, help="alternated rounds (15)")
    args = parser.parse_args()
    if args.rows < 1 or args.rounds < 1:
        parser.error("--rows and --rounds: give 1 or more")
    mission = load_mission(ROOT / "missions/obstacles.yaml")
    with tempfile.TemporaryDirectory() as tmp:
        apart, inside = Path(tmp) / "apart", Path(tmp) / "inside"
        apart.mkdir()
        inside.mkdir()
        tr = Trainer(mission, "cbf+shield", 0, apart)
        rng = np.random.default_rng(0)

        def add(k: int) -> None:
            n, a = tr.n_obs, tr.n_act
            obs, act = rng.normal(size=(k, n)), rng.uniform(-1, 1, (k, a))
            tr.buffer.add(obs, act, act, rng.normal(size=k), obs, np.zeros(k))

        while len(tr.buffer) < tr.buffer.capacity:
            add(10_000)
        train_checkpoint.save(tr)  # both replay files written whole once
        train_checkpoint.save(tr)

        def with_rows_inside() -> None:  # the same checkpoint, the rows in it (format 1)
            d = train_checkpoint.checkpoint_dict(tr, tr.buffer.state_dict())
            torch_save_atomic(d | {"format_version": 1}, inside / "checkpoint.pt")

        times: dict[str, list[float]] = {"apart": [], "inside": []}
        for _ in range(args.rounds):
            add(args.rows)
            t = time.perf_counter()
            train_checkpoint.save(tr)
            times["apart"].append(time.perf_counter() - t)
            add(args.rows)
            t = time.perf_counter()
            with_rows_inside()
            times["inside"].append(time.perf_counter() - t)
        sizes = {p.name: p.stat().st_size for p in apart.iterdir()}
    a, b = (float(np.median(times[k])) for k in ("apart", "inside"))
    print(f"machine: {platform.machine()}, python {platform.python_version()}")
    print(
        f"[checkpoint] replay of {tr.buffer.capacity:,} transitions, {args.rows:,} rows added "
        f"before each: rows inside checkpoint.pt {b * 1e3:.1f} ms (1.00x), rows apart "
        f"{a * 1e3:.1f} ms ({b / a:.1f}x faster); medians of {args.rounds} alternated rounds; "
        f"files {', '.join(f'{k} {v / 1e6:.1f} MB' for k, v in sorted(sizes.items()))}"
    )


if __name__ == "__main__":
    main()
