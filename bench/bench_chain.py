"""Benchmark: per-tick cost of policy + CBF-QP + shield for 2, 4 and 8 agents, and OSQP solves.

Run: ``python bench/bench_chain.py``. The baseline, measured in the same run, is the policy alone;
figures are compared with the tick budget of a 100 Hz loop (10 ms).
"""

from __future__ import annotations

import math
import platform
import time
from pathlib import Path

import numpy as np

from drivers.sim import SimPlant
from flightlab.mission import load_mission, mission_from_data
from flightlab.plant import flight
from flightlab.policies import make_policy
from safety.chain import build_chain, select_chain

ROOT = Path(__file__).resolve().parent.parent
BUDGET_S = 0.010  # 100 Hz


def ring8():
    """Eight agents on a circle, each flying to the antipode."""
    agents = []
    for k in range(8):
        a = 2 * math.pi * k / 8
        agents.append(
            {
                "name": f"cf{k + 1}",
                "start": [1.6 * math.cos(a), 1.6 * math.sin(a), a + math.pi],
                "goal": [-1.6 * math.cos(a), -1.6 * math.sin(a)],
            }
        )
    return mission_from_data(
        {
            "name": "ring8",
            "agents": agents,
            "workspace": {"x": [-2.5, 2.5], "y": [-2.5, 2.5]},
            "constraints": {
                "collision": {"min_separation_m": 0.3},
                "connectivity": {"max_separation_m": 3.6},
                "boundary": {"margin_m": 0.0},
            },
            "episodes": {"count": 1, "max_steps": 400},
            "policy": {"type": "expert"},
        }
    )


def measure(mission, policy_name, ticks):
    """Per-tick times (s) of the policy alone and of policy + chain; OSQP solve times (s)."""
    m = select_chain(mission, "cbf+shield")
    chain = build_chain(m)
    policy = make_policy(m, policy_name)
    plant = SimPlant.from_mission(m)
    t_policy, t_total, solves, reasons = [], [], [], {}
    with flight(plant):
        obs = plant.begin_episode(m.starts)
        for k in range(ticks):
            if k % m.episodes.max_steps == 0:
                obs = plant.begin_episode(m.starts)
                policy.reset(k)
            t0 = time.perf_counter()
            proposed = policy.act(obs)
            t1 = time.perf_counter()
            result = chain.apply(obs.state, proposed)
            t2 = time.perf_counter()
            t_policy.append(t1 - t0)
            t_total.append(t2 - t0)
            for step in result.steps:
                if step.intervened:
                    reasons[f"{step.name}:{step.reason}"] = (
                        reasons.get(f"{step.name}:{step.reason}", 0) + 1
                    )
                if step.name == "cbf" and step.details.get("solve_s", 0.0) > 0.0:
                    solves.append(step.details["solve_s"])
            plant.command(result.action)
            obs = plant.observe()
    return np.array(t_policy), np.array(t_total), np.array(solves), reasons


def pct(a, q):
    return float(np.percentile(a, q)) * 1e6 if len(a) else float("nan")


def main() -> None:
    print(
        f"machine: {platform.machine()}, python {platform.python_version()}; budget {BUDGET_S * 1e3:.0f} ms (100 Hz)"
    )
    missions = [
        load_mission(ROOT / "missions/connectivity.yaml"),
        load_mission(ROOT / "missions/swap4.yaml"),
        ring8(),
    ]
    for m in missions:
        for policy in ("random", "expert"):
            tp, tt, solves, reasons = measure(m, policy, 2000)
            print(
                f"[chain] N={m.n_agents} {m.name:<12s} {policy:<6s}: policy alone p50 {pct(tp, 50):6.1f} us "
                f"(1.00x); policy+cbf+shield p50 {pct(tt, 50):7.1f} us ({np.median(tt) / np.median(tp):5.1f}x) "
                f"p99 {pct(tt, 99):7.1f} us = {np.percentile(tt, 99) / BUDGET_S * 100:4.1f}% of budget; "
                f"OSQP solves on {len(solves) / len(tt) * 100:4.1f}% of ticks, p50 {pct(solves, 50):6.1f} us "
                f"p99 {pct(solves, 99):7.1f} us; {reasons}"
            )


if __name__ == "__main__":
    main()
