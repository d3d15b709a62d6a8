"""The learning sections of a mission: ``learned_cbf`` (the learned barrier's fit), ``td3`` and
``training`` (``flightlab train``).

Example::

    parse(TD3Config, {"batch_size": 128}, "td3").hidden     # (64, 64)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from flightlab.config import short_repr, spec
from flightlab.errors import ConfigError


@dataclass(frozen=True)
class LearnedCbf:
    """Hyperparameters of the learned CBF (``safety/learned.py``), with the paper's names.

    Sets live in the feature space of a pair of agents: the relative position of their look-ahead
    points, z = p~_j - p~_i (m). Distances there are measured in the ``p_norm``.
    """

    #: Margin demanded on the safe expert states: h >= gamma_safe.
    gamma_safe: float = spec(0.05, lo=0.0, lo_open=True)
    #: Margin demanded on the layer samples: h <= -gamma_unsafe.
    gamma_unsafe: float = spec(0.05, lo=0.0, lo_open=True)
    #: Margin demanded of the derivative condition on expert pairs, 1/s.
    gamma_exp: float = spec(0.01, lo=0.0, lo_open=True)
    #: Weight of the regulariser |theta|^2.
    lambda_theta: float = spec(1e-5, lo=0.0)
    #: Weights of the hinge terms T_s, T_u, T_e (means over their sets).
    lambda_s: float = spec(1.0, lo=0.0)
    lambda_u: float = spec(1.0, lo=0.0)
    lambda_e: float = spec(1.0, lo=0.0)
    #: Radius of the balls around expert states whose union is D, m.
    eps: float = spec(0.1, lo=0.0, lo_open=True)
    #: Width of the layer L outside D, m.
    sigma: float = spec(0.5, lo=0.0, lo_open=True)
    #: Spacing of the net X_L sampled from L (eps_bar), m.
    eps_bar: float = spec(0.04, lo=0.0, lo_open=True)
    #: The p of the p-norm balls (1, 2 or a large number for the max norm).
    p_norm: float = spec(2.0, lo=1.0)
    #: Prior Lipschitz bound L_h used to pick X_bar_safe before the fit, 1/m (checked after).
    lipschitz_h: float = spec(2.0, lo=0.0, lo_open=True)
    #: Look-ahead distance of the features, m (the same as the filter's).
    lookahead_m: float = spec(0.05, lo=0.0, hi=1.0)
    #: Hidden layer widths of the MLP (tanh).
    hidden: tuple[int, ...] = (32, 32)

    def __post_init__(self) -> None:
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise ConfigError("hidden", f"widths must be at least 1, got {list(self.hidden)}")

    #: Input scale of the network, 1/m (features are multiplied by it): sharper h for larger.
    feature_scale: float = spec(3.0, lo=0.0, lo_open=True)
    #: Adam learning rate.
    lr: float = spec(1e-2, lo=0.0, lo_open=True)
    #: Full-batch epochs of the first fit, and of each refit from the previous parameters.
    epochs: int = spec(600, lo=1)
    refit_epochs: int = spec(300, lo=1)
    #: Seed of the sampling and of the initial weights.
    seed: int = spec(0, lo=0)
    #: Held-out share of the expert episodes, for the report.
    holdout: float = spec(0.2, lo=0.0, hi=0.9)
    #: Aggregation: most recent runtime (state, action) pairs kept in X_RL.
    window: int = spec(20000, lo=1)
    #: Aggregation: a pair is near a constraint when its margin is in (0, near_m], m.
    near_m: float = spec(0.3, lo=0.0, lo_open=True)
    #: Aggregation: least cosine between the pair's feature velocity and the inward normal.
    align_min: float = spec(0.5, lo=-1.0, hi=1.0)
    #: Aggregation: the inward normal is grad h of the current learned h (``learned``, the
    #: paper's rule) or of the violated-first true constraint (``constraint``).
    align_with: Literal["learned", "constraint"] = "learned"
    #: Aggregation: pairs with an agent closer than this to B are left out, m.
    boundary_skip_m: float = spec(0.2, lo=0.0)
    #: Aggregation: at most this many selected pairs per refit.
    max_selected: int = spec(5000, lo=1)


@dataclass(frozen=True)
class TD3Config:
    """TD3 hyperparameters (the mission's ``td3`` section)."""

    #: Discount factor gamma.
    gamma: float = spec(0.99, lo=0.0, hi=1.0)
    #: Soft target update rate tau.
    tau: float = spec(0.005, lo=0.0, lo_open=True, hi=1.0)
    #: Adam learning rates of the actor and of the critics.
    actor_lr: float = spec(1e-3, lo=0.0, lo_open=True)
    critic_lr: float = spec(1e-3, lo=0.0, lo_open=True)
    #: Mini-batch size of each gradient update.
    batch_size: int = spec(256, lo=1)
    #: Hidden layer widths of the actor and of each critic.
    hidden: tuple[int, ...] = (64, 64)

    #: Std of the target policy smoothing noise sigma~ (in the [-1, 1] action space).
    policy_noise: float = spec(0.2, lo=0.0)
    #: Clip c of the smoothing noise.
    noise_clip: float = spec(0.5, lo=0.0)
    #: Critic updates per actor (and target) update.
    policy_delay: int = spec(2, lo=1)
    #: Std of the Gaussian exploration noise added to the actor's action while training.
    exploration_noise: float = spec(0.1, lo=0.0)
    #: Correlation rho of that noise from one step to the next: n_t = rho n_(t-1) + sqrt(1 -
    #: rho^2) sigma eps_t, an AR(1) (Ornstein-Uhlenbeck) process of std sigma. 0: independent
    #: per step (the paper's TD3); near 1: sustained deviations over 1/(1 - rho) steps, such as
    #: one agent giving way to the other for a while.
    exploration_correlation: float = spec(0.0, lo=0.0, hi=0.999)
    #: Replay buffer capacity, transitions.
    buffer_size: int = spec(200_000, lo=1)
    #: Environment steps of uniformly random actions before learning starts.
    learning_starts: int = spec(100, lo=0)
    #: Steps n of the n-step return the critic learns from: r_t + gamma r_(t+1) + ... +
    #: gamma^(n-1) r_(t+n-1) + gamma^n Q'(s_(t+n)), fewer steps where the episode ends first. It
    #: carries the goal's reward n steps back per update instead of one (slightly biased
    #: towards the exploring policy's returns). 1: TD3's one-step target.
    n_step: int = spec(5, lo=1, hi=64)
    #: Gradient updates per environment step (update-to-data ratio).
    utd: float = spec(1.0, lo=0.0, hi=64.0)
    #: Which action of a stored transition the critic learns Q of: ``proposed`` (the policy's own
    #: output; the chain is then part of the environment, so the actor learns proposals by what
    #: they lead to once filtered) or ``executed`` (after the safety chain: Q of the plain
    #: environment, for data recorded under another chain). See flightlab/td3/buffer.py.
    learn_from: str = "proposed"
    #: Weight beta of the actor's intervention term: on transitions where the safety chain
    #: changed the proposal, beta * mean|Q| * ||pi(s) - executed||^2 is added to the actor's loss
    #: (TD3+BC's form, Fujimoto & Gu 2021), so the actor learns to propose what the chain lets
    #: through and its proposals stay where the critic has data. 0: plain TD3.
    intervention_bc: float = spec(0.0, lo=0.0)
    #: Weight lambda of lambda * mean(u^2) over the actor's pre-tanh outputs u, added to its
    #: loss: keeps the tanh out of saturation, where its gradient vanishes (an actor whose v sits
    #: at its bound 0, tanh at -1, gets no gradient to move again). 0: plain TD3.
    actor_preact_penalty: float = spec(0.1, lo=0.0)
    #: Weight of the same behaviour-cloning term on the expert's demonstration transitions
    #: (TD3+BC on P_dem; not the paper's method): they are kept in the replay buffer for good,
    #: and the actor is pulled toward the expert's action there, so TD3 improves on the expert
    #: where its critic says so instead of unlearning it while the critic is still wrong.
    #: Needs ``training.replay_demos``; see also ``training.pretrain_updates``. 0: plain TD3.
    demo_bc: float = spec(0.0, lo=0.0)
    #: Compile the update with torch.compile (inductor; needs a C++ compiler): the same
    #: arithmetic, fused into a few kernels, after a one-off compile of tens of seconds per
    #: process (cached on disk). See bench/bench_td3.py for what it buys.
    compile: bool = False

    def __post_init__(self) -> None:
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise ConfigError("hidden", f"widths must be at least 1, got {list(self.hidden)}")
        if self.learn_from not in ("executed", "proposed"):
            raise ConfigError(
                "learn_from", f"must be executed or proposed, got {short_repr(self.learn_from)}"
            )


@dataclass(frozen=True)
class Training:
    """How ``flightlab train`` flies and learns (see ``flightlab/train.py``)."""

    #: Simulated environments stepped together (vectorised, lockstep; the chain filters them
    #: batched).
    n_envs: int = spec(20, lo=1, hi=256)
    #: When the gradient updates run: ``batch`` (after each flight batch, ``td3.utd`` per step
    #: it flew; the actor is fixed while a batch flies, as between real flight batches) or
    #: ``step`` (after every step of the ``n_envs`` environments, ``td3.utd`` per environment
    #: step, and the next step flies the updated actor: simulation only, the schedule of
    #: stable-baselines3 and cleanrl).
    update_schedule: Literal["batch", "step"] = "step"
    #: Episodes per flight batch; the CBF changes only between batches (the policy too, with
    #: ``update_schedule: batch``).
    batch_episodes: int = spec(20, lo=1)
    #: Deterministic evaluation episodes, after every ``eval_every`` batches and at the end.
    eval_episodes: int = spec(20, lo=1)
    #: Batches between evaluations of the deterministic actor during training (0: only at the
    #: end). Each flies ``eval_episodes`` from the same seeded ``eval_start_*`` starts, through
    #: the arm's chain, and goes to ``evals.jsonl``; the best evaluated actor is kept beside the
    #: last one.
    eval_every: int = spec(1, lo=0)
    #: Expert episodes recorded as P_dem for the initial learned CBF (arms cbf, cbf+shield). Its
    #: safe set is where these demonstrations went: with 10 on collision, go-to-goal through the
    #: chain of one seed in three reached no goal from the mission's starts
    #: (``Trainer.goto_through_chain``, printed at the start of every run).
    demo_episodes: int = spec(40, lo=1)
    #: Start-pose noise of those demonstrations, m and rad.
    demo_start_noise_m: float = spec(0.3, lo=0.0)
    demo_start_heading_rad: float = spec(0.6, lo=0.0)
    #: Each demonstration agent's top speed is scaled by a factor in [1 - spread, 1] per episode,
    #: so P_dem covers relative positions beyond agents moving in lockstep (the learned CBF's
    #: safe set is where the data is).
    demo_speed_spread: float = spec(0.6, lo=0.0, hi=0.9)
    #: Seed every arm's replay buffer with the transitions of those demonstrations (the reward
    #: of the paper is nearly flat far from the goals; the expert's episodes show TD3 the goal
    #: reward from the first batch). The same for every arm, so arms differ by their chain only.
    #: Off by default: the learner of record learns from its own flights, as in the paper.
    replay_demos: bool = False
    #: Batches between refits of the learned CBF with P_RL (0: never refit). There is no refit
    #: after a run's last batch: the final evaluation flies the chain the actor trained with.
    refit_every: int = spec(5, lo=0)
    #: The actor a run evaluates, keeps as its best and is judged by (and ``flightlab fly
    #: --policy`` flies): ``average`` (the default), a slow average of the actor's weights over
    #: about ``average_updates`` updates (flightlab/td3/average.py; it does not feed back into
    #: training); ``target``, TD3's target actor (the Polyak average theta' <- tau theta +
    #: (1 - tau) theta' of the actor's weights over about the last 1 / (tau policy_delay)
    #: updates, a fifteenth of a flight batch: steadier than the latest weights, which one burst
    #: of updates can move); or ``actor``, the latest weights.
    deliver: Literal["actor", "target", "average"] = "average"
    #: Time constant of ``deliver: average``, gradient updates (6,000: about one flight batch of
    #: 20 episodes of 300 steps at ``td3.utd`` 1).
    average_updates: int = spec(6000, lo=1)
    #: Window of training episodes over which the success rate is judged (90 % threshold).
    success_window: int = spec(20, lo=1)
    #: Start-pose noise of the training episodes, m and rad (0: always the mission's starts; the
    #: default is the evaluation's, so the actor trains on the starts it is judged from). A
    #: perturbed start is used only where every barrier of the arm's chain is non-negative, so
    #: no episode starts outside the safe set.
    start_noise_m: float = spec(0.1, lo=0.0)
    start_heading_rad: float = spec(0.2, lo=0.0)
    #: The same for the evaluation episodes (the same seeded draw for every actor evaluated).
    eval_start_noise_m: float = spec(0.1, lo=0.0)
    eval_start_heading_rad: float = spec(0.2, lo=0.0)
    #: Start TD3 from the expert (not the paper's method, which starts from scratch): before the
    #: first flight batch, this many behaviour-cloning steps fit the actor to the demonstrations'
    #: actions (mini-batches of ``td3.batch_size``, squared error summed over the action's
    #: components in the [-1, 1] action space and averaged over the batch, Adam at
    #: ``pretrain_lr``), then as many critic-only TD3 updates on the replay buffer
    #: (the demonstrations) evaluate that actor, so the first actor updates follow a critic that
    #: has seen what the expert's actions are worth. 0: off. Needs ``replay_demos``; set
    #: ``td3.learning_starts: 0`` with it, or the first batches fly random actions instead.
    pretrain_updates: int = spec(0, lo=0)
    #: Adam learning rate of the behaviour-cloning steps.
    pretrain_lr: float = spec(1e-3, lo=0.0, lo_open=True)

    def __post_init__(self) -> None:
        if self.pretrain_updates and not self.replay_demos:
            raise ConfigError(
                "pretrain_updates",
                "needs replay_demos: true (it learns from the demonstrations in the replay "
                "buffer); set replay_demos: true or pretrain_updates: 0",
            )
