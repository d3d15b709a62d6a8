"""Benchmark: the candidates for the batched CBF-QP, on the same captured ticks, in one run.

One batch of exploring collision episodes is flown through the analytic ``cbf+shield`` chain
(64 environments, the actor of a fresh learner with exploration noise) and the CBF layer's
inputs are captured at every tick. Each candidate then filters the same ticks:

* ``per env``: the single-environment filter called for every environment (OSQP per call);
* ``one block problem``: every environment needing a solve in one OSQP problem, OSQP's own cap;
* ``capped blocks``: the same stopped at ``BLOCK_MAX_ITER`` and kept block by block;
* ``blocks of 16``: the same, at most 16 environments a problem (the shipped OSQP stage);
* ``projection first``: the exact active-set projection, OSQP's blocks for what it leaves (the
  shipped filter).

Rounds alternate between the candidates; the medians of the time per tick are printed, with how
many environments each stage settled.

Run: ``python bench/bench_batch_qp.py [--rounds 3]``
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import safety.cbf_batch as cbf_batch
from flightlab.mission import load_mission
from flightlab.train import Trainer
from safety.chain import build_chain, select_chain

ROOT = Path(__file__).resolve().parent.parent


def capture(n_envs: int) -> tuple[object, list[tuple[np.ndarray, np.ndarray]]]:
    """The analytic cbf+shield mission and the CBF layer's inputs at every tick of one batch."""
    m = load_mission(ROOT / "missions/collision.yaml")
    m = m.replace(training=dataclasses.replace(m.training, n_envs=n_envs))
    ticks = []
    with tempfile.TemporaryDirectory() as tmp:
        t = Trainer(m, "rl", 0, Path(tmp) / "t")
        mission = select_chain(t.base, "cbf+shield")
        chain = build_chain(mission)
        layer = chain.layers[0]
        original = layer.filter_batch

        def spy(states: np.ndarray, actions: np.ndarray):  # noqa: ANN202
            ticks.append((states.copy(), actions.copy()))
            return original(states, actions)

        layer.filter_batch = spy
        t.total_steps = t.cfg.learning_starts
        t.fly_episodes(n_envs, chain, explore=True)
    return mission, ticks


def candidates(mission: object) -> dict:
    """Name -> (set-up, filter one tick, counters) of each candidate."""

    def fresh():  # noqa: ANN202
        return build_chain(mission).layers[0]

    def per_env(layer, s, a):  # noqa: ANN001, ANN202
        return [layer.filter(s[e], a[e]) for e in range(len(s))]

    def batched(envs_per_problem: int, max_iter: int, projection: bool):  # noqa: ANN202
        def run(layer, s, a):  # noqa: ANN001, ANN202
            saved = (cbf_batch.BLOCK_ENVS, cbf_batch.BLOCK_MAX_ITER, cbf_batch.PROJECTION_ITERS)
            cbf_batch.BLOCK_ENVS, cbf_batch.BLOCK_MAX_ITER = envs_per_problem, max_iter
            cbf_batch.PROJECTION_ITERS = cbf_batch.PROJECTION_ITERS if projection else 0
            try:
                return layer.filter_batch(s, a)
            finally:
                cbf_batch.BLOCK_ENVS, cbf_batch.BLOCK_MAX_ITER, cbf_batch.PROJECTION_ITERS = saved

        return run

    return {
        "per env": (fresh, per_env),
        "one block problem": (fresh, batched(1 << 20, 4000, False)),
        "capped blocks": (fresh, batched(1 << 20, cbf_batch.BLOCK_MAX_ITER, False)),
        "blocks of 16": (fresh, batched(16, cbf_batch.BLOCK_MAX_ITER, False)),
        "projection first": (fresh, batched(16, cbf_batch.BLOCK_MAX_ITER, True)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--envs", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; load average {os.getloadavg()[0]:.2f} at start"
    )
    mission, ticks = capture(args.envs)
    cands = candidates(mission)
    times: dict[str, list[float]] = {k: [] for k in cands}
    counts: dict[str, str] = {}
    for _ in range(args.rounds):
        for name, (setup, run) in cands.items():
            layer = setup()
            for s, a in ticks[:3]:  # set-ups and first warm starts out of the timing
                run(layer, s, a)
            t0 = time.perf_counter()
            for s, a in ticks:
                run(layer, s, a)
            times[name].append((time.perf_counter() - t0) / len(ticks))
            batch = getattr(layer, "_batch", None)
            if batch is not None:
                counts[name] = (
                    f"projection {batch.projected}, OSQP blocks {batch.solved} "
                    f"({batch.block_solves} problems, {batch.iterations / max(batch.block_solves, 1):.0f} "
                    f"iterations each), single filter {batch.handed_over}"
                )
    base = float(np.median(times["per env"]))
    print(f"{len(ticks)} captured ticks of {args.envs} collision environments, analytic cbf:")
    for name, ts in times.items():
        t = float(np.median(ts))
        print(
            f"  {name:18s} {t * 1e3:7.3f} ms a tick ({base / t:5.1f}x per env)  {counts.get(name, '')}"
        )
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
