"""Training between batches: a smoke run per arm, resume after a kill, training from runs."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import yaml

from flightlab.cli import main
from flightlab.errors import ConfigError
from flightlab.learned_policy import LearnedPolicy
from flightlab.mission import mission_from_data
from flightlab.td3 import Actor, InferenceActor
from flightlab.train import Trainer
from safety.chain import build_chain, select_chain
from tests.conftest import ROOT, make_mission, mission_data, ring_data

TINY = {
    "td3": {"hidden": [16, 16], "batch_size": 32, "learning_starts": 50, "utd": 0.5},
    "training": {
        "n_envs": 2,
        "batch_episodes": 2,
        "eval_episodes": 2,
        "demo_episodes": 2,
        "refit_every": 1,
        "success_window": 2,
    },
    "learned_cbf": {"epochs": 30, "refit_epochs": 10},
    "episodes": {"count": 1, "max_steps": 40},
}


def tiny_mission(name="collision"):
    return make_mission(name, **TINY)


@pytest.mark.parametrize("arm", ["rl", "cbf", "cbf+shield"])
def test_smoke_training_run(arm, tmp_path):
    result = Trainer(tiny_mission(), arm, 0, tmp_path / "t").run(episodes=4)
    s = result.summary
    assert s["episodes"] == 4 and s["steps"] > 0 and s["updates"] > 0
    assert set(s["training_violations"]) == {"collision", "connectivity", "obstacle", "boundary"}
    lines = (tmp_path / "t" / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 4
    ep = json.loads(lines[0])
    for key in ("return", "success", "steps", "violations", "interventions", "cbf_refits"):
        assert key in ep
    if arm == "cbf+shield":
        assert sum(s["training_violations"].values()) == 0
        assert s["cbf_refits"] >= 2  # the initial fit and at least one refit with P_RL
    if arm != "rl":
        assert (tmp_path / "t" / "cbf.pt").is_file()


def full_demo_obs(m):
    """The observations of the seed-3 demonstrations of ``m`` (recorded afresh)."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        t = Trainer(
            m.replace(training=dataclasses.replace(m.training, pretrain_updates=0)),
            "rl",
            3,
            Path(d),
        )
        t._demonstrations()
        return t.buffer.obs[: t.demo_transitions].copy()


def test_bc_weights_order_and_off():
    from flightlab.settings.learning import TD3Config
    from flightlab.train import bc_weights

    assert bc_weights(TD3Config()) is None
    assert bc_weights(TD3Config(intervention_bc=0.4, demo_bc=2.0)) == (0.4, 2.0)
    assert bc_weights(TD3Config(demo_bc=2.0)) == (0.0, 2.0)


def test_pretraining_clones_the_expert_before_the_first_batch(tmp_path):
    m = make_mission(
        "collision",
        **{
            **TINY,
            "td3": {**TINY["td3"], "learning_starts": 0, "demo_bc": 1.0},
            "training": {**TINY["training"], "pretrain_updates": 300, "replay_demos": True},
        },
    )
    t = Trainer(m, "cbf+shield", 0, tmp_path / "t")
    untrained = t.agent.inference_actor()
    t.run(episodes=0)  # demonstrations, the first fit, pretraining, evaluation; no batch
    n = t.demo_transitions
    obs, act = t.buffer.obs[:n], t.buffer.action[:n]

    def err(actor):
        return float(np.mean(np.sum((actor(obs) - act) ** 2, axis=1)))

    assert n > 0 and err(t.agent.inference_actor()) < 0.5 * err(untrained)
    # 300 critic updates evaluated the clone; TD3's own schedule has not started.
    assert t.agent.critic_opt.t == 300 and t.agent.n_updates == 0 and t.agent.actor_opt.t == 0
    assert t.buffer.protected == n  # demo_bc keeps the demonstrations for good


