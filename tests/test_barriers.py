"""Look-ahead barriers: hand-computed values and gradients, finite differences, soundness."""

from __future__ import annotations

import numpy as np
import pytest

from flightlab.mission import load_mission
from safety.barriers import LookaheadBarriers
from safety.constraints import SafeZone
from tests.conftest import MISSIONS, make_mission


def rows(b, state):
    h, dh = b.evaluate(np.array(state, float))
    return {label: (h[k], dh[k]) for k, label in enumerate(b.labels)}


def test_pair_barriers_by_hand():
    b = LookaheadBarriers(make_mission("connectivity").zone, lookahead_m=0.05)
    r = rows(b, [[0, 0, np.pi / 2], [1, 0, np.pi / 2]])
    # p~1 = (0, 0.05), p~2 = (1, 0.05): distance 1.
    h, dh = r["collision:0-1"]
    assert h == pytest.approx(1.0 - (0.3 + 0.1))
    np.testing.assert_allclose(dh[0], [-1, 0, 0.05], atol=1e-12)
    np.testing.assert_allclose(dh[1], [1, 0, -0.05], atol=1e-12)
    h, dh = r["connectivity:0-1"]
    assert h == pytest.approx((1.5 - 0.1) - 1.0)
    np.testing.assert_allclose(dh[0], [1, 0, -0.05], atol=1e-12)


def test_obstacle_and_boundary_barriers_by_hand():
    m = make_mission("obstacles")
    b = LookaheadBarriers(m.zone, lookahead_m=0.05)
    # Agent 0 at (-1.2, 0.4) heading +x towards obstacle 0 at (-0.6, 0.4), radius 0.25.
    r = rows(b, [[-1.2, 0.4, 0.0], [-1.2, -0.4, 0.0]])
    h, dh = r["obstacle:0-0"]
    assert h == pytest.approx((0.6 - 0.05) - (0.25 + 0.1 + 0.05))
    np.testing.assert_allclose(dh[0], [-1, 0, 0], atol=1e-12)
    # Boundary: x_max = 2, p~x = -1.15: h = (2 - 0.05) - (-1.15).
    h, dh = r["boundary:0-x_max"]
    assert h == pytest.approx(1.95 + 1.15)
    np.testing.assert_allclose(dh[0], [-1, 0, 0], atol=1e-12)
    h, dh = r["boundary:1-y_min"]
    assert h == pytest.approx(-0.4 - (-1.5 + 0.05))
    np.testing.assert_allclose(dh[1], [0, 1, 0.05], atol=1e-12)


@pytest.mark.parametrize("path", MISSIONS, ids=lambda p: p.stem)
def test_gradients_match_finite_differences(path):
    m = load_mission(path)
    b = LookaheadBarriers(m.zone, 0.07)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = m.starts + rng.normal(0, 0.3, m.starts.shape)
        _, dh = b.evaluate(x)
        num = np.zeros_like(dh)
        eps = 1e-6
        for i in range(m.n_agents):
            for k in range(3):
                xp, xm = x.copy(), x.copy()
                xp[i, k] += eps
                xm[i, k] -= eps
                num[:, i, k] = (b.evaluate(xp)[0] - b.evaluate(xm)[0]) / (2 * eps)
        np.testing.assert_allclose(dh, num, atol=1e-7)
        assert np.all((np.abs(dh).sum(-1) > 0) <= b.pattern)  # the pattern covers every entry


@pytest.mark.parametrize("path", MISSIONS, ids=lambda p: p.stem)
def test_safe_lookahead_points_imply_safe_agents(path):
    m = load_mission(path)
    b = LookaheadBarriers(m.zone, 0.1)
    zone = SafeZone(m.zone)
    rng = np.random.default_rng(1)
    lo = np.array([m.workspace.x[0], m.workspace.y[0], -np.pi])
    hi = np.array([m.workspace.x[1], m.workspace.y[1], np.pi])
    states = rng.uniform(lo, hi, (4000, m.n_agents, 3))
    certified = np.array([b.evaluate(s)[0].min() >= 0 for s in states])
    assert certified.sum() > 20
    assert zone.is_safe(states[certified]).all()
