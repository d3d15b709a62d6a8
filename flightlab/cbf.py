"""Fitting and refitting the learned CBF: from demonstrations P_dem, then with runtime data P_RL.

This is what ``flightlab cbf fit/refit/report`` and the training loop call: the fits, the
runtime data of recorded flights, a fit's outputs (checkpoint, ``report.json``, ``h.png``) and the
validity report in words. The mathematics lives in ``safety/learned_fit.py`` (the fit),
``safety/learned_report.py`` (its validity report) and ``safety/learned_aggregate.py`` (P_RL), the
checkpoint in ``safety/learned_checkpoint.py``.

Example::

    result = fit_from_demos(mission, load_demos("demos.npz"))
    save(result, "runs/cbf/cbf.pt")
    states, actions = runtime_window(mission, ["runs/20261213-101500-connectivity"])
    result2 = refit(load_checkpoint("runs/cbf/cbf.pt"), mission, states, actions)
    path, png = write_fit(result2, Path("runs/cbf2"), before=load_checkpoint("runs/cbf/cbf.pt"))
    print(report_text(result2.report, result2.refits))
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightlab.demos import Demos
from flightlab.errors import ConfigError
from flightlab.mission import Mission
from flightlab.plots import plot_barriers
from flightlab.records import load_records, write_json_atomic
from flightlab.settings.learning import LearnedCbf
from flightlab.settings.safety import CbfLayer
from safety.cbf import class_k
from safety.chain import check_compatible
from safety.learned import PairData, expert_pairs
from safety.learned_aggregate import RuntimeWindow, select_runtime_pairs
from safety.learned_checkpoint import Checkpoint, save_checkpoint
from safety.learned_fit import Fit, TorchClassK, fit_barrier
from safety.learned_report import validity_report


def mission_alpha(mission: Mission) -> tuple[str, float]:
    """The class-K function of the mission's CBF layer (the fit must use the filter's alpha)."""
    for layer in mission.safety.chain:
        if isinstance(layer, CbfLayer):
            return layer.alpha, layer.alpha_gain
    default = CbfLayer()
    return default.alpha, default.alpha_gain


@dataclass
class CbfResult:
    """A fit (or refit) with everything needed to save and report it."""

    fit: Fit
    mission: Mission
    alpha: tuple[str, float]
    dem: PairData
    rl: PairData
    report: dict
    refits: list[dict]
    heldout_states: np.ndarray
    train_states: np.ndarray


def _check_constraints(mission: Mission) -> None:
    c = mission.constraints
    if not (c.collision or c.connectivity):
        raise ConfigError(
            "constraints", "a learned CBF needs a collision or connectivity constraint to learn"
        )
    if mission.n_agents < 2:
        raise ConfigError("agents", "a learned pairwise CBF needs at least two agents")


def split_holdout(demos: Demos, share: float) -> np.ndarray:
    """Mask of held-out pairs: the last ``share`` of each source's episodes."""
    held = np.zeros(len(demos), bool)
    for src in np.unique(demos.source):
        eps = np.unique(demos.episode[demos.source == src])
        k = int(round(share * len(eps)))
        if k and len(eps) > 1:
            held |= (demos.source == src) & np.isin(demos.episode, eps[-k:])
    return held


def fit_from_demos(mission: Mission, demos: Demos) -> CbfResult:
    """The first fit, from the preliminary demonstrations P_dem only."""
    _check_constraints(mission)
    if demos.states.shape[1] != mission.n_agents:
        raise ConfigError(
            "--demos",
            f"the demonstrations have {demos.states.shape[1]} agents, "
            f"the mission {mission.n_agents}",
        )
    cfg = mission.learned_cbf
    alpha = mission_alpha(mission)
    held = split_holdout(demos, cfg.holdout)
    dem = expert_pairs(demos.states[~held], demos.actions[~held], cfg.lookahead_m)
    fit = fit_barrier(dem.z, dem.zdot, cfg, TorchClassK(*alpha))
    empty = PairData(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int))
    report = _report(fit, mission, alpha, demos.states[held], demos.states[~held])
    refits = [{"fit": 0, "pairs_dem": len(dem.z), "pairs_rl": 0, "fit_s": fit.fit_s}]
    return CbfResult(
        fit, mission, alpha, dem, empty, report, refits, demos.states[held], demos.states[~held]
    )


