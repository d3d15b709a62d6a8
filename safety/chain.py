"""Build a mission's safety chain from its configuration, and check the mission against it.

Each layer and barrier takes only what it needs of the mission: its layer spec, the safe zone's
parameters (:attr:`~flightlab.mission.Mission.zone`), the action bounds, the control period.
:func:`check_starts` is the mission's check that needs the barriers (the starts inside every
CBF's safe set); whatever loads a mission to fly, train or check it passes it to the loader.

Example::

    mission = load_mission("missions/obstacles.yaml", check=check_starts)
    chain = build_chain(mission)          # for example [cbf, shield, bounds]
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flightlab.config import short_repr, to_data
from flightlab.errors import ConfigError
from flightlab.mission import Mission, Override, ZoneSpec
from flightlab.settings.safety import (
    BoundsLayer,
    CbfLayer,
    LayerSpec,
    PassthroughLayer,
    ShieldLayer,
    parse_safety,
)
from safety.barriers import LookaheadBarriers, sampled_data_margin
from safety.cbf import CbfQpFilter, SparseCbfQpFilter, class_k
from safety.constraints import SafeZone
from safety.layers import Bounds, Passthrough, SafetyChain, SafetyLayer
from safety.learned import LearnedBarriers
from safety.learned_checkpoint import load_checkpoint
from safety.shield import PredictiveShield

if TYPE_CHECKING:
    from safety.learned_checkpoint import Checkpoint


def build_layer(spec: LayerSpec, mission: Mission) -> SafetyLayer:
    """The layer a chain entry of the mission describes."""
    low, high = mission.actions.low, mission.actions.high
    zone = mission.zone
    if isinstance(spec, PassthroughLayer):
        return Passthrough()
    if isinstance(spec, BoundsLayer):
        return Bounds(low, high)
    if isinstance(spec, CbfLayer):
        if spec.barrier == "learned":
            ckpt = load_checkpoint(str(spec.checkpoint))
            check_compatible(ckpt, zone, spec, "safety.chain.checkpoint")
            barrier = LearnedBarriers(zone, ckpt.model_numpy(), ckpt.lookahead_m)
            margin = None  # the learned rows carry the paper's Lipschitz margins instead
        else:
            barrier = LookaheadBarriers(zone, spec.lookahead_m)
            margin = None
            if spec.sampled_margin:
                nu = sampled_data_margin(
                    zone, mission.actions, mission.dt_s, spec.lookahead_m, spec.delay_s
                )
                margin = np.array([nu[k] for k in barrier.kinds])
        alpha = class_k(spec.alpha, spec.alpha_gain)
        sparse = spec.pairs == "sparse" and isinstance(barrier, LookaheadBarriers)
        return (SparseCbfQpFilter if sparse else CbfQpFilter)(
            barrier,
            low,
            high,
            alpha,
            spec.slack_weight,
            spec.circulation_gain,
            barrier.l,
            margin,
        )
    if isinstance(spec, ShieldLayer):
        seed = mission.seed if spec.seed is None else spec.seed
        return PredictiveShield(
            SafeZone(zone),
            low,
            high,
            mission.dt_s,
            spec.horizon,
            spec.noise_std,
            spec.max_tries,
            seed,
            sparse=spec.pairs == "sparse",
        )
    raise TypeError(f"no layer for {spec!r}")


def build_chain(mission: Mission) -> SafetyChain:
    """The mission's configured chain, in order."""
    return SafetyChain([build_layer(s, mission) for s in mission.safety.chain])


#: The chain variants the command line and the experiments select by name.
CHAIN_VARIANTS = ("none", "cbf", "shield", "cbf+shield")
#: The paper's three training arms (``flightlab train --arm``): no filter, the learned CBF, and
#: the learned CBF with the predictive shield.
ARMS = ("rl", "cbf", "cbf+shield")


