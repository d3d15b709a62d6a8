"""Where a training run's time went, from its run directory: the table of docs/results.md's
"2,000 episodes on one core".

Per run: wall and CPU time (``summary.json``; with the final evaluations and go-to-goal check
in runs of code that counts them); the first batch (demonstrations, the first fit, the first
go-to-goal check, the compile, the first episodes); the batches without a refit after it, per
environment step (one gradient update per step at ``td3.utd`` 1, the batch's evaluation
included); a batch with a refit, beyond its steps at that rate (the refit and its validity
report, and in runs of code that checked go-to-goal after every refit, that check); the fits'
own ``fit_s`` (``cbf.pt``: the first fit + the refits); the delivered actor's final evaluation,
the episodes with a violation, and the evaluations below 90 % after the first at 90 % or more.

Run: ``python bench/training_time.py RUN_DIR [RUN_DIR ...]`` (directories of ``flightlab
train``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from safety.learned_checkpoint import load_checkpoint


def batch_times(episodes: list[dict]) -> list[tuple[float, int, bool]]:
    """Per flight batch, in order: (wall s, environment steps, whether a refit followed it).

    A batch's ``wall_s`` is the run's clock when it was committed; a refit ran at the end of a
    batch when the next batch flew a later CBF fit (``cbf_refits``)."""
    batches: dict[int, list[dict]] = {}
    for ep in episodes:
        batches.setdefault(ep["batch"], []).append(ep)
    order = sorted(batches)
    out, before = [], 0.0
    for k, b in enumerate(order):
        eps = batches[b]
        after = batches[order[k + 1]][0]["cbf_refits"] if k + 1 < len(order) else None
        refit = after is not None and after > eps[0]["cbf_refits"]
        out.append((eps[0]["wall_s"] - before, sum(e["steps"] for e in eps), refit))
        before = eps[0]["wall_s"]
    return out


def row(run: Path) -> str:
    """The table's row for one run directory."""
    summary = json.loads((run / "summary.json").read_text())
    episodes = [json.loads(line) for line in (run / "episodes.jsonl").read_text().splitlines()]
    evals = [json.loads(line) for line in (run / "evals.jsonl").read_text().splitlines()]
    times = batch_times(episodes)
    first, rest = times[0], times[1:]
    regular = [t for t in rest if not t[2]]
    refits = [t for t in rest if t[2]]
    rate = sum(t[0] for t in regular) / sum(t[1] for t in regular)
    extra = [t[0] - t[1] * rate for t in refits]
    fits = "-"
    if (run / "cbf.pt").is_file():
        fit_s = [r["fit_s"] for r in load_checkpoint(str(run / "cbf.pt")).refits]
        fits = f"{fit_s[0]:.1f} + {sum(fit_s[1:]):.1f} s"
    reached = [e["episodes"] for e in evals if e["success_rate"] >= 0.9]
    after = [e for e in evals if reached and e["episodes"] >= reached[0]]
    low = [e["success_rate"] for e in after if e["success_rate"] < 0.9]
    dips = f"{len(low)} of {len(after)}" + (f" (lowest {min(low):.0%})" if low else "")
    cells = [
        summary["mission"],
        run.name,
        f"{summary['wall_s']:,.0f} s",
        f"{summary['cpu_s']:,.0f} s",
        f"{first[0]:.0f} s",
        f"{rate * 1e3:.2f} ms ({len(regular)} batches)",
        f"{sum(extra) / len(extra):.1f} s ({len(extra)} refits)" if extra else "-",
        fits,
        f"{summary['final_success_rate']:.0%}",
        str(summary["training_violation_episodes"]),
        dips,
    ]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run directories of 'flightlab train'")
    args = ap.parse_args()
    for run in args.runs:
        for name in ("summary.json", "episodes.jsonl", "evals.jsonl"):
            if not (run / name).is_file():
                ap.error(f"{run}: no {name}; give the directory of a finished 'flightlab train'")
    print(
        "| mission | run | wall time | CPU time | first batch | regular batches, per step "
        "| per refit | fits | last actor | episodes with a violation "
        "| evaluations below 90 % after 90 % |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for run in args.runs:
        print(row(run))


if __name__ == "__main__":
    main()
