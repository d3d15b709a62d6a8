"""The results table and plots of a set of finished training runs (the paper's Table and Figs.).

One code for ``bench/paper_experiments.py`` and ``flightlab sweep``: each takes the finished
runs' ``summary.json`` (with ``run_dir``, where its ``episodes.jsonl`` and ``evals.jsonl`` are,
and, from a sweep, the run's ``variant``: the settings that tell it from the sweep's other runs
of its mission and arm) and writes ``results.md`` (the table over seeds, then one line per run),
``runs.json`` and per mission ``MISSION.png`` and ``MISSION-seeds.png``.

Example::

    runs = load_runs(Path("runs/paper"))   # every run directory there with a summary.json
    finish(Path("runs/paper"), runs)       # results.md, runs.json and the plots
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

#: The paper's three experiments and the four-agent swap4, in the table's order; other missions
#: follow in the order of their names.
EXPERIMENTS = ("collision", "connectivity", "obstacles", "swap4")
ARMS = ("rl", "cbf", "cbf+shield")
#: The constraint each experiment is about (the left panel of its plot); None: every type.
KEY_CONSTRAINT = {
    "collision": "collision",
    "connectivity": "connectivity",
    "obstacles": None,
    "swap4": "collision",
}

Run = dict[str, Any]


def load_runs(out: Path) -> list[Run]:
    """The summaries of the run directories directly in ``out`` that have one."""
    return [
        json.loads((d / "summary.json").read_text()) | {"run_dir": str(d)}
        for d in sorted(out.iterdir())
        if (d / "summary.json").is_file()
    ]


def missions_of(runs: list[Run]) -> list[str]:
    """The missions of ``runs`` in the table's order."""
    names = {r["mission"] for r in runs}
    return [m for m in EXPERIMENTS if m in names] + sorted(names - set(EXPERIMENTS))


def _arm_rank(arm: str) -> int:
    return ARMS.index(arm) if arm in ARMS else len(ARMS)


def rows_of(runs: list[Run]) -> list[tuple[str, str, str, list[Run]]]:
    """``(mission, arm, variant, its runs by seed)`` in the table's order."""
    groups: dict[tuple[str, str, str], list[Run]] = {}
    for r in runs:
        groups.setdefault((r["mission"], r["arm"], r.get("variant") or ""), []).append(r)
    order = {m: i for i, m in enumerate(missions_of(runs))}
    keys = sorted(groups, key=lambda k: (order[k[0]], _arm_rank(k[1]), k[1], k[2]))
    return [(*k, sorted(groups[k], key=lambda r: r["seed"])) for k in keys]


def label(mission: str, variant: str) -> str:
    """The table's experiment cell: the mission, and the variant if any."""
    return f"{mission} ({variant})" if variant else mission


def episodes_of(run: Run) -> list[dict]:
    return [
        json.loads(x) for x in (Path(run["run_dir"]) / "episodes.jsonl").read_text().splitlines()
    ]


def smooth(x: np.ndarray, k: int = 20) -> np.ndarray:
    if len(x) < k:
        return x
    return np.convolve(x, np.ones(k) / k, mode="valid")


def violation_ticks(episode: dict, key: str | None) -> int:
    """An episode's violation ticks of one constraint type (None: of every type)."""
    v = episode["violations"]
    return v[key] if key else sum(v.values())


def mean_per_episode(eps: list[list[dict]], f: Callable[[dict], float]) -> np.ndarray:
    """``f`` of every episode, averaged over seeds (cut to the shortest run)."""
    n = min(len(e) for e in eps)
    return np.mean([[f(x) for x in e[:n]] for e in eps], axis=0)


