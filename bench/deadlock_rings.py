"""Rings of agents flying to their antipodes: deadlocks with the CBF's circulation off and on.

Run: ``python bench/deadlock_rings.py``. N agents evenly on a 1.6 m circle (the missions of
``tests/test_deadlock.py``, built by ``tests/conftest.ring_data``), the expert policy, one
deterministic episode of at most 400 steps per arm; ``cbf`` and ``cbf+shield`` with
``circulation_gain`` 0 (off) and the default, and the shield alone (no CBF, so no circulation).
Prints the episode's outcome and steps (to every goal, or to the deadlock's detection), the
violation ticks and the minimum separation.

``python bench/deadlock_rings.py --gains``: the choice of the gain instead. Steps to every goal
through ``cbf+shield`` for 8, 12, 16 and 20 agents and each gain, deterministic and then three
seeds with sensing noise and lag; and go-to-goal agents (no circulation of their own) on swap4.

``python bench/deadlock_rings.py --detector``: what the loop's detector flags on the shipped
missions: every mission, ``random`` and ``hazard`` (5 seeds) and ``expert`` and ``goto`` (1),
through each chain variant, one episode each; the flights that ended in a deadlock.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.sim import SimPlant  # noqa: E402
from flightlab.clock import ManualClock  # noqa: E402
from flightlab.mission import mission_from_data  # noqa: E402
from flightlab.policies import make_policy  # noqa: E402
from flightlab.runner import run_flight  # noqa: E402
from flightlab.settings.safety import CbfLayer  # noqa: E402
from safety.chain import select_chain  # noqa: E402
from tests.conftest import mission_data, ring_data  # noqa: E402

GAINS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5)
NOISE = {"pos_noise_m": 0.01, "heading_noise_rad": 0.02, "lag_tau_s": 0.05}


def fly(data, chain, gain, policy, run, seed=0, sim=None):
    """One episode; returns ``(outcome, steps, summary)``."""
    data = dict(data, seed=seed)
    if sim:
        data["sim"] = {**data.get("sim", {}), **sim}
    m = select_chain(mission_from_data(data), chain)
    if gain is not None:
        layers = tuple(
            dataclasses.replace(s, circulation_gain=gain) if isinstance(s, CbfLayer) else s
            for s in m.safety.chain
        )
        m = m.replace(safety=dataclasses.replace(m.safety, chain=layers))
    clock = ManualClock()
    plant = SimPlant.from_mission(m, clock=clock)
    s = run_flight(m, plant, make_policy(m, policy), run, clock=clock).summary
    ep = s["episode_results"][0]
    return ep["outcome"], ep["steps"], s


def cell(outcome, steps):
    return {"goal": str(steps), "deadlock": f"d{steps}"}.get(outcome, "t")


def gains_table(tmp) -> None:
    print("steps to every goal (d: deadlock detected, t: truncated at 400 steps); deterministic;")
    print(f"then seeds 0-2 with sim {NOISE}")
    print()
    sizes = (8, 12, 16, 20)
    print("| gain | " + " | ".join(f"{n} agents" for n in sizes) + " |")
    print("|---" * (len(sizes) + 1) + "|")
    k = 0
    for gain in GAINS:
        cells = []
        for n in sizes:
            runs = []
            for seed, sim in [(0, None), (0, NOISE), (1, NOISE), (2, NOISE)]:
                k += 1
                out, steps, _ = fly(
                    ring_data(n), "cbf+shield", gain, "expert", tmp / f"g{k}", seed, sim
                )
                runs.append(cell(out, steps))
            cells.append(f"{runs[0]}; {' '.join(runs[1:])}")
        print(f"| {gain:g} | " + " | ".join(cells) + " |")
    print()
    print("| swap4, `goto` through cbf+shield | " + " | ".join(f"{g:g}" for g in GAINS) + " |")
    print("|---" * (len(GAINS) + 1) + "|")
    row = []
    for gain in GAINS:
        k += 1
        data = dict(mission_data("swap4"), episodes={"count": 1, "max_steps": 400})
        out, steps, _ = fly(data, "cbf+shield", gain, "goto", tmp / f"g{k}")
        row.append(f"{out} {steps}")
    print("| outcome, steps | " + " | ".join(row) + " |")


def detector_table(tmp) -> None:
    variants = ("none", "cbf", "shield", "cbf+shield")
    print("| mission | policy | " + " | ".join(variants) + " |")
    print("|---" * (len(variants) + 2) + "|")
    k = 0
    for path in sorted((ROOT / "missions").glob("*.yaml")):
        data = mission_data(path.stem)
        data["episodes"] = dict(data["episodes"], count=1)
        for policy in ("random", "hazard", "expert", "goto"):
            seeds = range(5) if policy in ("random", "hazard") else range(1)
            cells = []
            for chain in variants:
                flagged = 0
                for seed in seeds:
                    k += 1
                    *_, s = fly(data, chain, None, policy, tmp / f"d{k}", seed)
                    flagged += s["deadlocks"] > 0
                cells.append(f"{flagged}/{len(seeds)}")
            print(f"| {path.stem} | {policy} | " + " | ".join(cells) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gains", action="store_true", help="the table of circulation gains")
    parser.add_argument("--detector", action="store_true", help="what the detector flags")
    args = parser.parse_args()
    if args.gains or args.detector:
        with tempfile.TemporaryDirectory() as tmp:
            (gains_table if args.gains else detector_table)(Path(tmp))
        return
    default = CbfLayer().circulation_gain
    print(
        "| agents | chain | circulation_gain | outcome | steps | violation ticks | min separation |"
    )
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for n in (8, 16):
            for chain, gains in (("cbf+shield", (0.0, default)), ("cbf", (0.0, default))) + (
                ("shield", (None,)),
            ):
                for gain in gains:
                    data = ring_data(n)
                    if gain is not None:
                        data["safety"]["chain"][0]["circulation_gain"] = gain
                    m = select_chain(mission_from_data(data), chain)
                    clock = ManualClock()
                    plant = SimPlant.from_mission(m, clock=clock)
                    run = Path(tmp) / f"{n}-{chain}-{gain}"
                    s = run_flight(m, plant, make_policy(m, "expert"), run, clock=clock).summary
                    ep = s["episode_results"][0]
                    g = "-" if gain is None else f"{gain:g}"
                    print(
                        f"| {n} | {chain} | {g} | {ep['outcome']} | {ep['steps']} | "
                        f"{s['violation_ticks']} | {s['min_separation_m']:.3f} m |"
                    )


if __name__ == "__main__":
    main()
