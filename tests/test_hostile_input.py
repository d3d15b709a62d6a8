"""Hostile and out-of-range input: each case exits 2 fast, in bounded memory, with one line naming
the file or the flag and the fix, and writes nothing.

Rows of the "Bad input" table in docs/faults.md; the alias bomb and the race run in subprocesses
(a memory limit, two processes), the rest through ``main`` in this process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from flightlab.cli import main
from flightlab.config import MAX_ITEMS
from flightlab.errors import EXIT_BAD_INPUT, EXIT_BROKEN_PIPE, ConfigError
from flightlab.mission import Episodes, load_mission
from flightlab.mission_file import MAX_MISSION_BYTES
from flightlab.records import claim_run_dir, write_json_atomic
from tests.conftest import ROOT, make_mission, mission_data

PY = sys.executable
#: A generous bound: every case takes milliseconds after the imports; this is a safety property
#: (no case may hang or grind), not a benchmark.
FAST_S = 5.0


def small_mission(tmp_path: Path, **changes) -> Path:
    """A one-agent mission of one five-step episode, written to ``tmp_path/small.yaml``."""
    data = {
        "name": "small",
        "agents": [{"name": "a", "start": [0.0, 0.0, 0.0], "goal": [1.0, 0.0]}],
        "episodes": {"count": 1, "max_steps": 5},
    }
    data.update(changes)
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def assert_bad_input(capsys, argv, *words):
    """Run ``flightlab ARGV``: exit 2 within FAST_S, one line on stderr holding ``words``."""
    t0 = time.perf_counter()
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    elapsed = time.perf_counter() - t0
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    if lines and lines[0].startswith("usage:"):
        lines = lines[-1:]  # argparse's convention: the usage, then one error line
    assert code == EXIT_BAD_INPUT, err
    assert elapsed < FAST_S
    assert len(lines) == 1, lines
    assert len(lines[0]) < 400, lines[0][:400]
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def no_flight(monkeypatch):
    """Any flight, demonstration or training run, or virtual Crazyflie fleet fails the test at
    once (a regression that accepted a bad value would fly two million episodes, or build a
    billion vehicles)."""

    def refuse(*args, **kwargs):
        raise AssertionError("flew despite the bad input")

    import drivers.vcf
    import flightlab.demos
    import flightlab.runner
    import flightlab.train

    monkeypatch.setattr(drivers.vcf, "vehicles_for", refuse)  # --count 10^9: 10^9 vehicles
    monkeypatch.setattr(flightlab.runner, "run_flight", refuse)
    monkeypatch.setattr(flightlab.demos, "record_demos", refuse)
    monkeypatch.setattr(flightlab.train.Trainer, "run", refuse)


def tree(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


# -- the file itself -------------------------------------------------------------------------------


def alias_bomb() -> str:
    """A billion laughs (9 levels of 9 aliases: 9^9 strings) where rate_hz wants a number."""
    lines = [
        "name: bomb",
        "agents: [{name: a, start: [0.0, 0.0, 0.0], goal: [1.0, 0.0]}]",
        "rate_hz: [",
        '  &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"],',
    ]
    lines += [f"  &l{k} [" + ", ".join([f"*l{k - 1}"] * 9) + "]," for k in range(1, 9)]
    return "\n".join(lines + ["]"]) + "\n"


#: Runs ``flightlab ARGV[2:]`` under a 1 GiB address-space limit (the old code grew past 3 GB to
#: a MemoryError) and writes its peak resident memory (VmHWM, KiB; this process only, since
#: exec) to ARGV[1].
MEASURED = (
    "import resource, sys\n"
    "resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))\n"
    "from flightlab.cli import main\n"
    "code = main(sys.argv[2:])\n"
    "hwm = [ln for ln in open('/proc/self/status') if ln.startswith('VmHWM:')][0]\n"
    "open(sys.argv[1], 'w').write(hwm.split()[1])\n"
    "sys.exit(code)\n"
)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads VmHWM from /proc")
def test_alias_bomb_is_rejected_fast_in_bounded_memory(tmp_path):
    path = tmp_path / "bomb.yaml"
    path.write_text(alias_bomb())
    peak = tmp_path / "peak_kib"
    t0 = time.perf_counter()
    proc = subprocess.run(
        [PY, "-c", MEASURED, str(peak), "check", str(path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    elapsed = time.perf_counter() - t0
    assert proc.returncode == EXIT_BAD_INPUT, proc.stderr[:500]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "aliases are not allowed" in lines[0]
    assert proc.stdout == ""
    assert elapsed < FAST_S
    assert int(peak.read_text()) < 200_000  # KiB: the imports alone take about 55 MB


def test_deep_nesting_is_rejected_without_recursion(tmp_path, capsys):
    path = tmp_path / "deep.yaml"
    depth = 50_000
    path.write_text("name: deep\nagents: []\nrate_hz: " + "[" * depth + "]" * depth + "\n")
    assert_bad_input(capsys, ["check", str(path)], str(path), "nested more than 64", "line 3")


def test_a_duplicate_key_is_rejected_with_its_line(tmp_path, capsys):
    text = (
        (ROOT / "missions/connectivity.yaml").read_text().replace("seed: 0\n", "seed: 0\nseed: 7\n")
    )
    path = tmp_path / "dup.yaml"
    path.write_text(text)
    line = assert_bad_input(capsys, ["check", str(path)], str(path), "duplicate key 'seed'")
    n = text.splitlines().index("seed: 7") + 1
    assert f"line {n}," in line and f"first at line {n - 1}" in line


def test_a_duplicate_key_in_a_nested_mapping_is_rejected(tmp_path, capsys):
    path = small_mission(tmp_path)
    path.write_text(path.read_text() + "reward: {c_n: 1.0, c_n: 2.0}\n")
    assert_bad_input(capsys, ["check", str(path)], "duplicate key 'c_n'")


@pytest.mark.parametrize("kind", ["fifo", "device", "directory"])
def test_a_mission_that_is_not_a_regular_file_is_named_for_what_it_is(kind, tmp_path, capsys):
    if kind == "fifo":
        path = tmp_path / "m.yaml"
        os.mkfifo(path)  # no writer: opening it for reading would block
        words = "is a named pipe (FIFO)"
    elif kind == "device":
        path = Path("/dev/zero")  # endless: reading it whole never ends
        words = "is a character device"
    else:
        path = tmp_path / "missions"
        path.mkdir()
        words = "is a directory"
    before = tree(tmp_path)
    runs = tmp_path / "runs"
    assert_bad_input(
        capsys, ["fly", str(path), "--runs-dir", str(runs)], str(path), words, "YAML file"
    )
    assert tree(tmp_path) == before


def test_a_file_over_the_size_limit_is_not_read(tmp_path, capsys):
    path = tmp_path / "big.yaml"
    with open(path, "wb") as fh:
        fh.truncate(50 * 2**20)  # 50 MB, sparse: the test writes nothing to disk
    runs = tmp_path / "runs"
    assert_bad_input(
        capsys, ["fly", str(path), "--runs-dir", str(runs)], str(path), "52428800 bytes", "256 KiB"
    )
    assert not runs.exists()


def test_a_file_at_the_size_limit_is_read(tmp_path):
    path = small_mission(tmp_path)
    text = path.read_text()
    path.write_text(text + "#" * (MAX_MISSION_BYTES - len(text) - 1) + "\n")
    assert load_mission(path).name == "small"


def test_a_file_of_too_many_values_stops_at_the_limit(tmp_path, capsys):
    path = tmp_path / "dense.yaml"
    path.write_text("name: dense\nobstacles: [" + "0, " * (MAX_MISSION_BYTES // 3 - 20) + "]\n")
    assert_bad_input(capsys, ["check", str(path)], str(path), "more than 20000 values")


def test_a_huge_description_is_not_stored(tmp_path, capsys):
    path = small_mission(tmp_path, description="x" * 1001)
    runs = tmp_path / "runs"
    line = assert_bad_input(
        capsys,
        ["fly", str(path), "--runs-dir", str(runs)],
        f"{path}: description: is 1001 characters long, above the limit of 1000",
    )
    assert "xxx" in line  # a prefix of the value, not the value
    assert not runs.exists()


def test_a_long_list_is_rejected_before_it_is_walked(tmp_path, capsys):
    path = small_mission(tmp_path)
    path.write_text(path.read_text() + "obstacles: [" + "0, " * (MAX_ITEMS + 1) + "]\n")
    assert_bad_input(
        capsys, ["check", str(path)], "obstacles: is 10001 items long, above the limit"
    )


@pytest.mark.parametrize(
    "text,words",
    [
        ("seed: " + "9" * 5000, "line 3, column 7: cannot read this value (Exceeds the limit"),
        ("seed: 2026-13-45", "line 3, column 7: cannot read this value (month must be"),
        ("reward: {[1, 2]: 3}", "found unhashable key"),
        ("rate_hz: " + "9" * 200_000 + ".0", "rate_hz: must be a finite number, got inf"),
        ("safety: {chain: [{layer: [cbf]}]}", "safety.chain[0].layer: unknown layer ['cbf']"),
        ("? " + "k" * 100_000 + "\n: 1", "unknown key"),
        ("rate_hz: '" + "x" * 100_000 + "'", "rate_hz: must be a number, got 'xxx"),
        ("---\nb: 2", "expected a single document in the stream, but found another"),
    ],
    ids=[
        "huge-int",
        "bad-date",
        "list-key",
        "huge-float",
        "list-layer",
        "long-key",
        "long-str",
        "two-docs",
    ],
)
def test_odd_values_give_one_short_line(text, words, tmp_path, capsys):
    path = small_mission(tmp_path)
    agents = "agents: [{name: a, start: [0.0, 0.0, 0.0], goal: [1.0, 0.0]}]"
    path.write_text(f"name: small\n{agents}\n{text}\n")
    assert_bad_input(capsys, ["check", str(path)], str(path), words)


# -- command-line overrides ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "command,flag,value,words",
    [
        ("fly", "--episodes", "2000000", "--episodes: episodes.count: must be <= 1000000"),
        ("fly", "--seed", str(2**32), "--seed: seed: must be <= 4294967295"),
        ("demos", "--episodes", "2000000", "--episodes: episodes.count: must be <= 1000000"),
        ("demos", "--seed", str(2**40), "--seed: seed: must be <= 4294967295"),
        ("train", "--episodes", "2000000", "--episodes: must be <= 1000000"),
        ("train", "--seed", str(2**40), "--seed: seed: must be <= 4294967295"),
    ],
    ids=lambda v: v if v.startswith(("fly", "demos", "train", "--")) else None,
)
def test_a_command_line_override_passes_the_rules_of_its_field(
    command, flag, value, words, tmp_path, capsys, no_flight
):
    path = small_mission(tmp_path)
    runs = tmp_path / "runs"
    assert_bad_input(capsys, [command, str(path), flag, value, "--runs-dir", str(runs)], words)
    assert not runs.exists()


def test_start_noise_must_be_finite(tmp_path, capsys, no_flight):
    path = small_mission(tmp_path)
    assert_bad_input(
        capsys, ["demos", str(path), "--start-noise", "inf"], "--start-noise", "finite"
    )


def test_vcf_vehicle_count_and_port_are_bounded(capsys, no_flight):
    assert_bad_input(capsys, ["vcf", "--count", "1000000000"], "--count: must be at most 64")
    assert_bad_input(capsys, ["vcf", "--port", "-5"], "--port", "0 (a free port) to 65535")


def test_an_override_applies_before_the_checks_and_passes_them(tmp_path):
    path = small_mission(tmp_path)
    m = load_mission(path)
    from flightlab.cli import _overrides, build_parser

    args = build_parser().parse_args(["fly", str(path), "--episodes", "7", "--seed", "3"])
    got = load_mission(path, _overrides(args))
    assert (got.episodes.count, got.seed) == (7, 3)
    assert got.replace(episodes=m.episodes, seed=m.seed) == m


def test_mission_replace_checks_the_ranges_of_a_replaced_section():
    m = make_mission()
    with pytest.raises(ConfigError, match="must be <= 1000000") as exc:
        m.replace(episodes=Episodes(2_000_000, 5))
    assert exc.value.path == "episodes.count"


def _start_in_the_barrier(tmp_path: Path, chain: list) -> Path:
    """The obstacles mission with cf1 facing obstacle 0 from just outside its keep-out radius:
    only a CBF's look-ahead point is inside the barrier."""
    data = mission_data("obstacles")
    data["agents"][0]["start"] = [-0.96, 0.4, 0.0]
    data["episodes"] = {"count": 1, "max_steps": 5}
    data["safety"] = {"chain": chain}
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_start_outside_the_command_line_chains_cbf_names_the_file_and_the_flag(tmp_path, capsys):
    path = _start_in_the_barrier(tmp_path, [{"layer": "bounds"}])
    runs = tmp_path / "runs"
    assert_bad_input(
        capsys,
        ["fly", str(path), "--chain", "cbf+shield", "--runs-dir", str(runs)],
        f"{path}: agents: a start violates the CBF's barrier obstacle:0-0",
        "(with --chain cbf+shield)",
    )
    assert not runs.exists()


