"""Safety layers, all of one shape, and the chain that applies them in order.

A layer holds configuration; ``filter(state, action)`` takes the joint state ``(N, 3)`` and the
proposed action ``(N, 2)`` and returns :class:`Filtered`: the action it lets through, a reason
code (``"pass"`` when it changed nothing) and details (numbers for the records). A failure inside a
layer is reported as a reason code with a defined fallback action, never printed or raised.

``filter_batch(states, actions)`` is the same layer over a batch of E environments, states
``(E, N, 3)`` and actions ``(E, N, 2)``, returning :class:`BatchFiltered` (the actions and one
reason per environment). It gives what ``filter`` gives each environment (exactly, or to the
solver's tolerance for the CBF-QP; tested), in one vectorised pass: training steps its
environments through it. The control loop, which records each layer's details, calls ``filter``.

Example::

    chain = SafetyChain([Bounds(low, high)])
    result = chain.apply(obs.state, proposed)
    result.action, result.steps[0].reason
    batch = chain.apply_batch(states, proposals)     # (E, N, 3), (E, N, 2)
    batch.action, batch.reasons[0]                   # (E, N, 2); the first layer's (E,) reasons
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

PASS = "pass"


class Filtered(NamedTuple):
    """What a layer let through: the action, why it changed it (``"pass"``: it did not), details."""

    action: np.ndarray
    reason: str = PASS
    details: Mapping[str, float] = {}

    @property
    def intervened(self) -> bool:
        """True if the layer changed the action or flagged it."""
        return self.reason != PASS


class BatchFiltered(NamedTuple):
    """What a layer let through for each of E environments: actions ``(E, N, 2)`` and reasons
    ``(E,)`` (an object array of reason codes, ``"pass"`` where it changed nothing)."""

    action: np.ndarray
    reason: np.ndarray


def passed(n_envs: int) -> np.ndarray:
    """``(n_envs,)`` reasons, all ``"pass"``."""
    return np.full(n_envs, PASS, dtype=object)


class SafetyLayer(Protocol):
    """One layer of the chain."""

    name: str

    def reset(self) -> None:
        """Forget per-episode state (warm starts, counters)."""
        ...

    def filter(self, state: np.ndarray, action: np.ndarray) -> Filtered:
        """Filter the proposed ``action`` ``(N, 2)`` at ``state`` ``(N, 3)``."""
        ...

    def filter_batch(self, states: np.ndarray, actions: np.ndarray) -> BatchFiltered:
        """Filter proposals ``(E, N, 2)`` at states ``(E, N, 3)``, environment by environment
        as :meth:`filter` would."""
        ...


class Passthrough:
    """Lets every action through unchanged."""

    name = "passthrough"

    def reset(self) -> None:
        """Nothing to forget."""

    def filter(self, state: np.ndarray, action: np.ndarray) -> Filtered:
        """Return ``action`` untouched."""
        return Filtered(action)

    def filter_batch(self, states: np.ndarray, actions: np.ndarray) -> BatchFiltered:
        """Return ``actions`` untouched."""
        return BatchFiltered(actions, passed(len(actions)))


class Bounds:
    """Clips the action into the action bounds; reason ``"clipped"`` when it had to."""

    name = "bounds"

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low = np.asarray(low, dtype=float)
        self.high = np.asarray(high, dtype=float)

    def reset(self) -> None:
        """Nothing to forget."""

    def filter(self, state: np.ndarray, action: np.ndarray) -> Filtered:
        """Clip ``action`` into ``[low, high]``; non-finite entries become 0 (stop)."""
        finite = np.isfinite(action)
        a = np.where(finite, action, 0.0)
        out = np.clip(a, self.low, self.high)
        if not finite.all():
            return Filtered(out, "non_finite", {"moved": float(np.linalg.norm(out - a))})
        if np.array_equal(out, action):
            return Filtered(action)
        return Filtered(out, "clipped", {"moved": float(np.linalg.norm(out - action))})

    def filter_batch(self, states: np.ndarray, actions: np.ndarray) -> BatchFiltered:
        """:meth:`filter` for each environment, vectorised."""
        finite = np.isfinite(actions)
        a = np.where(finite, actions, 0.0)
        out = np.clip(a, self.low, self.high)
        reason = passed(len(actions))
        reason[(out != actions).reshape(len(actions), -1).any(axis=1)] = "clipped"
        reason[~finite.reshape(len(actions), -1).all(axis=1)] = "non_finite"
        return BatchFiltered(out, reason)


@dataclass(frozen=True)
class LayerStep:
    """One layer's part in one tick."""

    name: str
    action: np.ndarray
    reason: str
    details: Mapping[str, float]
    time_s: float

    @property
    def intervened(self) -> bool:
        """True if this layer changed or flagged the action."""
        return self.reason != PASS


@dataclass(frozen=True)
class ChainResult:
    """The outcome of the whole chain for one tick: each layer's step and the final action."""

    action: np.ndarray
    steps: tuple[LayerStep, ...]


@dataclass(frozen=True)
class BatchChainResult:
    """The chain's outcome for E environments: the final actions ``(E, N, 2)`` and each layer's
    reasons ``(E,)``, in the chain's order (``names``)."""

    action: np.ndarray
    names: tuple[str, ...]
    reasons: tuple[np.ndarray, ...]

    def interventions(self, env: int) -> list[str]:
        """``"layer:reason"`` of every layer that changed or flagged environment ``env``'s action."""
        return [f"{n}:{r[env]}" for n, r in zip(self.names, self.reasons) if r[env] != PASS]


class SafetyChain:
    """Applies its layers in order, timing each one."""

    def __init__(self, layers: Sequence[SafetyLayer]) -> None:
        self.layers = tuple(layers)
        names = [layer.name for layer in self.layers]
        # Two layers of one kind get numbered names so their records stay apart.
        self.names = tuple(
            f"{n}{names[:i].count(n)}" if names.count(n) > 1 else n for i, n in enumerate(names)
        )

    def reset(self) -> None:
        """Reset every layer (start of an episode)."""
        for layer in self.layers:
            layer.reset()

    def apply(self, state: np.ndarray, action: np.ndarray) -> ChainResult:
        """Run the proposed ``action`` through every layer."""
        steps = []
        a = action
        for name, layer in zip(self.names, self.layers):
            t0 = time.perf_counter()
            out = layer.filter(state, a)
            steps.append(
                LayerStep(name, out.action, out.reason, out.details, time.perf_counter() - t0)
            )
            a = out.action
        return ChainResult(a, tuple(steps))

    def apply_batch(self, states: np.ndarray, actions: np.ndarray) -> BatchChainResult:
        """Run proposals ``(E, N, 2)`` at states ``(E, N, 3)`` through every layer's
        ``filter_batch``."""
        a = np.asarray(actions, float)
        reasons = []
        for layer in self.layers:
            out = layer.filter_batch(states, a)
            reasons.append(out.reason)
            a = out.action
        return BatchChainResult(a, self.names, tuple(reasons))