def plots(out: Path, runs: list[Run]) -> list[Path]:
    """Per experiment: cumulative violation ticks of its constraint (Fig. 3c; disconnections for
    connectivity, Fig. 4b), return per episode (Fig. 3d, 4b, 5d), training success rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = dict(zip(ARMS, ("tab:red", "tab:blue", "tab:green")))
    rows = rows_of(runs)
    paths = []
    for name in missions_of(runs):
        mine = [row for row in rows if row[0] == name]
        variants = any(variant for _, _, variant, _ in mine)
        fig, (ax_v, ax_r, ax_s) = plt.subplots(1, 3, figsize=(15, 4))
        key = KEY_CONSTRAINT.get(name)
        for _, arm, variant, group in mine:
            eps = [episodes_of(r) for r in group]
            viol = mean_per_episode(eps, lambda x, k=key: violation_ticks(x, k))
            ret = mean_per_episode(eps, lambda x: x["return"])
            succ = mean_per_episode(eps, lambda x: float(x["success"]))
            style = {"label": f"{arm} ({variant})" if variant else arm}
            if not variants and arm in colours:
                style["color"] = colours[arm]
            ax_v.plot(np.arange(len(viol)), np.cumsum(viol), **style)
            ax_r.plot(np.arange(len(smooth(ret))), smooth(ret), **style)
            ax_s.plot(np.arange(len(smooth(succ))), smooth(succ), **style)
        what = {"collision": "collision", "connectivity": "disconnection"}.get(name, "violation")
        ax_v.set_title(f"{name}: cumulative {what} ticks")
        ax_r.set_title(f"{name}: return per episode (20-episode mean)")
        ax_s.set_title(f"{name}: training success (20-episode mean)")
        for ax in (ax_v, ax_r, ax_s):
            ax.set_xlabel("episode (mean over seeds)")
            ax.legend()
        ax_s.set_ylim(-0.05, 1.05)
        fig.tight_layout()
        p = out / f"{name}.png"
        fig.savefig(p, dpi=72)
        plt.close(fig)
        paths.append(p)
    return paths


def seed_plots(out: Path, runs: list[Run]) -> list[Path]:
    """Per experiment: each run's training success and the actions its chain rewrote per
    episode, one line per seed (the means over seeds hide when a seed learns or collapses)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = rows_of(runs)
    paths = []
    for name in missions_of(runs):
        fig, (ax_s, ax_i) = plt.subplots(1, 2, figsize=(12, 3.8))
        for _, arm, variant, group in (row for row in rows if row[0] == name):
            for r in group:
                eps = episodes_of(r)
                succ = np.array([e["success"] for e in eps], float)
                inter = np.array([sum(e["interventions"].values()) for e in eps], float)
                what = f"{arm} ({variant})" if variant else arm
                ax_s.plot(smooth(succ), label=f"{what} seed {r['seed']}")
                ax_i.plot(smooth(inter), label=f"{what} seed {r['seed']}")
        ax_s.set_title(f"{name}: training success (20-episode mean)")
        ax_s.set_ylim(-0.05, 1.05)
        ax_i.set_title(f"{name}: actions the chain rewrote per episode")
        for ax in (ax_s, ax_i):
            ax.set_xlabel("episode")
            ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / f"{name}-seeds.png"
        fig.savefig(p, dpi=72)
        plt.close(fig)
        paths.append(p)
    return paths


def pct(x: float | None) -> str:
    return "-" if x is None else f"{x:.0%}"


