"""Benchmark: control-loop overhead per tick, and simulated steps per second (plain vs vectorised).

Run: ``python bench/bench_loop.py``. Every figure is measured in this run; ratios compare against
the baseline measured here too (the bare plant for the loop, the plain SimPlant for stepping).
"""

from __future__ import annotations

import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.sim import SimPlant, VecSim
from flightlab.clock import MonotonicClock
from flightlab.mission import Episodes, load_mission
from flightlab.plant import flight
from flightlab.policies import GoToGoal
from flightlab.runner import run_flight
from safety.chain import select_chain

ROOT = Path(__file__).resolve().parent.parent


def bare_plant_tick_s(mission, ticks):
    """Baseline: observe + command on the plant alone, per tick."""
    plant = SimPlant.from_mission(mission)
    policy = GoToGoal(mission)
    with flight(plant):
        plant.begin_episode(mission.starts)
        t0 = time.perf_counter()
        for k in range(ticks):
            if k % mission.episodes.max_steps == 0:
                plant.begin_episode(mission.starts)
            obs = plant.observe()
            plant.command(policy.act(obs))
        return (time.perf_counter() - t0) / ticks


def loop_tick_s(mission, ticks):
    """The full loop (observe, policy, chain, watchdog, command, records) per tick."""
    n_eps = max(1, ticks // mission.episodes.max_steps)
    m = mission.replace(episodes=Episodes(n_eps, mission.episodes.max_steps))
    with tempfile.TemporaryDirectory() as tmp:
        plant = SimPlant.from_mission(m)
        t0 = time.perf_counter()
        result = run_flight(m, plant, GoToGoal(m), Path(tmp) / "run", clock=MonotonicClock())
        wall = time.perf_counter() - t0
    return wall / result.summary["steps"], result.summary


def plain_steps_per_s(mission, steps):
    plant = SimPlant.from_mission(mission)
    u = np.tile([0.3, 0.2], (mission.n_agents, 1))
    with flight(plant):
        plant.begin_episode(mission.starts)
        t0 = time.perf_counter()
        for _ in range(steps):
            plant.command(u)
        return steps / (time.perf_counter() - t0)


def vec_steps_per_s(mission, n_envs, steps):
    vec = VecSim(mission, n_envs)
    vec.reset()
    u = np.tile([0.3, 0.2], (n_envs, mission.n_agents, 1))
    t0 = time.perf_counter()
    for _ in range(steps):
        vec.step(u)
    return n_envs * steps / (time.perf_counter() - t0)


def main() -> None:
    print(
        f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}"
    )
    for name in ("connectivity", "swap4"):
        # Bounds-only chain and the plain go-to-goal policy: this measures the loop itself; the
        # chain's cost is bench/bench_chain.py's.
        m = select_chain(load_mission(ROOT / "missions" / f"{name}.yaml"), "none")
        m = m.replace(episodes=Episodes(1, 300))
        bare = bare_plant_tick_s(m, 6000)
        full, summary = loop_tick_s(m, 6000)
        tc = summary["tick_compute_s"]
        print(
            f"[loop] {name} (N={m.n_agents}): bare plant {bare * 1e6:.1f} us/tick, full loop "
            f"{full * 1e6:.1f} us/tick ({full / bare:.2f}x), overhead {(full - bare) * 1e6:.1f} us; "
            f"tick compute p50 {tc['p50'] * 1e6:.1f} us p99 {tc['p99'] * 1e6:.1f} us; "
            f"budget at {m.rate_hz:.0f} Hz {m.dt_s * 1e6:.0f} us"
        )
        plain = plain_steps_per_s(m, 20000)
        print(f"[sim] {name} (N={m.n_agents}): plain SimPlant {plain:,.0f} env-steps/s (1.00x)")
        for n_envs in (1, 64, 1024):
            steps = max(50, 20000 // n_envs)
            v = vec_steps_per_s(m, n_envs, steps)
            print(
                f"[sim] {name} (N={m.n_agents}): VecSim E={n_envs:<5d} {v:,.0f} env-steps/s "
                f"({v / plain:.2f}x)"
            )


if __name__ == "__main__":
    main()