@pytest.mark.parametrize("from_expert", [False, True])
def test_resume_continues_exactly(tmp_path, from_expert):
    m = tiny_mission()
    if from_expert:  # the resumed run must not pretrain again, and keeps the protected rows
        m = m.replace(
            td3=dataclasses.replace(m.td3, demo_bc=1.0, buffer_size=120, learning_starts=0),
            training=dataclasses.replace(m.training, pretrain_updates=50, replay_demos=True),
        )
    full = Trainer(m, "rl", 3, tmp_path / "full").run(episodes=6)
    part = Trainer(m, "rl", 3, tmp_path / "part")
    part.run(episodes=6, stop_after_batches=1)  # as if killed after the first batch
    probe = Trainer(m, "rl", 3, tmp_path / "part")
    probe.load()
    assert probe.cpu_s == part.cpu_s > 0.0
    resumed = Trainer(m, "rl", 3, tmp_path / "part").run(episodes=6, resume=True)
    a = [e["return"] for e in full.episodes]
    b = [e["return"] for e in resumed.episodes]
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    # The checkpoint carries the CPU seconds spent, and the resumed run adds its own to them.
    assert resumed.summary["cpu_s"] > part.cpu_s > 0.0
    if from_expert:
        r = Trainer(m, "rl", 3, tmp_path / "part")
        r.load()
        assert r.buffer.full and r.buffer.protected == r.demo_transitions > 0
        np.testing.assert_array_equal(r.buffer.obs[: r.demo_transitions], full_demo_obs(m))
        off = m.replace(td3=dataclasses.replace(m.td3, demo_bc=0.0))
        with pytest.raises(ConfigError, match="td3.demo_bc: is 0.0, but .* with it on"):
            Trainer(off, "rl", 3, tmp_path / "part").run(episodes=8, resume=True)


def _filled(trainer, k, rng):
    """``k`` random transitions added to ``trainer``'s replay."""
    n, a = trainer.n_obs, trainer.n_act
    trainer.buffer.add(
        rng.normal(size=(k, n)), rng.uniform(-1, 1, (k, a)), rng.uniform(-1, 1, (k, a)),
        rng.normal(size=k), rng.normal(size=(k, n)), np.zeros(k),
    )  # fmt: skip


def _loaded(m, run_dir):
    t = Trainer(m, "rl", 0, run_dir)
    t.load()
    return t


def test_checkpoints_write_the_replay_rows_added_since_and_a_kill_keeps_the_last_one(tmp_path):
    from flightlab.errors import DataError
    from flightlab.train_checkpoint import ReplayFiles

    m = tiny_mission()
    m = m.replace(td3=dataclasses.replace(m.td3, buffer_size=100))
    d, rng = tmp_path / "run", np.random.default_rng(0)
    d.mkdir()
    (d / "episodes.jsonl").write_text("")
    t = Trainer(m, "rl", 0, d)
    a, b = (d / name for name in ReplayFiles.NAMES)
    row = t.buffer.storage().strides[0]
    _filled(t, 60, rng)
    t.save()  # the first checkpoint writes file a whole
    _filled(t, 10, rng)
    t.save()  # then file b whole
    assert a.stat().st_size == 60 * row and b.stat().st_size == 70 * row
    raw = bytearray(a.read_bytes())
    raw[30 * row : 31 * row] = bytes(row)  # a mark in a row that no later add touches
    a.write_bytes(raw)
    _filled(t, 50, rng)  # past the end of the ring: rows 60-99, then 0-19
    t.save()  # file a again: rows added since it was written alone
    on_disk = np.fromfile(a, np.float32).reshape(100, -1)
    assert not on_disk[30].any()  # the mark is still there: row 30 was not written again
    rows = t.buffer.storage()
    np.testing.assert_array_equal(on_disk[np.r_[0:30, 31:100]], rows[np.r_[0:30, 31:100]])
    on_disk[30] = rows[30]
    on_disk.tofile(a)
    np.testing.assert_array_equal(_loaded(m, d).buffer.storage(), rows)

    # Killed after the replay file was written and before the checkpoint naming it: the run
    # resumes with the replay the checkpoint on disk counted.
    kept, pos = rows.copy(), t.buffer.pos
    _filled(t, 30, rng)
    t.replay.write(t.buffer)  # file b, named by no checkpoint: killed 5 rows into it
    b.write_bytes(b.read_bytes()[: 5 * row])
    r = _loaded(m, d)
    assert r.buffer.pos == pos
    np.testing.assert_array_equal(r.buffer.storage(), kept)
    _filled(r, 30, rng)
    r.save()  # the resumed run writes file b whole, then a
    np.testing.assert_array_equal(_loaded(m, d).buffer.storage(), r.buffer.storage())
    _filled(r, 5, rng)
    r.save()
    np.testing.assert_array_equal(_loaded(m, d).buffer.storage(), r.buffer.storage())

    # The replay file the checkpoint names, missing or cut short, is named with what is wrong.
    assert torch.load(d / "checkpoint.pt", weights_only=True)["buffer"]["file"] == a.name
    a.write_bytes(a.read_bytes()[:-row])
    with pytest.raises(DataError, match=r"replay-a.rows: .* counts 100 rows .*incomplete"):
        _loaded(m, d)
    a.unlink()
    with pytest.raises(DataError, match=r"replay-a.rows: missing"):
        _loaded(m, d)


