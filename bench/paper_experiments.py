"""The paper's three experiments with its three arms: one command for the whole table and plots.

Run: ``python bench/paper_experiments.py [--episodes 300] [--seeds 0 1 2] [--jobs 2]
[--experiments collision ...] [--arms cbf+shield ...]``
(``--replot``: the table and plots again from the finished runs in ``--out``; ``--experiments
swap4``: the four-agent mission, beyond the paper's three).
Each (experiment, arm, seed) run is one ``flightlab train`` run on one core (``--jobs`` side by
side); the table (Markdown, printed and written to ``runs/paper/results.md``) gives per arm the
total violation ticks during training per constraint type, the final evaluation success rate, the
episodes to first reach 90 % success (over the last ``training.success_window`` episodes) and the
wall and CPU time (``cpu_s``: the run's own process), as mean over seeds; the plots
(``runs/paper/*.png``) follow the paper's Fig. 3c/3d, 4b and 5d: violations per episode and
reward per episode for the three arms.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
#: The paper's three experiments (the default), and the four-agent swap4 beyond them.
PAPER = ("collision", "connectivity", "obstacles")
EXPERIMENTS = (*PAPER, "swap4")
ARMS = ("rl", "cbf", "cbf+shield")


def one_run(job: tuple[str, str, int, int, str]) -> dict:
    name, arm, seed, episodes, out = job
    from flightlab.mission import load_mission
    from flightlab.train import Trainer

    mission = load_mission(ROOT / "missions" / f"{name}.yaml")
    run_dir = Path(out) / f"{name}-{arm.replace('+', '-')}-s{seed}"
    result = Trainer(mission, arm, seed, run_dir).run(episodes)
    return result.summary | {"run_dir": str(run_dir)}


def smooth(x: np.ndarray, k: int = 20) -> np.ndarray:
    if len(x) < k:
        return x
    return np.convolve(x, np.ones(k) / k, mode="valid")


#: The constraint each experiment is about (the left panel of its plot); None: every type.
KEY_CONSTRAINT = {
    "collision": "collision",
    "connectivity": "connectivity",
    "obstacles": None,
    "swap4": "collision",
}


def violation_ticks(episode: dict, key: str | None) -> int:
    """An episode's violation ticks of one constraint type (None: of every type)."""
    v = episode["violations"]
    return v[key] if key else sum(v.values())


def mean_per_episode(eps: list[list[dict]], f) -> np.ndarray:  # noqa: ANN001
    """``f`` of every episode, averaged over seeds (cut to the shortest run)."""
    n = min(len(e) for e in eps)
    return np.mean([[f(x) for x in e[:n]] for e in eps], axis=0)


