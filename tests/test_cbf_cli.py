"""flightlab cbf fit / report / refit, and a learned CBF in the flight chain."""

from __future__ import annotations

import json

import yaml

from flightlab.cli import main
from flightlab.demos import record_demos
from flightlab.mission import Episodes
from safety.learned_checkpoint import load_checkpoint
from tests.conftest import make_mission, mission_data


def write_mission(path, **changes):
    data = mission_data("connectivity")
    data["learned_cbf"] = {"epochs": 60, "refit_epochs": 20}
    data.update(changes)
    path.write_text(yaml.safe_dump(data))
    return path


def test_fit_report_fly_refit(tmp_path, capsys):
    m = make_mission("connectivity").replace(episodes=Episodes(3, 300))
    record_demos(m, tmp_path / "demos", start_noise_m=0.2)
    mission = write_mission(tmp_path / "m.yaml")
    out = tmp_path / "cbf"
    assert (
        main(
            [
                "cbf",
                "fit",
                str(mission),
                "--demos",
                str(tmp_path / "demos/demos.npz"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "false-safe rate" in text and "P_dem pairs" in text
    for name in ("cbf.pt", "report.json", "h.png"):
        assert (out / name).is_file()
    report = json.loads((out / "report.json").read_text())["report"]
    for key in (
        "heldout_safe_frac",
        "layer_unsafe_frac",
        "derivative_condition_frac",
        "false_safe_rate",
        "L_h",
        "L_q",
        "eps_bar_condition_holds",
        "eps_condition_holds",
    ):
        assert key in report
    assert main(["cbf", "report", str(out / "cbf.pt"), "--png", str(tmp_path / "r.png")]) == 0
    assert (tmp_path / "r.png").stat().st_size > 1000

    chain = {
        "chain": [
            {"layer": "cbf", "barrier": "learned", "checkpoint": str(out / "cbf.pt")},
            {"layer": "shield"},
        ]
    }
    flying = write_mission(
        tmp_path / "fly.yaml", safety=chain, episodes={"count": 1, "max_steps": 150}
    )
    run = tmp_path / "run"
    code = main(["fly", str(flying), "--policy", "random", "--run-dir", str(run), "--quiet"])
    summary = json.loads((run / "summary.json").read_text())
    assert code == 0 and summary["violation_ticks"] == 0
    assert summary["interventions"]["cbf"] > 0

    assert (
        main(
            [
                "cbf",
                "refit",
                str(out / "cbf.pt"),
                str(mission),
                "--runs",
                str(run),
                "--out",
                str(tmp_path / "cbf2"),
            ]
        )
        == 0
    )
    ck = load_checkpoint(str(tmp_path / "cbf2" / "cbf.pt"))
    assert len(ck.refits) == 2 and ck.refits[1]["pairs_dem"] == ck.refits[0]["pairs_dem"]
    assert "select_selected" in ck.refits[1]


def test_incompatible_or_broken_checkpoints_exit_2(tmp_path, capsys):
    m = make_mission("connectivity").replace(episodes=Episodes(2, 200))
    record_demos(m, tmp_path / "demos")
    mission = write_mission(tmp_path / "m.yaml")
    assert (
        main(
            [
                "cbf",
                "fit",
                str(mission),
                "--demos",
                str(tmp_path / "demos/demos.npz"),
                "--out",
                str(tmp_path / "cbf"),
            ]
        )
        == 0
    )
    capsys.readouterr()
    chain = {
        "chain": [
            {"layer": "cbf", "barrier": "learned", "checkpoint": str(tmp_path / "cbf/cbf.pt")}
        ]
    }
    other = write_mission(
        tmp_path / "o.yaml",
        safety=chain,
        constraints={
            "collision": {"min_separation_m": 0.25},
            "connectivity": {"max_separation_m": 1.5},
        },
    )
    assert main(["fly", str(other), "--run-dir", str(tmp_path / "r1")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "refit it" in err[0]
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["cbf", "report", str(bad)]) == 2
    assert "not a flightlab CBF checkpoint" in capsys.readouterr().err
    no_ckpt = write_mission(
        tmp_path / "n.yaml", safety={"chain": [{"layer": "cbf", "barrier": "learned"}]}
    )
    assert main(["check", str(no_ckpt)]) == 2
    assert "needs a checkpoint" in capsys.readouterr().err


def test_out_naming_a_file_is_refused_before_the_fit(tmp_path, capsys):
    mission = write_mission(tmp_path / "m.yaml")
    taken = tmp_path / "taken"
    taken.write_text("keep me")
    for argv in (
        ["cbf", "fit", str(mission), "--demos", str(tmp_path / "none.npz"), "--out", str(taken)],
        [
            "cbf",
            "refit",
            str(tmp_path / "none.pt"),
            str(mission),
            "--runs",
            "r",
            "--out",
            str(taken),
        ],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--out" in err[0] and "is a file" in err[0]
    assert taken.read_text() == "keep me"