def test_a_run_resumed_into_a_larger_replay_keeps_its_rows_in_every_checkpoint(tmp_path):
    m = tiny_mission()
    small = m.replace(td3=dataclasses.replace(m.td3, buffer_size=100))
    large = m.replace(td3=dataclasses.replace(m.td3, buffer_size=150))
    d, rng = tmp_path / "run", np.random.default_rng(2)
    d.mkdir()
    (d / "episodes.jsonl").write_text("")
    t = Trainer(small, "rl", 0, d)
    _filled(t, 130, rng)  # around the ring once: the count (130) is not the rows held (100)
    t.save()
    r = _loaded(large, d)
    for k in (10, 5, 20):
        _filled(r, k, rng)
        r.save()
        np.testing.assert_array_equal(_loaded(large, d).buffer.storage(), r.buffer.storage())


def test_a_format_1_checkpoint_with_its_replay_inside_still_resumes(tmp_path):
    m = tiny_mission()
    d, rng = tmp_path / "run", np.random.default_rng(1)
    d.mkdir()
    (d / "episodes.jsonl").write_text("")
    t = Trainer(m, "rl", 0, d)
    _filled(t, 70, rng)
    t.save()
    ck = torch.load(d / "checkpoint.pt", weights_only=True)
    ck["format_version"], ck["buffer"] = 1, t.buffer.state_dict()
    torch.save(ck, d / "checkpoint.pt")
    for f in d.glob("replay-*.rows"):
        f.unlink()
    r = _loaded(m, d)
    np.testing.assert_array_equal(r.buffer.storage(), t.buffer.storage())
    r.save()  # its next checkpoint keeps the rows in a replay file
    np.testing.assert_array_equal(_loaded(m, d).buffer.storage(), t.buffer.storage())


def test_a_run_killed_before_its_first_checkpoint_starts_over_and_flies_the_same(tmp_path):
    """Killed after its demonstrations (recorded, the CBF fitted) and before a checkpoint: the
    resumed run records them afresh in the same directory and flies what an unkilled run flies."""
    m = tiny_mission()
    full = Trainer(m, "cbf", 3, tmp_path / "full").run(episodes=4)
    part = tmp_path / "part"
    Trainer(m, "cbf", 3, part).run(episodes=4, stop_after_batches=1)
    (part / "checkpoint.pt").unlink()  # as if killed before the checkpoint was written
    again = Trainer(m, "cbf", 3, part)
    resumed = again.run(episodes=4, resume=True)
    assert again.resumed_from is None
    a = [e["return"] for e in full.episodes]
    b = [e["return"] for e in resumed.episodes]
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