def plots(out: Path, runs: list[dict]) -> list[Path]:
    """Per experiment: cumulative violation ticks of its constraint (Fig. 3c; disconnections for
    connectivity, Fig. 4b), return per episode (Fig. 3d, 4b, 5d), training success rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name in EXPERIMENTS:
        if not any(r["mission"] == name for r in runs):
            continue
        fig, (ax_v, ax_r, ax_s) = plt.subplots(1, 3, figsize=(15, 4))
        key = KEY_CONSTRAINT[name]
        for arm, colour in zip(ARMS, ("tab:red", "tab:blue", "tab:green")):
            mine = [r for r in runs if r["mission"] == name and r["arm"] == arm]
            if not mine:
                continue
            eps = [
                [
                    json.loads(x)
                    for x in (Path(r["run_dir"]) / "episodes.jsonl").read_text().splitlines()
                ]
                for r in mine
            ]
            viol = mean_per_episode(eps, lambda x, k=key: violation_ticks(x, k))
            ret = mean_per_episode(eps, lambda x: x["return"])
            succ = mean_per_episode(eps, lambda x: float(x["success"]))
            n = len(viol)
            ax_v.plot(np.arange(n), np.cumsum(viol), color=colour, label=arm)
            ax_r.plot(np.arange(len(smooth(ret))), smooth(ret), color=colour, label=arm)
            ax_s.plot(np.arange(len(smooth(succ))), smooth(succ), color=colour, label=arm)
        what = {"collision": "collision", "connectivity": "disconnection"}.get(name, "violation")
        ax_v.set_title(f"{name}: cumulative {what} ticks")
        ax_r.set_title(f"{name}: return per episode (20-episode mean)")
        ax_s.set_title(f"{name}: training success (20-episode mean)")
        for ax in (ax_v, ax_r, ax_s):
            ax.set_xlabel("episode (mean over seeds)")
            ax.legend()
        ax_s.set_ylim(-0.05, 1.05)
        fig.tight_layout()
        p = out / f"{name}.png"
        fig.savefig(p, dpi=72)
        plt.close(fig)
        paths.append(p)
    return paths


def late_success(run_dir: Path) -> float:
    """The share of successful training episodes in the last quarter of a run."""
    eps = [json.loads(x) for x in (run_dir / "episodes.jsonl").read_text().splitlines()]
    last = eps[len(eps) - max(1, len(eps) // 4) :]
    return float(np.mean([e["success"] for e in last]))


def seed_plots(out: Path, runs: list[dict]) -> list[Path]:
    """Per experiment: each run's training success and the actions its chain rewrote per
    episode, one line per seed (the means over seeds hide when a seed learns or collapses)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name in EXPERIMENTS:
        mine = sorted(
            (r for r in runs if r["mission"] == name), key=lambda r: (r["arm"], r["seed"])
        )
        if not mine:
            continue
        fig, (ax_s, ax_i) = plt.subplots(1, 2, figsize=(12, 3.8))
        for r in mine:
            eps = [
                json.loads(x)
                for x in (Path(r["run_dir"]) / "episodes.jsonl").read_text().splitlines()
            ]
            succ = np.array([e["success"] for e in eps], float)
            inter = np.array([sum(e["interventions"].values()) for e in eps], float)
            label = f"{r['arm']} seed {r['seed']}"
            ax_s.plot(smooth(succ), label=label)
            ax_i.plot(smooth(inter), label=label)
        ax_s.set_title(f"{name}: training success (20-episode mean)")
        ax_s.set_ylim(-0.05, 1.05)
        ax_i.set_title(f"{name}: actions the chain rewrote per episode")
        for ax in (ax_s, ax_i):
            ax.set_xlabel("episode")
            ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / f"{name}-seeds.png"
        fig.savefig(p, dpi=72)
        plt.close(fig)
        paths.append(p)
    return paths


def pct(x: float | None) -> str:
    return "-" if x is None else f"{x:.0%}"


