"""Benchmark: the wall time of one small results table through ``flightlab sweep`` (Ray core
tasks) against the process pool of ``bench/paper_experiments.py`` (``multiprocessing`` spawn,
``imap_unordered``, one ``Trainer`` per run), the same runs on the same machine in this run.

The table: collision and connectivity × rl and cbf+shield × ``--seeds`` seeds, or with
``--paper`` the 24 runs of ``sweeps/paper-1000.yaml`` (the docs' full table), at ``--episodes``
episodes a run, with tests/test_sweep.py's tiny training settings (``--full``: the shipped
missions' own settings), ``--jobs`` runs side by side. Each side is a fresh process timed from
its start to its table and plots written: the pool as the paper script runs it, the sweep as
``flightlab sweep SWEEP --num-cpus JOBS`` (its Ray start and stop included). Ray's start and
stop alone (``ray.init`` of a local instance, ``ray.shutdown``) are timed apart. The load average
is printed before each side: other jobs on the machine slow both.

Run: ``python bench/bench_sweep.py [--episodes 20] [--seeds 2 | --paper] [--jobs 2] [--full]``
(needs the ``sweep`` extra).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
#: tests/test_sweep.py's TINY: runs of seconds, not minutes.
TINY = {
    "td3.compile": False,
    "td3.hidden": [16, 16],
    "td3.batch_size": 32,
    "td3.learning_starts": 50,
    "td3.utd": 0.5,
    "training.n_envs": 2,
    "training.batch_episodes": 2,
    "training.eval_episodes": 2,
    "training.demo_episodes": 2,
    "training.refit_every": 1,
    "training.success_window": 2,
    "learned_cbf.epochs": 30,
    "learned_cbf.refit_epochs": 10,
    "episodes.max_steps": 40,
}


def sweep_file(path: Path, episodes: int, seeds: int, full: bool, paper: bool) -> Path:
    if paper:  # the shipped table's groups, each at ``episodes``, missions made absolute
        groups = yaml.safe_load((ROOT / "sweeps" / "paper-1000.yaml").read_text())["groups"]
        for g in groups:
            g["missions"] = [str((ROOT / "sweeps" / m).resolve()) for m in g["missions"]]
            g["episodes"] = [episodes]
    else:
        groups = [
            {
                "missions": [
                    str(ROOT / "missions" / f"{m}.yaml") for m in ("collision", "connectivity")
                ],
                "arms": ["rl", "cbf+shield"],
                "seeds": list(range(seeds)),
                "episodes": [episodes],
            }
        ]
    data = {"name": "bench", "groups": groups}
    if not full:
        data["overrides"] = TINY
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def pool_run(job: tuple) -> dict:
    """bench/paper_experiments.py's ``one_run`` for a sweep's run (its overrides applied)."""
    run, out = job
    from flightlab.train import Trainer
    from safety.chain import check_starts

    run_dir = Path(out) / run.name
    result = Trainer(run.load_mission(check_starts), run.arm, run.seed, run_dir).run(run.episodes)
    return result.summary | {"run_dir": str(run_dir), "variant": run.variant}


def pool(path: Path, out: Path, jobs: int) -> None:
    """The paper script's pool over the sweep file's runs, then its table and plots."""
    from flightlab.results import finish
    from flightlab.sweep import load_sweep

    out.mkdir(parents=True)
    runs = load_sweep(path).runs
    with mp.get_context("spawn").Pool(jobs) as p:
        done = list(p.imap_unordered(pool_run, [(r, str(out)) for r in runs]))
    finish(out, done, show=lambda line: None)


def timed(cmd: list[str]) -> float:
    print(f"  load average {os.getloadavg()[0]:.2f}: {' '.join(cmd[1:4])} ...", flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--full", action="store_true", help="the missions' own training settings")
    ap.add_argument("--paper", action="store_true", help="the runs of sweeps/paper-1000.yaml")
    ap.add_argument("--pool", nargs=2, metavar=("SWEEP", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pool:
        pool(Path(args.pool[0]), Path(args.pool[1]), args.jobs)
        return
    work = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    path = sweep_file(work / "bench.yaml", args.episodes, args.seeds, args.full, args.paper)
    from flightlab.sweep import load_sweep

    n = len(load_sweep(path).runs)
    print(
        f"{n} runs of {args.episodes} episodes ({'mission' if args.full else 'tiny'} settings), "
        f"{args.jobs} side by side, {os.cpu_count()} CPUs"
    )
    py = sys.executable
    t_pool = timed(
        [py, __file__, "--pool", str(path), str(work / "pool"), "--jobs", str(args.jobs)]
    )
    t_sweep = timed(
        [py, "-m", "flightlab.cli", "sweep", str(path), "--out", str(work / "sweep")]
        + ["--num-cpus", str(args.jobs), "--quiet", "--ray-temp-dir", str(work / "ray")]
    )
    ray_only = (
        "import ray, logging; ray.init(address='local', num_cpus=1, include_dashboard=False, "
        f"logging_level=logging.WARNING, _temp_dir={str(work / 'ray')!r}); ray.shutdown()"
    )
    t_ray = timed([py, "-c", ray_only])
    print(f"pool (bench/paper_experiments.py's): {t_pool:.1f} s")
    print(f"flightlab sweep (Ray core tasks):    {t_sweep:.1f} s")
    print(f"ratio sweep / pool: {t_sweep / t_pool:.2f}")
    print(f"Ray's overhead: {t_sweep - t_pool:.1f} s in all, {(t_sweep - t_pool) / n:.1f} s a run")
    print(
        f"  of which a Ray start and stop alone (python, import ray, init, shutdown): {t_ray:.1f} s"
    )
    print(f"load average at the end: {os.getloadavg()[0]:.2f}; runs and tables in {work}")


if __name__ == "__main__":
    main()
