"""Sparse pairs: the rows the sparse CBF-QP leaves out cannot bind, the sparse filter and shield
give the dense ones' answers, and the QP's rows grow with the agents, not with the pairs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import safety.cbf as cbf_module
import safety.qp as qp_module
from drivers.sim import SimPlant
from flightlab import dynamics
from flightlab.mission import mission_from_data
from flightlab.plant import flight
from flightlab.policies import RandomPolicy
from safety.barriers import LookaheadBarriers, lookahead_points, sampled_data_margin
from safety.cbf import CbfQpFilter, SparseCbfQpFilter, class_k
from safety.chain import build_chain
from safety.constraints import SafeZone, pair_indices
from safety.neighbours import pairs_beyond, pairs_within, smallest_reaching
from safety.pairs import pair_positions
from safety.shield import PredictiveShield
from tests.conftest import mission_data, ring_data


def ring_with_connectivity(n=16):
    """A ring small enough for an all-pairs connectivity limit (antipodes 2.8 m apart, d_max 3)."""
    return ring_data(n, 1.4, constraints={**mission_data("swap4")["constraints"]})


MISSIONS = {
    "ring16": lambda: ring_data(16),
    "ring16-connectivity": ring_with_connectivity,
    "swap4": lambda: mission_data("swap4"),
    "obstacles": lambda: mission_data("obstacles"),
}


def filters(m, gain=1.0, alpha=None):
    """The dense and the sparse filter of one mission, as the chain builds them."""
    b = LookaheadBarriers(m.zone, 0.05)
    nu = sampled_data_margin(m.zone, m.actions, m.dt_s, 0.05)
    margin = np.array([nu[k] for k in b.kinds])
    alpha = alpha or class_k("linear", 2.0)
    args = (m.actions.low, m.actions.high, alpha, 100.0, gain, 0.05, margin)
    return CbfQpFilter(b, *args), SparseCbfQpFilter(b, *args)


def random_states(m, rng, count, inside=None):
    """``count`` joint states about the mission's starts: shrunk towards the centre (crowded),
    jittered and turned at random. With ``inside`` (a filter), only states where every row of
    its barrier is >= 0; of a mission of more than four agents (which would rarely be), states
    about the starts, jittered and turned a little."""
    out = []
    while len(out) < count:
        x = m.starts.copy()
        if inside is None or m.n_agents <= 4:
            x[:, :2] *= rng.uniform(0.3, 1.0)
            x[:, :2] += rng.normal(0.0, 0.3, x[:, :2].shape)
            x[:, 2] = rng.uniform(-np.pi, np.pi, m.n_agents)
        else:
            x[:, :2] *= rng.uniform(0.9, 1.05)
            x[:, :2] += rng.normal(0.0, 0.03, x[:, :2].shape)
            x[:, 2] += rng.uniform(-0.6, 0.6, m.n_agents)
        if inside is None or inside.constraint_rows(x)[0].min() >= 0.0:
            out.append(x)
    return out


# -- the spatial index ---------------------------------------------------------------------------


@pytest.mark.parametrize("n", [0, 1, 2, 7, 40])
def test_the_index_finds_the_pairs_brute_force_finds(n):
    rng = np.random.default_rng(n)
    points = rng.uniform(-2.0, 2.0, (n, 2))
    every = list(itertools.combinations(range(n), 2))
    dist = {(i, j): np.hypot(*(points[i] - points[j])) for i, j in every}
    for r in (0.0, 0.5, 1.5, 6.0):
        near = [p for p in every if dist[p] <= r]
        far = [p for p in every if dist[p] >= r]
        assert list(zip(*pairs_within(points, r))) == near
        assert list(zip(*pairs_beyond(points, r))) == far
    i, j = pair_indices(n)
    np.testing.assert_array_equal(pair_positions(i, j, n), np.arange(len(i)))


def test_smallest_reaching_inverts_the_class_k_function():
    assert smallest_reaching(class_k("linear", 2.0), 1.0) == pytest.approx(0.5, abs=1e-12)
    h = smallest_reaching(class_k("cubic", 2.0), 0.25)
    assert h == pytest.approx(0.5, abs=1e-12) and 2.0 * h**3 >= 0.25
    assert smallest_reaching(lambda h: 0.0 * h, 1.0) == float("inf")  # no row can be left out


# -- no constraint missed ------------------------------------------------------------------------


@pytest.mark.parametrize("name", MISSIONS)
@pytest.mark.parametrize("alpha", ["linear", "cubic"])
def test_rows_left_out_hold_for_every_admissible_input(name, alpha):
    """Every row the sparse filter leaves out has ``min over the input box of Lg u >= b``: it
    excludes no input, so leaving it out of the QP changes neither its solution nor the pass."""
    m = mission_from_data(MISSIONS[name]())
    dense, sparse = filters(m, alpha=class_k(alpha, 2.0))
    low, high = dense.low, dense.high
    rng = np.random.default_rng(5)
    left_out = bound = 0
    for x in random_states(m, rng, 60):
        _, lg, b = dense.constraint_rows(x)
        kept = dense.barrier.row_index(sparse.select(lookahead_points(x, 0.05)))
        out = np.setdiff1d(np.arange(dense.m), kept)
        worst = np.minimum(lg * low, lg * high).sum(axis=1)  # min over the box, row by row
        assert np.all(worst[out] >= b[out] - 1e-12)
        left_out += len(out)
        bound += int(np.sum(worst[kept] < b[kept]))  # kept rows that some input breaks
    assert left_out > 0 and bound > 0


def test_the_radius_is_tight():
    """Two agents a hair inside the collision radius, look-ahead points closing at the full
    ``2 s``: some admissible input breaks their row (so the radius cannot be smaller)."""
    m = mission_from_data(ring_data(2))
    dense, sparse = filters(m)
    v_m, w_m, l_m = 0.5, 1.5, 0.05
    tilt = np.arctan2(l_m * w_m, v_m)  # heading whose v e + l w e_perp points along the line

    def facing(d):
        """Look-ahead points at (-d/2, 0) and (d/2, 0), each turned so it can run at the other."""
        th = np.array([-tilt, np.pi - tilt])
        q = np.array([[-d / 2, 0.0], [d / 2, 0.0]])
        return np.column_stack([q - l_m * np.column_stack([np.cos(th), np.sin(th)]), th])

    x = facing(sparse.radius_collision_m - 1e-4)
    _, lg, b = dense.constraint_rows(x)
    worst = np.minimum(lg * dense.low, lg * dense.high).sum(axis=1)
    assert worst[0] == pytest.approx(-2.0 * np.hypot(v_m, l_m * w_m), abs=1e-9)
    assert worst[0] < b[0]  # binding just inside ...
    x = facing(sparse.radius_collision_m + 1e-4)  # ... and, just outside, left out
    assert 0 not in dense.barrier.row_index(sparse.select(lookahead_points(x, l_m)))


# -- sparse equals dense -------------------------------------------------------------------------


@pytest.mark.parametrize("name", MISSIONS)
def test_sparse_filter_equals_dense_on_random_states(name, monkeypatch):
    """At tight solver tolerances the two filters agree to 1e-6 (same reason every time); a
    small mission (all rows within the spare rows) is forced to select its rows too."""
    monkeypatch.setitem(qp_module.OSQP_SETTINGS, "eps_abs", 1e-9)
    monkeypatch.setitem(qp_module.OSQP_SETTINGS, "eps_rel", 1e-9)
    monkeypatch.setitem(qp_module.OSQP_SETTINGS, "max_iter", 100_000)
    monkeypatch.setattr(cbf_module, "SPARE_ROWS", 0)
    m = mission_from_data(MISSIONS[name]())
    dense, sparse = filters(m)
    rng = np.random.default_rng(2)
    reasons, rows = set(), []
    for x in random_states(m, rng, 40, inside=dense):
        u = rng.uniform(m.actions.low, m.actions.high, (m.n_agents, 2))
        a, b = dense.filter(x, u), sparse.filter(x, u)
        assert a.reason == b.reason
        np.testing.assert_allclose(b.action, a.action, atol=1e-6)
        reasons.add(a.reason)
        rows.append(b.details["rows"])
    assert "filtered" in reasons
    assert min(rows) < dense.m  # rows were left out


def test_sparse_filter_equals_dense_along_a_flight(monkeypatch):
    """The row list is kept over the ticks of a flight (rebuilt only when it must be): the two
    filters' actions agree every tick, to 1e-6 at tight solver tolerances."""
    monkeypatch.setitem(qp_module.OSQP_SETTINGS, "eps_abs", 1e-9)
    monkeypatch.setitem(qp_module.OSQP_SETTINGS, "eps_rel", 1e-9)
    monkeypatch.setitem(qp_module.OSQP_SETTINGS, "max_iter", 100_000)
    m = mission_from_data(ring_with_connectivity())
    dense, sparse = filters(m)
    policy = RandomPolicy(m)
    plant = SimPlant.from_mission(m)
    worst = 0.0
    with flight(plant):
        obs = plant.begin_episode(m.starts)
        policy.reset(0)
        for _ in range(200):
            u = policy.act(obs)
            a, b = dense.filter(obs.state, u), sparse.filter(obs.state, u)
            worst = max(worst, float(np.abs(a.action - b.action).max()))
            plant.command(a.action)
            obs = plant.observe()
    assert worst < 1e-6
    assert 1 < sparse.rebuilds < 100