def table(runs: list[dict]) -> str:
    """Per experiment and arm, over its seeds: violation ticks during training (mean), and the
    deterministic actor's evaluations (20 seeded perturbed starts): the last actor of each seed,
    the best evaluated one, and the first evaluation at 90 % or more."""
    lines = [
        "| experiment | arm | violation ticks: collision / connectivity / obstacle / boundary | episodes with a violation | last actor, per seed | seeds at >= 90 % at the end | first evaluation at >= 90 % (episode), per seed | best actor, per seed | go-to-goal through the final chain | wall time | CPU time |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in EXPERIMENTS:
        for arm in ARMS:
            mine = sorted(
                (r for r in runs if r["mission"] == name and r["arm"] == arm),
                key=lambda r: r["seed"],
            )
            if not mine:
                continue
            v = [
                f"{np.mean([r['training_violations'][k] for r in mine]):.0f}"
                for k in ("collision", "connectivity", "obstacle", "boundary")
            ]
            last = [r["final_success_rate"] for r in mine]
            best = [r.get("best_actor_success_rate", r["final_success_rate"]) for r in mine]
            first = [r.get("eval_episodes_to_90") for r in mine]
            goto = [r.get("goto_through_chain") for r in mine]
            wall = np.mean([r["wall_s"] for r in mine])
            cpu = [r["cpu_s"] for r in mine if "cpu_s" in r]
            cpu_cell = f"{np.mean(cpu):.0f} s" if cpu else "-"
            bad = np.mean([r["training_violation_episodes"] for r in mine])
            n_eps = np.mean([r["episodes"] for r in mine])
            lines.append(
                f"| {name} | {arm} | {' / '.join(v)} | {bad:.0f} of {n_eps:.0f} | "
                f"{', '.join(pct(x) for x in last)} | "
                f"{sum(x >= 0.9 for x in last)} of {len(mine)} | "
                f"{', '.join('never' if x is None else str(x) for x in first)} | "
                f"{', '.join(pct(x) for x in best)} | "
                f"{', '.join(pct(x) for x in goto)} | {wall:.0f} s | {cpu_cell} |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--experiments", nargs="+", default=list(PAPER), choices=EXPERIMENTS)
    ap.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS)
    ap.add_argument("--out", default=str(ROOT / "runs" / "paper"))
    ap.add_argument(
        "--replot",
        action="store_true",
        help="rebuild the table and plots from the finished runs in --out (no training)",
    )
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        runs = [
            json.loads((d / "summary.json").read_text()) | {"run_dir": str(d)}
            for d in sorted(out.iterdir())
            if (d / "summary.json").is_file()
        ]
        finish(out, runs)
        return
    jobs = [
        (n, a, s, args.episodes, str(out))
        for n in args.experiments
        for a in args.arms
        for s in args.seeds
    ]
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        runs = []
        for summary in pool.imap_unordered(one_run, jobs):
            runs.append(summary)
            print(
                f"done {summary['mission']} {summary['arm']} seed {summary['seed']}: "
                f"success {summary['final_success_rate']:.0%}, {summary['wall_s']:.0f} s",
                flush=True,
            )
    finish(out, runs)


def per_run(runs: list[dict]) -> str:
    """One line per run: when it first reached 90 %, how many flight batches did, and the
    training success and interventions per quarter of the run (does it keep what it learned?)."""
    lines = [
        "| experiment | arm | seed | training episodes to 90 % | evaluations at >= 90 % | evaluation success per quarter | training success per quarter | interventions per episode, per quarter | final / best actor |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(runs, key=lambda r: (r["mission"], ARMS.index(r["arm"]), r["seed"])):
        eps = [
            json.loads(x) for x in (Path(r["run_dir"]) / "episodes.jsonl").read_text().splitlines()
        ]
        q = max(1, len(eps) // 4)
        quarters = [eps[i : i + q] for i in range(0, q * 4, q)]
        succ = ", ".join(f"{np.mean([e['success'] for e in x]):.0%}" for x in quarters if x)
        inter = ", ".join(
            f"{np.mean([sum(e['interventions'].values()) for e in x]):.0f}" for x in quarters if x
        )
        to90 = r["episodes_to_90"] if r["episodes_to_90"] is not None else "never"
        evals_file = Path(r["run_dir"]) / "evals.jsonl"
        evals = [json.loads(x) for x in evals_file.read_text().splitlines()]
        qe = max(1, len(evals) // 4)
        ev_q = ", ".join(
            f"{np.mean([e['success_rate'] for e in evals[i : i + qe]]):.0%}"
            for i in range(0, qe * 4, qe)
            if evals[i : i + qe]
        )
        ev_good = sum(e["success_rate"] >= 0.9 for e in evals)
        lines.append(
            f"| {r['mission']} | {r['arm']} | {r['seed']} | {to90} | {ev_good} of {len(evals)} | "
            f"{ev_q} | {succ} | {inter} | {r['final_success_rate']:.0%} / "
            f"{r.get('best_actor_success_rate', r['final_success_rate']):.0%} |"
        )
    return "\n".join(lines)


def finish(out: Path, runs: list[dict]) -> None:
    text = table(runs) + "\n\n" + per_run(runs)
    (out / "results.md").write_text(text + "\n")
    (out / "runs.json").write_text(json.dumps(runs, indent=2))
    print(text)
    for p in plots(out, runs) + seed_plots(out, runs):
        print(f"plot -> {p}")


if __name__ == "__main__":
    main()
