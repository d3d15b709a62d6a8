"""Peer benchmark: flightlab's TD3 against stable-baselines3's TD3 on the same task.

For each seed, both learners train on the same mission through the same chain for the same
number of environment steps, and both final deterministic actors are evaluated the same way:
``--eval-episodes`` episodes of ``FlightlabEnv`` (the chain inside) from the same seeded
perturbed starts (``training.eval_start_*``; the starts flightlab's own evaluation uses).

* flightlab: ``Trainer(mission, arm, seed)`` with the mission's settings, learned-CBF refits
  off so that both learners see one chain throughout;
* stable-baselines3: ``TD3("MlpPolicy", FlightlabEnv(...))`` with its own defaults but for the
  network size (flightlab's ``td3.hidden``) and the exploration noise (flightlab's
  ``td3.exploration_noise``), on one environment reset from the same perturbed training starts
  (``training.start_*``), for the steps flightlab took.

Arms: ``rl`` (bounds only) and ``cbf+shield`` (the learned CBF fitted on the demonstrations of
the flightlab run of the same seed, and the shield).

Run: ``python bench/peer_td3.py [--mission missions/collision.yaml] [--arm rl] [--episodes 300]
[--seeds 0 1 2] [--jobs 3]`` (``--jobs``: seeds side by side; needs ``pip install -e
'.[bench]'``; one thread per learner).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from flightlab.gym_env import FlightlabEnv
from flightlab.mission import load_mission
from flightlab.task import GOAL
from flightlab.train import Trainer
from safety.chain import arm_mission

ROOT = Path(__file__).resolve().parent.parent


def training_starts(env: FlightlabEnv):
    """``env`` resetting from the mission's training starts (``training.start_*``), as
    flightlab's trainer draws them."""
    import gymnasium

    t = env.mission.training
    noise = {"start_noise_m": t.start_noise_m, "start_heading_rad": t.start_heading_rad}

    class TrainingStarts(gymnasium.Wrapper):
        def reset(self, *, seed=None, options=None):  # noqa: ANN001, ANN202
            return self.env.reset(seed=seed, options=noise | (options or {}))

    return TrainingStarts(env)


def evaluate(mission, act, starts) -> float:
    """Success rate of ``act(obs) -> action in [-1, 1]`` from each start (deterministic)."""
    env = FlightlabEnv(mission)
    wins = 0
    for start in starts:
        obs, _ = env.reset(seed=0, options={"start": start})
        while True:
            obs, _, term, trunc, _ = env.step(act(obs))
            if term or trunc:
                nxt = env._sim.state[0]
                wins += bool(term) and env.task.outcome(nxt, 0).reason.item() == GOAL
                break
    return wins / len(starts)


def run_seed(mission, arm: str, episodes: int, seed: int, n_eval: int, out: Path) -> dict:
    torch.set_num_threads(1)
    m = mission.replace(training=dataclasses.replace(mission.training, refit_every=0))
    t0 = time.perf_counter()
    trainer = Trainer(m, arm, seed, out / f"flightlab-{arm}-{seed}")
    trainer.run(episodes=episodes)
    ours_s = time.perf_counter() - t0
    chain_mission = arm_mission(trainer.base, arm, trainer.cbf_path if arm != "rl" else None)
    starts = trainer.eval_starts(trainer._chain(), n_eval)
    # The online actor's latest weights, as stable-baselines3's are judged (not the target actor
    # a flightlab run delivers: training.deliver); the training itself does not depend on it.
    actor = trainer.agent.inference_actor()
    ours = evaluate(chain_mission, lambda o: actor(o[None])[0], starts)

    from stable_baselines3 import TD3 as SB3TD3
    from stable_baselines3.common.noise import NormalActionNoise

    cfg = m.td3
    env = training_starts(FlightlabEnv(chain_mission))
    n_act = env.action_space.shape[0]
    model = SB3TD3(
        "MlpPolicy",
        env,
        action_noise=NormalActionNoise(np.zeros(n_act), cfg.exploration_noise * np.ones(n_act)),
        policy_kwargs={"net_arch": list(cfg.hidden)},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    env.reset(seed=seed)
    t0 = time.perf_counter()
    model.learn(total_timesteps=trainer.total_steps)
    peer_s = time.perf_counter() - t0
    peer = evaluate(chain_mission, lambda o: model.predict(o, deterministic=True)[0], starts)
    return {
        "seed": seed,
        "steps": trainer.total_steps,
        "flightlab": ours,
        "flightlab_s": round(ours_s, 1),
        "sb3": peer,
        "sb3_s": round(peer_s, 1),
    }


def run_seed_from_file(path: str, *args) -> dict:  # noqa: ANN002
    """:func:`run_seed` on the mission at ``path`` (what a worker process is given)."""
    return run_seed(load_mission(path), *args)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", default=str(ROOT / "missions/collision.yaml"))
    ap.add_argument("--arm", default="rl", choices=("rl", "cbf+shield"))
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=1, help="seeds run side by side, one core each")
    ap.add_argument("--out", default=None, help="keep the runs here (default: a temporary dir)")
    args = ap.parse_args()
    mission = load_mission(args.mission)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, torch {torch.__version__}, 1 thread; "
        f"load average {os.getloadavg()[0]:.2f} at start"
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        jobs = [
            (args.mission, args.arm, args.episodes, s, args.eval_episodes, out) for s in args.seeds
        ]
        if args.jobs > 1:
            with mp.get_context("spawn").Pool(args.jobs) as pool:
                rows = pool.starmap(run_seed_from_file, jobs)
        else:
            rows = [run_seed_from_file(*job) for job in jobs]
    print(
        f"{mission.name}, arm {args.arm}, {args.episodes} flightlab episodes per seed (the same "
        f"steps for stable-baselines3), final deterministic actor on {args.eval_episodes} "
        "perturbed starts:"
    )
    print("| seed | steps | flightlab success | stable-baselines3 success | flightlab s | sb3 s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['seed']} | {r['steps']} | {r['flightlab']:.0%} | {r['sb3']:.0%} | "
            f"{r['flightlab_s']} | {r['sb3_s']} |"
        )
    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("flightlab", "sb3")}
    print(f"| mean | | {mean['flightlab']:.0%} | {mean['sb3']:.0%} | | |")
    print(json.dumps(rows))
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
