"""The replay buffer, its typed mini-batch, and the writer of n-step transitions.

The buffer stores the policy's **proposal** and the action actually **executed** after the
safety chain. By default (``td3.learn_from: proposed``) the critic learns Q of the proposal: the
chain is part of the environment, so the actor's gradient is taken where the critic has data
and proposals are valued by what they lead to once filtered, at the cost of a Q that holds only
for that chain. ``learn_from: executed`` learns Q of the executed action instead: the plain
environment's value, shared by every arm and valid for data recorded on real vehicles whatever
chain flew them. Each row also holds how many steps it spans (:class:`NStepWriter`).

Example::

    buffer = ReplayBuffer(200_000, obs_dim, act_dim)
    buffer.add(obs, executed, proposed, reward, next_obs, terminated)  # leading dim: envs
    batch = buffer.sample(256, np.random.default_rng(0))             # a Batch of tensors
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import NamedTuple

import numpy as np
import torch

#: At most this many bytes of rows gathered at once by :meth:`ReplayBuffer.sample_many`.
SAMPLE_BYTES = 4 << 20


class Batch(NamedTuple):
    """A mini-batch of transitions (torch tensors, float32)."""

    obs: torch.Tensor
    action: torch.Tensor  # executed, in [-1, 1]
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor  # 1.0 where s' is terminal (no bootstrap); truncation is not
    #: The executed action, and each transition's weight in the actor's behaviour-cloning term
    #: (``td3.intervention_bc`` where the chain changed the policy's proposal, plus
    #: ``td3.demo_bc`` on the expert's demonstrations); filled only when that term is on.
    executed: torch.Tensor | None = None
    bc_weight: torch.Tensor | None = None
    #: Steps k from s to s' (``td3.n_step`` transitions: r is the discounted sum of k rewards and
    #: the target bootstraps with gamma^k); None: one step each.
    steps: torch.Tensor | None = None

    def discount(self, gamma: float) -> torch.Tensor:
        """gamma^k (1 - terminated): the weight of Q'(s') in the target."""
        return Batch.discount_of(self.terminated, self.steps, gamma)

    @staticmethod
    def discount_of(
        terminated: torch.Tensor, steps: torch.Tensor | None, gamma: float
    ) -> torch.Tensor:
        """:meth:`discount` from the fields it reads (what a compiled update traces)."""
        g = gamma if steps is None else gamma**steps
        return g * (1.0 - terminated)


class ReplayBuffer:
    """A ring buffer of transitions, numpy-backed.

    All fields of a transition sit in one row of one array (``obs``, ``action`` ... are column
    views of it), so a mini-batch is one gather of rows: sampling 256 of 100,000 transitions took
    about 60 us as six gathers from six arrays, and about 15 us as one.
    """

    _FIELDS = ("obs", "next_obs", "action", "proposed", "reward", "terminated", "steps")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.capacity = int(capacity)
        #: Each field's width in a row, in ``_FIELDS`` order (a checkpoint's layout).
        self._widths = [obs_dim, obs_dim, act_dim, act_dim, 1, 1, 1]
        self._rows = np.zeros((capacity, sum(self._widths)), np.float32)
        self._cols: dict[str, slice] = {}
        start = 0
        for name, w in zip(self._FIELDS, self._widths):
            self._cols[name] = slice(start, start + w)
            start += w
        #: Each field's columns: an index for the scalar fields, a slice for the vectors.
        self._keys: dict[str, slice | int] = {
            name: s.start if name in ("reward", "terminated", "steps") else s
            for name, s in self._cols.items()
        }
        self.obs = self._rows[:, self._cols["obs"]]
        self.next_obs = self._rows[:, self._cols["next_obs"]]
        self.action = self._rows[:, self._cols["action"]]
        self.proposed = self._rows[:, self._cols["proposed"]]
        self.reward = self._rows[:, self._cols["reward"].start]
        self.terminated = self._rows[:, self._cols["terminated"].start]
        self.steps = self._rows[:, self._cols["steps"].start]
        self.pos = 0
        self.full = False
        #: Rows ``[0, protected)`` are kept for good: the ring wraps around after them.
        self.protected = 0
        #: Whether any row added spans more than one step (mini-batches then carry ``steps``).
        self.multi_step = False
        #: Rows added so far, over all turns of the ring (:meth:`rows_since`).
        self.added = 0

    def protect(self) -> None:
        """Keep every row added so far for good (the expert's demonstrations, for
        ``td3.demo_bc``): once full, the ring overwrites only the rows after them."""
        if self.full or len(self) >= self.capacity:
            raise ValueError(
                f"{len(self)} rows to keep leave no room in a buffer of {self.capacity}"
            )
        self.protected = len(self)

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        proposed: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        steps: np.ndarray | int = 1,
    ) -> None:
        """Add a batch of transitions (leading dimension: environments), in order; ``steps``:
        how many steps each spans (:class:`NStepWriter`)."""
        k = len(obs)
        block = np.empty((k, self._rows.shape[1]), np.float32)
        steps = np.broadcast_to(np.asarray(steps, np.float32), (k,))
        self.multi_step = self.multi_step or bool((steps != 1.0).any())
        values = (obs, next_obs, action, proposed, reward, terminated, steps)
        for name, value in zip(self._FIELDS, values):
            block[:, self._cols[name]] = np.asarray(value, np.float32).reshape(k, -1)
        done = 0
        while done < k:  # one copy per stretch of rows up to the end of the ring
            n = min(k - done, self.capacity - self.pos)
            self._rows[self.pos : self.pos + n] = block[done : done + n]
            self.pos += n
            done += n
            if self.pos == self.capacity:
                self.pos, self.full = self.protected, True
        self.added += k

    def rows_since(self, count: int) -> list[tuple[int, int]]:
        """The ranges ``[start, stop)`` of rows that the adds after the first ``count`` rows
        (:attr:`added`) wrote, in order; every filled row once they went around the ring."""
        ring = self.capacity - self.protected
        if self.added - count >= ring:
            return [(0, len(self))]
        out, i = [], count
        while i < self.added:
            if i < self.capacity:
                stop = min(self.added, self.capacity)
                out.append((i, stop))
            else:
                off = (i - self.capacity) % ring
                stop = i + min(self.added - i, ring - off)
                out.append((self.protected + off, self.protected + off + stop - i))
            i = stop
        return out

    def sample(
        self,
        n: int,
        rng: np.random.Generator,
        action: str = "executed",
        bc: tuple[float, float] | None = None,
    ) -> Batch:
        """A uniform mini-batch; ``action``: which stored action fills ``Batch.action``
        (``executed`` or ``proposed``); ``bc = (beta_intervention, beta_demo)``: also fill
        ``Batch.executed`` and ``Batch.bc_weight``, ``beta_intervention`` where executed and
        proposed differ by more than 1e-6 plus ``beta_demo`` on the protected rows."""
        idx = rng.integers(0, len(self), n)
        rows = self._rows.take(idx, axis=0)  # the method: 1.5 us less than np.take here
        return self._batch(rows, idx, action, bc)

    def sample_many(
        self,
        count: int,
        n: int,
        rng: np.random.Generator,
        action: str = "executed",
        bc: tuple[float, float] | None = None,
    ) -> Iterator[Batch]:
        """``count`` mini-batches, the ones ``count`` calls of :meth:`sample` would give.

        numpy's bounded integers keep their spare 32 bits in the generator's state, so one draw
        of ``(count, n)`` indices is ``count`` draws of ``n`` (tested); the rows of up to
        :data:`SAMPLE_BYTES` of batches are gathered at once (for a step's 20 updates about 1 %
        faster than one ``sample`` per update, docs/benchmarks.md). The buffer must not change
        while the batches are taken."""
        per = max(1, SAMPLE_BYTES // (n * self._rows.itemsize * self._rows.shape[1]))
        for start in range(0, count, per):
            k = min(per, count - start)
            idx = rng.integers(0, len(self), (k, n))
            rows = self._rows.take(idx.reshape(-1), axis=0).reshape(k, n, -1)
            for j in range(k):
                yield self._batch(rows[j], idx[j], action, bc)

    def _batch(
        self,
        rows: np.ndarray,
        idx: np.ndarray,
        action: str,
        bc: tuple[float, float] | None,
    ) -> Batch:
        """The mini-batch of gathered ``rows`` (the buffer's rows ``idx``)."""
        # Column views taken in numpy and wrapped: the same tensors as slicing a wrapped block,
        # at half the cost per field.
        col = {name: torch.from_numpy(rows[:, key]) for name, key in self._keys.items()}
        executed, proposed = col["action"], col["proposed"]
        extra: tuple = (None, None)
        if bc is not None:
            changed = ((executed - proposed).abs().amax(dim=1) > 1e-6).float()
            demo = torch.from_numpy(idx < self.protected).float()
            extra = (executed, bc[0] * changed + bc[1] * demo)
        return Batch(
            col["obs"],
            executed if action == "executed" else proposed,
            col["reward"],
            col["next_obs"],
            col["terminated"],
            *extra,
            col["steps"] if self.multi_step else None,
        )

    def state_dict(self, rows: bool = True) -> dict:
        """The filled rows as one tensor (loadable with ``weights_only=True``), each field's
        width in them, and the position; without the rows if not ``rows`` (a checkpoint that
        keeps them apart, :class:`flightlab.train_checkpoint.ReplayFiles`). One contiguous copy
        of the rows: at 200,000 transitions 10 ms, against 34 ms for a copy of each field's
        column view."""
        state = {
            "widths": list(self._widths),
            "pos": self.pos,
            "full": self.full,
            "protected": self.protected,
            "added": self.added,
        }
        if rows:
            state["rows"] = torch.from_numpy(self._rows[: len(self)].copy())
        return state

    def storage(self) -> np.ndarray:
        """The ring's rows ``(capacity, width)`` float32, in place (not a copy): rows
        ``[0, len)`` are filled; each field's columns in ``_FIELDS`` order."""
        return self._rows

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict` (or from the per-field arrays of older checkpoints)."""
        n = self._load_rows(d) if "rows" in d else self._load_fields(d)
        self.pos, self.full = int(d["pos"]), bool(d["full"])
        self.protected = int(d.get("protected", 0))
        self.multi_step = bool((self.steps[:n] != 1.0).any())
        if self.full and n < self.capacity:  # a larger buffer than the saved one: not full yet
            self.pos, self.full = n, False
        # The saved count where it puts the next row at pos; else (older checkpoints, another
        # capacity) a count that does, which is all rows_since needs of it.
        added, ring = int(d.get("added", -1)), self.capacity - self.protected
        fits = (
            added >= self.capacity and (added - self.capacity) % ring == self.pos - self.protected
            if self.full
            else added == self.pos
        )
        self.added = (
            added
            if fits
            else (self.capacity + self.pos - self.protected if self.full else self.pos)
        )

    def _load_rows(self, d: dict) -> int:
        """The rows of :meth:`state_dict`; returns how many."""
        rows = d["rows"]
        if len(rows) > self.capacity or list(d["widths"]) != self._widths:
            raise ValueError(
                f"a buffer of {len(rows)} rows of fields {list(d['widths'])} wide does not fit "
                f"{self.capacity} rows of fields {self._widths} wide"
            )
        self._rows[: len(rows)] = rows.numpy() if isinstance(rows, torch.Tensor) else rows
        return len(rows)

    def _load_fields(self, d: dict) -> int:
        """The per-field arrays of older checkpoints; returns how many rows."""
        n = len(d["obs"])
        if n > self.capacity or tuple(d["obs"].shape[1:]) != self.obs.shape[1:]:
            raise ValueError(
                f"a buffer of {n} x {tuple(d['obs'].shape[1:])} does not fit "
                f"{self.capacity} x {self.obs.shape[1:]}"
            )
        for key in self._FIELDS:
            if key == "steps" and key not in d:  # saved before n-step transitions: one step
                self.steps[:n] = 1.0
                continue
            v = d[key]
            getattr(self, key)[:n] = v.numpy() if isinstance(v, torch.Tensor) else v
        return n


class NStepWriter:
    """Folds each environment's steps into n-step transitions for a :class:`ReplayBuffer`.

    The transition from step t holds s_t, a_t (executed and proposed), the discounted sum
    r_t + gamma r_(t+1) + ... + gamma^(k-1) r_(t+k-1), s' = s_(t+k) and whether s_(t+k) is
    terminal, with k = n, or fewer where the episode ended (terminated or truncated) first. The
    critic's target is then r + gamma^k (1 - terminated) Q'(s'). With n = 1 every step is written
    as it comes.

    Example::

        writer = NStepWriter(buffer, n=3, gamma=0.99, n_envs=20)
        writer.add(envs, obs, executed, proposed, reward, next_obs, terminated, done)
    """

    def __init__(self, buffer: ReplayBuffer, n: int, gamma: float, n_envs: int) -> None:
        self.buffer = buffer
        self.n = int(n)
        self.gamma = float(gamma)
        self._queue: list[list[tuple]] = [[] for _ in range(n_envs)]

    def add(
        self,
        envs: np.ndarray,
        obs: np.ndarray,
        action: np.ndarray,
        proposed: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
        done: np.ndarray,
    ) -> None:
        """One step of the environments ``envs``; ``done``: where their episode ended."""
        if self.n == 1:
            self.buffer.add(obs, action, proposed, reward, next_obs, terminated)
            return
        rows: list[tuple] = []
        for k, e in enumerate(envs):
            queue = self._queue[e]
            queue.append((obs[k], action[k], proposed[k], float(reward[k])))
            if done[k]:
                while queue:  # the episode's last steps, each up to its end
                    rows.append(self._fold(queue, next_obs[k], terminated[k]))
                    queue.pop(0)
            elif len(queue) == self.n:
                rows.append(self._fold(queue, next_obs[k], 0.0))
                queue.pop(0)
        if rows:
            cols = list(zip(*rows))
            self.buffer.add(*(np.stack(c) for c in cols[:6]), steps=np.array(cols[6]))

    def _fold(self, queue: list[tuple], next_obs: np.ndarray, terminated: float) -> tuple:
        ret = sum(self.gamma**i * r for i, (*_, r) in enumerate(queue))
        obs, action, proposed, _ = queue[0]
        return (obs, action, proposed, ret, next_obs, float(terminated), len(queue))