@pytest.mark.parametrize("name", MISSIONS)
def test_sparse_shield_accepts_what_the_dense_shield_accepts(name):
    m = mission_from_data(MISSIONS[name]())
    zone = SafeZone(m.zone)
    shields = [
        PredictiveShield(zone, m.actions.low, m.actions.high, m.dt_s, 10, sparse=sparse)
        for sparse in (False, True)
    ]
    rng = np.random.default_rng(3)
    verdicts = []
    for x in random_states(m, rng, 30):
        cand = rng.uniform(m.actions.low, m.actions.high, (32, m.n_agents, 2))
        cand[:, :, 0] *= np.linspace(0.0, 1.0, 32)[:, None]  # down to standing still (safe)
        ok = [s.safe_for_horizon(x, cand) for s in shields]
        np.testing.assert_array_equal(ok[0], ok[1])
        verdicts.append(ok[0])
        p = shields[1].pairs(x)
        assert len(p.collision[0]) + len(p.connectivity[0]) <= len(pair_indices(m.n_agents)[0])
    verdicts = np.concatenate(verdicts)
    assert verdicts.any() and not verdicts.all()


# -- rows grow with the agents -------------------------------------------------------------------


def ring(n):
    """``n`` agents on a circle with 16 agents' spacing at 1.6 m (0.63 m between neighbours)."""
    r = 1.6 * n / 16
    w = r + 0.4
    return mission_from_data(ring_data(n, r, workspace={"x": [-w, w], "y": [-w, w]}))


