"""The geometric safe zone Z against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from safety.barriers import LookaheadBarriers
from safety.constraints import SafeZone, obstacle_distances, separations
from tests.conftest import make_mission


def test_hand_computed_margins_and_violations():
    m = make_mission(
        "obstacles"
    )  # d_min 0.3, d_max 1.5, obstacles r .25/.25/.15 + 0.1, B x±2 y±1.5
    zone = SafeZone(m.zone)
    # Agent 0 at (-0.6, 0.75): 0.35 m from obstacle 0's centre, exactly on its keep-out circle.
    # Agent 1 at (1.0, -1.6): 0.1 m outside B (y < -1.5); 2.35... from agent 0.
    x = np.array([[-0.6, 0.75, 0.0], [1.0, -1.6, 0.0]])
    d01 = np.hypot(1.6, 2.35)
    mg = zone.margins(x)
    assert mg.collision[0] == pytest.approx(d01 - 0.3)
    assert mg.connectivity[0] == pytest.approx(1.5 - d01)
    assert mg.obstacle[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert mg.obstacle[1, 1] == pytest.approx(np.hypot(0.4, 1.2) - 0.35)
    assert mg.boundary[1] == pytest.approx(-0.1)
    v = zone.violations(x)
    assert v["collision"] == 0.0
    assert v["connectivity"] == pytest.approx(d01 - 1.5)
    assert v["obstacle"] == 0.0  # on the circle is allowed
    assert v["boundary"] == pytest.approx(0.1)
    assert not zone.is_safe(x)
    # Push agent 0 1 cm into the obstacle's keep-out radius.
    x[0, 1] = 0.74
    assert zone.violations(x)["obstacle"] == pytest.approx(0.01)


def test_the_distances_are_np_linalg_norms_bit_for_bit():
    """The distances are written out for speed; runs stay reproducible only if they are the very
    numbers np.linalg.norm gives (the flight's records and the shield's decisions compare them)."""
    rng = np.random.default_rng(3)
    states = rng.normal(0.0, 2.0, (10, 7, 4, 3))  # a shield's (H, K, N, 3) rollout shape
    centres = rng.normal(0.0, 1.0, (5, 2))
    pos = states[..., :2]
    np.testing.assert_array_equal(
        obstacle_distances(states, centres),
        np.linalg.norm(pos[..., :, None, :] - centres, axis=-1),
    )
    i, j = np.triu_indices(4, 1)
    np.testing.assert_array_equal(
        separations(states), np.linalg.norm(pos[..., i, :] - pos[..., j, :], axis=-1)
    )


def test_batched_evaluation_matches_single():
    m = make_mission("swap4")
    zone = SafeZone(m.zone)
    rng = np.random.default_rng(0)
    xs = rng.uniform(-2, 2, (5, 7, 4, 3))
    batched = zone.flat_margins(xs)
    for idx in np.ndindex(5, 7):
        np.testing.assert_array_equal(batched[idx], zone.flat_margins(xs[idx]))
    assert separations(xs).shape == (5, 7, 6)


def test_zero_lookahead_barriers_are_the_constraints():
    m = make_mission("obstacles")
    b = LookaheadBarriers(m.zone, lookahead_m=0.0)
    rng = np.random.default_rng(2)
    for _ in range(20):
        x = rng.uniform([-2, -1.5, -3], [2, 1.5, 3], (2, 3))
        h, dh = b.evaluate(x)
        margins = SafeZone(m.zone).margins(x)
        for kind in ("collision", "connectivity", "obstacle", "boundary"):
            rows = [k for k, label in enumerate(b.labels) if label.startswith(kind)]
            assert h[rows].min() == pytest.approx(float(margins.worst(kind)), abs=1e-12)
        assert np.all(dh[..., 2] == 0.0)  # position barriers: no heading dependence
