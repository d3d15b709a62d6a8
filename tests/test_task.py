"""One mission, one MDP: the control loop, training's batched rollout, the gymnasium environment
and training from recorded flights give identical transitions for the same seeded actions; the
batched safety chain gives each environment what the single chain gives it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers.sim import SimPlant, VecSim
from flightlab.clock import ManualClock
from flightlab.policies import GoToGoal
from flightlab.records import load_records
from flightlab.rollout import BatchRollout
from flightlab.runner import run_flight
from flightlab.task import GOAL, OUTSIDE, RUNNING, TRUNCATED, Task
from flightlab.td3 import NStepWriter, ReplayBuffer, from_action
from flightlab.transitions import add_transitions
from safety.chain import build_chain, select_chain
from safety.shield import PredictiveShield
from tests.conftest import make_mission


class Replay:
    """Proposes the given actions ``(T, N, 2)`` tick by tick, then stops."""

    def __init__(self, actions):
        self.actions, self.k = actions, 0

    def reset(self, episode):
        self.k = 0

    def act(self, obs):
        a = self.actions[min(self.k, len(self.actions) - 1)]
        self.k += 1
        return a


def seeded_actions(m, kind, steps, seed=0):
    """``(steps, N, 2)`` actions within the bounds: random, full speed ahead, or the expert's."""
    rng = np.random.default_rng(seed)
    low, high = m.actions.low, m.actions.high
    if kind == "random":
        return rng.uniform(low, high, (steps, m.n_agents, 2))
    if kind == "straight":
        return np.tile([high[0], 0.0], (steps, m.n_agents, 1))
    plant = SimPlant.from_mission(m)
    expert, out, x = GoToGoal(m), [], m.starts.copy()
    plant.connect()
    plant.arm()
    plant.takeoff()
    obs = plant.begin_episode(x)
    for _ in range(steps):
        out.append(expert.act(obs))
        plant.command(out[-1])
        obs = plant.observe()
    return np.array(out)


def loop_transitions(m, actions, tmp_path):
    """(obs, executed, reward, next_obs, terminated, truncated) of the loop's one episode."""
    clock = ManualClock()
    plant = SimPlant.from_mission(m, clock=clock)
    run_flight(m, plant, Replay(actions), tmp_path / "loop", clock=clock)
    rec = load_records(tmp_path / "loop")
    task = Task(m)
    t = np.arange(len(rec.step) - 1)
    final = rec.terminal[1:] != 0
    return rec, {
        "obs": task.observe(rec.state[t], rec.step[t]),
        "executed": rec.executed[t],
        "reward": rec.reward[t + 1],
        "next_obs": task.observe(rec.state[t + 1], rec.step[t + 1]),
        "terminated": final & (rec.terminal[1:] != 2),
        "truncated": rec.terminal[1:] == 2,
    }


def rollout_transitions(m, actions):
    task = Task(m)
    rows = []

    def act(obs, envs):
        return actions[np.minimum(len(rows), len(actions) - 1)][None].repeat(len(envs), 0)

    def on_step(s):
        rows.append(s)

    stats = BatchRollout(task, VecSim(m, 1), build_chain(m)).run(m.starts[None], act, on_step)
    cat = {
        k: np.concatenate([getattr(s, k) for s in rows])
        for k in ("obs", "executed", "reward", "next_obs", "terminated", "truncated")
    }
    return stats[0], cat


def gym_transitions(m, actions):
    pytest.importorskip("gymnasium")
    from flightlab.gym_env import FlightlabEnv

    env = FlightlabEnv(m)
    obs, _ = env.reset(seed=0, options={"start": m.starts})
    out = {k: [] for k in ("obs", "executed", "reward", "next_obs", "terminated", "truncated")}
    for a in actions:
        nxt, r, term, trunc, info = env.step(from_action(a, m.actions.low, m.actions.high))
        for k, v in zip(out, (obs, info["executed"], r, nxt, term, trunc)):
            out[k].append(v)
        obs = nxt
        if term or trunc:
            break
    return {k: np.array(v) for k, v in out.items()}


def assert_same_transitions(a, b, label, atol=1e-9):
    assert len(a["reward"]) == len(b["reward"]), label
    for k in a:
        np.testing.assert_allclose(
            np.asarray(a[k], float), np.asarray(b[k], float), atol=atol, err_msg=f"{label}: {k}"
        )


