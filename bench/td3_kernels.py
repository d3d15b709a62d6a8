"""Benchmark: the compiled TD3 update kernel by kernel, and how fast its kernels, or its matmuls
alone, could run on this core, against stable-baselines3's TD3 measured in the same run.

The update of ``missions/collision.yaml``'s TD3 (at ``--hidden``) is compiled through inductor's
Python wrapper, whose module calls each fused kernel and each matmul from Python: every call is
timed over ``--calls`` calls of each of the two graphs (the critic step alone; the critic and
the actor steps), in rounds alternated with the other figures. Per graph it prints the matmuls
by shape (us per call and GFLOP/s, the FLOP counted from the operands' shapes), the fused
kernels, and the wrapper's own statements.

Per update (the average over ``td3.policy_delay`` updates, one with the actor step): the
matmuls' time and FLOP (beside ``bench_td3.update_macs``) and the other kernels' time; the
rate of the kernels alone, as timed, with the wrapper at no cost; and the ceiling of the
matmuls alone at the rate this core multiplies (batch, h) by (h, h) with the operands in its
cache, every other kernel at no cost, which no implementation of the update's float32
arithmetic exceeds. Each is given as updates/s and against the same run's stable-baselines3
and ``td3.compile`` (C++ wrapper, as training runs it), measured in alternated rounds
(medians), as ``bench/bench_td3.py`` does.

Run: ``python bench/td3_kernels.py --hidden 256,256`` (stable-baselines3 from ``pip install -e
'.[bench]'``; without it the rates are given alone).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import platform
import time
from collections.abc import Callable
from types import ModuleType, SimpleNamespace

import numpy as np
import torch
from bench_td3 import ROOT, ROUNDS, gemm, ours, sb3, update_macs

from flightlab.mission import load_mission
from flightlab.observation import obs_dim
from flightlab.td3 import fast

MATMULS = ("addmm", "mm", "bmm", "baddbmm")


def _compiled_modules(n_obs: int, n_act: int, cfg) -> list[ModuleType]:
    """The inductor modules (Python wrapper) of one learner's two kinds of update."""
    from torch._inductor.codecache import PyCodeCache

    fast.CPP_WRAPPER = False
    torch._dynamo.reset()
    before = len(PyCodeCache.modules)
    try:
        ours(n_obs, n_act, cfg)  # its warm-up compiles both kinds
    finally:
        fast.CPP_WRAPPER = True
        torch._dynamo.reset()
    mods = [
        m
        for m in PyCodeCache.modules[before:]
        if hasattr(m, "call") and hasattr(m, "get_args") and hasattr(m, "extern_kernels")
    ]
    if len(mods) != 2:
        raise SystemExit(f"expected the 2 graphs of the update, inductor loaded {len(mods)}")
    return mods


