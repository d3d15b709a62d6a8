"""The figures of a training run: its progress line per batch and the results in ``summary.json``.

Example::

    figures = run_figures(episodes, final_evals, best_evals, evals_during, success_window=20)
    figures["final_success_rate"], figures["eval_episodes_to_90"]
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safety.constraints import CONSTRAINT_TYPES


def first_window_at(successes: list[bool], window: int, level: float = 0.9) -> int | None:
    """The first episode count k at which episodes ``k - window .. k`` succeeded ``level``."""
    succ = np.asarray(successes, float)
    for k in range(window, len(succ) + 1):
        if succ[k - window : k].mean() >= level:
            return k
    return None


def run_figures(
    episodes: list[dict],
    evals: list[dict],
    best_evals: list[dict],
    during: list[dict],
    success_window: int,
) -> dict[str, Any]:
    """Training violations, the last and the best actors' final evaluations (episode metrics of
    each), and the deterministic evaluations during training (``evals.jsonl`` rows)."""
    totals = dict.fromkeys(CONSTRAINT_TYPES, 0)
    for e in episodes:
        for kind, v in e["violations"].items():
            totals[kind] += v
    return {
        "training_violations": totals,
        "training_violation_episodes": int(sum(any(e["violations"].values()) for e in episodes)),
        "final_success_rate": float(np.mean([e["success"] for e in evals])),
        "best_actor_success_rate": float(np.mean([e["success"] for e in best_evals])),
        "eval_violations": {
            k: int(sum(e["violations"][k] for e in evals)) for k in CONSTRAINT_TYPES
        },
        "episodes_to_90": first_window_at([e["success"] for e in episodes], success_window),
        # The deterministic actor during training: the first evaluation at 90 % or more, and
        # the last one.
        "eval_episodes_to_90": next(
            (e["episodes"] for e in during if e["success_rate"] >= 0.9), None
        ),
        "last_eval_success_rate": during[-1]["success_rate"] if during else None,
    }


def batch_line(
    batch: list[dict],
    window: list[dict],
    metrics: dict[str, float],
    refit: bool,
    evaluation: dict[str, Any] | None,
) -> str:
    """A flight batch in the progress line: mean return, training success over ``window``,
    violation ticks, the chain's interventions, the critic's loss, a refit, the evaluation."""
    success = np.mean([e["success"] for e in window])
    viol = sum(sum(e["violations"].values()) for e in batch)
    inter = sum(sum(e["interventions"].values()) for e in batch)
    ret = np.mean([e["return"] for e in batch])
    loss = metrics.get("losses/qf1_loss", float("nan"))
    return (
        f"return {ret:7.2f}, success(last {len(window)}) {success:4.0%}, violation ticks {viol}, "
        f"interventions {inter}, qf1 loss {loss:.3g}{', CBF refit' if refit else ''}"
        + (f", eval {evaluation['success_rate']:.0%}" if evaluation else "")
    )