def test_chain_none_flies_a_mission_whose_own_cbf_its_start_violates(tmp_path, capsys):
    path = _start_in_the_barrier(tmp_path, [{"layer": "cbf"}, {"layer": "shield"}])
    assert main(["check", str(path)]) == EXIT_BAD_INPUT
    capsys.readouterr()
    run = tmp_path / "run"
    code = main(
        ["fly", str(path), "--chain", "none", "--run-dir", str(run), "--quiet", "--rerun", "off"]
    )
    assert code in (0, 3), capsys.readouterr().err
    assert json.loads((run / "mission.json").read_text())["safety"]["chain"] == [
        {"layer": "bounds"}
    ]


# -- run directories -------------------------------------------------------------------------------


def test_runs_dir_naming_a_file(tmp_path, capsys):
    path = small_mission(tmp_path)
    afile = tmp_path / "runs"
    afile.write_text("not a directory\n")
    assert_bad_input(
        capsys, ["fly", str(path), "--runs-dir", str(afile)], f"--runs-dir: {afile} is a file"
    )
    assert afile.read_text() == "not a directory\n"
    inside = afile / "sub"
    assert_bad_input(
        capsys, ["fly", str(path), "--runs-dir", str(inside)], "--runs-dir", str(inside)
    )


def test_run_dir_naming_a_file_or_a_used_directory(tmp_path, capsys):
    path = small_mission(tmp_path)
    afile = tmp_path / "f"
    afile.write_text("x")
    assert_bad_input(
        capsys, ["fly", str(path), "--run-dir", str(afile)], f"--run-dir: {afile} is a file"
    )
    used = tmp_path / "used"
    used.mkdir()
    (used / "notes.txt").write_text("mine")
    assert_bad_input(capsys, ["fly", str(path), "--run-dir", str(used)], "exists and is not empty")
    assert tree(used) == ["notes.txt"]


