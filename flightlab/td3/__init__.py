"""TD3 (Fujimoto et al., 2018), written to read like a reference implementation.

Twin critics with the minimum target, target policy smoothing with clipped Gaussian noise,
delayed policy and target updates, exploration noise. Actions live in ``[-1, 1]^(2N)`` inside the
learner and are mapped to the mission's bounds at the edge (:func:`to_action`).

One job per module:

- :mod:`flightlab.td3.reference`: the networks, :class:`ReferenceTD3` (the algorithm with
  autograd, as cleanrl writes it) and the numpy :class:`InferenceActor` for the control loop;
- :mod:`flightlab.td3.fast`: :class:`TD3`, the learner training uses: the reference's update with
  hand-written gradients (:mod:`flightlab.td3.gradients`) over flat buffers, or compiled
  (``td3.compile``), tested against the reference;
- :mod:`flightlab.td3.buffer`: the :class:`ReplayBuffer`, its :class:`Batch` (which action of
  a transition the critic learns from is explained there) and the :class:`NStepWriter` of
  n-step returns (``td3.n_step``);
- :mod:`flightlab.td3.actions`: :class:`ExplorationNoise`, :func:`to_action`, :func:`from_action`.

Example::

    agent = TD3(obs_dim, act_dim, TD3Config())
    metrics = agent.update(buffer.sample(256, rng))    # {"losses/qf1_loss": ..., ...}
    actor = agent.inference_actor()                    # numpy, cheap per tick
"""

from __future__ import annotations

from flightlab.td3.actions import ExplorationNoise, from_action, to_action
from flightlab.td3.buffer import Batch, NStepWriter, ReplayBuffer
from flightlab.td3.fast import TD3
from flightlab.td3.reference import Actor, InferenceActor, ReferenceTD3, TwinCritic

__all__ = [
    "NStepWriter",
    "TD3",
    "Actor",
    "Batch",
    "ExplorationNoise",
    "InferenceActor",
    "ReferenceTD3",
    "ReplayBuffer",
    "TwinCritic",
    "from_action",
    "to_action",
]
