"""The paper's three experiments with its three arms: one command for the whole table and plots.

Run: ``python bench/paper_experiments.py [--episodes 600] [--seeds 0 1 2] [--jobs 2]``.
Each (experiment, arm, seed) run is one ``flightlab train`` run on one core (``--jobs`` side by
side); the table (Markdown, printed and written to ``runs/paper/results.md``) gives per arm the
total violation ticks during training per constraint type, the final evaluation success rate, the
episodes to first reach 90 % success (over the last ``training.success_window`` episodes) and the
wall time, as mean over seeds; the plots (``runs/paper/*.png``) follow the paper's Fig. 3c/3d,
4b and 5d: violations per episode and reward per episode for the three arms.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = {"collision": "collision", "connectivity": "connectivity", "obstacles": "obstacles"}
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


def plots(out: Path, runs: list[dict]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name in EXPERIMENTS:
        fig, (ax_v, ax_r) = plt.subplots(1, 2, figsize=(11, 4))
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
            n = min(len(e) for e in eps)
            viol = np.mean([[sum(x["violations"].values()) for x in e[:n]] for e in eps], axis=0)
            ret = np.mean([[x["return"] for x in e[:n]] for e in eps], axis=0)
            ax_v.plot(np.arange(n), np.cumsum(viol), color=colour, label=arm)
            ax_r.plot(np.arange(len(smooth(ret))), smooth(ret), color=colour, label=arm)
        ax_v.set_title(f"{name}: cumulative violation ticks (mean over seeds)")
        ax_v.set_xlabel("episode")
        ax_r.set_title(f"{name}: return per episode (20-episode mean)")
        ax_r.set_xlabel("episode")
        for ax in (ax_v, ax_r):
            ax.legend()
        fig.tight_layout()
        p = out / f"{name}.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(p)
    return paths


def table(runs: list[dict]) -> str:
    lines = [
        "| experiment | arm | collision | connectivity | obstacle | boundary | final success (last / best actor) | episodes to 90 % | wall time |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in EXPERIMENTS:
        for arm in ARMS:
            mine = [r for r in runs if r["mission"] == name and r["arm"] == arm]
            if not mine:
                continue
            v = {
                k: np.mean([r["training_violations"][k] for r in mine])
                for k in ("collision", "connectivity", "obstacle", "boundary")
            }
            succ = np.mean([r["final_success_rate"] for r in mine])
            best = np.mean(
                [r.get("best_actor_success_rate", r["final_success_rate"]) for r in mine]
            )
            reached = [r["episodes_to_90"] for r in mine if r["episodes_to_90"] is not None]
            to90 = (
                f"{np.mean(reached):.0f} ({len(reached)}/{len(mine)} seeds)"
                if reached
                else f"never (0/{len(mine)})"
            )
            wall = np.mean([r["wall_s"] for r in mine])
            lines.append(
                f"| {name} | {arm} | {v['collision']:.0f} | {v['connectivity']:.0f} | "
                f"{v['obstacle']:.0f} | {v['boundary']:.0f} | {succ:.0%} / {best:.0%} | {to90} | {wall:.0f} s |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--experiments", nargs="+", default=list(EXPERIMENTS))
    ap.add_argument("--out", default=str(ROOT / "runs" / "paper"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (n, a, s, args.episodes, str(out))
        for n in args.experiments
        for a in ARMS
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
    text = table(runs)
    (out / "results.md").write_text(text + "\n")
    (out / "runs.json").write_text(json.dumps(runs, indent=2))
    print(text)
    for p in plots(out, runs):
        print(f"plot -> {p}")


if __name__ == "__main__":
    main()
