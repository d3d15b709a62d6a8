"""The safety chain against attacking policies: violations with and without it.

Run: ``python bench/campaign_chain.py``. Every shipped mission, the random and hazard-seeking
policies, 5 seeds, one episode each; violation ticks per constraint type (summed over seeds).
The same flights are asserted in ``tests/test_safety_campaign.py``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from drivers.sim import SimPlant
from flightlab.clock import ManualClock
from flightlab.mission import Episodes, load_mission
from flightlab.policies import make_policy
from flightlab.runner import run_flight
from safety.chain import select_chain

ROOT = Path(__file__).resolve().parent.parent


def fly(mission, policy, run_dir):
    clock = ManualClock()
    plant = SimPlant.from_mission(mission, clock=clock)
    return run_flight(mission, plant, make_policy(mission, policy), run_dir, clock=clock).summary


def main() -> None:
    print(
        "| mission | policy | chain | collision | connectivity | obstacle | boundary | success | interventions |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        k = 0
        for path in sorted((ROOT / "missions").glob("*.yaml")):
            base = load_mission(path)
            base = base.replace(episodes=Episodes(1, base.episodes.max_steps))
            for policy in ("random", "hazard", "expert"):
                for variant in ("none", "cbf+shield"):
                    total = dict.fromkeys(("collision", "connectivity", "obstacle", "boundary"), 0)
                    inter: dict[str, int] = {}
                    success = 0.0
                    seeds = range(5) if policy != "expert" else range(1)
                    for seed in seeds:
                        k += 1
                        m = select_chain(base.replace(seed=seed), variant)
                        s = fly(m, policy, Path(tmp) / f"r{k}")
                        for key, v in s["violations"].items():
                            total[key] += v
                        for key, v in s["intervention_reasons"].items():
                            inter[key] = inter.get(key, 0) + v
                        success += s["success_rate"] / len(seeds)
                    cells = " | ".join(str(total[c]) for c in total)
                    itxt = ", ".join(f"{a} {b}" for a, b in sorted(inter.items())) or "-"
                    print(
                        f"| {base.name} | {policy} | {variant} | {cells} | {success:.0%} | {itxt} |"
                    )


if __name__ == "__main__":
    main()
