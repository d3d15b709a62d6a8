"""Sweep files, the sweep's index, the task body and the results table, without Ray."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from flightlab.cli import main
from flightlab.errors import ConfigError
from flightlab.results import quarters_of, rows_of, table
from flightlab.sweep import load_sweep
from flightlab.sweep_index import SweepIndex
from flightlab.sweep_ray import train_run
from tests.conftest import ROOT

#: Training settings small enough for a run of a few seconds (as tests/test_train.py's TINY).
TINY = {
    "td3.compile": False,
    "td3.hidden": [16, 16],
    "td3.batch_size": 32,
    "td3.learning_starts": 50,
    "td3.utd": 0.5,
    "training.n_envs": 2,
    "training.batch_episodes": 2,
    "training.eval_episodes": 2,
    "training.demo_episodes": 2,
    "training.refit_every": 1,
    "training.success_window": 2,
    "learned_cbf.epochs": 30,
    "learned_cbf.refit_epochs": 10,
    "episodes.max_steps": 40,
}
#: A run that passes validation and fails at its start: the replay cannot hold the
#: demonstrations that demo_bc keeps.
FAILING = {"td3.demo_bc": 1.0, "training.replay_demos": True, "td3.buffer_size": 50}


def mission(name: str) -> str:
    return str(ROOT / "missions" / f"{name}.yaml")


def write_sweep(path: Path, groups: list[dict], **top) -> Path:
    """A sweep file of ``groups`` with the TINY overrides for every run."""
    data = {"name": "t", "overrides": dict(TINY), "groups": groups, **top}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def group(missions=("collision",), arms=("rl",), seeds=(0,), episodes=(2,), **more) -> dict:
    return {
        "missions": [mission(m) for m in missions],
        "arms": list(arms),
        "seeds": list(seeds),
        "episodes": list(episodes),
        **more,
    }


def test_a_sweep_is_the_product_of_each_groups_lists(tmp_path):
    path = write_sweep(
        tmp_path / "s.yaml",
        [
            group(("collision", "connectivity"), ("rl", "cbf+shield"), (0, 1, 2)),
            group(("obstacles",), ("cbf",), (0,), (2, 4), grid={"td3.actor_lr": [1e-3, 3e-4]}),
        ],
    )
    sweep = load_sweep(path)
    assert len(sweep.runs) == 2 * 2 * 3 + 1 * 2 * 2
    names = [r.name for r in sweep.runs]
    assert len(set(names)) == len(names)
    # Names carry what differs between the sweep's runs: here the episodes and the grid field.
    assert "collision-cbf-shield-s2-e2" in names
    assert "obstacles-cbf-s0-e4-td3.actor_lr=0.0003" in names
    r = next(r for r in sweep.runs if r.name == "obstacles-cbf-s0-e4-td3.actor_lr=0.0003")
    assert (r.mission, r.arm, r.seed, r.episodes) == ("obstacles", "cbf", 0, 4)
    assert r.variant == "e4, td3.actor_lr=0.0003"
    assert dict(r.overrides)["td3.hidden"] == [16, 16]
    assert r.load_mission().td3.actor_lr == 3e-4
    # The shipped sweep files: the docs' table at 1,000 episodes, and at the paper's 10,000.
    for name, episodes in (("paper-1000", 1000), ("paper-10000", 10000)):
        shipped = load_sweep(ROOT / "sweeps" / f"{name}.yaml")
        assert len(shipped.runs) == 24 and {r.episodes for r in shipped.runs} == {episodes}
        arms = {(r.mission, r.arm) for r in shipped.runs}
        assert arms == {
            *((m, a) for m in ("collision", "connectivity") for a in ("rl", "cbf", "cbf+shield")),
            ("obstacles", "cbf"),
            ("obstacles", "cbf+shield"),
        }
        assert {r.seed for r in shipped.runs} == {0, 1, 2}
    more = load_sweep(ROOT / "sweeps" / "paper-1000-seeds-3-4.yaml")  # five seeds, with the above
    assert sorted((r.mission, r.arm, r.seed) for r in more.runs) == sorted(
        (m, a, seed)
        for m in ("collision", "connectivity")
        for a in ("cbf", "cbf+shield")
        for seed in (3, 4)
    )
    assert {r.episodes for r in more.runs} == {1000}
    # The same filtered arms, seeds 0-4, and obstacles' seeds 0-2, delivering the averaged actor.
    average = load_sweep(ROOT / "sweeps" / "deliver-average.yaml")
    assert sorted((r.mission, r.arm, r.seed) for r in average.runs) == sorted(
        [
            *(
                (m, a, seed)
                for m in ("collision", "connectivity")
                for a in ("cbf", "cbf+shield")
                for seed in range(5)
            ),
            *(("obstacles", a, seed) for a in ("cbf", "cbf+shield") for seed in range(3)),
        ]
    )
    assert {r.load_mission().training.deliver for r in average.runs} == {"average"}
    # Plain TD3 beside them, seeds 0-2, delivering the averaged actor too.
    rl = load_sweep(ROOT / "sweeps" / "deliver-average-rl.yaml")
    assert sorted((r.mission, r.arm, r.seed) for r in rl.runs) == sorted(
        (m, "rl", seed) for m in ("collision", "connectivity") for seed in range(3)
    )
    assert {r.load_mission().training.deliver for r in rl.runs} == {"average"}
    assert {r.episodes for r in rl.runs} == {1000}


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"grups": []}, r"grups: unknown key; known keys here: description, groups, name"),
        ({"groups": [group(arms=("rl", "cbf+sheild"))]}, r"groups\[0\]\.arms\[1\]: unknown arm"),
        ({"groups": [group(seeds=())]}, r"groups\[0\]\.seeds: must list at least one value"),
        ({"groups": [group(seeds=(-1,))]}, r"groups\[0\]\.seeds: must be >= 0, got -1"),
        ({"groups": [group(episodes=(0,))]}, r"groups\[0\]\.episodes: must be >= 1, got 0"),
        (
            {"groups": [group(overrides={"td3.actor_lr": -1.0})]},
            r"groups\[0\]\.overrides\.td3\.actor_lr: td3\.actor_lr: must be > 0",
        ),
        (
            {"groups": [group(grid={"td3.actor_lr": [1e-3, "fast"]})]},
            r"groups\[0\]\.grid\.td3\.actor_lr: td3\.actor_lr: must be a number",
        ),
        (
            {"groups": [group(grid={"td3.actr_lr": [1e-3]})]},
            r"groups\[0\]\.grid\.td3\.actr_lr: td3\.actr_lr: unknown key",
        ),
        ({"groups": [group(overrides={"seed": 3})]}, r"overrides\.seed: .* list it in seeds"),
        (
            {"groups": [group(missions=("nowhere",))]},
            r"groups\[0\]\.missions\[0\]: mission file .*nowhere\.yaml not found",
        ),
        ({"groups": [group(), group()]}, r"groups\[1\]: makes run collision-rl-s0 again"),
    ],
)
def test_a_bad_sweep_file_names_the_field(tmp_path, change, match):
    data = {"name": "t", "groups": [group()]} | change
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=match) as err:
        load_sweep(path)
    assert str(path) in str(err.value)  # the sweep file is named


def test_dry_run_lists_the_runs_without_ray_and_writes_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    path = write_sweep(tmp_path / "s.yaml", [group(seeds=(0, 1), grid={"td3.tau": [0.01]})])
    out = tmp_path / "sweep"
    assert main(["sweep", str(path), "--dry-run", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"sweep t: 2 runs (2 pending) -> {out}" in text
    assert "every run: td3.compile=False" in text and "td3.tau=0.01" in text
    assert "collision-rl-s0  arm rl  seed 0  episodes 2  collision.yaml  [pending]" in text
    assert not out.exists()


def test_without_ray_the_sweep_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    path = write_sweep(tmp_path / "s.yaml", [group()])
    assert main(["sweep", str(path), "--out", str(tmp_path / "sweep")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "needs Ray, which is not installed" in err
    assert "pip install 'flightlab[sweep]'" in err


def test_the_index_takes_a_runs_state_from_its_directory(tmp_path):
    path = write_sweep(tmp_path / "s.yaml", [group(seeds=(0, 1, 2))])
    sweep = load_sweep(path)
    d = tmp_path / "sweep"
    index = SweepIndex.open(d, sweep)
    assert index.counts() == {"pending": 3, "running": 0, "done": 0, "failed": 0}
    assert (d / "sweep.yaml").read_text() == path.read_text()
    # An earlier session: s0 finished (its summary written, the index not told), s1 was running,
    # s2 failed. Started again: s0 is done, s1 and s2 are to be run (s2 tried again).
    (d / "collision-rl-s0").mkdir()
    (d / "collision-rl-s0" / "summary.json").write_text(json.dumps({"episodes": 2}))
    data = json.loads((d / "index.json").read_text())
    data["runs"][1] |= {"state": "running", "attempts": 1}
    data["runs"][2] |= {"state": "failed", "reason": "DataError: x", "attempts": 1}
    (d / "index.json").write_text(json.dumps(data))
    index = SweepIndex.open(d, sweep)
    states = {n: (r.state, r.attempts) for n, r in index.runs.items()}
    assert states == {
        "collision-rl-s0": ("done", 0),
        "collision-rl-s1": ("pending", 1),
        "collision-rl-s2": ("pending", 1),
    }
    assert json.loads((d / "index.json").read_text())["counts"]["done"] == 1
    # Another file's runs in the same directory: refused, naming what differs.
    other = load_sweep(write_sweep(tmp_path / "o.yaml", [group(seeds=(0, 1, 3))]))
    with pytest.raises(ConfigError, match=r"--out: .* other runs \(new collision-rl-s3; not in"):
        SweepIndex.open(d, other)


def test_the_task_trains_once_and_reports_a_failure_with_its_reason(tmp_path):
    path = write_sweep(
        tmp_path / "s.yaml", [group(), group(missions=("connectivity",), overrides=FAILING)]
    )
    ok, bad = load_sweep(path).runs
    out = train_run(ok, str(tmp_path), "s1")
    assert out["summary"]["episodes"] == 2 and "skipped" not in out
    beat = json.loads((tmp_path / ok.name / "sweep-task.json").read_text())
    assert beat["session"] == "s1" and beat["episodes_done"] == 2
    mtime = (tmp_path / ok.name / "summary.json").stat().st_mtime_ns
    again = train_run(ok, str(tmp_path), "s2")  # finished: not trained again
    assert again["skipped"] and (tmp_path / ok.name / "summary.json").stat().st_mtime_ns == mtime
    failed = train_run(bad, str(tmp_path), "s1")
    assert failed["error"].startswith("ConfigError: td3.buffer_size: must exceed the")
    assert "Traceback" in (tmp_path / bad.name / "train.log").read_text()


def test_the_table_groups_runs_by_mission_arm_and_variant():
    def run(mission, arm, seed, variant=""):
        return {
            "mission": mission,
            "arm": arm,
            "seed": seed,
            "variant": variant,
            "training_violations": {
                "collision": 1,
                "connectivity": 0,
                "obstacle": 0,
                "boundary": 0,
            },
            "final_success_rate": 1.0,
            "best_actor_success_rate": 1.0,
            "eval_episodes_to_90": 40,
            "goto_through_chain": 1.0,
            "wall_s": 10.0,
            "cpu_s": 9.0,
            "training_violation_episodes": 1,
            "episodes": 100,
        }

    runs = [
        run("ring8", "cbf", 0),
        run("connectivity", "cbf+shield", 1),
        run("connectivity", "rl", 0),
        run("connectivity", "cbf+shield", 0),
        run("collision", "cbf", 0, "td3.tau=0.01"),
        run("collision", "cbf", 0),
    ]
    rows = [(m, a, v, [r["seed"] for r in rs]) for m, a, v, rs in rows_of(runs)]
    assert rows == [
        ("collision", "cbf", "", [0]),
        ("collision", "cbf", "td3.tau=0.01", [0]),
        ("connectivity", "rl", "", [0]),
        ("connectivity", "cbf+shield", "", [0, 1]),
        ("ring8", "cbf", "", [0]),
    ]
    lines = table(runs).splitlines()
    assert lines[3].startswith("| collision (td3.tau=0.01) | cbf | 1 / 0 / 0 / 0 | 1 of 100 |")
    assert lines[5].startswith(
        "| connectivity | cbf+shield | 1 / 0 / 0 / 0 | 1 of 100 | 100%, 100% |"
    )


def test_the_quarters_of_a_run_hold_every_evaluation_in_order():
    evals = [{"i": i} for i in range(50)]
    quarters = quarters_of(evals)
    assert [len(q) for q in quarters] == [12, 13, 12, 13]
    assert [e["i"] for q in quarters for e in q] == list(range(50))
    assert [len(q) for q in quarters_of(evals[:3])] == [0, 1, 1, 1]


def test_the_paper_script_replots_with_the_shared_table(tmp_path):
    """``bench/paper_experiments.py --replot`` writes what :func:`flightlab.results.finish`
    writes, from the same run directories."""
    path = write_sweep(tmp_path / "s.yaml", [group(seeds=(0, 1))])
    for run in load_sweep(path).runs:
        train_run(run, str(tmp_path / "paper"), "s")
    subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "paper_experiments.py"),
            "--replot",
            "--out",
            str(tmp_path / "paper"),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    text = (tmp_path / "paper" / "results.md").read_text()
    assert "| collision | rl | 0 / 0 / 0 / 0 | 0 of 2 |" in text
    assert text.count("| collision | rl | ") == 3  # the table's row and a line per run
    assert (tmp_path / "paper" / "collision.png").is_file()
    assert (tmp_path / "paper" / "collision-seeds.png").is_file()


class FakeRay:
    """Enough of Ray's API for the driver: a task runs at once, in this process."""

    class exceptions:  # noqa: N801 - as ray.exceptions
        class RayError(Exception):
            pass

        class RayTaskError(RayError):
            pass

    def __init__(self):
        self.inits, self.options, self.results, self.down = [], [], {}, False

    def init(self, **kwargs):
        self.inits.append(kwargs)
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(signum))  # as ray.init does

    def nodes(self):
        return [{"Alive": True}]

    def cluster_resources(self):
        return {"CPU": 2.0}

    def remote(self, **options):
        self.options.append(options)

        def task(fn):
            fake = self

            class Task:
                def remote(self, *args):
                    ref = object()
                    fake.results[ref] = fn(*args)
                    return ref

            return Task()

        return task

    def wait(self, refs, num_returns, timeout):
        return list(refs), []

    def get(self, ref):
        return self.results[ref]

    def shutdown(self):
        self.down = True


