"""Benchmark: the compiled TD3 update called directly against the same graphs through dynamo,
and through inductor's C++ wrapper against its Python wrapper.

``td3.compile`` compiles one graph per kind of update through ``torch.compile``; once a kind is
compiled, :class:`flightlab.td3.TD3` calls its graph directly, skipping dynamo's frame
evaluation, guards and wrappers on every later update (``TD3.direct_calls``). Both paths run the
same graphs, so they give the same numbers bit for bit, and one learner can alternate between
them:

- by default, in one process, rounds of updates on a filled buffer alternated between the two
  paths (the missions' network size and ``--hidden``), medians reported;
- with ``--train MISSION``, inside a real training run (``flightlab train``'s trainer, the arm
  ``--arm``), the learner switched between the paths every ``--every`` updates: the updates'
  own time, with the safety chain, the simulation and the evaluations between them;
- with ``--wrapper``, two learners, one compiled with the C++ wrapper that training uses
  (``flightlab.td3.fast.CPP_WRAPPER``) and one with inductor's Python wrapper, both called
  directly, in alternated rounds (medians). They run the same kernels in the same order
  (tests/test_td3.py checks the buffers bit for bit).

Run: ``python bench/bench_dispatch.py``,
``python bench/bench_dispatch.py --train missions/obstacles.yaml --episodes 300 --out DIR`` or
``python bench/bench_dispatch.py --wrapper``.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time
from pathlib import Path

import numpy as np
import torch
from bench_td3 import ROOT, ours

from flightlab.mission import load_mission
from flightlab.observation import obs_dim

ROUNDS = 9


def in_process(mission: Path, hidden: tuple[int, ...]) -> None:
    """Alternated rounds of updates of one compiled learner, directly and through dynamo."""
    m = load_mission(mission)
    n_obs, n_act = obs_dim(m), 2 * m.n_agents
    cfg = dataclasses.replace(m.td3, hidden=hidden, compile=True)
    round_, warm_s = ours(n_obs, n_act, cfg)
    agent = round_.agent
    rates: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(ROUNDS):
        for direct in (False, True):
            agent.direct_calls = direct
            rates[direct].append(round_())
    dynamo, direct = (float(np.median(rates[k])) for k in (False, True))
    print(
        f"[dispatch] hidden {hidden}, batch {cfg.batch_size}: through dynamo {dynamo:,.0f} "
        f"updates/s (1.00x), direct {direct:,.0f} updates/s ({direct / dynamo:.2f}x); medians "
        f"of {ROUNDS} alternated rounds; compile and warm-up {warm_s:.1f} s"
    )


def wrappers(mission: Path, hidden: tuple[int, ...]) -> None:
    """Alternated rounds of a learner compiled with the C++ wrapper and one with the Python one."""
    from flightlab.td3 import fast

    m = load_mission(mission)
    n_obs, n_act = obs_dim(m), 2 * m.n_agents
    cfg = dataclasses.replace(m.td3, hidden=hidden, compile=True)
    rounds = {}
    for cpp in (False, True):
        fast.CPP_WRAPPER = cpp
        torch._dynamo.reset()  # each learner compiles its own graphs
        rounds[cpp], _ = ours(n_obs, n_act, cfg)
    fast.CPP_WRAPPER = True
    rates: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(ROUNDS):
        for cpp in (False, True):
            rates[cpp].append(rounds[cpp]())
    python, cpp = (float(np.median(rates[k])) for k in (False, True))
    print(
        f"[wrapper] hidden {hidden}, batch {cfg.batch_size}: Python wrapper {python:,.0f} "
        f"updates/s (1.00x), C++ wrapper {cpp:,.0f} updates/s ({cpp / python:.2f}x); medians of "
        f"{ROUNDS} alternated rounds, both called directly"
    )


def in_training(mission: Path, arm: str, seed: int, episodes: int, out: Path, every: int) -> None:
    """A training run whose learner switches between the two paths every ``every`` updates."""
    from flightlab.train import Trainer

    trainer = Trainer(load_mission(mission), arm, seed, out)
    agent = trainer.agent
    update = agent.update
    spent = {True: [0.0, 0], False: [0.0, 0]}
    count = [0]

    def timed(batch):
        agent.direct_calls = (count[0] // every) % 2 == 0
        count[0] += 1
        t = time.perf_counter()
        out = update(batch)
        cell = spent[agent.direct_calls]
        cell[0] += time.perf_counter() - t
        cell[1] += 1
        return out

    agent.update = timed
    t0 = time.perf_counter()
    trainer.run(episodes)
    wall = time.perf_counter() - t0
    dynamo, direct = (spent[k][0] / max(spent[k][1], 1) for k in (False, True))
    print(
        f"[dispatch] training {mission.stem} --arm {arm} --seed {seed}, {episodes} episodes "
        f"({wall:.0f} s): through dynamo {1e6 * dynamo:,.0f} us per update "
        f"({spent[False][1]:,} updates), direct {1e6 * direct:,.0f} us per update "
        f"({spent[True][1]:,}), {dynamo / direct:.2f}x; alternated every {every:,} updates"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mission", type=Path, default=ROOT / "missions/obstacles.yaml")
    parser.add_argument("--hidden", default="64,64", help="in-process rounds' widths (64,64)")
    parser.add_argument("--train", type=Path, help="a mission to train on instead")
    parser.add_argument(
        "--wrapper", action="store_true", help="C++ against Python wrapper, in process"
    )
    parser.add_argument("--arm", default="cbf+shield")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--every", type=int, default=1000)
    parser.add_argument("--out", type=Path, help="the training run's directory (with --train)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        f"machine: {platform.machine()}, python {platform.python_version()}, "
        f"torch {torch.__version__}, 1 thread"
    )
    if args.train is None:
        hidden = tuple(int(w) for w in args.hidden.split(","))
        (wrappers if args.wrapper else in_process)(args.mission, hidden)
        return
    if args.out is None:
        parser.error("--train needs --out DIR (a new directory for the training run)")
    if args.out.exists():
        parser.error(f"--out {args.out}: exists; give a new directory")
    in_training(args.train, args.arm, args.seed, args.episodes, args.out, args.every)


if __name__ == "__main__":
    main()
