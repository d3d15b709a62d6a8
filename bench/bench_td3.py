"""Benchmark: TD3 gradient updates per second, ours against stable-baselines3's TD3 at the same
network sizes and batch size (measured in this run). Environment steps per second while
training: ``bench/bench_batch.py``.

Ours runs twice: eager (the default) and with ``td3.compile`` (torch.compile; its one-off compile
is done before timing and reported apart).

The roofline beside them: the multiply-adds one update needs (:func:`update_macs`, the
arithmetic every TD3 implementation must do) at the rate this core multiplies (batch, h) by (h, h)
float32 matrices, measured in the same rounds: no implementation of the same float32 arithmetic
exceeds it. It is given twice: with the operands in the core's cache (the same pair each time), and
with operands from L3 (32 pairs in turn), which is where an update finds most of its own.

Run: ``python bench/bench_td3.py`` (needs ``pip install stable-baselines3``; both on one thread,
as a training run uses; ``--threads N`` gives both N).
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time
from pathlib import Path

import numpy as np
import torch

from flightlab.mission import load_mission
from flightlab.observation import obs_dim
from flightlab.td3 import TD3, ReplayBuffer

ROOT = Path(__file__).resolve().parent.parent


ROUNDS = 9  # alternated rounds of ROUND_UPDATES updates per learner; medians reported
ROUND_UPDATES = 150


def update_macs(n_obs: int, n_act: int, hidden: tuple[int, ...], batch: int, delay: int) -> float:
    """Multiply-adds of one TD3 update, averaged over ``delay`` updates (one with the actor).

    Critic step: the target actor and both target critics forward; both critics forward and
    backward (weight gradients of every layer, input gradients of all but the first). Actor step:
    the actor forward, critic 1 forward and its input gradient down to the action, the actor's
    backward."""
    actor = list(zip((n_obs, *hidden), (*hidden, n_act), strict=True))
    critic = list(zip((n_obs + n_act, *hidden), (*hidden, 1), strict=True))

    def fwd(layers):
        return batch * sum(i * o for i, o in layers)

    def bwd(layers):  # weight gradients, and input gradients above the first layer
        return fwd(layers) + fwd(layers[1:])

    critic_step = fwd(actor) + 2 * fwd(critic) + 2 * (fwd(critic) + bwd(critic))
    to_action = fwd(critic[1:]) + batch * n_act * hidden[0]
    actor_step = fwd(actor) + fwd(critic) + to_action + bwd(actor)
    return critic_step + actor_step / delay


def gemm(batch: int, width: int, pairs: int = 1):
    """One round -> float32 FLOP/s of (batch, width) @ (width, width) on the threads set.

    ``pairs`` = 1 multiplies the same operands each time, which stay in the core's cache;
    ``pairs`` = 32 cycles through 32 pairs (16 MiB at (256, 256): more than L2, less than L3),
    as an update does, whose operands were last touched a few layers earlier."""
    a = [torch.randn(batch, width) for _ in range(pairs)]
    b = [torch.randn(width, width) for _ in range(pairs)]
    reps = max(pairs, int(4e8 / (2 * batch * width * width)))

    def round_() -> float:
        t = time.perf_counter()
        for i in range(reps):
            torch.mm(a[i % pairs], b[(7 * i) % pairs])
        return reps * 2 * batch * width * width / (time.perf_counter() - t)

    return round_


def ours(n_obs, n_act, cfg):
    """A TD3 of ours on a filled buffer: returns (one round -> updates/s, warm-up s); the
    round's ``agent`` is the learner it updates."""
    t0 = time.perf_counter()
    agent = TD3(n_obs, n_act, cfg)
    buf = ReplayBuffer(20000, n_obs, n_act)
    rng = np.random.default_rng(0)
    for _ in range(100):
        buf.add(
            rng.normal(size=(100, n_obs)),
            rng.uniform(-1, 1, (100, n_act)),
            rng.uniform(-1, 1, (100, n_act)),
            rng.normal(size=100),
            rng.normal(size=(100, n_obs)),
            np.zeros(100),
        )
    for _ in range(50):  # warm-up; with td3.compile this compiles
        agent.update(buf.sample(cfg.batch_size, rng))
    warm_s = time.perf_counter() - t0

    def round_() -> float:
        t = time.perf_counter()
        for _ in range(ROUND_UPDATES):
            agent.update(buf.sample(cfg.batch_size, rng))
        return ROUND_UPDATES / (time.perf_counter() - t)

    round_.agent = agent
    return round_, warm_s


