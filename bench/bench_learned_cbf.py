"""Benchmark: learned-CBF fit time against the number of demonstration pairs, and the per-tick
cost of the CBF-QP filter with the learned h (baseline: the analytic barriers, same run).

Run: ``python bench/bench_learned_cbf.py``.
"""

from __future__ import annotations

import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.sim import SimPlant
from flightlab import cbf
from flightlab.demos import record_demos
from flightlab.mission import Episodes, load_mission
from flightlab.plant import flight
from flightlab.policies import make_policy
from safety.barriers import LookaheadBarriers
from safety.cbf import CbfQpFilter
from safety.learned import LearnedBarriers

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_chain import ring8  # noqa: E402


def tick_times(mission, barrier, ticks=1500):
    f = CbfQpFilter(barrier, mission.actions.low, mission.actions.high)
    policy = make_policy(mission, "random")
    plant = SimPlant.from_mission(mission)
    out = []
    with flight(plant):
        obs = plant.begin_episode(mission.starts)
        for k in range(ticks):
            if k % 300 == 0:
                obs = plant.begin_episode(mission.starts)
            t0 = time.perf_counter()
            res = f.filter(obs.state, policy.act(obs))
            out.append(time.perf_counter() - t0)
            plant.command(res.action)
            obs = plant.observe()
    return np.array(out)


def main() -> None:
    print(f"machine: {platform.machine()}, python {platform.python_version()}")
    base = load_mission(ROOT / "missions/collision.yaml")
    with tempfile.TemporaryDirectory() as tmp:
        demos, _ = record_demos(
            base.replace(episodes=Episodes(40, 300)),
            Path(tmp) / "d",
            start_noise_m=0.3,
            start_heading_rad=0.6,
        )
        model = None
        for episodes in (3, 10, 40):
            sub = demos.episode < episodes
            d = type(demos)(
                demos.states[sub],
                demos.actions[sub],
                demos.episode[sub],
                demos.step[sub],
                demos.source[sub],
                demos.sources,
                demos.mission,
            )
            t0 = time.perf_counter()
            res = cbf.fit_from_demos(base, d)
            wall = time.perf_counter() - t0
            print(
                f"[fit] {episodes:3d} episodes, {len(res.dem.z):5d} P_dem pairs, "
                f"{len(res.fit.sets.z_layer):5d} layer samples: fit {res.fit.fit_s:5.1f} s "
                f"({base.learned_cbf.epochs} epochs), with report {wall:5.1f} s"
            )
            model = res.fit.model_numpy()
    for m in (load_mission(ROOT / "missions/connectivity.yaml"), ring8()):
        analytic = tick_times(m, LookaheadBarriers(m.zone, 0.05))
        learned = tick_times(m, LearnedBarriers(m.zone, model, 0.05))
        print(
            f"[tick] N={m.n_agents}: analytic cbf p50 {np.median(analytic) * 1e6:6.1f} us "
            f"p99 {np.percentile(analytic, 99) * 1e6:7.1f} us (1.00x); learned cbf p50 "
            f"{np.median(learned) * 1e6:6.1f} us ({np.median(learned) / np.median(analytic):.2f}x) "
            f"p99 {np.percentile(learned, 99) * 1e6:7.1f} us"
        )


if __name__ == "__main__":
    main()
