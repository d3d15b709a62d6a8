"""A training run's checkpoint: what :meth:`Trainer.save` writes to ``checkpoint.pt`` and how a run
resumes from it (:meth:`Trainer.load`), or a learner starts from another run's
(:meth:`Trainer.restore_learner`, ``flightlab train --from-runs --init``).

Example::

    save(trainer)            # checkpoint.pt, atomically
    load(trainer)            # the same trainer, as it was at that checkpoint
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import torch

from flightlab.errors import ConfigError, DataError
from flightlab.learned_policy import CHECKPOINT_VERSION, load_training_checkpoint, torch_save_atomic
from flightlab.td3.average import WeightAverage

if TYPE_CHECKING:
    import numpy as np

    from flightlab.mission import Mission
    from flightlab.settings.learning import TD3Config, Training
    from flightlab.td3 import TD3, ReplayBuffer
    from safety.learned_aggregate import RuntimeWindow


class Trainer(Protocol):
    """What a checkpoint holds of a training run (:class:`flightlab.train.Trainer`)."""

    base: Mission
    arm: str
    seed: int
    out_dir: Path
    cfg: TD3Config
    tcfg: Training
    n_obs: int
    n_act: int
    agent: TD3
    buffer: ReplayBuffer
    rng: np.random.Generator
    episodes: list[dict[str, Any]]
    evals: list[dict[str, Any]]
    total_steps: int
    batches: int
    refits: int
    wall_s: float
    cpu_s: float
    window: RuntimeWindow | None
    window_init: tuple[np.ndarray, np.ndarray] | None
    demo_transitions: int
    best_actor: dict | None
    best_score: tuple[float, float]
    average: WeightAverage | None
    goto_rate: float | None
    goto_fit: int | None


def save(tr: Trainer) -> None:
    """Write ``checkpoint.pt`` atomically (actor, critics, targets, optimisers, replay, counters,
    random state; the CBF lives beside it in ``cbf.pt``, also written atomically)."""
    torch_save_atomic(
        {
            "format_version": CHECKPOINT_VERSION,
            "mission": tr.base.to_data(),
            "arm": tr.arm,
            "seed": tr.seed,
            "td3": tr.agent.state_dict(),
            "buffer": tr.buffer.state_dict(),
            "rng": tr.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "total_steps": tr.total_steps,
            "batches": tr.batches,
            "refits": tr.refits,
            "n_episodes": len(tr.episodes),
            "wall_s": tr.wall_s,
            "cpu_s": tr.cpu_s,
            "obs_dim": tr.n_obs,
            "act_dim": tr.n_act,
            "demo_transitions": tr.demo_transitions,
            "best_actor": tr.best_actor,
            "actor_average": None if tr.average is None else tr.average.state_dict(),
            "best_score": list(tr.best_score),
            "n_evals": len(tr.evals),
            "goto_rate": tr.goto_rate,
            "goto_fit": tr.goto_fit,
            "window_states": None
            if tr.window is None or not len(tr.window)
            else torch.from_numpy(tr.window.states.copy()),
            "window_actions": None
            if tr.window is None or not len(tr.window)
            else torch.from_numpy(tr.window.actions.copy()),
        },
        tr.out_dir / "checkpoint.pt",
    )


def load(tr: Trainer) -> None:
    """Resume from ``checkpoint.pt`` and the episodes it had recorded."""
    path = tr.out_dir / "checkpoint.pt"
    d = load_training_checkpoint(path)
    if d.get("arm") != tr.arm or d.get("seed") != tr.seed:
        raise ConfigError(
            "--resume",
            f"{path} is arm {d.get('arm')} seed {d.get('seed')}; asked arm {tr.arm} seed {tr.seed}",
        )
    shape = (int(d["obs_dim"]), int(d["act_dim"]), tuple(d["mission"]["td3"]["hidden"]))
    if shape != (tr.n_obs, tr.n_act, tuple(tr.cfg.hidden)):
        raise ConfigError(
            "--resume",
            f"{path} was trained on another mission shape or network size; resume with "
            "the mission it was started with",
        )
    episodes_file = tr.out_dir / "episodes.jsonl"
    if not episodes_file.is_file():
        raise DataError(f"{episodes_file}: missing; the run directory is incomplete")
    restore_learner(tr, d, path)
    tr.demo_transitions = int(d.get("demo_transitions", 0))
    if (tr.cfg.demo_bc > 0) != (tr.buffer.protected > 0):
        raise ConfigError(
            "td3.demo_bc",
            f"is {tr.cfg.demo_bc}, but {path} was trained with it "
            f"{'on' if tr.buffer.protected else 'off'} (the demonstrations are kept in the "
            "replay only when it is on from the start); resume with the run's own setting",
        )
    tr.best_actor = d.get("best_actor")
    if d.get("actor_average") is not None:
        tr.average = WeightAverage(tr.agent.actor, tr.tcfg.average_updates)
        tr.average.load_state_dict(d["actor_average"])
    tr.goto_rate = d.get("goto_rate")
    tr.goto_fit = d.get("goto_fit")  # None where the checkpoint lacks it: measured at the end
    tr.best_score = tuple(d.get("best_score", (-1.0, -float("inf"))))  # type: ignore[assignment]
    if d.get("window_states") is not None:
        tr.window_init = (d["window_states"].numpy(), d["window_actions"].numpy())
    lines = episodes_file.read_text().splitlines()
    tr.episodes = [json.loads(x) for x in lines[: int(d["n_episodes"])]]
    evals_file = tr.out_dir / "evals.jsonl"
    lines = evals_file.read_text().splitlines() if evals_file.is_file() else []
    tr.evals = [json.loads(x) for x in lines[: int(d.get("n_evals", 0))]]
    rewrite_episodes(tr)


def restore_learner(tr: Trainer, d: dict, source: Path) -> None:
    """Networks, optimisers, replay, random state and counters from a loaded checkpoint."""
    try:
        tr.agent.load_state_dict(d["td3"])
        tr.buffer.load_state_dict(d["buffer"])
    except (RuntimeError, ValueError, KeyError) as err:
        raise DataError(f"{source}: does not fit this mission's learner ({err})") from None
    tr.rng.bit_generator.state = d["rng"]
    torch.set_rng_state(d["torch_rng"])
    tr.total_steps, tr.batches = int(d["total_steps"]), int(d["batches"])
    tr.refits, tr.wall_s = int(d["refits"]), float(d["wall_s"])
    tr.cpu_s = float(d.get("cpu_s", 0.0))


def rewrite_episodes(tr: Trainer) -> None:
    """``episodes.jsonl`` and ``evals.jsonl`` cut back to what the checkpoint counts (a run
    killed after appending a batch but before its checkpoint resumes without that batch)."""
    for name, rows in (("episodes.jsonl", tr.episodes), ("evals.jsonl", tr.evals)):
        tmp = tr.out_dir / f".{name}.tmp"
        tmp.write_text("".join(json.dumps(e) + "\n" for e in rows))
        os.replace(tmp, tr.out_dir / name)
