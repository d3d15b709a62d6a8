"""Learned CBF checkpoints: the fitted network, what it was fitted on, and its report.

A checkpoint is a numpy archive (``np.savez``, read with ``allow_pickle=False``: no code is
unpickled), so a flight loads its learned CBF with numpy alone; fitting and refitting
(``flightlab/cbf.py``) read and write the same file. It holds:

* ``format_version`` (:data:`CHECKPOINT_VERSION`) and ``meta``, one JSON string: the network's
  shape and input scale, the look-ahead of the features, the class-K function alpha it was
  fitted with, the separations of the mission's constraints, the mission's name, the
  ``learned_cbf`` section, the validity report and one entry per fit;
* ``weight_k``, ``bias_k``: the network's layers, float64 (``safety.learned.NumpyBarrier``);
* ``z_dem``, ``zdot_dem``, ``z_rl``, ``zdot_rl`` ``(M, 2)``: P_dem and P_RL in feature space;
  ``z_layer`` ``(K, 2)``: the layer samples X_L; ``heldout_states``, ``train_states``
  ``(T, N, 3)``: the demonstrations' states held out of the fit and used by it.

Format 1 was a torch file (``torch.save``); it is refused with the fix (fit it again).

Example::

    ckpt = load_checkpoint("runs/cbf/cbf.pt")
    h, dh_dz = ckpt.model_numpy()(z)
"""

from __future__ import annotations

import json
import os
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flightlab.config import to_data
from flightlab.errors import DataError
from flightlab.mission import ZoneSpec
from flightlab.settings.learning import LearnedCbf
from safety.learned import NumpyBarrier, PairData

#: Format 2: a numpy archive (format 1 was a torch file).
CHECKPOINT_VERSION = 2

#: What ``torch.load(..., weights_only=True)``, ``np.load(..., allow_pickle=False)`` and reading
#: the loaded data raise for a file that is not the checkpoint expected (truncated, foreign,
#: another format): turned into a DataError.
UNREADABLE_CHECKPOINT = (
    KeyError,
    RuntimeError,
    ValueError,
    TypeError,
    AttributeError,
    EOFError,
    OSError,
    pickle.UnpicklingError,
    zipfile.BadZipFile,
)


def _plain(value: Any) -> Any:
    """A numpy scalar as its Python value, for JSON."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON data")


def save_checkpoint(
    path: str,
    model: NumpyBarrier,
    *,
    mission_name: str,
    zone: ZoneSpec,
    cfg: LearnedCbf,
    alpha: tuple[str, float],
    dem: PairData,
    rl: PairData,
    z_layer: np.ndarray,
    report: dict,
    refits: list[dict],
    heldout_states: np.ndarray,
    train_states: np.ndarray,
) -> None:
    """Write the fitted CBF ``model``, the data it was fitted on and its report, atomically
    (a temporary file beside ``path``, then rename: a reader never sees half a file)."""
    meta = {
        "hidden": list(model.hidden),
        "scale": model.scale,
        "symmetric": model.symmetric,
        "lookahead_m": cfg.lookahead_m,
        "alpha_kind": alpha[0],
        "alpha_gain": float(alpha[1]),
        "min_separation_m": zone.min_separation_m,
        "max_separation_m": zone.max_separation_m,
        "mission": mission_name,
        "config": to_data(cfg),
        "report": report,
        "refits": refits,
    }
    arrays = {
        "format_version": np.array(CHECKPOINT_VERSION),
        "meta": np.array(json.dumps(meta, default=_plain)),
        "z_dem": np.asarray(dem.z, float),
        "zdot_dem": np.asarray(dem.zdot, float),
        "z_rl": np.asarray(rl.z, float),
        "zdot_rl": np.asarray(rl.zdot, float),
        "z_layer": np.asarray(z_layer, float),
        "heldout_states": np.asarray(heldout_states, float),
        "train_states": np.asarray(train_states, float),
    }
    for k, (w, b) in enumerate(zip(model.weights, model.biases)):
        arrays[f"weight_{k}"] = w
        arrays[f"bias_{k}"] = b
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, p)


@dataclass
class Checkpoint:
    """A loaded CBF checkpoint."""

    model: NumpyBarrier
    lookahead_m: float
    alpha: tuple[str, float]
    min_separation_m: float | None
    max_separation_m: float | None
    mission: str
    config: dict
    dem: PairData
    rl: PairData
    z_layer: np.ndarray
    report: dict
    refits: list[dict]
    heldout_states: np.ndarray
    train_states: np.ndarray

    def model_numpy(self) -> NumpyBarrier:
        """The inference-only network for the filter."""
        return self.model


def load_checkpoint(path: str) -> Checkpoint:
    """Read a CBF checkpoint (``np.load`` with ``allow_pickle=False``: no code is unpickled)."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no CBF checkpoint here; make one with 'flightlab cbf fit'")
    try:
        with np.load(p, allow_pickle=False) as d:
            if "format_version" not in d.files and any(f.endswith("data.pkl") for f in d.files):
                raise DataError(
                    f"{p}: checkpoint format 1 (a torch file), expected {CHECKPOINT_VERSION}; "
                    "fit it again with 'flightlab cbf fit'"
                )
            version = int(d["format_version"])
            if version != CHECKPOINT_VERSION:
                raise DataError(f"{p}: checkpoint format {version}, expected {CHECKPOINT_VERSION}")
            meta = json.loads(str(d["meta"]))
            layers = len(meta["hidden"]) + 1
            model = NumpyBarrier(
                [d[f"weight_{k}"] for k in range(layers)],
                [d[f"bias_{k}"] for k in range(layers)],
                float(meta["scale"]),
                bool(meta["symmetric"]),
            )

            def pairs(z: str, zd: str) -> PairData:
                zz = d[z].astype(float)
                return PairData(zz, d[zd].astype(float), np.zeros(len(zz), int))

            return Checkpoint(
                model,
                float(meta["lookahead_m"]),
                (str(meta["alpha_kind"]), float(meta["alpha_gain"])),
                meta["min_separation_m"],
                meta["max_separation_m"],
                str(meta["mission"]),
                dict(meta["config"]),
                pairs("z_dem", "zdot_dem"),
                pairs("z_rl", "zdot_rl"),
                d["z_layer"].astype(float),
                dict(meta["report"]),
                list(meta["refits"]),
                d["heldout_states"].astype(float),
                d["train_states"].astype(float),
            )
    except DataError:
        raise
    except UNREADABLE_CHECKPOINT as err:
        first = (str(err).strip().splitlines() or [""])[0]
        raise DataError(
            f"{p}: not a flightlab CBF checkpoint ({type(err).__name__}: {first})"
        ) from None
