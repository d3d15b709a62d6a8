"""Training from recorded flights alone: what happens between real flight batches.

A flight's records (``flightlab/records.py``) hold every tick's state and executed action; the
mission's :class:`~flightlab.task.Task` recomputes rewards and terminations from them, exactly
as simulated training computes them, and the learner of a training checkpoint trains on them::

    summary = train_from_runs([Path("runs/flight1")], Path("runs/t/checkpoint.pt"), Path("runs/t2"))
    summary["transitions"], summary["checkpoint"]
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch

from flightlab.errors import ConfigError, DataError
from flightlab.learned_policy import load_training_checkpoint
from flightlab.mission import mission_from_data
from flightlab.records import load_records
from flightlab.train import Trainer, bc_weights
from flightlab.transitions import add_transitions


def train_from_runs(runs: list[Path], init: Path, out: Path, updates: int | None = None) -> dict:
    """Train from recorded flights alone (no simulator): what happens between real batches.

    Loads the checkpoint ``init``, adds every recorded transition of ``runs`` (the executed
    action; rewards and terminations recomputed from the mission) to its replay buffer, runs
    ``updates`` gradient updates (default: ``td3.utd`` per new transition) and writes
    ``out/checkpoint.pt``.
    """
    d = load_training_checkpoint(init)
    if out.exists() and (out.resolve() == init.parent.resolve() or any(out.iterdir())):
        raise ConfigError("--out", f"{out} is not empty (or holds --init); choose a new directory")
    mission = mission_from_data(d["mission"], f"{init}:mission")
    trainer = Trainer(mission, d["arm"], int(d["seed"]), out)
    trainer.restore_learner(d, init)
    added = 0
    for run in runs:
        rec = load_records(run)
        if rec.state.shape[1] != mission.n_agents:
            raise DataError(
                f"{run}: {rec.state.shape[1]} agents, the checkpoint's mission has "
                f"{mission.n_agents}"
            )
        added += add_transitions(trainer.buffer, mission, rec)
    if added == 0:
        raise DataError("the runs hold no transitions with executed actions")
    torch.set_num_threads(1)
    n = updates if updates is not None else max(1, int(mission.td3.utd * added))
    for _ in range(n):
        trainer.agent.update(
            trainer.buffer.sample(
                mission.td3.batch_size,
                trainer.rng,
                mission.td3.learn_from,
                bc_weights(mission.td3),
            )
        )
    out.mkdir(parents=True, exist_ok=True)
    for name in ("cbf.pt", "episodes.jsonl", "mission.json"):
        if (init.parent / name).is_file():
            shutil.copy2(init.parent / name, out / name)
    if (out / "episodes.jsonl").is_file():
        trainer.episodes = [
            json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()
        ]
    trainer.save()
    return {"transitions": added, "updates": n, "checkpoint": str(out / "checkpoint.pt")}