def _report(
    fit: Fit, mission: Mission, alpha: tuple[str, float], held: np.ndarray, train: np.ndarray
) -> dict:
    cfg = mission.learned_cbf
    return validity_report(
        fit,
        mission.zone,
        mission.actions,
        cfg,
        class_k(*alpha),
        TorchClassK(*alpha),
        held,
        train,
        seed=cfg.seed,
    )


def checkpoint_config(ckpt: Checkpoint, mission: Mission) -> LearnedCbf:
    """The mission's ``learned_cbf`` with the checkpoint's feature map and network shape, which
    win over the mission's: a refit continues the same function."""
    saved = ckpt.config
    return dataclasses.replace(
        mission.learned_cbf,
        lookahead_m=ckpt.lookahead_m,
        hidden=tuple(saved["hidden"]),
        feature_scale=float(saved["feature_scale"]),
    )


def refit(ckpt: Checkpoint, mission: Mission, states: np.ndarray, actions: np.ndarray) -> CbfResult:
    """Aggregate runtime pairs into P_exp = P_dem u P_RL and refit from the previous parameters.

    ``states`` ``(T, N, 3)`` and ``actions`` ``(T, N, 2)`` are X_RL (the most recent executed
    pairs); P_RL is chosen from them by :func:`safety.learned_aggregate.select_runtime_pairs` with the
    checkpoint's h, and added to the P_RL the checkpoint already holds.
    """
    _check_constraints(mission)
    layer = next((x for x in mission.safety.chain if isinstance(x, CbfLayer)), CbfLayer())
    check_compatible(
        ckpt,
        mission.zone,
        dataclasses.replace(layer, alpha=ckpt.alpha[0], alpha_gain=ckpt.alpha[1]),
        "checkpoint",
    )
    mission = mission.replace(learned_cbf=checkpoint_config(ckpt, mission))
    cfg = mission.learned_cbf
    alpha = ckpt.alpha
    new, counts = select_runtime_pairs(states, actions, mission.zone, ckpt.model_numpy(), cfg)
    rl = PairData(
        np.concatenate([ckpt.rl.z, new.z]),
        np.concatenate([ckpt.rl.zdot, new.zdot]),
        np.zeros(len(ckpt.rl.z) + len(new.z), int),
    )
    z = np.concatenate([ckpt.dem.z, rl.z])
    zdot = np.concatenate([ckpt.dem.zdot, rl.zdot])
    fit = fit_barrier(
        z, zdot, cfg, TorchClassK(*alpha), init=ckpt.model_numpy(), epochs=cfg.refit_epochs
    )
    report = _report(fit, mission, alpha, ckpt.heldout_states, ckpt.train_states)
    entry = {
        "fit": len(ckpt.refits),
        "pairs_dem": len(ckpt.dem.z),
        "pairs_rl": len(rl.z),
        "new_rl": len(new.z),
        "fit_s": fit.fit_s,
        **{f"select_{k}": v for k, v in counts.items()},
    }
    return CbfResult(
        fit,
        mission,
        alpha,
        ckpt.dem,
        rl,
        report,
        ckpt.refits + [entry],
        ckpt.heldout_states,
        ckpt.train_states,
    )


def save(result: CbfResult, path: str | Path) -> Path:
    """Write the checkpoint (and nothing else)."""
    save_checkpoint(
        str(path),
        result.fit.model_numpy(),
        mission_name=result.mission.name,
        zone=result.mission.zone,
        cfg=result.mission.learned_cbf,
        alpha=result.alpha,
        dem=result.dem,
        rl=result.rl,
        z_layer=result.fit.sets.z_layer,
        report=result.report,
        refits=result.refits,
        heldout_states=result.heldout_states,
        train_states=result.train_states,
    )
    return Path(path)


def runtime_window(mission: Mission, runs: Sequence[str | Path]) -> tuple[np.ndarray, np.ndarray]:
    """X_RL of recorded flights: the most recent executed ``(states, actions)`` of the runs, in
    order, as many as the mission's ``learned_cbf.window`` holds."""
    records = [load_records(run) for run in runs]
    window = RuntimeWindow(mission.learned_cbf.window)
    for rec in records:
        window.add(rec.state, rec.executed)
    return window.states, window.actions


def _pairs_title(n_rl: int) -> str:
    return f"P_dem + {n_rl} P_RL pairs" if n_rl else "P_dem only"