@pytest.mark.parametrize(
    ("kind", "ending"), [("random", TRUNCATED), ("straight", OUTSIDE), ("expert", GOAL)]
)
def test_every_path_gives_the_same_transitions(kind, ending, tmp_path):
    m = select_chain(make_mission("connectivity"), "none")
    m = m.replace(
        episodes=m.episodes.__class__(1, 60 if kind == "random" else 400),
        td3=dataclasses.replace(m.td3, n_step=1),  # one-step transitions first, n-step below
    )
    if kind == "random":  # and with the potential-based shaping, which needs the state left
        m = m.replace(reward=dataclasses.replace(m.reward, shaping_k=0.5))
    actions = seeded_actions(m, kind, m.episodes.max_steps)
    rec, loop = loop_transitions(m, actions, tmp_path)
    stats, roll = rollout_transitions(m, actions)
    assert stats["outcome"] == ending
    assert (loop["terminated"][-1], loop["truncated"][-1]) == (
        ending != TRUNCATED,
        ending == TRUNCATED,
    )
    assert_same_transitions(loop, roll, "loop vs batched rollout")
    assert_same_transitions(loop, gym_transitions(m, actions), "loop vs gymnasium")
    buf = ReplayBuffer(1000, Task(m).obs_dim, 2 * m.n_agents)
    n = add_transitions(buf, m, rec)
    recorded = {
        "obs": buf.obs[:n],
        "executed": buf.action[:n],
        "reward": buf.reward[:n],
        "next_obs": buf.next_obs[:n],
        "terminated": buf.terminated[:n],
    }
    mine = {k: v for k, v in loop.items() if k != "truncated"}
    mine["executed"] = from_action(loop["executed"], m.actions.low, m.actions.high)
    # The replay buffer stores float32.
    assert_same_transitions(mine, recorded, "loop vs recorded flight", atol=1e-4)
    # n-step transitions: the recorded flight's and the rollout's steps fold the same way.
    m3 = m.replace(td3=dataclasses.replace(m.td3, n_step=3))
    from_rec, from_roll = (ReplayBuffer(1000, Task(m).obs_dim, 2 * m.n_agents) for _ in "ab")
    n3 = add_transitions(from_rec, m3, rec)
    writer = NStepWriter(from_roll, 3, m3.td3.gamma, 1)
    done = roll["terminated"] | roll["truncated"]
    for k in range(len(done)):
        row = [roll[c][k : k + 1] for c in ("obs", "executed", "executed", "reward", "next_obs")]
        row[1] = row[2] = from_action(row[1], m.actions.low, m.actions.high)
        writer.add(np.zeros(1, int), *row, roll["terminated"][k : k + 1], done[k : k + 1])
    assert n3 == n == len(from_roll)
    for c in ("obs", "reward", "next_obs", "terminated", "steps"):
        np.testing.assert_allclose(getattr(from_rec, c)[:n], getattr(from_roll, c)[:n], atol=1e-4)
    assert from_rec.steps[:n].max() == 3 and from_rec.steps[n - 1] == 1


def test_the_task_ends_episodes_by_its_rules():
    m = make_mission("connectivity")
    task = Task(m)
    goal = np.concatenate([m.goals, m.starts[:, 2:]], axis=1)
    outside = m.starts.copy()
    outside[0, 0] = m.workspace.x[1] + 0.1
    states = np.stack([goal, outside, m.starts, m.starts])
    out = task.outcome(states, np.array([5, 5, 5, m.episodes.max_steps]))
    assert list(out.reason) == [GOAL, OUTSIDE, RUNNING, TRUNCATED]
    assert list(out.terminated) == [True, True, False, False]
    assert list(out.truncated) == [False, False, False, True]
    assert out.reward[1] == -m.reward.c_n
    stay = Task(m.replace(episodes=m.episodes.__class__(1, 300, terminate_outside=False)))
    assert stay.outcome(outside, 5).reason.item() == RUNNING


def near_constraints(m, n_envs, seed):
    """States spread around the mission's starts, some close to their constraints."""
    rng = np.random.default_rng(seed)
    states = m.starts + np.zeros((n_envs, 1, 1))
    states[..., :2] += rng.normal(0.0, 0.35, states[..., :2].shape)
    states[..., 2] += rng.uniform(-np.pi, np.pi, states[..., 2].shape)
    return states


