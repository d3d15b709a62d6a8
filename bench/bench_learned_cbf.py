"""Benchmark: learned-CBF fit time against the number of demonstration pairs; one epoch's gradient
at a refit's size, :class:`safety.learned_fit.FitChunks` (what the fit uses) against autograd
through ``hinge_terms`` (the reference), alternated in this run; and the per-tick cost of the
CBF-QP filter with the learned h (baseline: the analytic barriers, same run).

Run: ``python bench/bench_learned_cbf.py`` (``--epoch-from CBF.pt``: only the epoch comparison, on
the expert pairs, P_dem and P_RL, of a fit's checkpoint, from its weights, e.g. a training run's
``cbf.pt``).
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from drivers.sim import SimPlant
from flightlab import cbf
from flightlab.demos import record_demos
from flightlab.mission import Episodes, load_mission
from flightlab.plant import flight
from flightlab.policies import make_policy
from safety.barriers import LookaheadBarriers
from safety.cbf import CbfQpFilter
from safety.learned import LearnedBarriers
from safety.learned_checkpoint import load_checkpoint
from safety.learned_fit import (
    BarrierNet,
    FitChunks,
    TorchClassK,
    build_sets,
    hinge_terms,
    total_loss,
)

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


def epoch_times(mission, z, zdot, rounds=5, epochs=10, init=None):
    """ms per epoch of the loss's gradient on the expert pairs ``z``, ``zdot``: autograd through
    ``hinge_terms`` over the whole sets, and ``FitChunks``; medians of alternated rounds. The
    network has the weights of ``init`` (a fit's model: where a refit starts, with the hinges
    it leaves active), else fresh ones (where a first fit starts)."""
    cfg = mission.learned_cbf
    sets = build_sets(z, zdot, cfg, np.random.default_rng(0))
    net = BarrierNet(2, cfg.hidden, cfg.feature_scale)
    if init is not None:
        net.load_numpy(init)
    chunks = FitChunks(sets)

    alpha = TorchClassK("linear", 2.0)

    def reference():
        net.zero_grad()
        total_loss(hinge_terms(net, sets, cfg, alpha), cfg).backward()

    def written_out():
        chunks.backward(net, cfg, alpha)

    times = {reference: [], written_out: []}
    for _ in range(rounds):
        for f, out in times.items():
            t0 = time.perf_counter()
            for _ in range(epochs):
                f()
            out.append((time.perf_counter() - t0) / epochs * 1e3)
    ref, new = (np.array(v) for v in times.values())
    return sets, float(np.median(ref)), float(np.median(new)), float(np.median(ref / new))


def print_epochs(mission, z, zdot, init=None) -> None:
    torch.set_num_threads(1)
    sets, ref, new, ratio = epoch_times(mission, z, zdot, init=init)
    print(
        f"[epoch] {len(sets.z_exp):,} expert features, {len(sets.z_layer):,} layer samples, "
        f"1 thread: autograd through hinge_terms {ref:.1f} ms (1.00x), FitChunks {new:.1f} ms "
        f"({ratio:.2f}x); medians of 5 alternated rounds of 10 epochs"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--epoch-from", help="a fit's cbf.pt: time the epochs on its expert pairs")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, python {platform.python_version()}")
    if args.epoch_from:
        ck = load_checkpoint(args.epoch_from)
        mission = load_mission(ROOT / "missions/collision.yaml")
        cfg = cbf.checkpoint_config(ck, mission)
        z, zdot = np.concatenate([ck.dem.z, ck.rl.z]), np.concatenate([ck.dem.zdot, ck.rl.zdot])
        print_epochs(mission.replace(learned_cbf=cfg), z, zdot, init=ck.model_numpy())
        return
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
        # A refit's size (about 20,000 expert features on obstacles after 2,000 episodes): the
        # 40 episodes' pairs four times over, each copy moved by up to 1 mm, from the 40
        # episodes' fit.
        rng = np.random.default_rng(1)
        z = np.concatenate(
            [res.dem.z + rng.uniform(-1e-3, 1e-3, res.dem.z.shape) for _ in range(4)]
        )
        print_epochs(base, z, np.tile(res.dem.zdot, (4, 1)), init=model)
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