def test_the_driver_reports_each_run_and_a_failure_does_not_stop_the_others(
    tmp_path, capsys, monkeypatch
):
    fake = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    path = write_sweep(
        tmp_path / "s.yaml",
        [group(seeds=(0, 1)), group(missions=("connectivity",), overrides=FAILING)],
    )
    out = tmp_path / "sweep"
    assert main(["sweep", str(path), "--out", str(out), "--num-cpus", "2"]) == 7
    captured = capsys.readouterr()
    (init,) = fake.inits
    assert init["address"] == "local" and init["num_cpus"] == 2  # never a cluster found by chance
    assert init["runtime_env"]["env_vars"]["OMP_NUM_THREADS"] == "1"
    assert fake.options == [{"num_cpus": 1, "max_calls": 1, "max_retries": 2}] and fake.down
    assert "done collision-rl-s0" in captured.err and "done collision-rl-s1" in captured.err
    assert "failed connectivity-rl-s0-" in captured.err
    assert "sweep t: 2 of 3 done, 0 running, 0 pending, 1 failed; ETA" in captured.err
    index = json.loads((out / "index.json").read_text())
    assert index["counts"] == {"pending": 0, "running": 0, "done": 2, "failed": 1}
    assert [r["attempts"] for r in index["runs"]] == [1, 1, 1]
    assert "| collision | rl | 0 / 0 / 0 / 0 | 0 of 2 | 0%, 0% |" in captured.out
    assert "failed connectivity-rl-s0-" in captured.out
    # Started again, the done runs are not trained again; the failed one is tried again.
    fake.results.clear()
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 7
    index = json.loads((out / "index.json").read_text())
    assert [r["attempts"] for r in index["runs"]] == [1, 1, 2]
    assert len(fake.results) == 1


def test_connect_keeps_the_callers_sigterm_handler(monkeypatch):
    from flightlab.sweep_ray import connect

    def mine(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, mine)
    try:
        assert connect(FakeRay(), None, 1, None) == {"nodes": 1, "cpus": 2}
        assert signal.getsignal(signal.SIGTERM) is mine
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_one_driver_at_a_time_runs_a_sweep(tmp_path):
    from flightlab.sweep_index import driver_lock
    from flightlab.sweep_ray import run_sweep

    sweep = load_sweep(write_sweep(tmp_path / "s.yaml", [group()]))
    d = tmp_path / "sweep"
    with driver_lock(d):
        with pytest.raises(ConfigError, match=rf"--out: {d} is being run by another .* \(pid "):
            run_sweep(sweep, d)
    assert not (d / "index.json").exists()