def tiny_mission_file(tmp_path, name="connectivity"):
    """The mission ``name`` with :data:`TINY`'s sizes, as a file ``m.yaml`` in ``tmp_path``."""
    data = mission_data(name)
    data.update(TINY)
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def batches_of_four(tmp_path):
    """A tiny collision training mission file with batches of 4 episodes of 200 steps."""
    data = mission_data("collision")
    data.update(TINY)
    data["training"] = dict(TINY["training"], batch_episodes=4)
    data["episodes"] = {"count": 1, "max_steps": 200}
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_kill_and_resume_through_the_cli(tmp_path):
    path = batches_of_four(tmp_path)
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "flightlab.cli",
        "train",
        str(path),
        "--arm",
        "rl",
        "--episodes",
        "400",
        "--out",
        str(out),
        "--quiet",
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (out / "checkpoint.pt").exists():
            time.sleep(0.1)
        time.sleep(0.5)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert (out / "checkpoint.pt").exists()
    before = len((out / "episodes.jsonl").read_text().splitlines())
    code = main(
        [
            "train",
            str(path),
            "--arm",
            "rl",
            "--episodes",
            str(before + 8),
            "--out",
            str(out),
            "--resume",
            "--quiet",
        ]
    )
    assert code == 0
    eps = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(eps) == before + 8 if before % 4 == 0 else len(eps) >= before + 4
    assert [e["episode"] for e in eps] == list(range(len(eps)))
    assert not list(out.glob(".*.tmp"))  # no half-written files left


def test_train_from_runs_and_fly_the_checkpoint(tmp_path, capsys):
    m = tiny_mission("connectivity")
    Trainer(m, "rl", 0, tmp_path / "t").run(episodes=2)
    path = tiny_mission_file(tmp_path)
    ckpt = tmp_path / "t" / "checkpoint.pt"
    assert main(
        ["fly", str(path), "--policy", str(ckpt), "--run-dir", str(tmp_path / "fly"), "--quiet"]
    ) in (0, 3, 4)
    assert (
        main(
            [
                "train",
                "--from-runs",
                str(tmp_path / "fly"),
                "--init",
                str(ckpt),
                "--out",
                str(tmp_path / "t2"),
                "--updates",
                "5",
            ]
        )
        == 0
    )
    assert "recorded transitions" in capsys.readouterr().out
    assert (tmp_path / "t2" / "checkpoint.pt").is_file()
    assert main(["train", "--from-runs", str(tmp_path / "fly"), "--out", str(tmp_path / "x")]) == 2
    assert (
        main(
            [
                "fly",
                str(path),
                "--policy",
                str(tmp_path / "nope.pt"),
                "--run-dir",
                str(tmp_path / "f2"),
            ]
        )
        == 2
    )