@pytest.mark.parametrize("name", ["collision", "connectivity", "obstacles"])
def test_the_batched_chain_gives_each_environment_the_single_chain(name):
    m = select_chain(make_mission(name), "cbf+shield")
    cbf, shield = build_chain(m).layers
    single_cbf = build_chain(m).layers[0]
    rng = np.random.default_rng(1)
    states = near_constraints(m, 48, 1)
    h, _ = cbf.barrier.evaluate_batch(states)
    states = states[h.min(axis=1) > -0.05]  # inside or at the edge of the safe set
    proposals = rng.uniform(m.actions.low, m.actions.high, (len(states), m.n_agents, 2))
    proposals[0, 0, 0] = np.nan
    batch = cbf.filter_batch(states, proposals)
    singles = [single_cbf.filter(s, a) for s, a in zip(states, proposals)]
    assert list(batch.reason) == [s.reason for s in singles]
    assert {"filtered", "pass"} <= set(batch.reason)
    assert batch.reason[0] == "non_finite_input"
    # The single filter's OSQP stops at residuals of 1e-4; the batch's active-set projection is
    # exact where it settles (test_the_projection_is_the_exact_qp_solution), so they differ by
    # the single filter's inaccuracy.
    np.testing.assert_allclose(batch.action, [s.action for s in singles], atol=1e-2)
    # The shield: environment e resamples as a shield seeded [seed, e] alone would.
    out = shield.filter_batch(states, batch.action)
    for e, (s, a) in enumerate(zip(states, batch.action)):
        alone = PredictiveShield(
            shield.zone,
            shield.low,
            shield.high,
            shield.dt_s,
            shield.horizon,
            m.safety.chain[1].noise_std,
            shield.max_tries,
            [shield.seed, e],
        )
        res = alone.filter(s, a)
        assert res.reason == out.reason[e]
        np.testing.assert_array_equal(res.action, out.action[e])


def learned_barrier(m, seed=0):
    import torch

    from safety.learned import LearnedBarriers
    from safety.learned_fit import BarrierNet

    torch.manual_seed(seed)
    return LearnedBarriers(m.zone, BarrierNet(2, (8, 8), 2.0).to_numpy(), 0.05)


@pytest.mark.parametrize("name", ["connectivity", "obstacles"])
def test_the_batched_barriers_equal_the_single_ones(name):
    m = select_chain(make_mission(name), "cbf")
    states = near_constraints(m, 16, 2)
    for barrier in (build_chain(m).layers[0].barrier, learned_barrier(m)):
        h, dh = barrier.evaluate_batch(states)
        for e, s in enumerate(states):
            h1, dh1 = barrier.evaluate(s)
            np.testing.assert_allclose(h[e], h1, atol=1e-12)
            np.testing.assert_allclose(dh[e], dh1, atol=1e-12)


def test_the_batched_filter_on_a_learned_barrier_gives_the_single_filter():
    from safety.cbf import CbfQpFilter

    m = make_mission("connectivity")
    low, high = m.actions.low, m.actions.high
    args = (low, high, None, 100.0, 1.0, 0.05)
    batched = CbfQpFilter(learned_barrier(m, 3), *args)
    single = CbfQpFilter(learned_barrier(m, 3), *args)
    states = near_constraints(m, 40, 4)
    proposals = np.random.default_rng(5).uniform(low, high, (40, m.n_agents, 2))
    out = batched.filter_batch(states, proposals)
    singles = [single.filter(s, a) for s, a in zip(states, proposals)]
    assert list(out.reason) == [s.reason for s in singles]
    assert "filtered" in set(out.reason)
    np.testing.assert_allclose(out.action, [s.action for s in singles], atol=1e-2)


