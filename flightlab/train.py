"""Training between flight batches: fly a batch, learn from it, fly the next with the new policy.

In simulation the cycle runs by itself (``flightlab train MISSION --arm ARM``): each cycle flies
``training.batch_episodes`` episodes on ``training.n_envs`` vectorised simulated missions through
the arm's safety chain, appends every transition (the executed action, with the proposal beside
it) to the replay buffer and every episode's metrics to ``episodes.jsonl``, runs
``td3.utd`` gradient updates per environment step, refits the learned CBF with runtime data every
``training.refit_every`` batches, and writes a checkpoint atomically, so a killed run resumes
(``--resume``) losing at most the batch in flight.

Arms (the paper's three): ``rl`` (no filter: the bounds layer only), ``cbf`` (the learned-CBF
filter), ``cbf+shield`` (the learned CBF and the predictive shield). The learned CBF starts from
``training.demo_episodes`` expert demonstrations (P_dem) recorded at the start of the run.

Between real flight batches the same learner trains from recorded flights alone
(``flightlab train --from-runs RUN... --init CHECKPOINT``; ``flightlab/offline.py``).

Example::

    result = Trainer(mission, "cbf+shield", seed=0, out_dir=Path("runs/t")).run(episodes=400)
    result.summary["final_success_rate"]
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivers import create_vec_sim
from flightlab import cbf, signals, train_checkpoint
from flightlab.demos import record_demos
from flightlab.errors import ConfigError, DataError
from flightlab.mission import Episodes, Mission
from flightlab.records import load_records, write_json_atomic
from flightlab.rollout import BatchRollout, Step, goto_success
from flightlab.settings.learning import TD3Config
from flightlab.task import Task
from flightlab.td3 import (
    TD3,
    ExplorationNoise,
    InferenceActor,
    NStepWriter,
    ReplayBuffer,
    from_action,
    to_action,
)
from flightlab.td3.average import WeightAverage
from flightlab.telemetry import NullTrainingTelemetry, TrainingTelemetry
from flightlab.train_figures import batch_line, run_figures
from flightlab.transitions import add_transitions
from safety.chain import ARMS, arm_mission, build_chain
from safety.constraints import CONSTRAINT_TYPES
from safety.layers import SafetyChain
from safety.learned_aggregate import RuntimeWindow
from safety.learned_checkpoint import load_checkpoint


@dataclass
class TrainResult:
    """The outcome of a training run."""

    out_dir: Path
    summary: dict[str, Any]
    episodes: list[dict[str, Any]]


class Trainer:
    """One training run of one arm on one mission and seed."""

    def __init__(
        self,
        mission: Mission,
        arm: str,
        seed: int,
        out_dir: Path,
        progress: Callable[[str], None] | None = None,
    ) -> None:
        if arm not in ARMS:
            raise ConfigError("--arm", f"unknown arm {arm!r}; known: {', '.join(ARMS)}")
        self.base = mission.replace(seed=seed)
        self.arm = arm
        self.seed = seed
        self.out_dir = Path(out_dir)
        self.progress = progress or (lambda line: None)
        self.cfg = mission.td3
        self.tcfg = mission.training
        self.task = Task(self.base)
        self.n_obs = self.task.obs_dim
        self.n_act = 2 * mission.n_agents
        self.agent = TD3(self.n_obs, self.n_act, self.cfg, seed)
        self.buffer = ReplayBuffer(self.cfg.buffer_size, self.n_obs, self.n_act)
        self.replay = train_checkpoint.ReplayFiles(self.out_dir)
        self.rng = np.random.default_rng(seed)
        self.episodes: list[dict[str, Any]] = []
        self.total_steps = 0
        self.batches = 0
        self.refits = 0
        self.wall_s = 0.0  # s of wall-clock time, and of this process's CPU time, over all resumes
        self.cpu_s = 0.0
        self.cbf_path = self.out_dir / "cbf.pt"
        self.window = None
        self.window_init: tuple[np.ndarray, np.ndarray] | None = None
        self.demo_transitions = 0
        # The actor of the best flight batch so far (training success rate, then return): TD3's
        # policy can collapse after a burst of updates, so the run keeps its best policy too.
        self.best_actor: dict | None = None
        self.best_score: tuple[float, float] = (-1.0, -float("inf"))
        #: The deterministic evaluations during training (``evals.jsonl``).
        self.evals: list[dict[str, Any]] = []
        #: Success rate of go-to-goal through the arm's chain from the evaluation starts
        #: (:meth:`goto_through_chain`), measured on CBF fit ``goto_fit``: the first chain's at
        #: the start of the run, the final chain's at its end; None before the first check.
        self.goto_rate: float | None = None
        self.goto_fit: int | None = None
        #: The slow average of the actor's weights (``training.deliver: average``), from the
        #: first gradient update on; None before it and with the other settings.
        self.average: WeightAverage | None = None
        #: The metrics of the last gradient update (for the progress line).
        self.last_metrics: dict[str, float] = {}
        #: The episodes the checkpoint held when :meth:`run` resumed it (None: not resumed).
        self.resumed_from: int | None = None
        #: Shows finished episodes and every fit of the learned CBF (``flightlab train --rerun``).
        self.telemetry: TrainingTelemetry = NullTrainingTelemetry()

    # -- set-up ----------------------------------------------------------------------------------
    def _demonstrations(self) -> None:
        """Record P_dem with the expert; seed the replay buffer with its transitions (every arm,
        if ``training.replay_demos``); fit the first learned CBF (learned arms)."""

        t = self.tcfg
        m = self.base.replace(episodes=Episodes(t.demo_episodes, self.base.episodes.max_steps))
        # a run killed before its first checkpoint may have left them, whole or half-written
        shutil.rmtree(self.out_dir / "demos", ignore_errors=True)
        demos, _ = record_demos(
            m,
            self.out_dir / "demos",
            start_noise_m=t.demo_start_noise_m,
            start_heading_rad=t.demo_start_heading_rad,
            speed_spread=t.demo_speed_spread,
            seed=self.seed,
        )
        if t.replay_demos:
            self.demo_transitions = add_transitions(
                self.buffer, self.base, load_records(self.out_dir / "demos")
            )
            if self.cfg.demo_bc > 0:
                if self.demo_transitions >= self.buffer.capacity:
                    raise ConfigError(
                        "td3.buffer_size",
                        f"must exceed the {self.demo_transitions} demonstration transitions "
                        "that demo_bc keeps; raise it or record fewer demo_episodes",
                    )
                self.buffer.protect()
        if self.arm != "rl":
            cbf.save(cbf.fit_from_demos(self.base, demos), self.cbf_path)
            self.refits = 1
        if t.pretrain_updates:
            self._pretrain()

    def _pretrain(self) -> None:
        """``training.pretrain_updates``: clone the expert's actions, then evaluate the clone."""
        n, steps = self.demo_transitions, self.tcfg.pretrain_updates
        if n == 0:
            raise DataError("training.pretrain_updates: the demonstrations hold no transitions")
        g = torch.Generator().manual_seed(self.seed)
        obs = torch.from_numpy(self.buffer.obs[:n].copy())
        act = torch.from_numpy(self.buffer.action[:n].copy())
        bc_loss = self.agent.pretrain_actor(obs, act, steps, self.tcfg.pretrain_lr, g)
        metrics: dict[str, float] = {}
        for batch in self.buffer.sample_many(
            steps, self.cfg.batch_size, self.rng, self.cfg.learn_from
        ):
            metrics = self.agent.critic_update(batch)
        self.progress(
            f"[{self.arm} seed {self.seed}] pretrained on {n} demonstration transitions: "
            f"{steps} cloning steps (loss {bc_loss:.4f}), {steps} critic updates "
            f"(Q {metrics.get('values/qf1', float('nan')):.1f})"
        )

    def _chain(self, cbf_path: Path | None = None) -> SafetyChain:
        """The arm's chain (one for every environment: its layers filter them batched)."""
        path = cbf_path or self.cbf_path
        return build_chain(arm_mission(self.base, self.arm, path if self.arm != "rl" else None))

    # -- checkpoints (flightlab/train_checkpoint.py) ----------------------------------------------
    def save(self) -> None:
        """Write ``checkpoint.pt`` atomically (actor, critics, targets, optimisers, replay, counters,
        random state; the CBF lives beside it in ``cbf.pt``, also written atomically)."""
        train_checkpoint.save(self)

    def load(self) -> None:
        """Resume from ``checkpoint.pt`` and the episodes it had recorded."""
        train_checkpoint.load(self)

    def restore_learner(self, d: dict, source: Path) -> None:
        """Networks, optimisers, replay, random state and counters from a loaded checkpoint."""
        train_checkpoint.restore_learner(self, d, source)

    # -- flying a batch ----------------------------------------------------------------------------
    def fly_episodes(
        self,
        n: int,
        chain: SafetyChain,
        explore: bool,
        record: bool = True,
    ) -> list[dict]:
        """Fly ``n`` episodes in ``training.n_envs`` environments at once (the chain batched);
        returns their metrics in order (and fills the buffer when ``record``).

        Exploring episodes start from ``training.start_*`` noise; evaluation episodes (``explore``
        false) from :meth:`eval_starts`."""
        t = self.tcfg
        m = self.base
        low, high = m.actions.low, m.actions.high
        n_envs = min(self.tcfg.n_envs, n)
        if explore:
            starts = self._starts(n, chain, self.rng, t.start_noise_m, t.start_heading_rad)
        else:
            starts = self.eval_starts(chain, n)
        sim = create_vec_sim("sim", m, n_envs, seed=int(self.rng.integers(2**31)))
        actor = self.agent.inference_actor() if explore else self._delivered_inference()
        learn_per_step = record and explore and t.update_schedule == "step"
        owed = 0.0  # updates due but not yet run (td3.utd per environment step)
        noise = ExplorationNoise(
            self.cfg.exploration_noise,
            self.cfg.exploration_correlation,
            (n_envs, self.n_act),
            self.rng,
        )
        states_log, actions_log = [], []
        writer = NStepWriter(self.buffer, self.cfg.n_step, self.cfg.gamma, n_envs)

        def act(obs: np.ndarray, envs: np.ndarray) -> np.ndarray:
            if explore and self.total_steps < self.cfg.learning_starts:
                a = self.rng.uniform(-1.0, 1.0, (len(envs), self.n_act))
            else:
                a = actor(obs)
                if explore:
                    a = a + noise.sample()[envs]
                a = np.clip(a, -1.0, 1.0)
            return to_action(a, low, high)

        def on_step(s: Step) -> None:
            nonlocal actor, owed
            writer.add(
                s.envs,
                s.obs,
                from_action(s.executed, low, high),
                from_action(s.proposed, low, high),
                s.reward,
                s.next_obs,
                s.terminated.astype(np.float32),
                s.terminated | s.truncated,
            )
            states_log.append(s.state)
            actions_log.append(s.executed)
            self.total_steps += len(s.envs)
            if learn_per_step and self._may_learn():
                owed += self.cfg.utd * len(s.envs)
                if int(owed):  # the next step flies the updated actor
                    self.last_metrics = self._updates(int(owed))
                    owed -= int(owed)
                    actor = self.agent.inference_actor()

        episodes = BatchRollout(self.task, sim, chain).run(starts, act, on_step if record else None)
        if record and states_log and self.window is not None:
            self.window.add(np.concatenate(states_log), np.concatenate(actions_log))
        return episodes

    def _starts(
        self,
        n: int,
        chain: SafetyChain,
        rng: np.random.Generator,
        noise_m: float,
        heading_rad: float,
    ) -> np.ndarray:
        """Episode starts ``(n, N, 3)`` (:meth:`flightlab.task.Task.start`), inside the analytic
        look-ahead barriers and every barrier of the arm's chain."""
        learned = [layer.barrier for layer in chain.layers if hasattr(layer, "barrier")]
        barriers = self.task.start_barriers(learned)
        return np.stack([self.task.start(rng, noise_m, heading_rad, barriers) for _ in range(n)])

    # -- the cycle -------------------------------------------------------------------------------
    def run(
        self, episodes: int, resume: bool = False, stop_after_batches: int | None = None
    ) -> TrainResult:
        """Train until ``episodes`` training episodes have been flown."""
        torch.set_num_threads(1)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / "cbf.next.pt").unlink(missing_ok=True)
        if resume and not (self.out_dir / "checkpoint.pt").is_file():
            # Killed before its first checkpoint (demonstrations, first fit or first batch):
            # there is nothing to continue, so the run starts over in the same directory.
            self.progress(
                f"[{self.arm} seed {self.seed}] no checkpoint yet in {self.out_dir}: starting over"
            )
            resume = False
        if resume:
            self.load()
            self.resumed_from = len(self.episodes)
            self.progress(
                f"[{self.arm} seed {self.seed}] resumed from {self.out_dir / 'checkpoint.pt'}: "
                f"{len(self.episodes)} episodes, {self.batches} batches"
            )
        else:
            (self.out_dir / "episodes.jsonl").write_text("")
            (self.out_dir / "evals.jsonl").write_text("")
            write_json_atomic(self.out_dir / "mission.json", self.base.to_data())
            t0 = self._clocks()
            self._demonstrations()
            self._charge(t0)
        self.telemetry.episodes(self.episodes)  # a resumed run's earlier episodes
        if self.arm != "rl":
            self.telemetry.barrier(self.refits, self.cbf_path)

        self.window = RuntimeWindow(self.base.learned_cbf.window)
        if self.window_init is not None:
            self.window.add(*self.window_init)
        chain = self._chain()
        if self.goto_rate is None:
            self._check_chain(chain)
        batches_here = 0
        while len(self.episodes) < episodes:
            t0 = self._clocks()
            n = min(self.tcfg.batch_episodes, episodes - len(self.episodes))
            steps_before = self.total_steps
            for_fit = self.refits  # the CBF fit this batch flies with
            batch = self.fly_episodes(n, chain, explore=True)
            for ep in batch:
                ep["cbf_refits"] = for_fit
            score = (
                float(np.mean([e["success"] for e in batch])),
                float(np.mean([e["return"] for e in batch])),
            )
            # Without evaluations during training, the best actor is the one of the best batch
            # it flew (not the uniformly random warm-up).
            if (
                not self.tcfg.eval_every
                and steps_before >= self.cfg.learning_starts
                and score >= self.best_score
            ):
                self.best_score = score
                self.best_actor = self._delivered_weights()
            metrics = self.last_metrics
            if self.tcfg.update_schedule == "batch" and self._may_learn():
                metrics = self._updates(int(self.cfg.utd * (self.total_steps - steps_before)))
            self.batches += 1
            evaluation = None
            if self.tcfg.eval_every and self.batches % self.tcfg.eval_every == 0:
                evaluation = self._evaluate(chain, len(self.episodes) + len(batch))
            refit = False
            pending = self.out_dir / "cbf.next.pt"
            if (
                self.arm != "rl"
                and self.tcfg.refit_every
                and self.batches % self.tcfg.refit_every == 0
                and len(self.window)
                and len(self.episodes) + len(batch) < episodes  # not after the last batch
            ):
                self._refit(pending)
                refit = True
            self._charge(t0)
            with signals.deferred():  # an interrupt ends the run between batches, not inside one
                self._commit_batch(batch, evaluation)
                if refit:
                    # The refitted CBF becomes current only once the checkpoint that counts it is
                    # on disk: a kill in between resumes with the old CBF and refits again, once.
                    os.replace(pending, self.cbf_path)
            if refit:
                chain = self._chain()
                self.telemetry.barrier(self.refits, self.cbf_path)
            self._report_progress(batch, metrics, refit, evaluation)
            batches_here += 1
            if stop_after_batches is not None and batches_here >= stop_after_batches:
                break
        return self.finish()

    def goto_through_chain(self, chain: SafetyChain) -> float:
        """:func:`~flightlab.rollout.goto_success` from the evaluation starts: how much of the
        task the chain lets through."""
        starts = self.eval_starts(chain, self.tcfg.eval_episodes)
        sim = create_vec_sim("sim", self.base, min(self.tcfg.n_envs, len(starts)), seed=self.seed)
        return goto_success(self.task, sim, chain, starts)

    @staticmethod
    def _clocks() -> tuple[float, float]:
        return time.perf_counter(), time.process_time()

    def _charge(self, t0: tuple[float, float]) -> None:
        """Add the wall-clock and CPU seconds since ``t0`` (:meth:`_clocks`) to the run's."""
        self.wall_s += time.perf_counter() - t0[0]
        self.cpu_s += time.process_time() - t0[1]

    def _check_chain(self, chain: SafetyChain) -> None:
        self.goto_rate = self.goto_through_chain(chain)
        self.goto_fit = self.refits
        self.progress(
            f"[{self.arm} seed {self.seed}] go-to-goal through the chain (CBF fit {self.refits}): "
            f"{self.goto_rate:.0%} of the evaluation starts reach the goals"
        )

    def _may_learn(self) -> bool:
        return (
            self.total_steps >= self.cfg.learning_starts and len(self.buffer) >= self.cfg.batch_size
        )

    def _updates(self, n: int) -> dict[str, float]:
        """``n`` TD3 updates on mini-batches from the replay; the last one's metrics."""
        metrics: dict[str, float] = {}
        averaging = self.tcfg.deliver == "average"
        if averaging and self.average is None and n > 0:
            self.average = WeightAverage(self.agent.actor, self.tcfg.average_updates)
        batches = self.buffer.sample_many(
            n, self.cfg.batch_size, self.rng, self.cfg.learn_from, bc_weights(self.cfg)
        )
        for batch in batches:
            metrics = self.agent.update(batch)
            if averaging:
                self.average.update()
        return metrics

    def _delivered_module(self) -> torch.nn.Module:
        """The actor the run evaluates and delivers (``training.deliver``; ``average`` is the
        actor itself until the first update)."""
        if self.tcfg.deliver == "target":
            return self.agent.actor_target
        if self.tcfg.deliver == "average" and self.average is not None:
            return self.average.module
        return self.agent.actor

    def _delivered_inference(self) -> InferenceActor:
        return InferenceActor.from_actor(self._delivered_module())

    def _delivered_weights(self) -> dict:
        return {k: v.clone() for k, v in self._delivered_module().state_dict().items()}

    def _evaluate(self, chain: SafetyChain, episodes: int) -> dict[str, Any]:
        """The deterministic actor on ``eval_episodes`` seeded perturbed starts (the same starts
        at every evaluation); keeps it as the best actor if it scores best so far."""
        evals = self.fly_episodes(self.tcfg.eval_episodes, chain, False, record=False)
        score = (
            float(np.mean([e["success"] for e in evals])),
            float(np.mean([e["return"] for e in evals])),
        )
        if score >= self.best_score:
            self.best_score = score
            self.best_actor = self._delivered_weights()
        return {
            "batch": self.batches,
            "episodes": episodes,
            "success_rate": score[0],
            "return": round(score[1], 3),
            "violations": {
                k: int(sum(e["violations"][k] for e in evals)) for k in CONSTRAINT_TYPES
            },
        }

    def _evaluate_weights(self, weights: dict, chain: SafetyChain) -> list[dict]:
        """The evaluation episodes of ``weights`` flown in place of the delivered actor's, which
        are restored afterwards."""
        delivered = self._delivered_module()
        current = self._delivered_weights()
        delivered.load_state_dict(weights)
        try:
            return self.fly_episodes(self.tcfg.eval_episodes, chain, False, record=False)
        finally:
            delivered.load_state_dict(current)

    def eval_starts(self, chain: SafetyChain, n: int) -> np.ndarray:
        """The first ``n`` evaluation starts ``(n, N, 3)`` (``training.eval_start_*`` noise): one
        seeded draw, the same for every actor evaluated and for go-to-goal."""
        t = self.tcfg
        rng = np.random.default_rng([self.seed, 1])
        return self._starts(n, chain, rng, t.eval_start_noise_m, t.eval_start_heading_rad)

    def _commit_batch(self, batch: list[dict], evaluation: dict[str, Any] | None = None) -> None:
        """Append the batch's episodes to ``episodes.jsonl`` (and its evaluation to
        ``evals.jsonl``) and write the checkpoint."""
        with open(self.out_dir / "episodes.jsonl", "a", encoding="utf-8") as fh:
            for ep in batch:
                ep.update(
                    episode=len(self.episodes),
                    batch=self.batches,
                    wall_s=round(self.wall_s, 3),
                )
                self.episodes.append(ep)
                fh.write(json.dumps(ep) + "\n")
        if evaluation is not None:
            evaluation["wall_s"] = round(self.wall_s, 3)
            self.evals.append(evaluation)
            with open(self.out_dir / "evals.jsonl", "a", encoding="utf-8") as fh:
                fh.write(json.dumps(evaluation) + "\n")
        self.telemetry.episodes(batch)
        self.save()

    def _refit(self, dest: Path) -> None:
        result = cbf.refit(
            load_checkpoint(str(self.cbf_path)), self.base, self.window.states, self.window.actions
        )
        cbf.save(result, dest)
        self.refits += 1

    def _report_progress(
        self,
        batch: list[dict],
        metrics: dict[str, float],
        refit: bool,
        evaluation: dict[str, Any] | None = None,
    ) -> None:
        window = self.episodes[-self.tcfg.success_window :]
        self.progress(
            f"[{self.arm} seed {self.seed}] episodes {len(self.episodes)}, steps {self.total_steps}, "
            + batch_line(batch, window, metrics, refit, evaluation)
            + f", {self.wall_s:.0f} s"
        )

    def finish(self) -> TrainResult:
        """Evaluate deterministically and write ``summary.json`` (its wall and CPU time count
        these evaluations too; the checkpoint's, written before them, do not)."""
        t0 = self._clocks()
        if self.goto_fit != self.refits:  # the chain was refitted since the check at the start
            self._check_chain(self._chain())
        chain = self._chain()

        # The delivered, the best and the online actor fly the same evaluation starts.
        evals = self.fly_episodes(self.tcfg.eval_episodes, chain, False, record=False)
        best_evals = evals
        if self.best_actor is not None:
            best_evals = self._evaluate_weights(self.best_actor, chain)
        online = None  # the latest weights, beside the delivered target or average actor
        if self.tcfg.deliver != "actor":
            online = self._evaluate_weights(self.agent.actor.state_dict(), chain)
        wall_s = self.wall_s + time.perf_counter() - t0[0]
        cpu_s = self.cpu_s + time.process_time() - t0[1]
        summary = {
            "mission": self.base.name,
            "arm": self.arm,
            "seed": self.seed,
            "episodes": len(self.episodes),
            "steps": self.total_steps,
            "updates": self.agent.n_updates,
            "demo_transitions": self.demo_transitions,
            "cbf_refits": self.refits,
            **run_figures(
                self.episodes,
                evals,
                best_evals,
                self.evals,
                self.tcfg.success_window,
            ),
            # (success, return) of the best actor kept: of its evaluation (training.eval_every),
            # else of the best batch it flew.
            "best_batch_score": list(self.best_score),
            # What the run judges itself by (final_success_rate): training.deliver; with
            # "target" or "average", the online actor's latest weights on the same starts
            # beside it.
            "delivered_actor": self.tcfg.deliver,
            "online_actor_success_rate": None
            if online is None
            else float(np.mean([e["success"] for e in online])),
            # Go-to-goal through the final chain (goto_through_chain): below 1, the chain itself
            # keeps some evaluation starts from their goals.
            "goto_through_chain": self.goto_rate,
            "wall_s": wall_s,
            "cpu_s": cpu_s,
        }
        write_json_atomic(self.out_dir / "summary.json", summary)
        return TrainResult(self.out_dir, summary, self.episodes)


def bc_weights(cfg: TD3Config) -> tuple[float, float] | None:
    """``(intervention_bc, demo_bc)`` for :meth:`ReplayBuffer.sample`; None when both are 0."""
    if cfg.intervention_bc > 0 or cfg.demo_bc > 0:
        return (cfg.intervention_bc, cfg.demo_bc)
    return None
