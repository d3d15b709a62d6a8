"""Expert demonstrations P_dem: state-action pairs of safe and desirable behaviour.

The expert is the go-to-goal nominal controller of :class:`~flightlab.policies.Expert` through
the analytic CBF-QP filter and the shield. :func:`record_demos` flies it (from the mission's starts,
perturbed per episode so the pairs cover more of the state space) and keeps every executed
(state, action) pair whose state lies strictly inside the safe zone Z; :func:`demos_from_runs` does
the same for any recorded flights (sim or hardware).

File format (``.npz``, read with :func:`load_demos`)::

    states       float64 (M, N, 3)   joint state x_i: x_m, y_m, theta_rad per agent
    actions      float64 (M, N, 2)   the action executed there: v_m_s, omega_rad_s per agent
    episode      int64   (M,)        episode index within its source
    step         int64   (M,)        step within the episode
    source       int64   (M,)        index into ``sources``
    sources      str     (S,)        where each pair came from (``expert:<mission>`` or a run dir)
    mission      str     ()          the resolved mission, JSON
    format_version int   ()          1

Example::

    demos = load_demos("runs/20261213-100000-collision/demos.npz")
    demos.states.shape        # (M, 2, 3)
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers import create_plant
from flightlab.clock import ManualClock
from flightlab.errors import DataError
from flightlab.mission import Mission, mission_from_data
from flightlab.policies import Expert
from flightlab.records import load_records
from flightlab.runner import run_flight
from flightlab.starts import sample_start, start_barriers
from safety.chain import select_chain
from safety.constraints import SafeZone

FORMAT_VERSION = 1


@dataclass(frozen=True)
class Demos:
    """A set of demonstration pairs (see the module doc for the fields)."""

    states: np.ndarray
    actions: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    source: np.ndarray
    sources: tuple[str, ...]
    mission: Mission

    def __len__(self) -> int:
        return len(self.states)

    def merged(self, other: Demos) -> Demos:
        """Both sets in one (sources renumbered)."""
        return Demos(
            np.concatenate([self.states, other.states]),
            np.concatenate([self.actions, other.actions]),
            np.concatenate([self.episode, other.episode]),
            np.concatenate([self.step, other.step]),
            np.concatenate([self.source, other.source + len(self.sources)]),
            self.sources + other.sources,
            self.mission,
        )


def save_demos(demos: Demos, path: str | Path) -> Path:
    """Write ``demos`` to ``path`` atomically (``.npz``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez_compressed(
        tmp,
        states=demos.states,
        actions=demos.actions,
        episode=demos.episode,
        step=demos.step,
        source=demos.source,
        sources=np.array(demos.sources, dtype=str),
        mission=np.array(json.dumps(demos.mission.to_data())),
        format_version=np.array(FORMAT_VERSION),
    )
    os.replace(tmp, path)
    return path


def load_demos(path: str | Path) -> Demos:
    """Read a demonstrations file, checking its fields and shapes."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no demonstrations file here; make one with 'flightlab demos'")
    try:
        with np.load(path, allow_pickle=False) as z:
            version = int(z["format_version"])
            if version != FORMAT_VERSION:
                raise DataError(f"{path}: format version {version}, expected {FORMAT_VERSION}")
            mission = mission_from_data(json.loads(str(z["mission"])), f"{path}:mission")
            demos = Demos(
                z["states"].astype(float),
                z["actions"].astype(float),
                z["episode"].astype(int),
                z["step"].astype(int),
                z["source"].astype(int),
                tuple(str(s) for s in z["sources"]),
                mission,
            )
    except (KeyError, ValueError, OSError, zipfile.BadZipFile, EOFError) as err:
        raise DataError(f"{path}: not a flightlab demonstrations file ({err})") from None
    n = mission.n_agents
    m = len(demos.states)
    if demos.states.shape != (m, n, 3) or demos.actions.shape != (m, n, 2):
        raise DataError(f"{path}: states/actions shapes do not match {n} agents")
    return demos


def demos_from_runs(run_dirs: list[Path], mission: Mission | None = None) -> Demos:
    """Turn recorded flights into demonstrations: executed pairs at states strictly inside Z."""
    parts = []
    for run_dir in run_dirs:
        rec = load_records(run_dir)
        m = mission or mission_from_data(rec.meta["mission"], f"{run_dir}/records.sqlite")
        if m.n_agents != rec.state.shape[1]:
            raise DataError(f"{run_dir}: {rec.state.shape[1]} agents, the mission has {m.n_agents}")
        zone = SafeZone(m.zone)
        acted = np.isfinite(rec.executed).all(axis=(1, 2))
        inside = np.all(zone.flat_margins(rec.state) > 0.0, axis=-1)
        keep = acted & inside
        parts.append(
            Demos(
                rec.state[keep],
                rec.executed[keep],
                rec.episode[keep],
                rec.step[keep],
                np.zeros(int(keep.sum()), int),
                (str(run_dir),),
                m,
            )
        )
    if not parts:
        raise DataError("no runs given")
    out = parts[0]
    for p in parts[1:]:
        out = out.merged(p)
    return out


def record_demos(
    mission: Mission,
    run_dir: Path,
    *,
    start_noise_m: float = 0.1,
    start_heading_rad: float = 0.3,
    speed_spread: float = 0.0,
    seed: int | None = None,
    clock: object | None = None,
) -> tuple[Demos, object]:
    """Fly the expert through the analytic CBF-QP filter and the shield in simulation
    (``speed_spread``: see :class:`flightlab.policies.Expert`).

    Returns the demonstrations (also left as ``run_dir/demos.npz``) and the flight result.
    """

    m = select_chain(mission, "cbf+shield")
    seed = m.seed if seed is None else seed
    clock = clock or ManualClock()
    plant = create_plant("sim", m, clock=clock)
    rng = np.random.default_rng(seed)
    barriers = start_barriers(m)
    starts = [
        sample_start(m, rng, start_noise_m, start_heading_rad, barriers)
        for _ in range(m.episodes.count)
    ]
    result = run_flight(
        m,
        plant,
        Expert(m, speed_spread, seed),
        run_dir,
        clock=clock,
        policy_name="expert",
        starts=lambda ep: starts[ep],
    )
    demos = demos_from_runs([Path(run_dir)], m)
    demos = Demos(
        demos.states,
        demos.actions,
        demos.episode,
        demos.step,
        demos.source,
        (f"expert:{m.name}",),
        m,
    )
    save_demos(demos, Path(run_dir) / "demos.npz")
    return demos, result
