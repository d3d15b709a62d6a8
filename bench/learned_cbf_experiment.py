"""The learned CBF on the collision and connectivity missions: P_dem only, then with P_RL.

Run: ``python bench/learned_cbf_experiment.py [--seeds 5] [--demo-episodes 30]``. For each
mission it records expert demonstrations, fits h from them, flies the random policy on the same
seeds with no filter, the analytic CBF, the learned CBF without and with the shield, aggregates
P_RL from the learned-CBF flights (without shield), refits, and flies again. Violation ticks are
counted on the records. Prints a Markdown table and writes the h plots (before/after) to
``runs/learned-cbf-<mission>.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.sim import SimPlant
from flightlab import cbf
from flightlab.clock import ManualClock
from flightlab.demos import record_demos
from flightlab.mission import Episodes, load_mission
from flightlab.plots import plot_barriers
from flightlab.policies import make_policy
from flightlab.records import load_records
from flightlab.runner import run_flight
from flightlab.settings.safety import CbfLayer, ShieldLayer
from safety.chain import select_chain
from safety.learned_aggregate import RuntimeWindow
from safety.learned_checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parent.parent


def fly(mission, run_dir):
    clock = ManualClock()
    plant = SimPlant.from_mission(mission, clock=clock)
    s = run_flight(mission, plant, make_policy(mission, "random"), run_dir, clock=clock).summary
    return s, load_records(run_dir)


def learned(mission, ckpt, shield):
    layers = (CbfLayer(barrier="learned", checkpoint=str(ckpt)),)
    if shield:
        layers += (ShieldLayer(),)
    return mission.replace(safety=dataclasses.replace(mission.safety, chain=layers))


def campaign(mission, seeds, tmp, tag, window=None):
    total = dict.fromkeys(("collision", "connectivity", "obstacle", "boundary"), 0)
    reasons: dict[str, int] = {}
    for seed in seeds:
        s, rec = fly(mission.replace(seed=seed), Path(tmp) / f"{tag}-{seed}")
        for k, v in s["violations"].items():
            total[k] += v
        for k, v in s["intervention_reasons"].items():
            reasons[k] = reasons.get(k, 0) + v
        if window is not None:
            window.add(rec.state, rec.executed)
    return total, reasons


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--demo-episodes", type=int, default=30)
    args = ap.parse_args()
    seeds = range(100, 100 + args.seeds)  # flight seeds, distinct from the demonstrations' seed
    rows = []
    for name in ("collision", "connectivity"):
        base = load_mission(ROOT / "missions" / f"{name}.yaml")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            demos, _ = record_demos(
                base.replace(episodes=Episodes(args.demo_episodes, base.episodes.max_steps)),
                Path(tmp) / "demos",
                start_noise_m=0.3,
                start_heading_rad=0.6,
            )
            first = cbf.fit_from_demos(base, demos)
            ck0 = cbf.save(first, Path(tmp) / "cbf0.pt")
            m = base.replace(episodes=Episodes(1, base.episodes.max_steps))
            arms = {
                "none": select_chain(m, "none"),
                "analytic cbf": select_chain(m, "cbf"),
                "learned cbf (P_dem)": learned(m, ck0, False),
                "learned cbf (P_dem) + shield": learned(m, ck0, True),
            }
            window = RuntimeWindow(base.learned_cbf.window)
            results = {}
            for arm, mission in arms.items():
                collect = window if arm == "learned cbf (P_dem)" else None
                results[arm] = campaign(mission, seeds, tmp, arm.replace(" ", "_"), collect)
            second = cbf.refit(load_checkpoint(str(ck0)), base, window.states, window.actions)
            ck1 = cbf.save(second, Path(tmp) / "cbf1.pt")
            results["learned cbf (P_dem + P_RL)"] = campaign(
                learned(m, ck1, False), seeds, tmp, "agg"
            )
            results["learned cbf (P_dem + P_RL) + shield"] = campaign(
                learned(m, ck1, True), seeds, tmp, "aggs"
            )
            c = base.constraints
            circles = [(c.collision.min_separation_m, "d_min")] if c.collision else []
            if c.connectivity:
                circles.append((c.connectivity.max_separation_m, "d_max"))
            ck0l, ck1l = load_checkpoint(str(ck0)), load_checkpoint(str(ck1))
            plot_barriers(
                [
                    ("P_dem only", ck0l.model_numpy(), ck0l.dem.z, ck0l.z_layer),
                    (
                        f"P_dem + {len(ck1l.rl.z)} P_RL",
                        ck1l.model_numpy(),
                        np.concatenate([ck1l.dem.z, ck1l.rl.z]),
                        ck1l.z_layer,
                    ),
                ],
                ROOT / "runs" / f"learned-cbf-{name}.png",
                1.2 * max(r for r, _ in circles),
                circles,
            )
            wall = time.perf_counter() - t0
        r0, r1 = first.report, second.report
        rows.append((name, len(demos), r0, r1, second.refits[-1], results, wall))
    for name, n_demos, r0, r1, refit_info, results, wall in rows:
        print(f"\n### {name}: {n_demos} demonstration pairs, {args.seeds} seeds, {wall:.0f} s\n")
        print("| | P_dem only | P_dem + P_RL |")
        print("|---|---|---|")
        for key, fmt in (
            ("false_safe_rate", "{:.3%}"),
            ("safe_coverage", "{:.1%}"),
            ("heldout_safe_frac", "{:.1%}"),
            ("layer_unsafe_frac", "{:.1%}"),
            ("derivative_condition_frac", "{:.1%}"),
            ("L_h", "{:.2f}"),
            ("L_q", "{:.2f}"),
            ("eps_bar_condition_holds", "{}"),
            ("eps_condition_holds", "{}"),
            ("fit_s", "{:.1f}"),
        ):
            print(f"| {key} | {fmt.format(r0[key])} | {fmt.format(r1[key])} |")
        print(f"| P_RL selection | - | {refit_info} |")
        print(
            "\n| arm (random policy) | collision | connectivity | obstacle | boundary | interventions |"
        )
        print("|---|---|---|---|---|---|")
        for arm, (v, reasons) in results.items():
            itxt = ", ".join(f"{a} {b}" for a, b in sorted(reasons.items())) or "-"
            print(
                f"| {arm} | {v['collision']} | {v['connectivity']} | {v['obstacle']} | {v['boundary']} | {itxt} |"
            )


if __name__ == "__main__":
    main()
