"""The learned CBF: hinge terms, sets, selection rule, gradients, a toy problem, checkpoints."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml
from scipy.spatial import cKDTree

from flightlab.errors import DataError
from flightlab.settings.learning import LearnedCbf
from safety.learned import (
    LearnedBarriers,
    PairData,
    expert_pairs,
    pair_feature_velocity,
    pair_features,
    pair_jacobian,
)
from safety.learned_aggregate import select_runtime_pairs
from safety.learned_checkpoint import load_checkpoint, save_checkpoint
from safety.learned_fit import (
    BarrierNet,
    FitChunks,
    Sets,
    TorchClassK,
    _grid_thin,
    build_sets,
    fit_barrier,
    hinge_adjoints,
    hinge_terms,
    hinge_values,
    sample_layer,
    total_loss,
)
from tests.conftest import ROOT, make_mission, mission_data

CFG = LearnedCbf()


def constant_net(value: float) -> BarrierNet:
    net = BarrierNet(2, (4,), 1.0, symmetric=False)
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.mlp[-1].bias.fill_(value)
    return net


def one_unit_net(w1, b1, w2, b2) -> BarrierNet:
    """h(z) = w2 tanh(w1 . z + b1) + b2."""
    net = BarrierNet(2, (1,), 1.0, symmetric=False)
    with torch.no_grad():
        net.mlp[0].weight.copy_(torch.tensor([w1], dtype=torch.float32))
        net.mlp[0].bias.fill_(b1)
        net.mlp[2].weight.fill_(w2)
        net.mlp[2].bias.fill_(b2)
    return net


def sets_of(z_safe, z_layer, z_exp, zdot):
    z_all = np.concatenate([z_safe, z_exp])
    mask = np.concatenate([np.ones(len(z_safe), bool), np.zeros(len(z_exp), bool)])
    zdot_all = np.concatenate([np.zeros_like(z_safe), zdot])
    return Sets(z_all, zdot_all, z_layer, mask, 0)


def test_hinge_terms_of_a_constant_barrier():
    cfg = dataclasses.replace(CFG, gamma_safe=0.1, gamma_unsafe=0.05, gamma_exp=0.3)
    net = constant_net(0.02)  # h = 0.02 everywhere, grad h = 0
    sets = sets_of(np.zeros((3, 2)), np.ones((5, 2)), np.zeros((0, 2)), np.zeros((0, 2)))
    t = hinge_terms(net, sets, cfg, lambda h: 2.0 * h)
    assert float(t["T_s"].detach()) == pytest.approx(0.1 - 0.02)
    assert float(t["T_u"].detach()) == pytest.approx(0.05 + 0.02)
    # T_e over all of P_exp (here the 3 safe points): max(0.3 - (0 + 2 * 0.02), 0)
    assert float(t["T_e"].detach()) == pytest.approx(0.3 - 0.04)
    assert float(t["theta2"].detach()) == pytest.approx(0.02**2)


def test_hinge_terms_by_hand_with_a_gradient():
    cfg = dataclasses.replace(CFG, gamma_safe=0.5, gamma_unsafe=0.2, gamma_exp=1.0)
    net = one_unit_net([1.0, 0.0], 0.0, 1.0, 0.0)  # h = tanh(z_x), dh/dz = (1 - tanh^2, 0)
    zs = np.array([[0.2, 0.0], [2.0, 0.0]])
    zl = np.array([[-1.0, 0.0], [0.1, 3.0]])
    ze = np.array([[0.3, 0.0]])
    zd = np.array([[0.5, 7.0]])
    sets = Sets(
        np.concatenate([zs, ze]),
        np.concatenate([np.zeros((2, 2)), zd]),
        zl,
        np.array([True, True, False]),
        0,
    )
    t = hinge_terms(net, sets, cfg, lambda h: 2.0 * h)
    th = np.tanh
    t_s = np.mean([max(0.5 - th(0.2), 0), max(0.5 - th(2.0), 0)])
    t_u = np.mean([max(0.2 + th(-1.0), 0), max(0.2 + th(0.1), 0)])
    q = [2 * th(0.2), 2 * th(2.0), (1 - th(0.3) ** 2) * 0.5 + 2 * th(0.3)]
    t_e = np.mean([max(1.0 - v, 0) for v in q])
    assert float(t["T_s"].detach()) == pytest.approx(t_s, rel=1e-5)
    assert float(t["T_u"].detach()) == pytest.approx(t_u, rel=1e-5)
    assert float(t["T_e"].detach()) == pytest.approx(t_e, rel=1e-5)


def test_layer_samples_lie_in_the_layer_and_form_a_net():
    rng = np.random.default_rng(0)
    z = rng.uniform(-1, 1, (300, 2))
    cfg = dataclasses.replace(CFG, eps=0.1, sigma=0.2, eps_bar=0.05)
    layer, n_cand = sample_layer(z, cfg, rng)
    d, _ = cKDTree(z).query(layer)
    assert np.all(d > cfg.eps) and np.all(d <= cfg.eps + cfg.sigma + 1e-9)
    assert n_cand > len(layer) > 50
    pts = rng.uniform(-2, 2, (5000, 2))
    kept = _grid_thin(pts, 0.05)
    dk, _ = cKDTree(kept).query(pts)
    assert dk.max() <= 0.05 + 1e-12  # every point is covered by a kept one
    assert len(kept) < len(pts)


def test_safe_bar_keeps_expert_points_far_from_the_layer():
    rng = np.random.default_rng(1)
    z = rng.uniform(-1, 1, (200, 2))
    cfg = dataclasses.replace(CFG, gamma_safe=0.05, gamma_unsafe=0.05, lipschitz_h=0.8)
    sets = build_sets(z, np.zeros_like(z), cfg, rng)
    d, _ = cKDTree(sets.z_layer).query(z)
    r = (cfg.gamma_safe + cfg.gamma_unsafe) / cfg.lipschitz_h
    np.testing.assert_array_equal(sets.safe_mask, d >= r)
    assert 0 < sets.safe_mask.sum() < len(z)


def test_numpy_barrier_matches_autograd_and_finite_differences():
    torch.manual_seed(0)
    net = BarrierNet(2, (16, 16), 3.0)
    nb = net.to_numpy()
    z = np.random.default_rng(2).normal(size=(20, 2))
    h, g = nb(z)
    zt = torch.tensor(z, dtype=torch.float32, requires_grad=True)
    ht = net(zt)
    (gt,) = torch.autograd.grad(ht.sum(), zt)
    np.testing.assert_allclose(h, ht.detach().numpy(), atol=1e-5)
    np.testing.assert_allclose(g, gt.numpy(), atol=1e-5)
    eps = 1e-6
    fd = np.stack([(nb(z + eps * e)[0] - nb(z - eps * e)[0]) / (2 * eps) for e in np.eye(2)], 1)
    np.testing.assert_allclose(g, fd, atol=1e-6)
    np.testing.assert_allclose(nb(-z)[0], h, atol=1e-12)  # symmetric in the pair's order


def test_a_large_input_goes_through_the_numpy_barrier_in_chunks_with_the_same_values():
    import safety.learned as learned

    torch.manual_seed(0)
    nb = BarrierNet(2, (16, 16), 3.0).to_numpy()
    n = 3 * learned.CHUNK_ROWS + 17  # three whole chunks and a remainder
    z = np.random.default_rng(5).normal(size=(n, 2))
    h, g = nb(z)
    assert h.shape == (n,) and g.shape == (n, 2)
    picks = [0, learned.CHUNK_ROWS - 1, learned.CHUNK_ROWS, 2 * learned.CHUNK_ROWS + 3, n - 1]
    for i in picks:  # one row alone, far below the chunk size
        hi, gi = nb(z[i : i + 1])
        np.testing.assert_allclose(h[i], hi[0], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(g[i], gi[0], rtol=1e-12, atol=1e-14)
    whole = learned.CHUNK_ROWS
    try:
        learned.CHUNK_ROWS = 10**9
        h1, g1 = nb(z)
    finally:
        learned.CHUNK_ROWS = whole
    np.testing.assert_allclose(h, h1, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(g, g1, rtol=1e-12, atol=1e-14)


def test_the_derivative_conditions_sup_is_the_best_corner_of_the_action_box():
    from itertools import product

    from flightlab import dynamics
    from safety.cbf import class_k
    from safety.learned_report import derivative_condition_sup

    m = make_mission("swap4")
    torch.manual_seed(2)
    b = LearnedBarriers(m.zone, BarrierNet(2, (8,), 2.0).to_numpy(), 0.05)
    rng = np.random.default_rng(7)
    states = m.starts + rng.normal(0, 0.3, (5, 4, 3))
    low, high, alpha = m.actions.low, m.actions.high, class_k("linear", 2.0)
    sup = derivative_condition_sup(b, states, low, high, alpha)
    n_pairs = 6
    assert sup.shape == (5, n_pairs)
    for e, x in enumerate(states):
        h, dh = b.evaluate(x)
        h, dh = h[:n_pairs], dh[:n_pairs]
        lg = np.einsum("pnk,nkj->pnj", dh, dynamics.g(x)).reshape(n_pairs, -1)
        corners = np.array(list(product(*zip(np.tile(low, 4), np.tile(high, 4)))))  # (256, 8)
        brute = (lg @ corners.T).max(axis=1) + alpha(h)
        np.testing.assert_allclose(sup[e], brute, rtol=1e-12, atol=1e-12)


def test_learned_barrier_rows_and_state_gradient():
    m = make_mission("swap4")
    torch.manual_seed(1)
    b = LearnedBarriers(m.zone, BarrierNet(2, (8,), 2.0).to_numpy(), 0.05)
    assert b.n_rows == 6 + 16  # 6 learned pairs, 4 walls x 4 agents
    x = m.starts + np.random.default_rng(3).normal(0, 0.2, (4, 3))
    h, dh = b.evaluate(x)
    eps = 1e-6
    for i in range(4):
        for k in range(3):
            xp, xm = x.copy(), x.copy()
            xp[i, k] += eps
            xm[i, k] -= eps
            np.testing.assert_allclose(
                dh[:, i, k], (b.evaluate(xp)[0] - b.evaluate(xm)[0]) / (2 * eps), atol=1e-6
            )
    assert np.all((np.abs(dh).sum(-1) > 0) <= b.pattern)


def test_feature_velocity_is_the_jacobian_times_the_dynamics():
    from flightlab import dynamics

    rng = np.random.default_rng(4)
    x = rng.normal(size=(3, 3))
    u = rng.normal(size=(3, 2))
    zdot = pair_feature_velocity(x, u, 0.07)
    jac = pair_jacobian(x, 0.07)
    np.testing.assert_allclose(zdot, np.einsum("pkna,na->pk", jac, dynamics.xdot(x, u)), atol=1e-12)
    dt = 1e-7
    fd = (pair_features(dynamics.step(x, u, dt), 0.07) - pair_features(x, 0.07)) / dt
    np.testing.assert_allclose(zdot, fd, atol=1e-5)


def test_selection_rule():
    m = make_mission("connectivity")  # d_min 0.3, d_max 1.5; B = [-2, 2]^2
    cfg = dataclasses.replace(
        m.learned_cbf, near_m=0.3, align_min=0.5, boundary_skip_m=0.2, align_with="constraint"
    )
    model = BarrierNet(2, (4,), 1.0).to_numpy()
    states = np.array(
        [
            [[0.0, 0.0, np.pi], [0.5, 0.0, 0.0]],  # 0.5 apart: margin 0.2 to d_min, moving apart
            [[0.0, 0.0, 0.0], [0.5, 0.0, np.pi]],  # same place, moving together
            [[0.0, 0.0, np.pi], [0.9, 0.0, 0.0]],  # margin 0.6: far from every boundary
            [[1.4, 0.0, np.pi], [1.9, 0.0, 0.0]],  # near d_min, but agent 1 is 0.1 m from B
            [[0.0, 0.0, np.pi], [0.35, 0.0, 0.0]],  # margin 0.05 < eps + 2 l: too close to keep
            [[0.0, 0.0, 0.0], [1.25, 0.0, np.pi]],  # margin 0.25 to d_max, moving together
        ]
    )
    actions = np.tile([[0.3, 0.0]], (6, 2, 1))
    data, counts = select_runtime_pairs(states, actions, m.zone, model, cfg)
    assert sorted(data.group.tolist()) == [0, 5]
    assert counts["selected"] == 2 and counts["near"] == 4


def test_toy_disk_with_single_integrator():
    """Known barrier: stay inside the unit disk, x' = u. Demonstrations inside r <= 0.9 moving
    towards the centre; the fitted h must recover the disk (false-safe rate bounded)."""
    rng = np.random.default_rng(5)
    r = 0.9 * np.sqrt(rng.uniform(0, 1, 1500))
    a = rng.uniform(0, 2 * np.pi, 1500)
    x = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    u = -0.5 * x  # f = 0, g = I: the feature velocity is u
    cfg = dataclasses.replace(
        CFG, eps=0.1, sigma=0.4, eps_bar=0.05, feature_scale=1.5, epochs=400, gamma_exp=0.01
    )
    fit = fit_barrier(x, u, cfg, TorchClassK("linear", 2.0))
    h = fit.model_numpy()
    grid = rng.uniform(-2, 2, (40000, 2))
    hv = h(grid)[0]
    outside = np.linalg.norm(grid, axis=1) > 1.0
    false_safe = np.sum((hv >= 0) & outside) / max(1, np.sum(hv >= 0))
    inside = np.linalg.norm(grid, axis=1) < 0.8
    assert false_safe < 0.05, false_safe
    assert np.mean(hv[inside] >= 0) > 0.9  # and it is not vacuous: the demonstrated disk is safe


# -- checkpoints and the numpy-only runtime ------------------------------------------------------


def small_checkpoint(path, m):
    """A quickly fitted CBF for mission ``m`` (alpha linear 2, the CbfLayer default), saved."""
    rng = np.random.default_rng(0)
    starts = m.starts
    states = starts + rng.normal(0.0, 0.05, (40, *starts.shape))
    actions = rng.uniform(m.actions.low, m.actions.high, (40, m.n_agents, 2))
    cfg = dataclasses.replace(m.learned_cbf, hidden=(8,), epochs=5)
    dem = expert_pairs(states, actions, cfg.lookahead_m)
    fit = fit_barrier(dem.z, dem.zdot, cfg, TorchClassK("linear", 2.0))
    save_checkpoint(
        str(path),
        fit.model_numpy(),
        mission_name=m.name,
        zone=m.zone,
        cfg=cfg,
        alpha=("linear", 2.0),
        dem=dem,
        rl=PairData(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int)),
        z_layer=fit.sets.z_layer,
        report={"L_h": float("inf"), "derivative_condition_frac": float("nan"), "ok": True},
        refits=[{"fit": 0, "pairs_dem": len(dem.z)}],
        heldout_states=states[:5],
        train_states=states[5:],
    )
    return fit


def test_a_checkpoint_reads_back_the_network_the_data_and_the_report(tmp_path):
    m = make_mission("connectivity")
    fit = small_checkpoint(tmp_path / "cbf.pt", m)
    ck = load_checkpoint(str(tmp_path / "cbf.pt"))
    z = np.random.default_rng(1).normal(0.0, 1.0, (50, 2))
    for got, want in zip(ck.model_numpy()(z), fit.model_numpy()(z)):
        np.testing.assert_array_equal(got, want)
    assert (ck.min_separation_m, ck.max_separation_m) == (0.3, 1.5)
    assert ck.alpha == ("linear", 2.0) and ck.mission == m.name
    assert ck.report["L_h"] == float("inf") and np.isnan(ck.report["derivative_condition_frac"])
    np.testing.assert_array_equal(ck.z_layer, fit.sets.z_layer)
    np.testing.assert_array_equal(ck.dem.z, fit.sets.z_exp)
    # A refit starts from the checkpoint's weights exactly.
    net = BarrierNet(2, ck.model_numpy().hidden, 1.0)
    net.load_numpy(ck.model_numpy())
    np.testing.assert_array_equal(net.to_numpy()(z)[0], ck.model_numpy()(z)[0])


def test_a_format_1_torch_checkpoint_is_refused_with_the_fix(tmp_path):
    old = tmp_path / "cbf.pt"
    torch.save({"format_version": 1, "state_dict": {}}, old)
    with pytest.raises(DataError, match="checkpoint format 1 .a torch file.*'flightlab cbf fit'"):
        load_checkpoint(str(old))


#: Flies ``argv`` with the CLI (or, with no argv, evaluates the learned barrier alone) and prints
#: which of torch and scipy were imported.
_PROBE = """
import json, sys
from flightlab.cli import main
from flightlab.mission import load_mission
argv = json.loads(sys.argv[1])
if argv:
    code = main(argv)