def _flip_a_bit_of_the_largest_record(src, dst):
    """Copy the zip archive ``src`` to ``dst`` with one bit of its largest record's data flipped."""
    import zipfile

    with zipfile.ZipFile(src) as archive:
        rec = max(archive.infolist(), key=lambda i: i.file_size)
    data = bytearray(src.read_bytes())
    # The local header: 30 bytes, the name, the extra field; then the record's bytes (stored).
    at = rec.header_offset
    name_len, extra_len = (int.from_bytes(data[at + k : at + k + 2], "little") for k in (26, 28))
    data[at + 30 + name_len + extra_len + rec.file_size // 2] ^= 0x10
    dst.write_bytes(bytes(data))
    return rec.filename


def test_a_damaged_training_checkpoint_is_refused_with_its_record_named(tmp_path, capsys):
    from flightlab.errors import DataError
    from flightlab.learned_policy import load_training_checkpoint

    m = tiny_mission("connectivity")
    Trainer(m, "rl", 0, tmp_path / "t").run(episodes=2)
    good = tmp_path / "t" / "checkpoint.pt"
    assert load_training_checkpoint(good)["n_episodes"] == 2
    bad_dir = tmp_path / "bad"
    bad_dir.mkdir()
    bad = bad_dir / "checkpoint.pt"
    record = _flip_a_bit_of_the_largest_record(good, bad)
    before = bad.read_bytes()
    with pytest.raises(DataError, match=rf"{bad}: damaged \(its record {record} fails its CRC-32"):
        load_training_checkpoint(bad)
    # Through the command line: one line naming the file, exit 2, the file and its run untouched.
    mission = tiny_mission_file(tmp_path)
    capsys.readouterr()
    assert main(["fly", str(mission), "--policy", str(bad), "--run-dir", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "damaged" in err[0]
    assert not (tmp_path / "f").exists()
    for name in ("replay-a.rows", "replay-b.rows", "episodes.jsonl", "evals.jsonl"):
        if (tmp_path / "t" / name).exists():
            (bad_dir / name).write_bytes((tmp_path / "t" / name).read_bytes())
    assert main(["train", str(mission), "--arm", "rl", "--out", str(bad_dir), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "damaged" in err[0]
    assert bad.read_bytes() == before


def test_training_starts_are_perturbed_inside_every_barrier(tmp_path):
    from safety.barriers import LookaheadBarriers

    m = tiny_mission()
    t = Trainer(m, "cbf", 0, tmp_path / "t")
    t.out_dir.mkdir(parents=True)
    t._demonstrations()
    chain = t._chain()
    starts = t._starts(64, chain, t.rng, 0.3, 0.0)
    assert starts.shape == (64, m.n_agents, 3)
    moved = np.linalg.norm(starts[:, :, :2] - m.starts[:, :2], axis=-1)
    assert (moved > 1e-6).mean() > 0.5 and moved.max() < 2.0  # most are perturbed
    np.testing.assert_array_equal(starts[:, :, 2], np.broadcast_to(m.starts[:, 2], (64, 2)))
    learned = chain.layers[0].barrier
    for s in starts:
        assert LookaheadBarriers(m.zone).evaluate(s)[0].min() >= 0.0
        assert learned.evaluate(s)[0].min() >= 0.0
    # Without noise, the mission's own starts.
    np.testing.assert_array_equal(
        t._starts(3, chain, t.rng, 0.0, 0.0), np.broadcast_to(m.starts, (3, 2, 3))
    )


def test_learn_from_picks_the_stored_action():
    from flightlab.td3 import ReplayBuffer

    buf = ReplayBuffer(10, 3, 2)
    buf.add(
        np.zeros((4, 3)),
        np.full((4, 2), 0.5),
        np.full((4, 2), -0.5),
        np.zeros(4),
        np.zeros((4, 3)),
        np.zeros(4),
    )
    rng = np.random.default_rng(0)
    assert (buf.sample(8, rng).action == 0.5).all()
    assert (buf.sample(8, rng, "proposed").action == -0.5).all()
    with pytest.raises(Exception, match="learn_from"):
        make_mission("collision", td3={"learn_from": "both"})


def test_expert_speed_spread_scales_each_agent_per_episode():
    from flightlab.policies import Expert

    m = make_mission("collision")
    e = Expert(m, speed_spread=0.5, seed=1)
    e.reset(0)
    s0 = e.scale.copy()
    e.reset(1)
    assert not np.allclose(s0, e.scale) and ((e.scale >= 0.5) & (e.scale <= 1.0)).all()
    e.reset(0)
    np.testing.assert_array_equal(e.scale, s0)  # seeded by episode
    far = np.linalg.norm(e.desired_velocity(m.starts), axis=-1)  # 1.5 m away: top speed
    np.testing.assert_allclose(far, 0.5 * s0, rtol=1e-6)


def test_the_deterministic_actor_is_evaluated_after_every_batch(tmp_path):
    m = tiny_mission()
    m = m.replace(training=dataclasses.replace(m.training, batch_episodes=2, eval_episodes=3))
    t = Trainer(m, "rl", 0, tmp_path / "t")
    result = t.run(episodes=6)
    evals = [json.loads(x) for x in (tmp_path / "t" / "evals.jsonl").read_text().splitlines()]
    assert [e["batch"] for e in evals] == [1, 2, 3]
    assert [e["episodes"] for e in evals] == [2, 4, 6]
    s = result.summary
    assert s["last_eval_success_rate"] == evals[-1]["success_rate"]
    # The best actor kept is the best evaluated one; the final figure is the last actor's.
    assert s["best_batch_score"][0] == max(e["success_rate"] for e in evals)
    # The same seeded starts at every evaluation: an actor evaluated twice scores the same.
    chain = t._chain()
    again = [t._evaluate(chain, 6)["return"] for _ in range(2)]
    assert again[0] == again[1] == evals[-1]["return"]


def test_no_cbf_refit_follows_the_last_batch(tmp_path):
    # refit_every 1, three batches: the initial fit and refits after batches 1 and 2 only, so
    # the final evaluation flies the CBF of the last batch's training.
    t = Trainer(tiny_mission(), "cbf", 0, tmp_path / "t")
    s = t.run(episodes=6).summary
    assert t.batches == 3 and s["cbf_refits"] == 3
    refits = [json.loads(x)["cbf_refits"] for x in (tmp_path / "t" / "episodes.jsonl").open()]
    assert refits == [1, 1, 2, 2, 3, 3]
    # Continued to 10 episodes: a refit after batch 4, none after batch 5, the new last one.
    t2 = Trainer(tiny_mission(), "cbf", 0, tmp_path / "t")
    assert t2.run(episodes=10, resume=True).summary["cbf_refits"] == 4


def test_go_to_goal_is_checked_through_the_first_chain_and_the_final_one(tmp_path):
    # Three batches, refits after the first two: the check runs on fit 1 (the start) and on fit
    # 3 (the end, for the summary), not after each refit.
    t = Trainer(tiny_mission(), "cbf", 0, tmp_path / "t")
    checked = []
    measure = t.goto_through_chain

    def logged(chain):
        checked.append((t.refits, measure(chain)))
        return checked[-1][1]

    t.goto_through_chain = logged
    s = t.run(episodes=6).summary
    assert [fit for fit, _ in checked] == [1, 3]
    assert s["goto_through_chain"] == checked[-1][1] == measure(t._chain())
    # The summary's time counts the final evaluations and this check; the checkpoint's does not.
    assert s["cpu_s"] > t.cpu_s > 0.0


def _zeroed(module):
    for p in module.parameters():
        p.data.zero_()  # in place: the flat buffers of the fast learner stay shared


def _zero_actor_return(m, seed, out):
    """The mean evaluation return of an actor whose weights are all zero (it proposes the middle
    of the action box), from the evaluation starts of ``seed``."""
    ref = Trainer(
        m.replace(training=dataclasses.replace(m.training, deliver="actor")), "rl", seed, out
    )
    _zeroed(ref.agent.actor)
    return ref._evaluate(ref._chain(), 2)["return"]


@pytest.mark.parametrize("deliver", ["target", "actor"])
def test_evaluations_fly_the_delivered_actor(tmp_path, deliver):
    # An actor whose weights are all zero proposes the middle of the action box; the untrained
    # one does not. Evaluations fly the actor training.deliver names, and only that one.
    m = tiny_mission()
    m = m.replace(training=dataclasses.replace(m.training, deliver=deliver, eval_episodes=2))
    returns = {}
    for zeroed in ("actor", "actor_target"):
        t = Trainer(m, "rl", 0, tmp_path / zeroed)
        _zeroed(getattr(t.agent, zeroed))
        returns[zeroed] = t._evaluate(t._chain(), 2)["return"]
        if zeroed == {"target": "actor_target", "actor": "actor"}[deliver]:
            kept = t.best_actor
            assert all(float(v.abs().max()) == 0.0 for v in kept.values())
    zero_return = _zero_actor_return(m, 0, tmp_path / "ref")
    flown = {"target": "actor_target", "actor": "actor"}[deliver]
    other = {"actor_target": "actor", "actor": "actor_target"}[flown]
    assert returns[flown] == zero_return
    assert returns[other] != zero_return


def test_a_run_reports_the_online_actor_beside_the_average_it_delivers(tmp_path):
    s = Trainer(tiny_mission(), "rl", 0, tmp_path / "t").run(episodes=2).summary
    assert s["delivered_actor"] == "average"  # the default
    assert 0.0 <= s["online_actor_success_rate"] <= 1.0


@pytest.mark.parametrize("deliver", ["target", "average", "actor"])
def test_fly_policy_flies_the_delivered_actor_not_the_best_kept(tmp_path, deliver):
    m = tiny_mission()
    m = m.replace(training=dataclasses.replace(m.training, deliver=deliver, average_updates=20))
    t = Trainer(m, "rl", 0, tmp_path / "t")
    t.run(episodes=8)
    obs = np.random.default_rng(0).normal(size=(16, t.n_obs))
    flown = LearnedPolicy.from_checkpoint(m, str(tmp_path / "t" / "checkpoint.pt")).actor(obs)
    np.testing.assert_allclose(flown, t._delivered_inference()(obs), rtol=0, atol=1e-6)
    best = Actor(t.n_obs, t.n_act, m.td3.hidden)
    best.load_state_dict(t.best_actor)
    assert not np.allclose(flown, InferenceActor.from_actor(best)(obs), atol=1e-4)


def test_an_averaging_run_evaluates_the_average_and_resumes_it_exactly(tmp_path):
    m = tiny_mission()
    m = m.replace(training=dataclasses.replace(m.training, deliver="average", average_updates=20))
    full = Trainer(m, "rl", 3, tmp_path / "full")
    s = full.run(episodes=6).summary
    assert s["delivered_actor"] == "average" and 0.0 <= s["online_actor_success_rate"] <= 1.0
    average = [p.detach().clone() for p in full.average.module.parameters()]
    for other in (full.agent.actor, full.agent.actor_target):
        assert not all(torch.equal(a, p) for a, p in zip(average, other.parameters(), strict=True))
    # The checkpoint carries the average: a run killed after a batch resumes it exactly.
    Trainer(m, "rl", 3, tmp_path / "part").run(episodes=6, stop_after_batches=1)
    resumed = Trainer(m, "rl", 3, tmp_path / "part")
    resumed.run(episodes=6, resume=True)
    for a, b in zip(average, resumed.average.module.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # Evaluations fly the average (zeroed: the zero actor's return), not the actor or target.
    zero_return = _zero_actor_return(m, 3, tmp_path / "r")
    assert full._evaluate(full._chain(), 2)["return"] != zero_return
    _zeroed(full.average.module)
    assert full._evaluate(full._chain(), 2)["return"] == zero_return


@pytest.mark.parametrize("schedule", ["batch", "step"])
def test_the_update_schedule_decides_which_actor_flies(tmp_path, schedule):
    # No exploration noise and no warm-up: every stored proposal is the flying actor's output.
    m = tiny_mission()
    m = m.replace(
        td3=dataclasses.replace(m.td3, exploration_noise=0.0, learning_starts=0, utd=1.0, n_step=1),
        training=dataclasses.replace(m.training, update_schedule=schedule, replay_demos=False),
    )
    t = Trainer(m, "rl", 0, tmp_path / "t")
    before = t.agent.inference_actor()
    t.run(episodes=2)
    n = len(t.buffer)
    steps = t.total_steps
    # utd 1: one update per step flown (under ``step``, from the step that fills a mini-batch).
    assert steps - m.td3.batch_size <= t.agent.n_updates <= steps
    proposed = t.buffer.proposed[:n]
    first = before(t.buffer.obs[:n])
    # The first step is flown by the initial actor under both schedules.
    np.testing.assert_allclose(proposed[:2], first[:2], atol=1e-5)
    if schedule == "batch":  # the actor is fixed while the batch flies
        np.testing.assert_allclose(proposed, first, atol=1e-5)
    else:  # every later step flies the actor updated after the step before
        assert np.abs(proposed[-2:] - first[-2:]).max() > 1e-3


def test_goto_through_the_chain_measures_what_the_chain_lets_through(tmp_path):
    data = ring_data(8, episodes={"count": 1, "max_steps": 200})
    data["safety"]["chain"][0]["circulation_gain"] = 0.0  # the ring deadlocks in the CBF
    data["training"] = {"eval_episodes": 2, "eval_start_noise_m": 0.0}
    m = mission_from_data(data)
    t = Trainer(m, "rl", 0, tmp_path / "t")
    assert t.goto_through_chain(build_chain(select_chain(m, "none"))) == 1.0
    assert t.goto_through_chain(build_chain(select_chain(m, "cbf"))) == 0.0