def sb3(n_obs, n_act, cfg):
    """stable-baselines3's TD3 with the same sizes: returns one round -> updates/s."""
    import gymnasium as gym
    from stable_baselines3 import TD3 as SB3TD3
    from stable_baselines3.common.logger import configure

    class Dummy(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (n_obs,), np.float32)
        action_space = gym.spaces.Box(-1, 1, (n_act,), np.float32)

        def reset(self, seed=None, options=None):
            return np.zeros(n_obs, np.float32), {}

        def step(self, a):
            return np.zeros(n_obs, np.float32), 0.0, False, False, {}

    model = SB3TD3(
        "MlpPolicy",
        Dummy(),
        policy_kwargs={"net_arch": list(cfg.hidden)},
        batch_size=cfg.batch_size,
        policy_delay=cfg.policy_delay,
        device="cpu",
        verbose=0,
    )
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(0)
    for _ in range(10000):
        model.replay_buffer.add(
            rng.normal(size=(1, n_obs)),
            rng.normal(size=(1, n_obs)),
            rng.uniform(-1, 1, (1, n_act)),
            rng.normal(size=1),
            np.zeros(1),
            [{}],
        )
    model.train(gradient_steps=50, batch_size=cfg.batch_size)

    def round_() -> float:
        t = time.perf_counter()
        model.train(gradient_steps=ROUND_UPDATES, batch_size=cfg.batch_size)
        return ROUND_UPDATES / (time.perf_counter() - t)

    return round_


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads of both (1)")
    threads = parser.parse_args().threads
    if threads < 1:
        parser.error(f"--threads {threads}: give 1 or more")
    torch.set_num_threads(threads)
    print(
        f"machine: {platform.machine()}, python {platform.python_version()}, "
        f"torch {torch.__version__}, {threads} thread{'s' if threads > 1 else ''}"
    )
    m = load_mission(ROOT / "missions/collision.yaml")
    n_obs, n_act = obs_dim(m), 2 * m.n_agents
    for hidden in ((64, 64), (256, 256)):
        cfg = dataclasses.replace(m.td3, hidden=hidden, compile=False)
        base_round = sb3(n_obs, n_act, cfg)
        eager_round, _ = ours(n_obs, n_act, cfg)
        compiled_round, compile_s = ours(n_obs, n_act, dataclasses.replace(cfg, compile=True))
        # Short rounds alternated between the three, medians reported: the machine's speed
        # drifts by 10-20 % over seconds, which a single long run per learner would mistake for
        # a difference between them.
        hot_round = gemm(cfg.batch_size, max(hidden))
        cold_round = gemm(cfg.batch_size, max(hidden), pairs=32)
        rounds = [
            (base_round(), eager_round(), compiled_round(), hot_round(), cold_round())
            for _ in range(ROUNDS)
        ]
        base, eager, comp, flops, cold = (
            float(np.median([r[k] for r in rounds])) for k in range(5)
        )
        macs = update_macs(n_obs, n_act, hidden, cfg.batch_size, cfg.policy_delay)
        bound, cold_bound = flops / (2 * macs), cold / (2 * macs)
        print(
            f"[td3] hidden {hidden}, batch {cfg.batch_size}, obs {n_obs}, act {n_act}: "
            f"stable-baselines3 {base:,.0f} updates/s (1.00x), flightlab {eager:,.0f} updates/s "
            f"({eager / base:.2f}x), flightlab td3.compile {comp:,.0f} updates/s "
            f"({comp / base:.2f}x; compile and warm-up {compile_s:.1f} s); "
            f"medians of {ROUNDS} alternated rounds of {ROUND_UPDATES} updates"
        )
        print(
            f"[roofline] hidden {hidden}: {2 * macs / 1e6:.0f} MFLOP per update at the "
            f"{flops / 1e9:.1f} GFLOP/s these threads multiply ({cfg.batch_size}, {max(hidden)}) "
            f"by ({max(hidden)}, {max(hidden)}): at most {bound:,.0f} updates/s "
            f"({bound / base:.2f}x stable-baselines3; flightlab td3.compile at "
            f"{comp / bound:.0%} of it); with operands from L3 ({cold / 1e9:.1f} GFLOP/s) "
            f"at most {cold_bound:,.0f} updates/s ({cold_bound / base:.2f}x; td3.compile at "
            f"{comp / cold_bound:.0%})"
        )


if __name__ == "__main__":
    main()