else:
    from safety.learned import LearnedBarriers
    from safety.learned_checkpoint import load_checkpoint
    m = load_mission(sys.argv[2])
    ck = load_checkpoint(sys.argv[3])
    h, dh = LearnedBarriers(m.zone, ck.model_numpy(), ck.lookahead_m).evaluate(m.starts)
    code = 0 if dh.shape == (len(h), m.n_agents, 3) else 1
print(json.dumps({"code": code, "heavy": [k for k in ("torch", "scipy") if k in sys.modules]}))
"""


def _probe(tmp_path, *args):
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    )
    env["HOME"] = str(tmp_path / "home")
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(args[0]), *args[1:]],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_flight_with_a_learned_cbf_runs_on_numpy_alone(tmp_path):
    m = make_mission("connectivity")
    small_checkpoint(tmp_path / "cbf.pt", m)
    data = mission_data("connectivity")
    data["episodes"] = {"count": 1, "max_steps": 20}
    data["safety"] = {
        "chain": [{"layer": "cbf", "barrier": "learned", "checkpoint": str(tmp_path / "cbf.pt")}]
    }
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    # The runtime barrier: the checkpoint read and the rows evaluated with numpy alone.
    got = _probe(tmp_path, [], str(path), str(tmp_path / "cbf.pt"))
    assert got == {"code": 0, "heavy": []}
    # A whole flight: no torch (scipy comes in with the QP solver, osqp and scipy.sparse).
    argv = ["fly", str(path), "--policy", "random", "--run-dir", str(tmp_path / "run")]
    got = _probe(tmp_path, argv + ["--quiet", "--rerun", "off"])
    assert got["code"] in (0, 3) and "torch" not in got["heavy"], got


def test_the_barrier_networks_tanh_is_numpys():
    from safety.learned import _tanh

    x = np.concatenate([np.linspace(-40.0, 40.0, 10001), [0.0, -0.0, 1e-300, -1e-12]])
    np.testing.assert_allclose(_tanh(x), np.tanh(x), rtol=0, atol=4e-16)
    assert np.signbit(_tanh(np.array([-0.0])))[0]


def test_the_losss_gradient_is_that_of_each_term_on_its_own_points():
    # T_s reuses h at the expert features; its gradient must be that of h evaluated at
    # X_bar_safe on its own (the loss as the paper writes it), with part of P_exp not in it.
    cfg = dataclasses.replace(CFG, gamma_safe=0.5, gamma_unsafe=0.2, gamma_exp=1.0)
    rng = np.random.default_rng(3)
    z_exp, zdot = rng.normal(size=(40, 2)), rng.normal(size=(40, 2))
    mask = rng.uniform(size=40) < 0.6
    sets = Sets(z_exp, zdot, rng.normal(size=(15, 2)), mask, 0)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        net = BarrierNet(2, (8, 8), 1.5)

    def alpha(h):
        return 2.0 * h

    loss = total_loss(hinge_terms(net, sets, cfg, alpha), cfg)
    got = torch.autograd.grad(loss, list(net.parameters()))

    f32 = torch.float32
    zs = torch.as_tensor(z_exp[mask], dtype=f32)
    ze = torch.as_tensor(z_exp, dtype=f32).requires_grad_(True)
    h_e = net(ze)
    (g,) = torch.autograd.grad(h_e.sum(), ze, create_graph=True)
    hdot = (g * torch.as_tensor(zdot, dtype=f32)).sum(-1)
    want_loss = (
        cfg.lambda_theta * sum((p**2).sum() for p in net.parameters())
        + cfg.lambda_s * torch.relu(cfg.gamma_safe - net(zs)).mean()
        + cfg.lambda_u
        * torch.relu(cfg.gamma_unsafe + net(torch.as_tensor(sets.z_layer, dtype=f32))).mean()
        + cfg.lambda_e * torch.relu(cfg.gamma_exp - (hdot + alpha(h_e))).mean()
    )
    want = torch.autograd.grad(want_loss, list(net.parameters()))
    assert float(loss) == pytest.approx(float(want_loss), rel=1e-6)
    assert 0 < mask.sum() < len(mask)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    assert any(float(a.abs().max()) > 0 for a in got)


def _hinge_inputs(net, sets):
    """h at the expert features, dh/dz . zdot there, and h at the layer samples (autograd)."""
    ze = torch.as_tensor(sets.z_exp, dtype=torch.float32).requires_grad_(True)
    h = net(ze)
    (dh,) = torch.autograd.grad(h.sum(), ze)
    with torch.no_grad():
        hdot = (dh * torch.as_tensor(sets.zdot_exp, dtype=torch.float32)).sum(1)
        return h.detach(), hdot, net(torch.as_tensor(sets.z_layer, dtype=torch.float32))


def _between(v: torch.Tensor) -> float:
    """Halfway between the two middle values of ``v``: a margin with no row at its kink."""
    s = v.sort().values
    return float(s[len(s) // 2 - 1] + s[len(s) // 2]) / 2


@pytest.mark.parametrize(
    "n_exp, n_layer, hidden, symmetric, cubic, partly_off",
    [
        (40, 15, (8, 8), True, False, False),
        (9, 30, (8, 8), True, True, False),
        (40, 15, (6, 5, 4), False, True, False),
        (20, 12, (5,), True, False, False),
        (40, 15, (8, 8), True, False, True),
        (9, 30, (8, 8), True, True, True),
        (40, 15, (6, 5, 4), False, True, True),
    ],
)
def test_the_chunked_loss_has_the_whole_sets_loss_and_gradient(
    n_exp, n_layer, hidden, symmetric, cubic, partly_off
):
    # FitChunks' gradient, written out, against autograd's through hinge_terms: chunks of 7,
    # the last ones partial, some without layer samples (or without expert features),
    # X_bar_safe a part of P_exp; the weights must make the chunks' sum the loss. With
    # ``partly_off`` the margins sit at the medians, so that each set also holds rows whose
    # hinge is off (FitChunks' backward pass skips them) and P_exp holds rows where only T_s
    # is on (no rate tangent).
    cfg = dataclasses.replace(CFG, gamma_safe=0.5, gamma_unsafe=0.2, gamma_exp=1.0)
    rng = np.random.default_rng(4)
    mask = rng.uniform(size=n_exp) < 0.6
    sets = Sets(
        rng.normal(size=(n_exp, 2)),
        rng.normal(size=(n_exp, 2)),
        rng.normal(size=(n_layer, 2)),
        mask,
        0,
    )
    with torch.random.fork_rng():
        torch.manual_seed(0)
        net = BarrierNet(2, hidden, 1.5, symmetric=symmetric)

    alpha = TorchClassK("cubic" if cubic else "linear", 2.0)
    if partly_off:
        shift = _between(_hinge_inputs(net, sets)[2]) + 0.05
        with torch.no_grad():
            net.linears()[-1].bias -= shift
        h, hdot, h_l = _hinge_inputs(net, sets)
        cfg = dataclasses.replace(
            CFG,
            gamma_safe=max(_between(h[torch.as_tensor(mask)]), 1e-3),
            gamma_unsafe=0.05,
            gamma_exp=max(_between(hdot + alpha(h)), 1e-3),
        )
        rate_on = cfg.gamma_exp - (hdot + alpha(h)) > 0
        safe_on = (cfg.gamma_safe - h > 0) & torch.as_tensor(mask)
        layer_on = cfg.gamma_unsafe + h_l > 0
        assert (~rate_on & ~safe_on).any() and (safe_on & ~rate_on).any()
        assert (~layer_on).any() and layer_on.any()
    want_terms = hinge_terms(net, sets, cfg, alpha)
    want_loss = total_loss(want_terms, cfg)
    want = torch.autograd.grad(want_loss, list(net.parameters()))
    chunks = FitChunks(sets, size=7)
    assert len(chunks.parts) == -(-max(n_exp, n_layer) // 7)
    got_terms = chunks.backward(net, cfg, alpha)
    assert float(got_terms["loss"]) == pytest.approx(float(want_loss), rel=1e-6)
    for k in ("T_s", "T_u", "T_e", "theta2"):
        assert float(got_terms[k]) == pytest.approx(float(want_terms[k]), rel=1e-6, abs=1e-9)
    for p, w in zip(net.parameters(), want, strict=True):
        torch.testing.assert_close(p.grad, w, rtol=1e-5, atol=1e-7)
    assert all(float(t) > 0 for k, t in want_terms.items() if k != "theta2")


@pytest.mark.parametrize("kind", ["linear", "cubic"])
@pytest.mark.parametrize(
    "n_exp, n_safe, n_layer", [(50, 30, 20), (50, 0, 20), (50, 50, 0), (0, 0, 9)]
)
def test_the_hinge_adjoints_are_autograds_bit_for_bit(kind, n_exp, n_safe, n_layer):
    # hinge_adjoints' gradient in h_e, hdot and h_l against autograd's through hinge_values,
    # compared as bits: the fit's steps (and so every refit of a training run) stay those of
    # autograd's gradient. Margins at the medians leave about half of each hinge on.
    rng = np.random.default_rng(7)
    h_e = torch.as_tensor(rng.normal(size=n_exp), dtype=torch.float32)
    hdot = torch.as_tensor(rng.normal(size=n_exp), dtype=torch.float32)
    h_l = torch.as_tensor(rng.normal(size=n_layer), dtype=torch.float32)
    safe = torch.as_tensor(rng.permutation(n_exp) < n_safe)
    alpha = TorchClassK(kind, 1.7)
    cfg = dataclasses.replace(CFG, gamma_safe=0.1, gamma_unsafe=0.05, gamma_exp=0.3)
    weights = (0.37, 1.3, 2.9)
    terms, got = hinge_adjoints(h_e, hdot, h_l, safe, cfg, alpha, weights)
    leaves = [v.clone().requires_grad_(True) for v in (h_e, hdot, h_l)]
    want_terms = hinge_values(*leaves, safe, cfg, alpha)
    head = sum(w * want_terms[k] for w, k in zip(weights, ("T_s", "T_u", "T_e"), strict=True))
    want = torch.autograd.grad(head, leaves, allow_unused=True)
    for k in ("T_s", "T_u", "T_e"):
        assert torch.equal(terms[k], want_terms[k].detach())
    for g, w in zip(got, want, strict=True):
        assert (g is None) == (w is None)
        if g is not None:
            assert torch.equal(g.view(torch.int32), w.view(torch.int32))
    on = [g for g in got if g is not None and len(g)]
    assert on and all(bool((g != 0).any()) and bool((g == 0).any()) for g in on)