def test_rows_grow_about_linearly_with_the_agents():
    counts = {}
    for n in (16, 64):
        m = ring(n)
        dense, sparse = filters(m)
        rng = np.random.default_rng(0)
        x = m.starts.copy()
        x[:, 2] += rng.uniform(-0.5, 0.5, n)
        u = np.tile([0.5, 0.0], (n, 1))  # everyone at full speed into the ring
        counts[n] = (dense.m, len(sparse.active_rows(x)[2]))
        out = sparse.filter(x, u)
        assert out.details["rows"] == counts[n][1]
    dense_ratio = counts[64][0] / counts[16][0]
    sparse_ratio = counts[64][1] / counts[16][1]
    assert dense_ratio > 10  # pairs: 2016 + 256 rows against 120 + 64
    assert 3.0 <= sparse_ratio <= 5.0  # four times the agents: about four times the rows


def test_the_chain_flies_sparse_by_default_and_dense_on_request():
    data = ring_data(8)
    layers = build_chain(mission_from_data(data)).layers
    assert isinstance(layers[0], SparseCbfQpFilter) and layers[1].sparse
    data["safety"]["chain"] = [
        {**data["safety"]["chain"][0], "pairs": "dense"},
        {**data["safety"]["chain"][1], "pairs": "dense"},
    ]
    layers = build_chain(mission_from_data(data)).layers
    assert type(layers[0]) is CbfQpFilter and not layers[1].sparse


def test_rows_of_one_barrier_evaluated_sparsely_equal_the_dense_rows():
    m = mission_from_data(ring_with_connectivity(6))
    b = LookaheadBarriers(m.zone, 0.07)
    rng = np.random.default_rng(9)
    x = m.starts + rng.normal(0.0, 0.2, m.starts.shape)
    h, dh = b.evaluate(x)
    i, j = pair_indices(6)
    pick = rng.random(len(i)) < 0.5
    sel = b.select((i[pick], j[pick]), (i[~pick], j[~pick]), None, ([1, 4], [0, 3]))
    rows = b.evaluate_rows(x, sel)
    np.testing.assert_allclose(rows.h, h[rows.index], atol=1e-12)
    for r, k in enumerate(rows.index):
        a, c = rows.agents[r]
        np.testing.assert_allclose(rows.dh[r, 0], dh[k, a], atol=1e-12)
        if a != c:
            np.testing.assert_allclose(rows.dh[r, 1], dh[k, c], atol=1e-12)
        else:
            np.testing.assert_array_equal(rows.dh[r, 1], 0.0)
        assert np.abs(dh[k]).sum() == pytest.approx(np.abs(rows.dh[r]).sum())
    assert [b.labels[k] for k in rows.index[-2:]] == ["boundary:1-x_min", "boundary:4-y_max"]
    # The rollout's displacement bound behind the shield's radius: a chord is at most its arc.
    u = rng.uniform(m.actions.low, m.actions.high, (6, 2))
    moved = np.hypot(*(dynamics.rollout(x, u, m.dt_s, 10)[..., :2] - x[:, :2]).T)
    assert np.all(moved <= 0.5 * m.dt_s * np.arange(1, 11)[None, :] + 1e-12)


def test_a_non_finite_state_is_checked_over_every_pair():
    data = ring_data(4)
    data["constraints"]["boundary"] = None  # collision only: a NaN agent has no other margin
    m = mission_from_data(data)
    zone = SafeZone(m.zone)
    x = m.starts.copy()
    x[1, 0] = np.nan
    out = [
        PredictiveShield(zone, m.actions.low, m.actions.high, m.dt_s, sparse=s).filter(
            x, np.zeros((4, 2))
        )
        for s in (False, True)
    ]
    assert out[0].reason == out[1].reason == "fallback_stop"