def test_the_projection_is_the_exact_qp_solution(monkeypatch):
    """safety.cbf_batch.project against OSQP run to 1e-9 on random projections onto polytopes
    (rows and a box, as in the CBF-QP); an infeasible problem is never reported settled."""
    import safety.qp as qp_module
    from safety.cbf_batch import project
    from safety.qp import Qp

    monkeypatch.setitem(qp_module.OSQP_SETTINGS, "eps_abs", 1e-10)
    monkeypatch.setitem(qp_module.OSQP_SETTINGS, "eps_rel", 1e-10)
    monkeypatch.setitem(qp_module.OSQP_SETTINGS, "max_iter", 200_000)
    rng = np.random.default_rng(7)
    k, m, n = 200, 6, 4
    g = rng.normal(size=(k, m, n))
    z_ref = rng.uniform(-1.0, 1.0, (k, n))
    # Rows through a feasible point inside the box, some of them broken by z_ref.
    inside = rng.uniform(-0.5, 0.5, (k, n))
    b = np.einsum("kmn,kn->km", g, inside) - rng.uniform(0.0, 0.3, (k, m))
    eye = np.broadcast_to(np.eye(n), (k, n, n))
    g_all = np.concatenate([g, eye, -eye], axis=1)
    b_all = np.concatenate([b, -np.ones((k, n)), -np.ones((k, n))], axis=1)
    z, ok = project(g_all, b_all, z_ref)
    assert ok.mean() > 0.9
    rows, cols = np.nonzero(np.ones((m, n), bool))
    qp = Qp(rows, cols, m, np.ones(n), -np.ones(n), np.ones(n), None)
    for e in np.flatnonzero(ok):
        res = qp.solve(g[e][rows, cols], -2.0 * z_ref[e], b[e])
        assert res.info.status_val == 1
        np.testing.assert_allclose(z[e], res.x, atol=1e-6)
    # Infeasible: two opposite rows that no point keeps.
    g_bad = np.zeros((1, 2, 2))
    g_bad[0, 0, 0], g_bad[0, 1, 0] = 1.0, -1.0
    _, ok_bad = project(g_bad, np.array([[1.0, 0.0]]), np.zeros((1, 2)))
    assert not ok_bad.any()
    # The same row twice, both broken: a (nearly) singular system, never an exception.
    g_twice = np.zeros((1, 2, 2))
    g_twice[0, :, 0] = 1.0
    z_twice, ok_twice = project(g_twice, np.array([[1.0, 1.0]]), np.zeros((1, 2)))
    if ok_twice[0]:  # settled: then it is the projection, (1, 0)
        np.testing.assert_allclose(z_twice[0], [1.0, 0.0], atol=1e-9)


def test_shaping_adds_the_potential_difference():
    m = make_mission("connectivity")
    k, gamma = 0.5, m.td3.gamma
    shaped = Task(m.replace(reward=dataclasses.replace(m.reward, shaping_k=k)))
    prev = m.starts
    nxt = m.starts.copy()
    nxt[:, :2] += 0.1 * (m.goals - m.starts[:, :2])  # a tenth of the way to the goals
    d = lambda s: np.linalg.norm(s[:, :2] - m.goals, axis=1).sum()  # noqa: E731
    plain = Task(m).outcome(nxt, 3).reward
    np.testing.assert_allclose(
        shaped.outcome(nxt, 3, prev).reward, plain + gamma * (-k * d(nxt)) - (-k * d(prev))
    )
    with pytest.raises(ValueError, match="prev"):
        shaped.outcome(nxt, 3)


@pytest.mark.parametrize(("max_iter", "name"), [(200, "osqp blocks"), (1, "second round")])
def test_the_osqp_stages_behind_the_projection_give_the_single_filter(max_iter, name, monkeypatch):
    """With the projection off, OSQP's blocks settle the QPs (capped at 1 iteration: the second
    round, uncapped, does); the result is still the single filter's."""
    import safety.cbf_batch as cbf_batch

    monkeypatch.setattr(cbf_batch, "PROJECTION_ITERS", 0)
    monkeypatch.setattr(cbf_batch, "BLOCK_MAX_ITER", max_iter)
    m = select_chain(make_mission("obstacles"), "cbf")
    cbf, single = build_chain(m).layers[0], build_chain(m).layers[0]
    states = near_constraints(m, 80, 6)
    h, _ = cbf.barrier.evaluate_batch(states)
    # Well inside the safe set, where no QP is infeasible (an infeasible block makes the whole
    # problem infeasible, and every environment of it goes to the single filter).
    states = states[h.min(axis=1) > 0.05]
    proposals = np.random.default_rng(8).uniform(
        m.actions.low, m.actions.high, (len(states), m.n_agents, 2)
    )
    out = cbf.filter_batch(states, proposals)
    singles = [single.filter(s, a) for s, a in zip(states, proposals)]
    batch = cbf._batch
    assert (
        batch.projected == 0
        and batch.solved > 0
        and batch.block_solves >= (2 if max_iter == 1 else 1)
    )
    assert list(out.reason) == [s.reason for s in singles]
    np.testing.assert_allclose(out.action, [s.action for s in singles], atol=1e-2)
