"""Benchmark: environment steps per second while training, the safety chain batched over the
environments against the same chain applied one environment at a time, and against the ``rl``
arm (no filter), all measured in this run.

Each measurement flies ``--episodes`` exploring episodes of the collision mission in ``--envs``
environments with ``Trainer.fly_episodes`` (the actor with exploration noise, replay and
window filled as in training; gradient updates excluded):

* ``rl``: the bounds layer only;
* ``cbf+shield`` with the analytic look-ahead barrier and with the learned CBF (fitted on the
  demonstrations, as ``flightlab train`` does), each twice: batched (``SafetyChain.apply_batch``,
  one block QP per tick) and per environment (one chain per environment, ``apply`` in a Python
  loop: the rollout before the batched chain).

Rounds alternate between the variants and medians are reported (the machine's speed drifts).

Run: ``python bench/bench_batch.py [--envs 64] [--episodes 64] [--rounds 3]``
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from flightlab.mission import load_mission
from flightlab.train import Trainer
from safety.chain import arm_mission, build_chain, select_chain
from safety.layers import BatchChainResult, SafetyChain

ROOT = Path(__file__).resolve().parent.parent


class PerEnvironment:
    """The chain applied environment by environment (one chain each), as a batched chain."""

    def __init__(self, make: Callable[[], SafetyChain], n_envs: int) -> None:
        self.chains = [make() for _ in range(n_envs)]
        self.layers = self.chains[0].layers
        self.names = self.chains[0].names

    def reset(self) -> None:
        for c in self.chains:
            c.reset()

    def apply_batch(self, states: np.ndarray, actions: np.ndarray) -> BatchChainResult:
        out = np.empty_like(actions)
        reasons = [np.empty(len(states), object) for _ in self.names]
        for e in range(len(states)):
            res = self.chains[e].apply(states[e], actions[e])
            out[e] = res.action
            for k, s in enumerate(res.steps):
                reasons[k][e] = s.reason
        return BatchChainResult(out, self.names, tuple(reasons))


def steps_per_s(trainer: Trainer, chain: SafetyChain | PerEnvironment, episodes: int) -> float:
    trainer.total_steps = max(trainer.total_steps, trainer.cfg.learning_starts)  # the actor flies
    s0, t0 = trainer.total_steps, time.perf_counter()
    trainer.fly_episodes(episodes, chain, explore=True)
    return (trainer.total_steps - s0) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    load0 = os.getloadavg()[0]
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, torch {torch.__version__}, 1 thread; "
        f"load average {load0:.2f} at start"
    )
    m = load_mission(ROOT / "missions/collision.yaml")
    m = m.replace(training=dataclasses.replace(m.training, n_envs=args.envs))
    with tempfile.TemporaryDirectory() as tmp:
        t = Trainer(m, "cbf+shield", 0, Path(tmp))
        t.out_dir.mkdir(parents=True, exist_ok=True)
        t._demonstrations()
        learned = arm_mission(t.base, "cbf+shield", t.cbf_path)
        analytic = select_chain(t.base, "cbf+shield")
        rl = select_chain(t.base, "none")
        variants = {
            "rl": build_chain(rl),
            "cbf+shield analytic, batched": build_chain(analytic),
            "cbf+shield analytic, per env": PerEnvironment(
                lambda: build_chain(analytic), args.envs
            ),
            "cbf+shield learned, batched": build_chain(learned),
            "cbf+shield learned, per env": PerEnvironment(lambda: build_chain(learned), args.envs),
        }
        rates: dict[str, list[float]] = {k: [] for k in variants}
        for _ in range(args.rounds):
            for name, chain in variants.items():
                rates[name].append(steps_per_s(t, chain, args.episodes))
    med = {k: float(np.median(v)) for k, v in rates.items()}
    rl_rate = med["rl"]
    print(
        f"collision, {args.envs} envs, {args.episodes} exploring episodes per measurement, "
        f"{args.rounds} alternated rounds (updates excluded); rates: medians over the rounds; "
        "ratios: medians of each round's own ratio (the machine's speed drifts between rounds):"
    )
    print(f"  rl                              {rl_rate:9,.0f} env-steps/s")
    for barrier in ("analytic", "learned"):
        b, p = rates[f"cbf+shield {barrier}, batched"], rates[f"cbf+shield {barrier}, per env"]
        speedup = float(np.median(np.divide(b, p)))
        of_rl = float(np.median(np.divide(b, rates["rl"])))
        print(
            f"  cbf+shield {barrier:8s} per env    {float(np.median(p)):9,.0f} env-steps/s\n"
            f"  cbf+shield {barrier:8s} batched    {float(np.median(b)):9,.0f} env-steps/s  "
            f"({speedup:.1f}x per env, {of_rl:.2f} of rl; rounds: "
            + ", ".join(f"{x / y:.1f}x/{x / r:.2f}" for x, y, r in zip(b, p, rates["rl"]))
            + ")"
        )
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
