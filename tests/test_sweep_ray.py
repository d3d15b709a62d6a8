"""``flightlab sweep`` on Ray: a two-node cluster on this machine, a killed sweep resumed, and
SIGTERM to a sweep.

Skipped where Ray is not installed (the ``sweep`` extra). Every Ray process a test starts lives
under a temporary directory of its own (``--temp-dir``), and the teardown stops exactly the
processes whose command line names it: never ``ray stop``, which stops every Ray on the machine.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from flightlab.train_checkpoint import load_training_checkpoint
from tests.conftest import ROOT
from tests.test_sweep import FAILING, group, write_sweep

ray = pytest.importorskip("ray")

RAY = str(Path(sys.executable).with_name("ray"))
ENV = os.environ | {"RAY_USAGE_STATS_ENABLED": "0", "PYTHONUNBUFFERED": "1"}


def short_temp_dir() -> str:
    """A new directory with a short path: Ray's socket paths under it must fit 107 bytes."""
    return tempfile.mkdtemp(prefix="fl-ray-", dir="/tmp")


def processes_under(temp_dir: str) -> list[int]:
    """The processes of the Ray session(s) in ``temp_dir``: those whose command line names it
    (GCS, raylets, monitors) and their descendants (the workers, which rename themselves
    ``ray::...``, so that their command line no longer names it)."""
    me, parent, named = os.getpid(), {}, set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        try:
            stat = (entry / "stat").read_text()
            parent[int(entry.name)] = int(stat[stat.rindex(")") + 2 :].split()[1])
            if temp_dir.encode() in (entry / "cmdline").read_bytes():
                named.add(int(entry.name))
        except (OSError, ValueError):
            continue
    found, grew = set(named), True
    while grew:
        children = {pid for pid, ppid in parent.items() if ppid in found} - found
        found |= children
        grew = bool(children)
    return sorted(found)


def kill_all(pids: list[int], sig: int = signal.SIGKILL) -> None:
    for pid in pids:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


