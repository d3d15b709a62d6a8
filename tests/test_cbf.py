"""The CBF-QP filter against closed-form and reference solutions."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from safety.barriers import LookaheadBarriers
from safety.cbf import CbfQpFilter, class_k
from tests.conftest import make_mission


def one_agent_mission():
    return make_mission(
        "connectivity",
        agents=[{"name": "a", "start": [1.5, 0.0, 0.3], "goal": [0.0, 0.0]}],
        constraints={"boundary": {"margin_m": 0.0}},
        actions={"v": [-0.5, 0.5], "omega": [-1.5, 1.5]},
    )


def test_single_active_row_matches_closed_form():
    m = one_agent_mission()
    cbf = CbfQpFilter(
        LookaheadBarriers(m.zone, 0.05), m.actions.low, m.actions.high, class_k("linear", 2.0)
    )
    x = np.array([[1.85, 0.0, 0.3]])
    u_rl = np.array([[0.45, 0.4]])
    h, lg, b = cbf.constraint_rows(x)
    active = lg @ u_rl.reshape(-1) < b
    assert active.sum() == 1  # only the x_max wall binds
    a, bj = lg[active][0], b[active][0]
    w = 1.0 / (m.actions.high - m.actions.low) ** 2
    expected = u_rl.reshape(-1) + (bj - a @ u_rl.reshape(-1)) / np.sum(a**2 / w) * a / w
    out = cbf.filter(x, u_rl)
    assert out.reason == "filtered"
    np.testing.assert_allclose(out.action.reshape(-1), expected, atol=2e-4)
    assert a @ out.action.reshape(-1) >= bj - 1e-4  # the barrier condition holds


def test_satisfied_rows_pass_without_solving():
    m = one_agent_mission()
    cbf = CbfQpFilter(LookaheadBarriers(m.zone), m.actions.low, m.actions.high)
    out = cbf.filter(np.array([[0.0, 0.0, 0.0]]), np.array([[0.3, 0.2]]))
    assert out.reason == "pass" and cbf.solves == 0
    np.testing.assert_array_equal(out.action, [[0.3, 0.2]])


class WallBehind:
    """A toy barrier h = -1 with dh/dx = (1, 0, 0): demands v >= alpha(1) = 2 m/s at heading 0."""

    n_rows = 1
    pattern = np.array([[True]])
    labels = ("toy",)

    def evaluate(self, state):
        return np.array([-1.0]), np.array([[[1.0, 0.0, 0.0]]])


def test_infeasible_qp_is_relaxed_and_reported():
    m = one_agent_mission()
    cbf = CbfQpFilter(WallBehind(), m.actions.low, m.actions.high, class_k("linear", 2.0))
    out = cbf.filter(np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0]]))
    assert out.reason == "infeasible_relaxed"
    assert cbf.relaxed == 1
    np.testing.assert_allclose(out.action, [[0.5, 0.0]], atol=1e-3)  # as close as the bounds allow
    assert out.details["slack_max"] == pytest.approx(1.5, abs=1e-2)


def reference_qp(u_rl, lg, b, w, low, high):
    """The same QP, dense, by SLSQP."""
    return minimize(
        lambda u: np.sum(w * (u - u_rl) ** 2),
        u_rl,
        jac=lambda u: 2 * w * (u - u_rl),
        bounds=list(zip(low, high)),
        constraints=[{"type": "ineq", "fun": lambda u: lg @ u - b, "jac": lambda u: lg}],
        method="SLSQP",
        options={"ftol": 1e-12, "maxiter": 500},
    )


def test_matches_a_dense_reference_solver():
    m = make_mission("obstacles")
    cbf = CbfQpFilter(LookaheadBarriers(m.zone), m.actions.low, m.actions.high)
    rng = np.random.default_rng(4)
    low, high = np.tile(m.actions.low, 2), np.tile(m.actions.high, 2)
    w = 1.0 / (high - low) ** 2
    checked = 0
    for _ in range(60):
        x = m.starts.copy()
        x[:, 0] += rng.uniform(0.3, 0.55)  # close to obstacle 0 / 1
        x[:, 2] = rng.uniform(-1, 1, 2)
        if cbf.constraint_rows(x)[0].min() < 0:
            continue
        u_rl = rng.uniform(m.actions.low, m.actions.high, (2, 2))
        out = cbf.filter(x, u_rl)
        if out.reason != "filtered":
            continue
        _, lg, b = cbf.constraint_rows(x)
        ref = reference_qp(u_rl.reshape(-1), lg, b, w, low, high)
        assert ref.success
        np.testing.assert_allclose(out.action.reshape(-1), ref.x, atol=5e-3)
        checked += 1
    assert checked >= 10


def test_cubic_class_k():
    alpha = class_k("cubic", 2.0)
    assert alpha(np.array([0.5]))[0] == pytest.approx(0.25)
    with pytest.raises(ValueError):
        class_k("quadratic", 1.0)


def test_non_finite_input_stops_and_does_not_poison_later_solves():
    m = make_mission("obstacles")
    cbf = CbfQpFilter(LookaheadBarriers(m.zone), m.actions.low, m.actions.high)
    x = m.starts.copy()
    x[:, 0] += 0.45  # near obstacles 0 and 1, still inside C
    assert cbf.constraint_rows(x)[0].min() >= 0
    push = np.array([[0.5, 0.0], [0.5, 0.0]])
    before = cbf.filter(x, push)
    bad = cbf.filter(x, np.array([[np.nan, 0.0], [0.5, 0.0]]))
    assert bad.reason == "non_finite_input"
    np.testing.assert_array_equal(bad.action, 0.0)
    after = cbf.filter(x, push)
    assert after.reason == before.reason == "filtered"
    np.testing.assert_allclose(after.action, before.action, atol=1e-4)


def head_on_pair():
    """Two agents 0.54 m apart flying at each other: the collision row binds."""
    m = make_mission(
        "collision",
        agents=[
            {"name": "a", "start": [-1.5, 0.0, 0.0], "goal": [1.5, 0.0]},
            {"name": "b", "start": [1.5, 0.0, np.pi], "goal": [-1.5, 0.0]},
        ],
    )
    x = np.array([[-0.27, 0.0, 0.0], [0.27, 0.0, np.pi]])
    return m, x, np.array([[0.5, 0.0], [0.5, 0.0]])


def test_circulation_turns_both_agents_the_same_hand_and_keeps_every_row():
    m, x, u_rl = head_on_pair()
    plain = CbfQpFilter(LookaheadBarriers(m.zone), m.actions.low, m.actions.high).filter(x, u_rl)
    assert plain.reason == "filtered" and np.all(plain.action[:, 0] < 0.5)
    np.testing.assert_allclose(plain.action[:, 1], 0.0, atol=1e-3)  # nobody turns: deadlock
    cbf = CbfQpFilter(
        LookaheadBarriers(m.zone),
        m.actions.low,
        m.actions.high,
        circulation_gain=1.0,
        lookahead_m=0.05,
    )
    out = cbf.filter(x, u_rl)
    assert out.reason == "filtered" and out.details["circulation"] > 0.0
    # Clockwise about the other agent: a (heading east) and b (heading west) both turn left.
    assert np.all(out.action[:, 1] > 0.5)
    _, lg, b = cbf.constraint_rows(x)
    assert np.all(lg @ out.action.reshape(-1) >= b - 1e-4)  # the constraints are the plain QP's
    # The QP is the plain one around the biased reference (dense reference solver).
    h, dh = cbf.barrier.evaluate(x)
    u_ref = np.clip(
        u_rl.reshape(-1) + cbf.circulation(x, dh, lg @ u_rl.reshape(-1) < b, u_rl.reshape(-1)),
        cbf.low,
        cbf.high,
    )
    ref = reference_qp(u_ref, lg, b, 1.0 / (cbf.high - cbf.low) ** 2, cbf.low, cbf.high)
    np.testing.assert_allclose(out.action.reshape(-1), ref.x, atol=5e-3)


def test_circulation_leaves_stopping_agents_and_single_agent_rows_alone():
    m, x, _ = head_on_pair()
    cbf = CbfQpFilter(
        LookaheadBarriers(m.zone),
        m.actions.low,
        m.actions.high,
        circulation_gain=1.0,
        lookahead_m=0.05,
    )
    h, dh = cbf.barrier.evaluate(x)
    u = np.array([0.5, 0.0, 0.0, 0.0])  # b stops: only a runs into the row
    du = cbf.circulation(x, dh, np.ones(cbf.m, bool), u)
    assert du[1] > 0.0 and np.all(du[2:] == 0.0)
    wall = one_agent_mission()
    single = CbfQpFilter(
        LookaheadBarriers(wall.zone),
        wall.actions.low,
        wall.actions.high,
        circulation_gain=1.0,
        lookahead_m=0.05,
    )
    x1 = np.array([[1.85, 0.0, 0.3]])
    h1, dh1 = single.barrier.evaluate(x1)
    assert np.all(single.circulation(x1, dh1, np.ones(single.m, bool), np.array([0.45, 0.4])) == 0)
    with pytest.raises(ValueError, match="look-ahead"):
        CbfQpFilter(LookaheadBarriers(m.zone), m.actions.low, m.actions.high, circulation_gain=1.0)