def test_the_loser_of_a_claim_race_gets_a_config_error_and_writes_nothing(tmp_path, monkeypatch):
    run = tmp_path / "run"
    claim_run_dir(run, {"name": "first"})
    # The second claimant looked while the directory was still empty, then lost the exclusive
    # create of mission.json:
    monkeypatch.setattr(Path, "iterdir", lambda self: iter(()))
    with pytest.raises(ConfigError, match="taken by another run at the same moment") as exc:
        claim_run_dir(run, {"name": "second"})
    assert exc.value.path == "--run-dir"
    monkeypatch.undo()
    assert tree(run) == ["mission.json"]
    assert json.loads((run / "mission.json").read_text()) == {"name": "first"}


def test_concurrent_atomic_writes_of_one_file_never_fail(tmp_path):
    path = tmp_path / "mission.json"
    failures: list[BaseException] = []

    def writer(k: int) -> None:
        try:
            for i in range(200):
                write_json_atomic(path, {"writer": k, "i": i})
        except BaseException as err:  # noqa: BLE001 - collected for the assertion
            failures.append(err)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert failures == []
    assert json.loads(path.read_text())["i"] == 199
    assert tree(tmp_path) == ["mission.json"]  # no temporary file left behind


#: Two processes import flightlab, say they are ready, wait for the go file, then call main():
#: the run-directory claims collide within milliseconds.
RACER = (
    "import os, sys, time\n"
    "from flightlab.cli import main\n"
    "ready, go = sys.argv[1:3]\n"
    "open(ready, 'w').close()\n"
    "while not os.path.exists(go):\n"
    "    time.sleep(0.001)\n"
    "sys.exit(main(sys.argv[3:]))\n"
)