def stop_processes_under(temp_dir: str, grace_s: float = 3.0) -> None:
    """SIGTERM the Ray processes of ``temp_dir``, then SIGKILL what is left after ``grace_s``."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        pids = processes_under(temp_dir)
        kill_all(pids, sig)
        deadline = time.monotonic() + grace_s
        while any(Path(f"/proc/{p}").exists() for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
    assert not processes_under(temp_dir)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def two_nodes():
    """A Ray head and a worker node, each started by its own ``ray start``, one CPU each."""
    temp_dir = short_temp_dir()
    port = free_port()
    node = ["--node-ip-address=127.0.0.1", "--num-cpus=1", "--disable-usage-stats"]
    try:
        for args in (
            ["--head", f"--port={port}", "--include-dashboard=false", f"--temp-dir={temp_dir}"],
            [f"--address=127.0.0.1:{port}", f"--temp-dir={temp_dir}"],
        ):
            subprocess.run(
                [RAY, "start", *args, *node],
                check=True,
                capture_output=True,
                timeout=120,
                env=ENV,
                start_new_session=True,
            )
        yield f"127.0.0.1:{port}"
    finally:
        stop_processes_under(temp_dir)
        shutil.rmtree(temp_dir, ignore_errors=True)


def sweep_command(path: Path, out: Path, *more: str) -> list[str]:
    return [sys.executable, "-m", "flightlab.cli", "sweep", str(path), "--out", str(out), *more]


def runs_of(out: Path) -> dict[str, dict]:
    return {r["name"]: r for r in json.loads((out / "index.json").read_text())["runs"]}


@pytest.mark.slow  # two `ray start`s and a sweep: about 40 s on the 2-core development machine
def test_a_sweep_runs_across_a_two_node_cluster(tmp_path, two_nodes):
    path = write_sweep(
        tmp_path / "s.yaml",
        [
            group(("collision",), ("rl",), (0, 1, 2)),
            group(("connectivity",), ("cbf",), (0,)),
            group(("connectivity",), ("rl",), (5,), overrides=FAILING),
        ],
    )
    out = tmp_path / "sweep"
    proc = subprocess.run(
        sweep_command(path, out, "--address", two_nodes, "--status-every", "5"),
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env=ENV,
    )
    assert proc.returncode == 7, proc.stderr  # one run failed; the others done
    assert "on 2 Ray node(s), 2 CPU(s)" in proc.stderr
    runs = runs_of(out)
    (bad,) = [r for r in runs.values() if r["state"] == "failed"]
    assert bad["name"].startswith("connectivity-rl-s5-")
    del runs[bad["name"]]
    assert bad["state"] == "failed"
    assert bad["reason"].startswith("ConfigError: td3.buffer_size: must exceed the")
    assert f"failed {bad['name']}: ConfigError: td3.buffer_size" in proc.stderr
    assert {r["state"] for r in runs.values()} == {"done"}
    assert len({r["node_id"] for r in runs.values()}) == 2  # the runs landed on both nodes
    # The table and the plots of the done runs, by the code of docs/results.md's table.
    text = (out / "results.md").read_text()
    assert "| collision | rl | 0 / 0 / 0 / 0 | 0 of 2 | 0%, 0%, 0% | 0 of 3 |" in text
    assert text.count("| collision | rl | ") == 1 + 3 and text.count("| connectivity | cbf | ") == 2
    assert "connectivity | rl" not in text
    for name in ("collision.png", "connectivity.png", "collision-seeds.png"):
        assert (out / name).is_file()
    assert "sweep t: 4 of 5 runs done, 1 failed" in proc.stdout


@pytest.mark.slow  # two sweeps, each starting Ray: about 40 s on the 2-core development machine
def test_a_killed_sweep_resumes_without_running_a_finished_run_again(tmp_path):
    temp_dir = short_temp_dir()
    long_run = "connectivity-rl-s0-e60"
    path = write_sweep(
        tmp_path / "s.yaml",
        [
            group(("collision",), ("rl",), (0, 1), (2,)),
            group(("connectivity",), ("rl",), (0,), (60,)),
        ],
    )
    out = tmp_path / "sweep"
    cmd = sweep_command(path, out, "--num-cpus", "2", "--ray-temp-dir", temp_dir, "--quiet")
    try:
        driver = subprocess.Popen(
            cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        # Kill the driver, and every Ray process of its session, once the index records a
        # finished run and the long run has checkpointed a batch or more.
        deadline, ready = time.monotonic() + 180, False
        while not ready and time.monotonic() < deadline and driver.poll() is None:
            try:
                done = [n for n, r in runs_of(out).items() if r["state"] == "done"]
            except (OSError, ValueError):
                done = []
            ready = bool(done) and (out / long_run / "checkpoint.pt").is_file()
            if not ready:
                time.sleep(0.2)
        assert driver.poll() is None, driver.stderr.read().decode()
        assert ready, "in 180 s no run finished beside a checkpoint of the long run"
        session = processes_under(temp_dir)  # while the driver lives: its Ray and workers
        kill_all([driver.pid, *session])
        driver.wait(timeout=10)
        stop_processes_under(temp_dir)
        before = runs_of(out)
        finished = {n for n, r in before.items() if r["state"] == "done"}
        assert finished and long_run not in finished
        stamps = {n: (out / n / "summary.json").stat().st_mtime_ns for n in finished}
        kept = load_training_checkpoint(out / long_run / "checkpoint.pt")["n_episodes"]
        lines = (out / long_run / "episodes.jsonl").read_text().splitlines()
        assert kept >= 2 and len(lines) - kept <= 2  # at most the batch in flight is lost

        again = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
        assert again.returncode == 0, again.stderr
    finally:
        stop_processes_under(temp_dir)
        shutil.rmtree(temp_dir, ignore_errors=True)
    after = runs_of(out)
    assert {r["state"] for r in after.values()} == {"done"}
    for name in finished:  # not run again
        assert after[name]["attempts"] == 1
        assert (out / name / "summary.json").stat().st_mtime_ns == stamps[name]
    # The interrupted run resumed from its checkpoint: its first episodes are the ones it had.
    assert after[long_run]["resumed_from"] == kept and after[long_run]["attempts"] == 2
    eps = (out / long_run / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(x)["episode"] for x in eps] == list(range(60))
    assert eps[:kept] == lines[:kept]
    log = (out / long_run / "train.log").read_text()
    assert f"resumed from {out / long_run / 'checkpoint.pt'}: {kept} episodes" in log
    text = (out / "results.md").read_text()
    assert text.count("| collision (e2) | rl | ") == 1 + 2
    assert text.count("| connectivity (e60) | rl | ") == 1 + 1


def test_sigterm_stops_the_sweep_and_its_ray_and_records_the_runs_pending(tmp_path):
    temp_dir = short_temp_dir()
    path = write_sweep(tmp_path / "s.yaml", [group(("collision",), ("rl",), (0,), (400,))])
    out = tmp_path / "sweep"
    cmd = sweep_command(path, out, "--num-cpus", "1", "--ray-temp-dir", temp_dir, "--quiet")
    try:
        driver = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and driver.poll() is None:
            if (out / "collision-rl-s0" / "checkpoint.pt").is_file():
                break
            time.sleep(0.2)
        driver.send_signal(signal.SIGTERM)
        _, err = driver.communicate(timeout=60)
        assert driver.returncode == 143, err
        assert "flightlab: interrupted; each running run keeps its last checkpoint" in err
        (run,) = runs_of(out).values()
        assert run["state"] == "pending" and run["attempts"] == 1
        deadline = time.monotonic() + 30  # ray.shutdown stopped the local instance
        while processes_under(temp_dir) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not processes_under(temp_dir)
    finally:
        stop_processes_under(temp_dir)
        shutil.rmtree(temp_dir, ignore_errors=True)
