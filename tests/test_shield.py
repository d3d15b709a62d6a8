"""The predictive shield: pass, resample, fall back, and not blocking recovery."""

from __future__ import annotations

import numpy as np

from flightlab import dynamics
from safety.constraints import SafeZone
from safety.shield import PredictiveShield
from tests.conftest import make_mission


def shield_for(m, **kw):
    return PredictiveShield(SafeZone(m.zone), m.actions.low, m.actions.high, m.dt_s, **kw)


# Agent 0 just outside obstacle 0's keep-out radius (0.35 m) and heading straight at it.
NEAR = np.array([[-1.0, 0.4, 0.0], [-1.0, -0.4, 0.0]])


def test_safe_action_passes():
    m = make_mission("obstacles")
    out = shield_for(m).filter(NEAR, np.array([[0.0, 0.5], [0.2, 0.0]]))
    assert out.reason == "pass" and out.details["tries"] == 0


def test_unsafe_action_is_resampled_into_a_safe_one():
    m = make_mission("obstacles")
    shield = shield_for(m, horizon=10, noise_std=0.5, max_tries=256, seed=3)
    action = np.array([[0.5, 0.0], [0.1, 0.0]])
    assert not shield.safe_for_horizon(NEAR, action[None])[0]
    out = shield.filter(NEAR, action)
    assert out.reason == "resampled" and out.details["tries"] >= 1
    # Independent rollout of the chosen action: safe for the whole horizon.
    x, zone = NEAR.copy(), SafeZone(m.zone)
    for _ in range(10):
        x = dynamics.step(x, out.action, m.dt_s)
        assert zone.is_safe(x)


def test_no_safe_candidate_falls_back_to_stop():
    m = make_mission("obstacles")
    shield = shield_for(m, noise_std=0.0, max_tries=8)
    out = shield.filter(NEAR, np.array([[0.5, 0.0], [0.1, 0.0]]))
    assert out.reason == "fallback_stop"
    assert out.details["tries"] == 8
    np.testing.assert_array_equal(out.action, 0.0)


def test_recovery_from_a_violation_is_not_blocked():
    m = make_mission("obstacles")
    inside = np.array([[-0.85, 0.4, np.pi], [-1.0, -0.4, 0.0]])  # 0.25 m from the centre: too close
    assert not SafeZone(m.zone).is_safe(inside)
    shield = shield_for(m, noise_std=0.0, max_tries=1)
    away = np.array([[0.3, 0.0], [0.0, 0.0]])  # moving away only improves the margin
    assert shield.filter(inside, away).reason == "pass"
    towards = np.array([[0.0, 0.0], [0.0, 0.0]])
    assert shield.filter(inside, towards).reason == "pass"  # holding still does not worsen it
