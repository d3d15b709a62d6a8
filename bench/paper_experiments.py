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
reward per episode for the three arms. The table and plots are :mod:`flightlab.results`'s, which
``flightlab sweep`` writes too; ``sweeps/paper-1000.yaml`` is this script's table as a sweep file
(docs/sweeps.md).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
from pathlib import Path

from flightlab.results import ARMS, EXPERIMENTS, finish, load_runs

ROOT = Path(__file__).resolve().parent.parent
#: The paper's three experiments (the default), and the four-agent swap4 beyond them.
PAPER = ("collision", "connectivity", "obstacles")


def one_run(job: tuple[str, str, int, int, str]) -> dict:
    name, arm, seed, episodes, out = job
    from flightlab.mission import load_mission
    from flightlab.train import Trainer

    mission = load_mission(ROOT / "missions" / f"{name}.yaml")
    run_dir = Path(out) / f"{name}-{arm.replace('+', '-')}-s{seed}"
    result = Trainer(mission, arm, seed, run_dir).run(episodes)
    return result.summary | {"run_dir": str(run_dir)}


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
        finish(out, load_runs(out))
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


if __name__ == "__main__":
    main()