def test_two_flights_racing_for_one_run_dir(tmp_path):
    path = small_mission(tmp_path)
    sync = tmp_path / "sync"
    sync.mkdir()
    for trial in range(4):
        run = tmp_path / f"run{trial}"
        go = sync / f"go{trial}"
        ready = [sync / f"ready{trial}-{k}" for k in range(2)]
        argv = ["fly", str(path), "--run-dir", str(run), "--quiet", "--rerun", "off"]
        procs = [
            subprocess.Popen(
                [PY, "-c", RACER, str(r), str(go), *argv],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                cwd=ROOT,
                text=True,
            )
            for r in ready
        ]
        deadline = time.monotonic() + 60
        while not all(r.exists() for r in ready) and time.monotonic() < deadline:
            time.sleep(0.005)
        go.touch()
        results = [(p.wait(timeout=60), p.stderr.read()) for p in procs]
        for p in procs:
            p.stderr.close()
        codes = sorted(code for code, _ in results)
        assert codes == [0, EXIT_BAD_INPUT], results
        loser = next(err for code, err in results if code == EXIT_BAD_INPUT)
        lines = loser.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"flightlab: error: --run-dir: {run}")
        assert sorted(p.name for p in run.iterdir()) == [
            "mission.json",
            "records.sqlite",
            "summary.json",
        ]


# -- output ----------------------------------------------------------------------------------------


def test_output_into_a_closed_pipe_exits_quietly():
    proc = subprocess.Popen(
        [PY, "-m", "flightlab.cli", "check", str(ROOT / "missions/connectivity.yaml")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=ROOT,
    )
    proc.stdout.close()  # the reader is gone before the first byte, as after 'head -1'
    err = proc.stderr.read()
    proc.stderr.close()
    assert proc.wait(timeout=60) == EXIT_BROKEN_PIPE
    assert err == b""
