"""A trained actor flying in the control loop, and the reader of the training checkpoint it
comes from.

``flightlab fly MISSION --policy runs/t/checkpoint.pt`` flies the actor its run delivers
(``training.deliver``; the one ``summary.json``'s ``final_success_rate`` judges, not the best
actor kept beside it, which was chosen under an earlier CBF fit) with numpy inference and no
exploration noise::

    policy = LearnedPolicy.from_checkpoint(mission, "runs/t/checkpoint.pt")
    action = policy.act(obs)  # (N, 2)

The checkpoint is written by :meth:`flightlab.train.Trainer.save` (through
:func:`torch_save_atomic`); this module reads it, so a flight imports no trainer.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flightlab.errors import ConfigError, DataError
from flightlab.mission import Mission
from flightlab.observation import obs_dim, observe
from flightlab.td3 import Actor, InferenceActor, to_action
from safety.learned_checkpoint import UNREADABLE_CHECKPOINT

#: Format of a training ``checkpoint.pt`` (its ``format_version``): 2 keeps the replay's rows in
#: files beside it (:class:`flightlab.train_checkpoint.ReplayFiles`), 1 held them.
CHECKPOINT_VERSION = 2
#: The formats read.
CHECKPOINT_VERSIONS = (1, 2)


def torch_save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary file beside ``path``, then rename: a reader never sees a
    half-written file (a kill leaves the old one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_training_checkpoint(path: Path) -> dict:
    """Read a training ``checkpoint.pt`` safely (``weights_only=True``: no code is unpickled);
    any unreadable, damaged or foreign file is a :class:`DataError`.

    ``torch.load`` does not check the CRC-32 that ``torch.save`` writes for each record, so a
    flipped bit in the weights would load as other weights: every record is checked first (2 ms
    for an obstacles run's 2 MB checkpoint)."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no training checkpoint here; make one with 'flightlab train'")
    try:
        with zipfile.ZipFile(p) as archive:
            damaged = archive.testzip()
        if damaged is not None:
            raise DataError(
                f"{p}: damaged (its record {damaged} fails its CRC-32 check); restore the file "
                "from a copy or train again"
            )
        d = torch.load(p, weights_only=True)
        if not isinstance(d, dict) or d.get("format_version") not in CHECKPOINT_VERSIONS:
            raise DataError(
                f"{p}: not a flightlab training checkpoint (format "
                f"{d.get('format_version') if isinstance(d, dict) else '?'})"
            )
        for key in ("mission", "arm", "seed", "td3", "buffer", "obs_dim", "act_dim"):
            d[key]  # noqa: B018 - presence check
        return d
    except DataError:
        raise
    except UNREADABLE_CHECKPOINT as err:
        first = (str(err).strip().splitlines() or [""])[0]
        raise DataError(
            f"{p}: not a flightlab training checkpoint ({type(err).__name__}: {first})"
        ) from None


def delivered_actor(d: dict) -> dict:
    """The weights of the actor a loaded training checkpoint's run delivers (``training.deliver``;
    runs made before that setting delivered the latest weights; ``average`` before its first
    update is the actor itself)."""
    deliver = d["mission"].get("training", {}).get("deliver", "actor")
    if deliver == "average" and d.get("actor_average") is not None:
        return d["actor_average"]
    return d["td3"]["actor_target" if deliver == "target" else "actor"]


class LearnedPolicy:
    """A trained actor flying in the control loop (numpy inference, no exploration noise): the
    one its run delivers (``training.deliver``)."""

    def __init__(self, mission: Mission, actor: Any) -> None:
        self.mission = mission
        self.actor = actor
        self.low, self.high = mission.actions.low, mission.actions.high
        self.step = 0

    @classmethod
    def from_checkpoint(cls, mission: Mission, path: str) -> LearnedPolicy:
        """The actor of a training ``checkpoint.pt``, checked against the mission's shape."""
        p = Path(path)
        d = load_training_checkpoint(p)
        try:
            n_obs, n_act = int(d["obs_dim"]), int(d["act_dim"])
            actor = Actor(n_obs, n_act, tuple(d["mission"]["td3"]["hidden"]))
            actor.load_state_dict(delivered_actor(d))
        except (KeyError, RuntimeError, ValueError, TypeError, EOFError) as err:
            raise DataError(
                f"{p}: not a flightlab training checkpoint ({type(err).__name__})"
            ) from None
        if (n_obs, n_act) != (obs_dim(mission), 2 * mission.n_agents):
            raise ConfigError(
                "--policy",
                f"{p} was trained for observations {n_obs} / actions "
                f"{n_act}; this mission has {obs_dim(mission)} / {2 * mission.n_agents}",
            )
        return cls(mission, InferenceActor.from_actor(actor))

    def reset(self, episode: int) -> None:
        """A new episode: its step count (in the observation when the reward charges for time)
        starts again."""
        self.step = 0

    def act(self, obs: Any) -> np.ndarray:
        """The actor's action for the observed state (one call per tick of the episode)."""
        a = self.actor(observe(self.mission, obs.state, self.step))
        self.step += 1
        return to_action(a, self.low, self.high)