def _extent(circles: list[tuple[float, str]]) -> float:
    """Half the side of the plotted square of z, m."""
    return 1.2 * max(r for r, _ in circles) if circles else 2.0


def write_fit(
    result: CbfResult, out_dir: Path, before: Checkpoint | None = None
) -> tuple[Path, Path]:
    """Write a fit's checkpoint ``cbf.pt``, ``report.json`` and ``h.png`` (h over z, after the
    panel of the checkpoint ``before`` it when given) into ``out_dir``; returns the checkpoint's
    and the plot's paths."""
    path = save(result, out_dir / "cbf.pt")
    write_json_atomic(out_dir / "report.json", {"report": result.report, "refits": result.refits})
    c = result.mission.constraints
    circles = [(c.collision.min_separation_m, "d_min")] if c.collision else []
    if c.connectivity:
        circles.append((c.connectivity.max_separation_m, "d_max"))
    panels = []
    if before is not None:
        panels.append(
            (
                "before: " + _pairs_title(len(before.rl.z)),
                before.model_numpy(),
                np.concatenate([before.dem.z, before.rl.z]),
                before.z_layer,
            )
        )
    z_exp = np.concatenate([result.dem.z, result.rl.z])
    title = _pairs_title(len(result.rl.z))
    panels.append((title, result.fit.model_numpy(), z_exp, result.fit.sets.z_layer))
    png = plot_barriers(panels, out_dir / "h.png", _extent(circles), circles)
    return path, png


def plot_checkpoints(paths: Sequence[str], ckpts: Sequence[Checkpoint], png: str | Path) -> Path:
    """h of each checkpoint, one panel each (titled by its directory), with the first one's
    d_min and d_max; returns the plot's path."""
    circles = []
    if ckpts[0].min_separation_m:
        circles.append((ckpts[0].min_separation_m, "d_min"))
    if ckpts[0].max_separation_m:
        circles.append((ckpts[0].max_separation_m, "d_max"))
    panels = [
        (
            Path(p).parent.name or p,
            ck.model_numpy(),
            np.concatenate([ck.dem.z, ck.rl.z]),
            ck.z_layer,
        )
        for p, ck in zip(paths, ckpts)
    ]
    return plot_barriers(panels, png, _extent(circles), circles)


def report_text(report: dict, refits: list[dict]) -> str:
    """The validity report of a fit in words, one indented line per condition."""

    def f(key: str, fmt: str = "{:.3f}") -> str:
        v = report.get(key)
        return "n/a" if v is None else fmt.format(v)

    lines = [
        f"  data: {refits[-1]['pairs_dem']} P_dem pairs + {refits[-1]['pairs_rl']} P_RL pairs; "
        f"layer samples {report['layer_samples']}; fit {f('fit_s', '{:.1f}')} s",
        f"  held-out expert pairs with h >= gamma_safe: {f('heldout_safe_frac', '{:.1%}')} "
        f"(h >= 0: {f('heldout_nonneg_frac', '{:.1%}')})",
        f"  layer samples with h <= -gamma_unsafe: {f('layer_unsafe_frac', '{:.1%}')}",
        f"  states in D where the derivative condition holds: "
        f"{f('derivative_condition_frac', '{:.1%}')} of {report['d_states_checked']}",
        f"  false-safe rate (h >= 0 outside Z): {f('false_safe_rate', '{:.2%}')} "
        f"({report['false_safe_count']} of {report['dense_samples']} dense states); "
        f"safe coverage {f('safe_coverage', '{:.1%}')}",
        f"  L_h {f('L_h')} (prior {f('L_h_prior')}), L_q {f('L_q')}",
        f"  eps_bar {f('eps_bar')} < gamma_unsafe/L_h = {f('eps_bar_bound')}: "
        f"{'holds' if report['eps_bar_condition_holds'] else 'FAILS'} "
        f"(locally at {f('eps_bar_condition_frac', '{:.0%}')} of layer samples)",
        f"  eps {f('eps')} <= gamma_exp/L_q = {f('eps_bound', '{:.4f}')}: "
        f"{'holds' if report['eps_condition_holds'] else 'FAILS'} "
        f"(locally at {f('eps_condition_frac', '{:.0%}')} of expert pairs)",
    ]
    return "\n".join(lines)
