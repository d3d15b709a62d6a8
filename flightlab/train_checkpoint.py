"""A training run's checkpoint: what :meth:`Trainer.save` writes to ``checkpoint.pt`` and how a run
resumes from it (:meth:`Trainer.load`), or a learner starts from another run's
(:meth:`Trainer.restore_learner`, ``flightlab train --from-runs --init``).

The replay buffer's rows live beside ``checkpoint.pt`` in two files used in turn
(:class:`ReplayFiles`): each checkpoint brings the older one up to date in place, writing only
the rows added since that file was last written, and names it. At 200,000 transitions a
checkpoint then writes about 2.5 MB of rows instead of 58 MB.

Example::

    save(trainer)            # replay-a.rows or replay-b.rows, then checkpoint.pt atomically
    load(trainer)            # the same trainer, as it was at that checkpoint
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch

from flightlab.errors import ConfigError, DataError
from flightlab.learned_policy import CHECKPOINT_VERSION, load_training_checkpoint, torch_save_atomic
from flightlab.td3.average import WeightAverage

if TYPE_CHECKING:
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
    replay: ReplayFiles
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


class ReplayFiles:
    """A run's replay rows on disk, in two files beside ``checkpoint.pt`` used in turn.

    :meth:`write` brings the file that the checkpoint on disk does not name up to date in place
    (the rows added since it was last written; all of them where its content is unknown) and
    returns the buffer's state naming it; :meth:`committed` records that a checkpoint naming it
    is on disk. A kill while a file is written leaves the other one, which the checkpoint on
    disk names, as that checkpoint counted it."""

    NAMES = ("replay-a.rows", "replay-b.rows")

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = Path(out_dir)
        #: ``ReplayBuffer.added`` when each file was last written; None: content unknown.
        self.synced: list[int | None] = [None, None]
        #: The file the checkpoint on disk names (None: none yet, or the rows in it).
        self.current: int | None = None

    def write(self, buffer: ReplayBuffer) -> dict:
        """Write the other file's stale rows; the buffer's state for the checkpoint."""
        k = 1 if self.current == 0 else 0
        since = self.synced[k]
        self.synced[k] = None  # until written whole
        ranges = [(0, len(buffer))] if since is None else buffer.rows_since(since)
        rows = buffer.storage()
        fd = os.open(self.out_dir / self.NAMES[k], os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if since is None:
                os.ftruncate(fd, 0)
            for start, stop in ranges:
                view = memoryview(rows[start:stop]).cast("B")
                offset = start * rows.strides[0]
                while view:  # pwrite may write less than asked
                    n = os.pwrite(fd, view, offset)
                    view, offset = view[n:], offset + n
        finally:
            os.close(fd)
        self.synced[k] = buffer.added
        state = buffer.state_dict(rows=False)
        return state | {"file": self.NAMES[k], "rows": len(buffer)}

    def committed(self, state: dict) -> None:
        """A checkpoint holding ``state`` (from :meth:`write`) is on disk."""
        self.current = self.NAMES.index(state["file"])

    def resumed(self, state: dict) -> None:
        """The run resumed from a checkpoint with buffer ``state``: its file is current, and
        both are written whole next (the other one may have been cut short by the kill; the
        buffer may count its rows anew, resumed into another ``td3.buffer_size``)."""
        self.synced = [None, None]
        self.current = self.NAMES.index(state["file"]) if "file" in state else None


def read_replay(state: dict, run_dir: Path) -> dict:
    """A checkpoint's buffer state with its rows read from the replay file it names (states
    that hold their rows are returned as they are)."""
    if "file" not in state:
        return state
    name = str(state["file"])
    if name not in ReplayFiles.NAMES:
        raise DataError(f"{run_dir / 'checkpoint.pt'}: names an unknown replay file {name!r}")
    path, n, width = run_dir / name, int(state["rows"]), sum(int(w) for w in state["widths"])
    rows = np.empty((n, width), np.float32)
    try:
        with open(path, "rb") as fh:
            got = fh.readinto(memoryview(rows).cast("B"))
    except FileNotFoundError:
        got = -1
    if got != rows.nbytes:
        raise DataError(
            f"{path}: {'missing' if got < 0 else f'{got} bytes'}, the checkpoint beside it "
            f"counts {n} rows ({rows.nbytes} bytes); the run directory is incomplete"
        )
    return state | {"rows": rows}


def save(tr: Trainer) -> None:
    """Write the replay's rows (:class:`ReplayFiles`), then ``checkpoint.pt`` atomically (actor,
    critics, targets, optimisers, the replay's state, counters, random state; the CBF lives
    beside it in ``cbf.pt``, also written atomically)."""
    buffer_state = tr.replay.write(tr.buffer)
    torch_save_atomic(checkpoint_dict(tr, buffer_state), tr.out_dir / "checkpoint.pt")
    tr.replay.committed(buffer_state)


def checkpoint_dict(tr: Trainer, buffer_state: dict) -> dict:
    """What ``checkpoint.pt`` holds, with the replay buffer's state ``buffer_state``."""
    return {
        "format_version": CHECKPOINT_VERSION,
        "mission": tr.base.to_data(),
        "arm": tr.arm,
        "seed": tr.seed,
        "td3": tr.agent.state_dict(),
        "buffer": buffer_state,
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
    }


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
    tr.replay.resumed(d["buffer"])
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
        tr.buffer.load_state_dict(read_replay(d["buffer"], source.parent))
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
