"""TD3 mechanics on tiny deterministic cases, and the paper's reward by hand."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from flightlab.reward import reward
from flightlab.settings.learning import TD3Config
from flightlab.td3 import (
    TD3,
    Batch,
    NStepWriter,
    ReferenceTD3,
    ReplayBuffer,
    TwinCritic,
    from_action,
    to_action,
)
from flightlab.td3.average import WeightAverage
from tests.conftest import make_mission


def tiny_batch(seed=0, n=8, obs=3, act=2, terminated=None):
    g = torch.Generator().manual_seed(seed)
    return Batch(
        torch.randn(n, obs, generator=g),
        torch.rand(n, act, generator=g) * 2 - 1,
        torch.randn(n, generator=g),
        torch.randn(n, obs, generator=g),
        torch.zeros(n) if terminated is None else terminated,
    )


#: The learner training uses and the plain autograd reference it is tested against.
LEARNERS = pytest.mark.parametrize("learner", [TD3, ReferenceTD3])


@LEARNERS
def test_target_is_reward_plus_discounted_min_of_target_critics(learner):
    cfg = dataclasses.replace(TD3Config(), hidden=(8,), policy_noise=0.0, gamma=0.9)
    agent = learner(3, 2, cfg, seed=1)
    b = tiny_batch(terminated=torch.tensor([0, 1, 0, 0, 1, 0, 0, 0], dtype=torch.float32))
    with torch.no_grad():
        a2 = agent.actor_target(b.next_obs)
        q = agent.critic_target(b.next_obs, a2)
        expected = b.reward + 0.9 * (1 - b.terminated) * torch.minimum(q[0], q[1])
    torch.testing.assert_close(agent.target(b), expected)
    # Terminal transitions do not bootstrap.
    torch.testing.assert_close(agent.target(b)[b.terminated == 1], b.reward[b.terminated == 1])


@LEARNERS
def test_n_step_targets_discount_by_gamma_to_the_steps(learner):
    cfg = dataclasses.replace(TD3Config(), hidden=(8,), policy_noise=0.0, gamma=0.9)
    agent = learner(3, 2, cfg, seed=1)
    steps = torch.tensor([1, 3, 2, 3, 1, 3, 3, 2], dtype=torch.float32)
    b = tiny_batch(terminated=torch.tensor([0, 1, 0, 0, 1, 0, 0, 0], dtype=torch.float32))
    b = b._replace(steps=steps)
    with torch.no_grad():
        q = agent.critic_target(b.next_obs, agent.actor_target(b.next_obs))
        expected = b.reward + 0.9**steps * (1 - b.terminated) * torch.minimum(q[0], q[1])
    torch.testing.assert_close(agent.target(b), expected)
    agent.update(b)  # the update takes the same target (the compiled path included)


def test_n_step_writer_folds_each_episode_up_to_its_end():
    gamma, n = 0.9, 3
    buf = ReplayBuffer(100, 1, 1)
    writer = NStepWriter(buf, n, gamma, n_envs=2)
    # Env 0 flies 5 steps and ends terminated; env 1 flies 2 steps and ends truncated. The
    # observation is the step index, the reward 10 * env + step.
    lengths, ends_terminal = [5, 2], [True, False]
    for t in range(5):
        envs = np.array([e for e in (0, 1) if t < lengths[e]])
        obs = np.full((len(envs), 1), t, np.float32)
        reward = 10.0 * envs + t
        done = np.array([t == lengths[e] - 1 for e in envs])
        term = np.array([d and ends_terminal[e] for d, e in zip(done, envs)], np.float32)
        writer.add(envs, obs, obs[:, :1], obs[:, :1], reward, obs + 1, term, done)
    assert len(buf) == 7
    for e, length in enumerate(lengths):
        for t in range(length):
            k = min(n, length - t)
            ret = sum(gamma**i * (10.0 * e + t + i) for i in range(k))
            rows = [
                i for i in range(len(buf)) if buf.obs[i, 0] == t and abs(buf.reward[i] - ret) < 1e-4
            ]
            assert len(rows) == 1, (e, t)
            i = rows[0]
            assert buf.steps[i] == k
            assert buf.next_obs[i, 0] == t + k
            assert buf.terminated[i] == float(ends_terminal[e] and t + k == length)


def test_mini_batches_carry_steps_once_any_row_spans_several():
    # gamma^k for k > 1 needs each row's k; one-step buffers leave it out (gamma itself).
    buf = ReplayBuffer(10, 1, 1)
    one = np.ones((4, 1))
    buf.add(one, one, one, np.ones(4), one, np.zeros(4))
    batch = buf.sample(6, np.random.default_rng(0))
    assert batch.steps is None
    torch.testing.assert_close(batch.discount(0.9), torch.full((6,), 0.9))
    buf.add(one[:1], one[:1], one[:1], np.ones(1), one[:1], np.zeros(1), steps=3)
    batch = buf.sample(50, np.random.default_rng(1))
    assert batch.steps is not None and set(batch.steps.tolist()) == {1.0, 3.0}
    want = torch.where(batch.steps == 3.0, 0.9**3, 0.9)
    torch.testing.assert_close(batch.discount(0.9), want)
    restored = ReplayBuffer(10, 1, 1)
    restored.load_state_dict(buf.state_dict())
    assert restored.sample(4, np.random.default_rng(2)).steps is not None


@LEARNERS
def test_target_smoothing_noise_is_clipped(learner):
    cfg = dataclasses.replace(TD3Config(), hidden=(8,), policy_noise=100.0, noise_clip=0.0)
    agent = learner(3, 2, cfg, seed=2)
    b = tiny_batch()
    no_noise = learner(3, 2, dataclasses.replace(cfg, policy_noise=0.0), seed=2)
    torch.testing.assert_close(agent.target(b), no_noise.target(b))  # clip 0: noise has no effect


def params(module):
    return [p.detach().clone() for p in module.parameters()]


@LEARNERS
def test_delayed_policy_and_soft_target_updates(learner):
    cfg = dataclasses.replace(TD3Config(), hidden=(8,), policy_delay=2, tau=0.1)
    agent = learner(3, 2, cfg, seed=3)
    actor0, critic_t0, actor_t0 = (
        params(agent.actor),
        params(agent.critic_target),
        params(agent.actor_target),
    )
    m1 = agent.update(tiny_batch(1))
    assert "losses/actor_loss" not in m1
    assert all(torch.equal(a, b) for a, b in zip(actor0, params(agent.actor)))  # actor waits
    assert all(torch.equal(a, b) for a, b in zip(critic_t0, params(agent.critic_target)))
    critic1 = params(agent.critic)
    assert not all(torch.equal(a, b) for a, b in zip(critic1, params(agent.critic_target)))
    m2 = agent.update(tiny_batch(2))
    assert "losses/actor_loss" in m2
    assert not all(torch.equal(a, b) for a, b in zip(actor0, params(agent.actor)))
    # Soft update: target = tau * online + (1 - tau) * old target, after the second step.
    for new_t, old_t, online in zip(params(agent.critic_target), critic_t0, params(agent.critic)):
        torch.testing.assert_close(new_t, 0.1 * online + 0.9 * old_t)
    for new_t, old_t, online in zip(params(agent.actor_target), actor_t0, params(agent.actor)):
        torch.testing.assert_close(new_t, 0.1 * online + 0.9 * old_t)


def test_twin_critic_matches_two_separate_mlps():
    torch.manual_seed(0)
    critic = TwinCritic(3, 2, (5, 4))
    obs, act = torch.randn(6, 3), torch.randn(6, 2)
    x = torch.cat([obs, act], -1)
    for k in range(2):
        h = x
        for i, (w, b) in enumerate(zip(critic.weights, critic.biases)):
            h = h @ w[k] + b[k, 0]
            if i < len(critic.weights) - 1:
                h = torch.relu(h)
        torch.testing.assert_close(critic(obs, act)[k], h[:, 0])


def test_buffer_round_trip_and_ring():
    buf = ReplayBuffer(5, 2, 1)
    for k in range(7):
        buf.add(
            np.full((1, 2), k),
            np.full((1, 1), 0.1 * k),
            np.zeros((1, 1)),
            np.array([k]),
            np.full((1, 2), k + 1),
            np.array([0.0]),
        )
    assert len(buf) == 5 and set(buf.reward.tolist()) == {2.0, 3.0, 4.0, 5.0, 6.0}
    other = ReplayBuffer(5, 2, 1)
    other.load_state_dict(buf.state_dict())
    for field in ReplayBuffer._FIELDS:
        np.testing.assert_array_equal(getattr(other, field), getattr(buf, field))
    assert other.pos == buf.pos and other.full
    # An older checkpoint's per-field arrays load into the same rows.
    fields = {k: torch.from_numpy(getattr(buf, k).copy()) for k in ReplayBuffer._FIELDS}
    older = ReplayBuffer(5, 2, 1)
    older.load_state_dict(fields | {"pos": buf.pos, "full": True})
    np.testing.assert_array_equal(older._rows, buf._rows)
    with pytest.raises(ValueError, match="does not fit"):  # another layout of the fields
        ReplayBuffer(5, 3, 1).load_state_dict(buf.state_dict())


def test_action_maps_are_inverse():
    low, high = np.array([0.0, -1.5]), np.array([0.5, 1.5])
    a = np.random.default_rng(0).uniform(-1, 1, (7, 4))
    np.testing.assert_allclose(from_action(to_action(a, low, high), low, high), a, atol=1e-12)
    np.testing.assert_allclose(
        to_action(np.array([-1, -1, 1, 1.0]), low, high), [[0, -1.5], [0.5, 1.5]]
    )


def test_reward_by_hand():
    m = make_mission("connectivity")  # goals (1.5, 0.6), (1.5, -0.6); c_n 10, c_p 0.1, delta 0.1
    r = m.reward
    s = np.array([[0.5, 0.6, 0.0], [1.5, 0.4, 0.0]])  # d = 1.0 and 1.0
    assert reward(m, s, 5) == pytest.approx(r.c_p / 2.0)
    s = np.array([[1.55, 0.6, 0.0], [1.5, -0.65, 0.0]])  # both within delta
    assert reward(m, s, 40) == pytest.approx(r.r_goal - r.c_t * 40)
    s = np.array([[1.55, 0.6, 0.0], [1.5, -0.9, 0.0]])  # one still 0.3 m away
    assert reward(m, s, 40) == pytest.approx(r.c_p / (0.05 + 0.3))
    s = np.array([[2.1, 0.6, 0.0], [1.5, -0.6, 0.0]])  # outside B, even though the other is home
    assert reward(m, s, 3) == pytest.approx(-r.c_n)
    batch = np.stack([np.array([[0.5, 0.6, 0.0], [1.5, 0.4, 0.0]]), s])
    np.testing.assert_allclose(reward(m, batch, 5), [r.c_p / 2.0, -r.c_n])


def test_observation_layout_by_hand():
    from flightlab.observation import obs_dim, observe, scale_m

    m = make_mission("obstacles")  # 2 agents, 3 obstacles
    assert obs_dim(m) == 8 * 2 + 2 + 2 * 2 * 3 + 1  # + the step: the reward charges for time
    s = np.array([[0.0, 0.4, np.pi / 2], [-1.6, -0.4, 0.0]])
    o = observe(m, s, 75)
    L = scale_m(m)
    assert o.shape == (obs_dim(m),)
    np.testing.assert_allclose(o[0:2], np.array([1.6, 0.0]) / L, atol=1e-6)  # goal offset, world
    np.testing.assert_allclose(
        o[2:4], np.array([0.0, -1.6]) / L, atol=1e-6
    )  # body frame (facing +y)
    np.testing.assert_allclose(o[4:6], [0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(o[16:18], np.array([-1.6, -0.8]) / L, atol=1e-6)  # pair offset
    np.testing.assert_allclose(
        o[18:20], np.array([-0.6, 0.0]) / L, atol=1e-6
    )  # agent 0 -> obstacle 0

    np.testing.assert_allclose(o[-1], 1.0 - 75 / m.episodes.max_steps, atol=1e-6)  # budget left
    untimed = m.replace(reward=dataclasses.replace(m.reward, c_t=0.0))
    assert observe(untimed, s).shape == (obs_dim(m) - 1,)
    with pytest.raises(ValueError, match="t_step"):
        observe(m, s)


def test_flat_adam_matches_torch_adam():
    from flightlab.td3.fast import FlatAdam, flatten_parameters

    torch.manual_seed(0)
    a = torch.nn.Linear(4, 3)
    b = torch.nn.Linear(4, 3)
    b.load_state_dict(a.state_dict())
    ref = torch.optim.Adam(a.parameters(), lr=1e-2)
    mine = FlatAdam(flatten_parameters(b), lr=1e-2)
    for k in range(25):
        x = torch.randn(16, 4, generator=torch.Generator().manual_seed(k))
        ref.zero_grad()
        (a(x) ** 2).mean().backward()
        ref.step()
        grads = torch.autograd.grad((b(x) ** 2).mean(), list(b.parameters()))
        mine.step(torch.cat([g.reshape(-1) for g in grads]))
    for p, q in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("hidden", [(8,), (16, 16), (8, 8, 8)])
def test_hand_written_gradients_equal_autograd(hidden):
    from flightlab.td3.gradients import actor_forward, actor_grads, critic_grads

    cfg = dataclasses.replace(TD3Config(), hidden=hidden)
    agent = TD3(5, 4, cfg, seed=4)
    b = tiny_batch(7, n=16, obs=5, act=4)
    y = torch.randn(16, generator=torch.Generator().manual_seed(3))
    grads, per_critic, q = critic_grads(agent.critic, b.obs, b.action, y)
    q_ref = agent.critic(b.obs, b.action)
    loss = ((q_ref - y) ** 2).mean(dim=1)
    ref = torch.autograd.grad(loss.sum(), list(agent.critic.parameters()))
    torch.testing.assert_close(per_critic, loss.detach())
    for g, r in zip(grads, ref, strict=True):
        torch.testing.assert_close(g, r)
    actor_loss_ref = -agent.critic.q1(b.obs, agent.actor(b.obs)).mean()
    ref = torch.autograd.grad(actor_loss_ref, list(agent.actor.parameters()))
    grads, actor_loss = actor_grads(agent.actor, agent.critic, b.obs)
    torch.testing.assert_close(actor_loss, actor_loss_ref.detach())
    for g, r in zip(grads, ref, strict=True):
        torch.testing.assert_close(g, r)
    torch.testing.assert_close(actor_forward(agent.actor, b.obs), agent.actor(b.obs).detach())


@pytest.mark.parametrize("bc, preact", [(False, 0.0), (True, 0.0), (True, 0.3)])
def test_update_equals_the_reference_td3(bc, preact):
    """Six updates and a critic-only update of TD3 (hand-written gradients, FlatAdam, flat
    buffers) against ReferenceTD3 (autograd, torch.optim.Adam) from the same seed and batches:
    the same parameters, targets and metrics. With ``bc`` the batches carry per-transition
    weights of the behaviour-cloning term (what td3.intervention_bc and td3.demo_bc fill), with
    ``preact`` the pre-tanh penalty (td3.actor_preact_penalty)."""
    cfg = dataclasses.replace(
        TD3Config(), hidden=(16, 16), policy_delay=2, tau=0.05, actor_preact_penalty=preact
    )
    fast, ref = TD3(5, 4, cfg, seed=5), ReferenceTD3(5, 4, cfg, seed=5)
    for k in range(7):
        b = tiny_batch(10 + k, n=32, obs=5, act=4)
        if bc:  # weights 0, 0.4 (rewritten), 2.0 (demonstration) and 2.4 (both)
            w = torch.tensor([0.0, 0.4, 2.0, 2.4]).repeat(8)
            b = b._replace(executed=b.action.flip(0), bc_weight=w)
        step = "critic_update" if k == 3 else "update"
        torch.manual_seed(k)  # the same target smoothing noise
        m_fast = getattr(fast, step)(b)
        torch.manual_seed(k)
        m_ref = getattr(ref, step)(b)
        assert m_fast.keys() == m_ref.keys()
        for key in m_fast:
            assert m_fast[key] == pytest.approx(m_ref[key], rel=1e-4, abs=1e-6)
    assert fast.n_updates == ref.n_updates == 6
    for net in ("actor", "critic", "actor_target", "critic_target"):
        mine, theirs = getattr(fast, net), getattr(ref, net)
        for p, q in zip(mine.parameters(), theirs.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)


def test_intervention_and_saturation_terms_gradients_equal_autograd():
    """The actor's intervention term (td3.intervention_bc) and pre-tanh penalty
    (td3.actor_preact_penalty) by hand against autograd."""
    from flightlab.td3.gradients import actor_grads

    agent = TD3(5, 4, dataclasses.replace(TD3Config(), hidden=(16, 16)), seed=6)
    b = tiny_batch(8, n=16, obs=5, act=4)
    executed = torch.rand(16, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    intervened = (torch.arange(16) % 3 == 0).float()
    pre = agent.actor.net[:-1](b.obs)  # before the tanh
    pi = torch.tanh(pre)
    q = agent.critic.q1(b.obs, pi)
    scale = 0.4 * q.abs().mean().detach()
    loss_ref = (
        -q.mean()
        + scale * (intervened * ((pi - executed) ** 2).sum(dim=1)).mean()
        + 0.3 * (pre**2).mean()
    )
    ref = torch.autograd.grad(loss_ref, list(agent.actor.parameters()))
    grads, loss = actor_grads(
        agent.actor, agent.critic, b.obs, bc=(executed, 0.4 * intervened), preact=0.3
    )
    torch.testing.assert_close(loss, loss_ref.detach())
    for g, r in zip(grads, ref, strict=True):
        torch.testing.assert_close(g, r)
    # Where nothing was rewritten and lambda is 0 the terms vanish: plain TD3's gradient.
    plain, _ = actor_grads(agent.actor, agent.critic, b.obs)
    none, _ = actor_grads(agent.actor, agent.critic, b.obs, bc=(executed, intervened * 0))
    for g, r in zip(none, plain, strict=True):
        torch.testing.assert_close(g, r)


def test_sample_marks_the_transitions_the_chain_rewrote():
    buf = ReplayBuffer(10, 2, 2)
    executed = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    proposed = executed.copy()
    proposed[1, 0] = 0.9  # the chain changed the second transition's proposal
    buf.add(np.zeros((3, 2)), executed, proposed, np.zeros(3), np.zeros((3, 2)), np.zeros(3))
    b = buf.sample(64, np.random.default_rng(0), bc=(0.4, 0.0))
    changed = torch.isclose(b.executed[:, 0], torch.tensor(0.3))
    assert changed.any() and (~changed).any()
    torch.testing.assert_close(b.bc_weight, 0.4 * changed.float())
    torch.testing.assert_close(b.action, b.executed)  # Q learns the executed action
    assert buf.sample(4, np.random.default_rng(0)).bc_weight is None  # not asked: not formed


@pytest.mark.parametrize("size", [10, 200_003])  # a full ring, a ring partly filled
@pytest.mark.parametrize("chunk_bytes", [1, 3 * 7 * 9 * 4, 1 << 30])  # 1 batch, 3, all 13
def test_sample_many_gives_the_batches_of_as_many_samples(monkeypatch, size, chunk_bytes):
    """One draw of indices for many batches is the draws of one batch after another: the same
    batches, fields, strides and random state after, whether gathered in chunks or at once."""
    import flightlab.td3.buffer as buffer

    monkeypatch.setattr(buffer, "SAMPLE_BYTES", chunk_bytes)
    buf = ReplayBuffer(size, 2, 1)  # rows of 2 + 2 + 1 + 1 + 3 = 9 floats
    rng = np.random.default_rng(3)
    n = min(size, 9000)
    proposed = rng.uniform(-1, 1, (n, 1))
    executed = np.where(rng.random((n, 1)) < 0.5, proposed, 0.0)
    buf.add(rng.normal(size=(n, 2)), executed, proposed, rng.normal(size=n),
            rng.normal(size=(n, 2)), rng.random(n) < 0.1, steps=rng.integers(1, 4, n))  # fmt: skip
    buf.protected = 5
    for action, bc in (("executed", None), ("proposed", (0.4, 0.7))):
        one, many = np.random.default_rng(8), np.random.default_rng(8)
        one.normal(size=3), many.normal(size=3)
        singles = [buf.sample(7, one, action, bc) for _ in range(13)]
        batches = list(buf.sample_many(13, 7, many, action, bc))
        assert len(batches) == 13
        for a, b in zip(singles, batches, strict=True):
            for x, y in zip(a, b, strict=True):
                assert (x is None) == (y is None)
                if x is not None:
                    assert torch.equal(x, y) and x.stride() == y.stride()
        assert one.bit_generator.state == many.bit_generator.state
    assert batches[0].bc_weight is not None and batches[0].steps is not None


def test_protected_rows_are_kept_and_weighted_as_demonstrations():
    buf = ReplayBuffer(5, 1, 1)
    z = np.zeros((2, 1))
    rewritten = np.array([[0.0], [0.5]])  # the chain changed the second demonstration's action
    buf.add(np.array([[1.0], [2.0]]), z, rewritten, np.zeros(2), z, np.zeros(2))  # demonstrations
    buf.protect()
    for k in range(3, 10):  # seven more rows through a ring of three free rows
        buf.add(np.array([[float(k)]]), z[:1], z[:1], np.zeros(1), z[:1], np.zeros(1))
    assert len(buf) == 5 and buf.protected == 2
    assert buf.obs[:, 0].tolist() == [1.0, 2.0, 9.0, 7.0, 8.0]  # 3-6 overwritten, 1-2 kept
    b = buf.sample(200, np.random.default_rng(0), bc=(0.4, 2.5))
    demo = b.obs[:, 0] <= 2.0
    both = b.obs[:, 0] == 2.0  # a demonstration the chain rewrote: both weights
    assert demo.any() and (~demo).any() and both.any()
    torch.testing.assert_close(b.bc_weight, 2.5 * demo.float() + 0.4 * both.float())
    other = ReplayBuffer(5, 1, 1)
    other.load_state_dict(buf.state_dict())
    assert other.protected == 2 and other.pos == buf.pos and other.full
    with pytest.raises(ValueError, match="no room"):
        buf.protect()
    bigger = ReplayBuffer(8, 1, 1)  # resumed with a larger td3.buffer_size
    bigger.load_state_dict(buf.state_dict())
    assert len(bigger) == 5 and not bigger.full and bigger.pos == 5
    assert (bigger.sample(100, np.random.default_rng(0)).obs[:, 0] > 0).all()  # no empty rows


@pytest.mark.slow  # compiling costs 15-35 s here; .ci/run runs it
@pytest.mark.parametrize("bc, preact", [(0.0, 0.0), (0.4, 0.1)])
def test_compiled_update_equals_the_eager_update(bc, preact):
    """td3.compile traces the same arithmetic: nine updates agree with the eager path, each
    through the graph of its kind (actor step or not, n-step discount or not, the layout of the
    batch's tensors), the first of a kind through dynamo and the later ones called directly."""
    cfg = dataclasses.replace(
        TD3Config(),
        hidden=(16, 16),
        policy_delay=2,
        tau=0.05,
        intervention_bc=bc,
        actor_preact_penalty=preact,
    )
    torch._dynamo.reset()  # graphs compiled for another learner stay behind dynamo
    compiled = TD3(5, 4, dataclasses.replace(cfg, compile=True), seed=5)
    eager = TD3(5, 4, cfg, seed=5)
    for k in range(9):  # the kinds of updates 0-3 again in 5-8, update 4's again in 8
        b = tiny_batch(10 + k, n=32, obs=5, act=4)
        b = b._replace(executed=b.action.flip(0), bc_weight=bc * (torch.arange(32) % 2).float())
        b = b if bc else b._replace(executed=None, bc_weight=None)
        if k in (1, 2, 7):  # n-step transitions (td3.n_step): gamma^k in the target
            b = b._replace(steps=(torch.arange(32) % 5 + 1).float())
        if k in (4, 8):  # the first update's kind with strided observations (replay's views)
            wide = torch.cat([b.obs, b.next_obs], dim=1)
            b = b._replace(obs=wide[:, :5], next_obs=wide[:, 5:])
        torch.manual_seed(k)
        m1 = compiled.update(b)
        torch.manual_seed(k)
        m2 = eager.update(b)
        assert m1.keys() == m2.keys()
        for key in m1:
            assert m1[key] == pytest.approx(m2[key], rel=1e-5, abs=1e-7)
    assert compiled.n_updates == eager.n_updates == 9
    assert compiled.actor_opt.t == eager.actor_opt.t == 4
    assert len(compiled._graphs) == 5  # each kind's graph, called directly after its first
    for a, b in (
        (compiled._actor_flat, eager._actor_flat),
        (compiled._critic_flat, eager._critic_flat),
        (compiled._actor_target_flat, eager._actor_target_flat),
        (compiled._critic_target_flat, eager._critic_target_flat),
        (compiled.critic_opt.v, eager.critic_opt.v),
    ):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


@pytest.mark.slow  # two compiles
def test_the_cpp_wrapper_computes_what_the_python_wrapper_does_bit_for_bit(monkeypatch):
    """td3.compile's graphs are called through inductor's C++ wrapper (fast.CPP_WRAPPER): the
    same kernels in the same order as its Python wrapper, so six updates of each kind of graph
    leave every buffer equal to the last bit."""
    import flightlab.td3.fast as fast

    cfg = dataclasses.replace(TD3Config(), hidden=(16, 16), tau=0.05, compile=True)
    agents = {}
    for cpp in (False, True):
        monkeypatch.setattr(fast, "CPP_WRAPPER", cpp)
        torch._dynamo.reset()  # each compiles its own graphs
        agents[cpp] = agent = TD3(5, 4, cfg, seed=5)
        for k in range(6):
            torch.manual_seed(k)
            agent.update(tiny_batch(20 + k, n=32, obs=5, act=4))
        assert len(agent._graphs) == 2  # critic only, critic and actor: called directly
        for fn, _ in agent._graphs.values():  # the wrapper asked for (inductor's source)
            assert ("def call(self, args)" in fn.source_code) is not cpp
    py, cpp = agents[False], agents[True]
    for name, a in py._state_tensors().items():
        assert torch.equal(a, cpp._state_tensors()[name]), name
    assert not torch.equal(py._critic_flat, TD3(5, 4, cfg, seed=5)._critic_flat)  # they moved


@pytest.mark.slow
def test_compile_without_a_compiler_says_what_to_set(monkeypatch):
    import torch._inductor.config as inductor_config

    from flightlab.errors import ConfigError

    monkeypatch.setattr(inductor_config, "fx_graph_cache", False)
    monkeypatch.setattr(inductor_config.cpp, "cxx", (None, "/nonexistent/g++"))
    agent = TD3(5, 4, dataclasses.replace(TD3Config(), hidden=(7,), compile=True))
    with pytest.raises(ConfigError, match=r"td3.compile: .*set td3.compile: false"):
        agent.update(tiny_batch(1, n=32, obs=5, act=4))


def test_exploration_noise_is_independent_or_ar1_with_the_configured_std():
    from flightlab.td3.actions import ExplorationNoise

    plain = ExplorationNoise(0.2, 0.0, (3, 4), np.random.default_rng(5))
    np.testing.assert_array_equal(  # rho 0: the paper's per-step Gaussian, the same draws
        plain.sample(), np.random.default_rng(5).normal(0.0, 0.2, (3, 4))
    )
    ou = ExplorationNoise(0.2, 0.9, (4000, 2), np.random.default_rng(6))
    x = np.stack([ou.sample() for _ in range(60)])  # (step, env, action)
    assert x.std() == pytest.approx(0.2, rel=0.02)  # stationary from the first step on
    assert x[0].std() == pytest.approx(0.2, rel=0.03)
    lag1 = np.mean(x[1:] * x[:-1]) / np.mean(x * x)
    assert lag1 == pytest.approx(0.9, abs=0.01)
    lag10 = np.mean(x[10:] * x[:-10]) / np.mean(x * x)
    assert lag10 == pytest.approx(0.9**10, abs=0.02)


def test_behaviour_cloning_fits_the_demonstrated_actions_and_syncs_the_target():
    cfg = dataclasses.replace(TD3Config(), hidden=(32, 32), batch_size=64)
    agent = TD3(3, 2, cfg, seed=5)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(512, 3, generator=g)
    actions = torch.tanh(obs[:, :2] * torch.tensor([1.5, -0.8]) + 0.2)  # a smooth "expert"
    critic0, n0 = params(agent.critic), agent.n_updates

    def mse():
        with torch.no_grad():
            return float(((agent.actor(obs) - actions) ** 2).sum(dim=1).mean())

    before = mse()
    agent.pretrain_actor(obs, actions, 600, 3e-3, torch.Generator().manual_seed(1))
    assert mse() < 0.05 * before
    assert all(torch.equal(a, b) for a, b in zip(params(agent.actor), params(agent.actor_target)))
    # Only the actor learned: the critics and the TD3 counters are as they were.
    assert all(torch.equal(a, b) for a, b in zip(critic0, params(agent.critic)))
    assert agent.n_updates == n0 and agent.actor_opt.t == 0


@LEARNERS
def test_critic_update_is_the_critic_step_of_update_and_a_soft_target_update(learner):
    cfg = dataclasses.replace(TD3Config(), hidden=(8,), policy_delay=1000, tau=0.1)
    warm, plain = learner(3, 2, cfg, seed=6), learner(3, 2, cfg, seed=6)
    target0, actor0 = params(warm.critic_target), params(warm.actor)
    b = tiny_batch(3)
    torch.manual_seed(9)
    m_warm = warm.critic_update(b)
    torch.manual_seed(9)  # the same smoothing noise
    m_plain = plain.update(b)  # critic only: the actor waits 1000 updates
    assert m_warm == m_plain
    for a, b_ in zip(params(warm.critic), params(plain.critic)):
        torch.testing.assert_close(a, b_)
    for new_t, old_t, online in zip(params(warm.critic_target), target0, params(warm.critic)):
        torch.testing.assert_close(new_t, 0.1 * online + 0.9 * old_t)
    assert all(torch.equal(a, b_) for a, b_ in zip(actor0, params(warm.actor)))
    assert warm.n_updates == 0 and plain.n_updates == 1


def test_the_default_pre_tanh_penalty_keeps_a_pushed_down_actor_out_of_saturation():
    """A critic that pays for lower v (reward -v) pushes the actor's v to its bound. Plain TD3
    (penalty 0) drives the pre-tanh output deep into saturation, where tanh' ~ 0 leaves no
    gradient to move again; the default td3.actor_preact_penalty holds it where tanh still has
    slope."""

    def v_preactivation(penalty: float) -> torch.Tensor:
        cfg = dataclasses.replace(
            TD3Config(), hidden=(16, 16), batch_size=64, n_step=1, actor_preact_penalty=penalty
        )
        agent = TD3(3, 2, cfg, seed=0)
        rng = np.random.default_rng(0)
        buf = ReplayBuffer(1000, 3, 2)
        obs = rng.normal(size=(1000, 3))
        act = rng.uniform(-1.0, 1.0, (1000, 2))
        buf.add(obs, act, act, -act[:, 0], rng.normal(size=(1000, 3)), np.zeros(1000))
        for _ in range(1000):
            agent.update(buf.sample(64, rng))
        with torch.no_grad():
            return agent.actor.preactivation(torch.as_tensor(obs, dtype=torch.float32))[:, 0]

    assert TD3Config().actor_preact_penalty > 0.0
    held = v_preactivation(TD3Config().actor_preact_penalty)
    plain = v_preactivation(0.0)
    assert held.min() > -2.5  # tanh' >= 0.03 everywhere
    assert plain.min() < -5.0  # tanh' < 2e-4: saturated


@LEARNERS
def test_the_weight_average_follows_the_actor_with_its_time_constant(learner):
    # TD3's actor lies in one buffer (one step on the two buffers), the reference's does not.
    agent = learner(3, 2, TD3Config(hidden=(8, 8), batch_size=8, policy_delay=1))
    average = WeightAverage(agent.actor, horizon=4)
    assert (average._theirs_flat is not None) == (learner is TD3)
    expected = [p.detach().clone() for p in agent.actor.parameters()]
    for k in range(6):
        agent.update(tiny_batch(seed=k))
        average.update()
        for e, p in zip(expected, agent.actor.parameters(), strict=True):
            e += (p.detach() - e) / 4  # theta_bar <- theta_bar + (theta - theta_bar) / horizon
    for a, e, p in zip(
        average.module.parameters(), expected, agent.actor.parameters(), strict=True
    ):
        torch.testing.assert_close(a, e, rtol=1e-6, atol=1e-7)
        assert not torch.allclose(a, p)  # an average, not the latest weights
    assert not any(p.requires_grad for p in average.module.parameters())
    restored = WeightAverage(agent.actor, horizon=4)
    restored.load_state_dict(average.state_dict())
    for a, b in zip(restored.module.parameters(), average.module.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("protected", [0, 7])
def test_rows_since_names_every_row_written_after_a_count(protected):
    # A copy of the rows taken at each count, brought up to date with rows_since's ranges
    # alone, equals the buffer's rows: the ring's wrap past the protected rows, adds that
    # straddle the end, and gaps of a whole turn or more.
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(30, 2, 1)

    def add(k):
        buf.add(
            rng.normal(size=(k, 2)), rng.normal(size=(k, 1)), rng.normal(size=(k, 1)),
            rng.normal(size=k), rng.normal(size=(k, 2)), np.zeros(k),
        )  # fmt: skip

    if protected:
        add(protected)
        buf.protect()
    snapshots = []
    for k in (5, 9, 13, 1, 17, 40, 3, 23, 8):
        snapshots.append((buf.added, buf.storage()[: len(buf)].copy()))
        add(k)
        for count, old in snapshots:
            rows = np.zeros_like(buf.storage()[: len(buf)])
            rows[: len(old)] = old
            for start, stop in buf.rows_since(count):
                rows[start:stop] = buf.storage()[start:stop]
            np.testing.assert_array_equal(rows, buf.storage()[: len(buf)])
    assert buf.full and buf.added > 2 * buf.capacity
    assert buf.rows_since(buf.added) == []
    assert sum(b - a for a, b in buf.rows_since(buf.added - 4)) == 4
    # The count survives a checkpoint, and one without it loads with the same positions.
    again = ReplayBuffer(30, 2, 1)
    again.load_state_dict(buf.state_dict())
    assert again.added == buf.added
    older = ReplayBuffer(30, 2, 1)
    older.load_state_dict({k: v for k, v in buf.state_dict().items() if k != "added"})
    assert older.rows_since(older.added - 4) == buf.rows_since(buf.added - 4)