def chain_variant(chain: tuple[LayerSpec, ...], variant: str) -> tuple[LayerSpec, ...]:
    """The layers of a named chain variant, keeping ``chain``'s own parameters.

    ``none``: only the bounds layer. ``cbf``: the CBF-QP filter. ``shield``: the shield alone.
    ``cbf+shield``: both, CBF first. The layers keep the parameters ``chain`` configures for them,
    and the defaults otherwise.
    """
    if variant not in CHAIN_VARIANTS:
        raise ConfigError(
            "--chain",
            f"unknown chain {short_repr(variant)}; known: {', '.join(CHAIN_VARIANTS)}",
        )
    mine = {type(s): s for s in chain}
    cbf = mine.get(CbfLayer, CbfLayer())
    shield = mine.get(ShieldLayer, ShieldLayer())
    return {
        "none": (BoundsLayer(),),
        "cbf": (cbf,),
        "shield": (shield,),
        "cbf+shield": (cbf, shield),
    }[variant]


def select_chain(mission: Mission, variant: str) -> Mission:
    """The mission with its chain replaced by a named variant (see :func:`chain_variant`),
    its starts checked against that chain (:func:`check_starts`)."""
    layers = chain_variant(mission.safety.chain, variant)
    chosen = mission.replace(safety=dataclasses.replace(mission.safety, chain=layers))
    check_starts(chosen)
    return chosen


def chain_override(variant: str) -> Override:
    """``--chain VARIANT`` as an override of a mission file's ``safety`` section.

    Applied before the mission is validated, so the check that the starts lie in a CBF's safe
    set sees the chain that will fly (not the file's own).
    """
    chain_variant((), variant)  # an unknown name fails here, naming --chain

    def apply(section: object) -> object:
        safety = parse_safety(section)
        return to_data(dataclasses.replace(safety, chain=chain_variant(safety.chain, variant)))

    return Override("--chain", "safety", apply, variant)


def check_starts(mission: Mission) -> None:
    """The starts must lie in the safe set of every analytic CBF layer of the mission's chain.

    A mission's own check that needs the barriers, so it runs where they are known: pass it to
    the loader (``load_mission(path, overrides, check=check_starts)``) wherever a mission is
    loaded to fly, train or check, and an error reads like the schema's (with the flags that
    caused it). Raises :class:`ConfigError` at ``agents``.
    """
    for k, layer in enumerate(mission.safety.chain):
        if not isinstance(layer, CbfLayer) or layer.barrier != "analytic":
            continue
        barrier = LookaheadBarriers(mission.zone, layer.lookahead_m)
        h, _ = barrier.evaluate(mission.starts)
        if len(h) and h.min() < 0.0:
            bad = barrier.labels[int(np.argmin(h))]
            raise ConfigError(
                "agents",
                f"a start violates the CBF's barrier {bad} (by {-h.min():.3f} m with look-ahead "
                f"{layer.lookahead_m} m, safety.chain[{k}]): the filter would start outside its "
                "safe set; move the start or turn it away",
            )


def check_compatible(ckpt: Checkpoint, zone: ZoneSpec, layer: CbfLayer, source: str) -> None:
    """A checkpoint may filter a safe zone only with the same separations and alpha."""
    mine = (zone.min_separation_m, zone.max_separation_m)
    if mine != (ckpt.min_separation_m, ckpt.max_separation_m):
        raise ConfigError(
            source,
            f"the CBF was fitted for separations {ckpt.min_separation_m}/"
            f"{ckpt.max_separation_m} m, the mission asks {mine[0]}/{mine[1]} m; refit it",
        )
    if (layer.alpha, layer.alpha_gain) != ckpt.alpha:
        raise ConfigError(
            source,
            f"the CBF was fitted with alpha {ckpt.alpha}, the layer uses "
            f"({layer.alpha!r}, {layer.alpha_gain}); set the layer's alpha to match",
        )


def arm_mission(mission: Mission, arm: str, cbf_checkpoint: str | Path | None) -> Mission:
    """The mission with the arm's chain: none, learned CBF, or learned CBF + shield."""
    if arm not in ARMS:
        raise ConfigError("--arm", f"unknown arm {arm!r}; known: {', '.join(ARMS)}")
    if arm == "rl":
        return select_chain(mission, "none")
    mine = {type(s): s for s in mission.safety.chain}
    cbf = dataclasses.replace(
        mine.get(CbfLayer, CbfLayer()), barrier="learned", checkpoint=str(cbf_checkpoint)
    )
    layers: tuple = (cbf,)
    if arm == "cbf+shield":
        layers += (mine.get(ShieldLayer, ShieldLayer()),)
    return mission.replace(safety=dataclasses.replace(mission.safety, chain=layers))
