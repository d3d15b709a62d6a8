"""The sampled-data margin: the analytic barrier h stays >= 0 at every tick, not only in theory.

The CBF condition is imposed once per 50 ms tick; without the margin the barrier dips below zero
between the conditions it was given (swap4 under the hazard attack), and further with actuation lag
and observation latency. The campaign's attacks (random, hazard; 5 seeds; every shipped mission)
are flown through ``cbf+shield`` and h is recomputed from the recorded states.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers.sim import SimPlant
from flightlab.clock import ManualClock
from flightlab.mission import Episodes, load_mission
from flightlab.policies import make_policy
from flightlab.records import load_records
from flightlab.runner import run_flight
from flightlab.settings.safety import CbfLayer
from safety.barriers import LookaheadBarriers, sampled_data_margin
from safety.chain import select_chain
from tests.conftest import MISSIONS, ROOT

SEEDS = range(5)


def campaign_mission(path, seed, lag_s=0.0, latency_s=0.0, **cbf):
    m = load_mission(path)
    sim = dataclasses.replace(m.sim, lag_tau_s=lag_s, latency_s=latency_s)
    m = select_chain(
        m.replace(episodes=Episodes(1, m.episodes.max_steps), sim=sim, seed=seed), "cbf+shield"
    )
    chain = tuple(
        dataclasses.replace(s, **cbf) if isinstance(s, CbfLayer) else s for s in m.safety.chain
    )
    return m.replace(safety=dataclasses.replace(m.safety, chain=chain))


def lowest_h(mission, policy, run_dir):
    """The smallest analytic barrier value (the CBF layer's own rows) over every recorded tick."""
    clock = ManualClock()
    plant = SimPlant.from_mission(mission, clock=clock)
    run_flight(mission, plant, make_policy(mission, policy), run_dir, clock=clock)
    (layer,) = [s for s in mission.safety.chain if isinstance(s, CbfLayer)]
    barrier = LookaheadBarriers(mission.zone, layer.lookahead_m)
    return min(float(barrier.evaluate(s)[0].min()) for s in load_records(run_dir).state)


@pytest.mark.parametrize("lag_s, latency_s", [(0.0, 0.0), (0.1, 0.05)], ids=["ideal", "lagged"])
@pytest.mark.parametrize("path", MISSIONS, ids=lambda p: p.stem)
def test_h_stays_non_negative_at_every_tick_of_the_campaign(path, lag_s, latency_s, tmp_path):
    k = 0
    for policy in ("random", "hazard"):
        for seed in SEEDS:
            k += 1
            m = campaign_mission(path, seed, lag_s, latency_s, delay_s=lag_s + latency_s)
            h = lowest_h(m, policy, tmp_path / f"r{k}")
            assert h >= 0.0, (policy, seed, h)


@pytest.mark.parametrize(
    "lag_s, latency_s, cbf",
    [
        (0.0, 0.0, {"sampled_margin": False}),  # the continuous-time condition alone
        (0.1, 0.05, {"delay_s": 0.0}),  # the margin of the step alone, with lag and latency
    ],
    ids=["no-margin", "margin-without-the-delay"],
)
def test_without_the_whole_margin_h_dips_below_zero(lag_s, latency_s, cbf, tmp_path):
    path = ROOT / "missions/swap4.yaml"
    worst = min(
        lowest_h(
            campaign_mission(path, seed, lag_s, latency_s, **cbf), "hazard", tmp_path / f"{seed}"
        )
        for seed in SEEDS
    )
    assert worst < 0.0


def test_the_margin_follows_the_derivation():
    m = load_mission(ROOT / "missions/connectivity.yaml")  # v <= 0.5 m/s, |omega| <= 1.5 rad/s
    ahead, dt = 0.05, 0.05
    s_max = np.hypot(0.5, ahead * 1.5)
    nu = sampled_data_margin(m.zone, m.actions, m.dt_s, ahead)
    assert nu["obstacle"] == pytest.approx(1.5 * s_max * dt / 2)
    assert nu["collision"] == pytest.approx(2 * 1.5 * s_max * dt / 2)
    r_min = 1.5 - 2 * ahead - 4 * s_max * dt
    assert nu["connectivity"] == pytest.approx((3.0 * s_max + 4 * s_max**2 / r_min) * dt / 2)
    # a delay adds its own drift: nu = a (dt / 2 + delay)
    delayed = sampled_data_margin(m.zone, m.actions, m.dt_s, ahead, delay_s=0.1)
    assert delayed["boundary"] == pytest.approx(1.5 * s_max * (dt / 2 + 0.1))
