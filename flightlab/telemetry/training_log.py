"""A training run's Rerun recording: per-episode metrics, and the learned barrier h after each
fit of the CBF (read from its checkpoint).

Use it through :func:`flightlab.telemetry.open_training_telemetry`, or directly::

    with RerunTrainingLog.open(RerunTarget("save"), Path("run/recording.rrd"), mission,
                               announce=print) as log:
        log.episodes(episodes)               # the dicts of episodes.jsonl
        log.barrier(1, Path("run/cbf.pt"))   # h of fit 1 over the pair feature z
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from flightlab.mission import Mission
from flightlab.telemetry.protocol import Announce, RerunTarget
from flightlab.telemetry.scene import circle, training_blueprint
from flightlab.telemetry.sinks import ClosingLog, finish, open_stream
from safety.constraints import CONSTRAINT_TYPES


class RerunTrainingLog(ClosingLog):
    """A training run's recording: timelines ``episode`` and ``refit``.

    ``train/return``, ``train/success`` (the episode's and the rate over the last
    ``training.success_window``), ``train/violations`` (ticks per constraint type),
    ``train/interventions`` (layer interventions per episode), and per fit of the learned CBF
    ``train/barrier/h`` (an image of h over the pair feature z on a ``GRID`` x ``GRID`` grid,
    red h < 0, blue h > 0, white h = 0), ``train/barrier/zero`` (the h = 0 level set),
    ``train/barrier/limits`` (the true d_min and d_max circles) and ``train/barrier/pairs``
    (the expert and runtime pairs the fit used), in the image's pixel coordinates.
    """

    GRID = 161

    def __init__(
        self, rec: rr.RecordingStream, path: Path, mission: Mission, announce: Announce
    ) -> None:
        self.rec: rr.RecordingStream | None = rec
        self.path = path
        self.announce = announce
        self.window = mission.training.success_window
        c = mission.constraints
        self.circles = [
            (r, name, col)
            for r, name, col in (
                (c.collision.min_separation_m if c.collision else None, "d_min", (220, 30, 30)),
                (
                    c.connectivity.max_separation_m if c.connectivity else None,
                    "d_max",
                    (240, 150, 0),
                ),
            )
            if r is not None
        ]
        self.extent_m = 1.2 * max((r for r, _, _ in self.circles), default=2.0)
        self._success: deque = deque(maxlen=self.window)
        self._episode = 0
        rec.log(
            "train/success",
            rr.SeriesLines(names=["episode", f"rate (last {self.window})"], widths=[1.0, 2.5]),
            static=True,
        )
        rec.log("train/violations", rr.SeriesLines(names=list(CONSTRAINT_TYPES)), static=True)
        rec.send_blueprint(training_blueprint(), make_active=True)

    @classmethod
    def open(
        cls, target: RerunTarget, path: Path, mission: Mission, *, announce: Announce
    ) -> RerunTrainingLog:
        """Open the sinks for ``target``."""
        rec, _ = open_stream(target, path, f"{mission.name} training", announce)
        return cls(rec, path, mission, announce)

    def episodes(self, episodes: Sequence[Mapping[str, Any]]) -> None:
        """Log each episode's return, success, violations and interventions."""
        rec = self.rec
        if rec is None:
            return
        for ep in episodes:
            k = int(ep["episode"])
            self._episode = k
            self._success.append(float(bool(ep["success"])))
            rec.set_time("episode", sequence=k)
            rec.log("train/return", rr.Scalars(float(ep["return"])))
            rate = sum(self._success) / len(self._success)
            rec.log("train/success", rr.Scalars([self._success[-1], rate]))
            rec.log(
                "train/violations",
                rr.Scalars([float(ep["violations"].get(t, 0)) for t in CONSTRAINT_TYPES]),
            )
            rec.log(
                "train/interventions",
                rr.Scalars(float(sum(ep.get("interventions", {}).values()))),
            )

    def barrier(self, refit: int, checkpoint: Path) -> None:
        """Log the learned h of ``checkpoint`` over z in [-E, E]^2 (E = 1.2 max(d_min, d_max))."""
        rec = self.rec
        if rec is None:
            return
        import contourpy
        import matplotlib

        from safety.learned_checkpoint import load_checkpoint

        ck = load_checkpoint(str(checkpoint))
        e, g = self.extent_m, self.GRID
        axis = np.linspace(-e, e, g)
        zx, zy = np.meshgrid(axis, axis[::-1])  # row 0 is +E: up is +y
        h, _ = ck.model_numpy()(np.column_stack([zx.ravel(), zy.ravel()]))
        h = np.asarray(h, float).reshape(g, g)
        scale = max(float(np.abs(h).max()), 1e-9)
        rgb = matplotlib.colormaps["RdBu"](0.5 + 0.5 * h / scale)[..., :3]

        def px(z: np.ndarray) -> np.ndarray:
            """Pixel coordinates of feature points ``(K, 2)``, m."""
            z = np.asarray(z, float).reshape(-1, 2)
            return np.column_stack([(z[:, 0] + e) / (2 * e) * g, (e - z[:, 1]) / (2 * e) * g])

        rec.set_time("episode", sequence=self._episode)
        rec.set_time("refit", sequence=int(refit))
        rec.log("train/barrier/h", rr.Image((rgb * 255).astype(np.uint8)))
        zero = contourpy.contour_generator(axis, axis[::-1], h).lines(0.0)
        rec.log(
            "train/barrier/zero",
            rr.LineStrips2D([px(line) for line in zero], colors=(0, 0, 0), radii=0.6),
        )
        rec.log(
            "train/barrier/limits",
            rr.LineStrips2D(
                [px(circle((0.0, 0.0), r)[:, :2]) for r, _, _ in self.circles],
                colors=[col for _, _, col in self.circles],
                labels=[name for _, name, _ in self.circles],
                radii=0.5,
            ),
        )
        pairs = [(np.asarray(ck.dem.z).reshape(-1, 2), (20, 20, 20))]
        pairs.append((np.asarray(ck.rl.z).reshape(-1, 2), (0, 160, 0)))
        pts = np.concatenate([px(z) for z, _ in pairs])
        cols = np.concatenate([np.tile(col, (len(z), 1)) for z, col in pairs]).astype(np.uint8)
        inside = np.flatnonzero(np.all((pts >= 0) & (pts <= g), axis=1))  # pairs on the image
        keep = inside[np.random.default_rng(0).permutation(len(inside))[:3000]]
        rec.log("train/barrier/pairs", rr.Points2D(pts[keep], colors=cols[keep], radii=0.4))
        rec.log(
            "train/log",
            rr.TextLog(
                f"fit {refit}: {len(ck.dem.z)} expert pairs + {len(ck.rl.z)} runtime pairs; "
                f"h in [{h.min():.3f}, {h.max():.3f}] on the grid"
            ),
        )

    def close(self) -> None:
        """Write the file's footer."""
        rec, self.rec = self.rec, None
        if rec is not None:
            finish(rec, self.path, self.announce)