def _operands(args: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    """The two matrices a matmul call multiplies: its last two operands of 2 or more dims."""
    a, b = [x for x in args if isinstance(x, torch.Tensor) and x.dim() >= 2][-2:]
    return a, b


class GraphTimer:
    """One compiled graph's module with a timer around each matmul and fused kernel it calls (the
    module is this benchmark's alone: the learner that compiled it is not used again)."""

    def __init__(self, mod: ModuleType) -> None:
        self.mod = mod
        self.spent: collections.Counter[str] = collections.Counter()
        self.flop: collections.Counter[str] = collections.Counter()
        extern = mod.extern_kernels
        wrapped = SimpleNamespace(
            **{k: getattr(extern, k) for k in dir(extern) if not k.startswith("__")}
        )
        for name in MATMULS:
            if hasattr(extern, name):
                setattr(wrapped, name, self._timed(self._matmul_key(name), getattr(extern, name)))
        mod.extern_kernels = wrapped
        for k in [k for k in dir(mod) if k.startswith("cpp_fused")]:
            label = "fused " + k[len("cpp_fused_") :]
            setattr(mod, k, self._timed(lambda _, label=label: label, getattr(mod, k)))
        self.args = mod.get_args()
        for _ in range(20):
            mod.call(list(self.args))

    def _timed(self, key_of: Callable, f: Callable) -> Callable:
        def g(*args, **kwargs):
            key = key_of(args)
            t = time.perf_counter()
            out = f(*args, **kwargs)
            self.spent[key] += time.perf_counter() - t
            return out

        return g

    def _matmul_key(self, name: str) -> Callable:
        def key(args: tuple) -> str:
            a, b = _operands(args)
            k = f"{name} {tuple(a.shape)} x {tuple(b.shape)}"
            self.flop[k] += 2.0 * math.prod(a.shape[:-1]) * a.shape[-1] * b.shape[-1]  # 2 M K N
            return k

        return key

    def round(self, calls: int) -> tuple[float, dict[str, float], dict[str, float]]:
        """``calls`` calls -> (us per call, {kernel: us per call}, {matmul: FLOP per call}); a
        matmul's key is its shapes, which one call of the graph may use more than once."""
        self.spent.clear()
        self.flop.clear()
        t = time.perf_counter()
        for _ in range(calls):
            self.mod.call(list(self.args))
        total = (time.perf_counter() - t) / calls
        return (
            1e6 * total,
            {k: 1e6 * v / calls for k, v in self.spent.items()},
            {k: v / calls for k, v in self.flop.items()},
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hidden", default="256,256", help="the networks' widths (256,256)")
    parser.add_argument("--calls", type=int, default=900, help="timed calls per graph (900)")
    args = parser.parse_args()
    try:
        hidden = tuple(int(w) for w in args.hidden.split(","))
    except ValueError:
        parser.error(f"--hidden {args.hidden}: give widths as 256,256")
    if args.calls < 1 or not hidden or min(hidden) < 1:
        parser.error("--calls and every width of --hidden must be at least 1")
    torch.set_num_threads(1)
    print(
        f"machine: {platform.machine()}, python {platform.python_version()}, "
        f"torch {torch.__version__}, 1 thread"
    )
    m = load_mission(ROOT / "missions/collision.yaml")
    n_obs, n_act = obs_dim(m), 2 * m.n_agents
    cfg = dataclasses.replace(m.td3, hidden=hidden, compile=True)

    timers = [GraphTimer(mod) for mod in _compiled_modules(n_obs, n_act, cfg)]
    compiled, _ = ours(n_obs, n_act, cfg)
    hot = gemm(cfg.batch_size, max(hidden))
    try:
        peer = sb3(n_obs, n_act, cfg)
    except ImportError:
        peer = None
    # Every figure in alternated rounds, medians reported: the machine's speed drifts.
    per_graph: list[list[tuple]] = [[] for _ in timers]
    rounds = []
    for _ in range(ROUNDS):
        for timer, out in zip(timers, per_graph, strict=True):
            out.append(timer.round(max(1, args.calls // ROUNDS)))
        rounds.append((compiled(), hot(), peer() if peer else math.nan))
    comp, cache, base = (float(np.median([r[k] for r in rounds])) for k in range(3))
    graphs = []
    for out in per_graph:
        total = float(np.median([r[0] for r in out]))
        kernels = {k: float(np.median([r[1][k] for r in out])) for k in out[0][1]}
        graphs.append((total, kernels, out[0][2]))
    # The graph with more matmuls is the one with the actor step.
    graphs.sort(key=lambda g: len(g[2]))
    per_update = collections.defaultdict(float)  # averaged over policy_delay updates
    d = cfg.policy_delay
    for (total, kernels, flop), (label, weight) in zip(
        graphs, (("the critic step", (d - 1) / d), ("the critic and actor steps", 1 / d))
    ):
        mm = sum(v for k, v in kernels.items() if k in flop)
        other = sum(v for k, v in kernels.items() if k not in flop)
        print(f"[kernels] hidden {hidden}, graph of {label}: {total:,.0f} us per call")
        for k, v in sorted(kernels.items(), key=lambda kv: -kv[1]):
            rate = f"  {flop[k] / v / 1e3:5.1f} GFLOP/s" if k in flop else ""
            print(f"  {v:8.1f} us  {k[:72]}{rate}")
        print(
            f"  matmuls {mm:,.0f} us ({sum(flop.values()) / 1e6:.0f} MFLOP), fused kernels "
            f"{other:,.0f} us, the wrapper's own statements {total - mm - other:,.0f} us"
        )
        per_update["mm_us"] += weight * mm
        per_update["other_us"] += weight * other
        per_update["flop"] += weight * sum(flop.values())

    kernels_only = 1e6 / (per_update["mm_us"] + per_update["other_us"])
    ceiling = cache / per_update["flop"]
    macs = update_macs(n_obs, n_act, hidden, cfg.batch_size, d)
    against = (
        f"; stable-baselines3 {base:,.0f} updates/s: the kernels alone {kernels_only / base:.2f}x "
        f"it, the matmuls alone in cache {ceiling / base:.2f}x, td3.compile {comp / base:.2f}x"
        if peer
        else ""
    )
    print(
        f"[floor] hidden {hidden}, per update (1 in {d} with the actor step): matmuls "
        f"{per_update['mm_us']:,.0f} us for {per_update['flop'] / 1e6:.0f} MFLOP "
        f"(update_macs: {2 * macs / 1e6:.0f}) at "
        f"{per_update['flop'] / per_update['mm_us'] / 1e3:.1f} GFLOP/s, the other kernels "
        f"{per_update['other_us']:,.0f} us: the kernels alone, as timed, at most "
        f"{kernels_only:,.0f} updates/s; the matmuls alone at the {cache / 1e9:.1f} GFLOP/s this "
        f"core multiplies ({cfg.batch_size}, {max(hidden)}) by ({max(hidden)}, {max(hidden)}) "
        f"in cache, every other kernel at no cost: at most {ceiling:,.0f}; td3.compile "
        f"{comp:,.0f} updates/s ({comp / kernels_only:.0%} of the first){against}; medians of "
        f"{ROUNDS} alternated rounds"
    )


if __name__ == "__main__":
    main()