def table(runs: list[Run]) -> str:
    """Per experiment and arm, over its seeds: violation ticks during training (mean), and the
    deterministic actor's evaluations (20 seeded perturbed starts): the last actor of each seed,
    the best evaluated one, and the first evaluation at 90 % or more."""
    lines = [
        "| experiment | arm | violation ticks: collision / connectivity / obstacle / boundary | episodes with a violation | last actor, per seed | seeds at >= 90 % at the end | first evaluation at >= 90 % (episode), per seed | best actor, per seed | go-to-goal through the final chain | wall time | CPU time |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, arm, variant, mine in rows_of(runs):
        v = [
            f"{np.mean([r['training_violations'][k] for r in mine]):.0f}"
            for k in ("collision", "connectivity", "obstacle", "boundary")
        ]
        last = [r["final_success_rate"] for r in mine]
        best = [r.get("best_actor_success_rate", r["final_success_rate"]) for r in mine]
        first = [r.get("eval_episodes_to_90") for r in mine]
        goto = [r.get("goto_through_chain") for r in mine]
        wall = np.mean([r["wall_s"] for r in mine])
        cpu = [r["cpu_s"] for r in mine if "cpu_s" in r]
        cpu_cell = f"{np.mean(cpu):.0f} s" if cpu else "-"
        bad = np.mean([r["training_violation_episodes"] for r in mine])
        n_eps = np.mean([r["episodes"] for r in mine])
        lines.append(
            f"| {label(name, variant)} | {arm} | {' / '.join(v)} | {bad:.0f} of {n_eps:.0f} | "
            f"{', '.join(pct(x) for x in last)} | "
            f"{sum(x >= 0.9 for x in last)} of {len(mine)} | "
            f"{', '.join('never' if x is None else str(x) for x in first)} | "
            f"{', '.join(pct(x) for x in best)} | "
            f"{', '.join(pct(x) for x in goto)} | {wall:.0f} s | {cpu_cell} |"
        )
    return "\n".join(lines)


def quarters_of(items: list[dict]) -> list[list[dict]]:
    """``items`` in four consecutive parts whose lengths differ by at most one, every item in
    one (the last evaluations of a run are in its last quarter)."""
    bounds = [len(items) * k // 4 for k in range(5)]
    return [items[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def per_run(runs: list[Run]) -> str:
    """One line per run: when it first reached 90 %, how many flight batches did, and the
    training success and interventions per quarter of the run (does it keep what it learned?)."""
    lines = [
        "| experiment | arm | seed | training episodes to 90 % | evaluations at >= 90 % | evaluation success per quarter | training success per quarter | interventions per episode, per quarter | final / best actor |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, arm, variant, mine in rows_of(runs):
        for r in mine:
            eps = episodes_of(r)
            quarters = quarters_of(eps)
            succ = ", ".join(f"{np.mean([e['success'] for e in x]):.0%}" for x in quarters if x)
            inter = ", ".join(
                f"{np.mean([sum(e['interventions'].values()) for e in x]):.0f}"
                for x in quarters
                if x
            )
            to90 = r["episodes_to_90"] if r["episodes_to_90"] is not None else "never"
            evals_file = Path(r["run_dir"]) / "evals.jsonl"
            evals = [json.loads(x) for x in evals_file.read_text().splitlines()]
            ev_q = ", ".join(
                f"{np.mean([e['success_rate'] for e in x]):.0%}" for x in quarters_of(evals) if x
            )
            ev_good = sum(e["success_rate"] >= 0.9 for e in evals)
            lines.append(
                f"| {label(name, variant)} | {arm} | {r['seed']} | {to90} | {ev_good} of "
                f"{len(evals)} | {ev_q} | {succ} | {inter} | {r['final_success_rate']:.0%} / "
                f"{r.get('best_actor_success_rate', r['final_success_rate']):.0%} |"
            )
    return "\n".join(lines)


def finish(out: Path, runs: list[Run], show: Callable[[str], None] = print) -> list[Path]:
    """Write ``results.md`` (the table, then one line per run), ``runs.json`` and the plots into
    ``out``; ``show`` gets the table and each plot's path. Returns the files written."""
    text = table(runs) + "\n\n" + per_run(runs)
    (out / "results.md").write_text(text + "\n")
    (out / "runs.json").write_text(json.dumps(runs, indent=2))
    show(text)
    written = [out / "results.md", out / "runs.json"]
    for p in plots(out, runs) + seed_plots(out, runs):
        show(f"plot -> {p}")
        written.append(p)
    return written
