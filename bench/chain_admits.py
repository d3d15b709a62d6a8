"""How much of the task the learned chain lets through, against the number of demonstrations.

For each mission, demonstration count and seed: record that many expert demonstrations as
``flightlab train`` does (the seed's draw, ``training.demo_*``), fit the first learned CBF from
them, and fly go-to-goal (``Trainer.goto_through_chain``) through the ``cbf+shield`` chain from
the mission's own starts and from the evaluation's perturbed starts. A learned CBF's safe set is
where its demonstrations went; where it misses the relative positions a mission passes through,
no policy can reach the goals through it.

Run: ``python bench/chain_admits.py [--missions collision connectivity] [--demos 10 40]
[--seeds 0 1 2]``
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from flightlab import cbf
from flightlab.demos import record_demos
from flightlab.mission import Episodes, load_mission
from flightlab.train import Trainer
from safety.chain import arm_mission, build_chain

ROOT = Path(__file__).resolve().parent.parent


def admitted(name: str, n_demos: int, seed: int, tmp: Path) -> tuple[float, float, float]:
    """Go-to-goal's success from the mission's starts and from the perturbed ones; fit seconds."""
    base = load_mission(ROOT / "missions" / f"{name}.yaml").replace(seed=seed)
    t = base.training
    m = base.replace(episodes=Episodes(n_demos, base.episodes.max_steps))
    run = tmp / f"{name}-{n_demos}-{seed}"
    t0 = time.perf_counter()
    demos, _ = record_demos(
        m,
        run / "demos",
        start_noise_m=t.demo_start_noise_m,
        start_heading_rad=t.demo_start_heading_rad,
        speed_spread=t.demo_speed_spread,
        seed=seed,
    )
    cbf.save(cbf.fit_from_demos(base, demos), run / "cbf.pt")
    fit_s = time.perf_counter() - t0
    rates = []
    for noise_m, heading in ((0.0, 0.0), (t.eval_start_noise_m, t.eval_start_heading_rad)):
        mission = base.replace(
            training=dataclasses.replace(
                t, eval_start_noise_m=noise_m, eval_start_heading_rad=heading
            )
        )
        trainer = Trainer(mission, "cbf+shield", seed, run / "t")
        chain = build_chain(arm_mission(mission, "cbf+shield", run / "cbf.pt"))
        rates.append(trainer.goto_through_chain(chain))
    return rates[0], rates[1], fit_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--missions", nargs="+", default=["collision", "connectivity"])
    ap.add_argument("--demos", type=int, nargs="+", default=[10, 40])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, torch {torch.__version__}; load average "
        f"{os.getloadavg()[0]:.2f} at start"
    )
    print(
        "| mission | demonstrations | seed | from the mission's starts | from perturbed starts | demonstrations + fit |"
    )
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.missions:
            for n in args.demos:
                for seed in args.seeds:
                    nominal, perturbed, fit_s = admitted(name, n, seed, Path(tmp))
                    print(
                        f"| {name} | {n} | {seed} | {nominal:.0%} | {perturbed:.0%} | "
                        f"{fit_s:.0f} s |",
                        flush=True,
                    )
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
