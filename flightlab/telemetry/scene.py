"""How a recording looks: agent colours, the shapes drawn, the viewer layouts (blueprints) of a
flight and of a training run, and a flight's static scene (workspace, obstacles, goals, the
entities' styles and series names), logged once before the first tick.

Example::

    rec.send_blueprint(flight_blueprint(mission), make_active=True)
    rings = log_flight_scene(rec, mission, chain.names, barrier, "h of ...", info={}, world_every=1)
    ring = circle((0.0, 0.0), 0.5)          # (49, 3) points around the origin at z = 0
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from flightlab.mission import Mission
from safety.barriers import Barrier
from safety.constraints import pair_indices

#: Agent colours (matplotlib's tab10), by agent index: the same agent keeps its colour.
PALETTE = np.array(
    [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ],
    dtype=np.uint8,
)


def agent_colors(n: int) -> np.ndarray:
    """``(n, 3)`` uint8 RGB colours, one per agent index (stable across runs)."""
    return PALETTE[np.arange(n) % len(PALETTE)]


def circle(
    centre: Sequence[float], radius: float, z: float = 0.0, segments: int = 48
) -> np.ndarray:
    """A closed polyline ``(segments + 1, 3)`` around ``centre`` in the plane at height ``z``."""
    a = np.linspace(0.0, 2.0 * math.pi, segments + 1)
    return np.column_stack(
        [centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), np.full(len(a), z)]
    )


def link_colors(sep: np.ndarray, d_max: float) -> np.ndarray:
    """``(P, 3)`` uint8: green below 60 % of d_max, through yellow (85 %) to red at d_max;
    magenta beyond it (the link is broken)."""
    q = np.asarray(sep, float) / d_max
    stops = np.array([0.6, 0.85, 1.0])
    rgb = np.stack(
        [
            np.interp(q, stops, [40, 230, 220]),
            np.interp(q, stops, [170, 200, 30]),
            np.interp(q, stops, [40, 20, 30]),
        ],
        axis=-1,
    )
    rgb[q > 1.0] = (200, 0, 200)
    return rgb.astype(np.uint8)


def flight_blueprint(mission: Mission) -> rrb.Blueprint:
    """World on the left (seen from above, a little tilted), key series on the right, events
    below the world."""
    ws = mission.workspace
    cx, cy = (ws.x[0] + ws.x[1]) / 2, (ws.y[0] + ws.y[1]) / 2
    span = max(ws.x[1] - ws.x[0], ws.y[1] - ws.y[0])
    world = rrb.Spatial3DView(
        origin="world",
        name="World (drag to orbit, scroll to zoom)",
        eye_controls=rrb.EyeControls3D(
            position=(cx, cy - 0.3 * span, 1.15 * span),
            look_target=(cx, cy, 0.0),
            eye_up=(0, 0, 1),
        ),
    )
    series = [
        rrb.TimeSeriesView(origin="series/separation", name="Separation and limits (m)"),
        rrb.TimeSeriesView(origin="series/barrier", name="Barrier h"),
        rrb.Tabs(
            rrb.TimeSeriesView(origin="series/action/v", name="v proposed / executed (m/s)"),
            rrb.TimeSeriesView(origin="series/action/omega", name="ω proposed / executed (rad/s)"),
        ),
        rrb.StateTimelineView(origin="layers", name="Layer reasons"),
        rrb.TimeSeriesView(origin="series/timing", name="Tick compute, state age, budget (ms)"),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(world, rrb.TextLogView(origin="events", name="Events"), row_shares=[4, 1]),
            rrb.Vertical(*series, row_shares=[1, 1, 1, 0.6, 0.8]),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="flight_time", state="collapsed"),
    )


def training_blueprint() -> rrb.Blueprint:
    """Episode metrics on the left, the learned h per refit on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="train/return", name="Return per episode"),
                rrb.TimeSeriesView(origin="train/success", name="Success"),
                rrb.TimeSeriesView(origin="train/violations", name="Violation ticks per episode"),
                rrb.TimeSeriesView(origin="train/interventions", name="Interventions per episode"),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(
                    origin="train/barrier", name="Learned h over z = p̃_j − p̃_i (blue safe)"
                ),
                rrb.TextLogView(origin="train/log", name="Refits"),
                row_shares=[4, 1],
            ),
            column_shares=[1, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="episode", state="collapsed"),
    )


def log_flight_scene(
    rec: rr.RecordingStream,
    m: Mission,
    layer_names: Sequence[str],
    barrier: Barrier,
    barrier_note: str,
    info: Mapping[str, Any],
    world_every: int,
) -> list[str]:
    """Log a flight's static entities (see :mod:`flightlab.telemetry.flight_log` for the list);
    returns the ring entities (``world/collision``, ``world/connectivity``) the mission has."""
    n = m.n_agents
    names = [a.name for a in m.agents]
    c = m.constraints
    d_min = c.collision.min_separation_m if c.collision else None
    d_max = c.connectivity.max_separation_m if c.connectivity else None
    pi, pj = pair_indices(n)
    colors = agent_colors(n)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    ws = m.workspace
    box = [[ws.x[0], ws.y[0], 0], [ws.x[1], ws.y[0], 0], [ws.x[1], ws.y[1], 0]]
    box += [[ws.x[0], ws.y[1], 0], [ws.x[0], ws.y[0], 0]]
    strips, strip_colors = [np.array(box, float)], [(200, 200, 200)]
    if c.boundary and c.boundary.margin_m > 0.0:
        g = c.boundary.margin_m
        inner = [[ws.x[0] + g, ws.y[0] + g, 0], [ws.x[1] - g, ws.y[0] + g, 0]]
        inner += [[ws.x[1] - g, ws.y[1] - g, 0], [ws.x[0] + g, ws.y[1] - g, 0]]
        strips.append(np.array(inner + inner[:1], float))
        strip_colors.append((140, 140, 140))
    rec.log(
        "world/boundary",
        rr.LineStrips3D(strips, colors=strip_colors, radii=0.008),
        static=True,
    )
    if m.obstacles:
        clearance = c.obstacle.clearance_m if c.obstacle else 0.0
        rec.log(
            "world/obstacles",
            rr.Cylinders3D(
                centers=[(o.centre[0], o.centre[1], 0.1) for o in m.obstacles],
                radii=[o.radius_m for o in m.obstacles],
                lengths=[0.2] * len(m.obstacles),
                colors=[(120, 120, 120, 200)] * len(m.obstacles),
                labels=[f"obstacle {k}" for k in range(len(m.obstacles))],
                fill_mode="solid",
            ),
            static=True,
        )
        rec.log(
            "world/obstacles/clearance",
            rr.LineStrips3D(
                [circle(o.centre, o.radius_m + clearance) for o in m.obstacles],
                colors=(170, 60, 60),
                radii=0.005,
            ),
            static=True,
        )
    goals = m.goals
    rec.log(
        "world/goals",
        rr.Points3D(
            np.column_stack([goals, np.zeros(n)]),
            colors=colors,
            radii=0.025,
            labels=[f"{a} goal" for a in names],
        ),
        static=True,
    )
    rec.log(
        "world/goals/proximity",
        rr.LineStrips3D([circle(g, m.reward.delta_m) for g in goals], colors=colors, radii=0.004),
        static=True,
    )
    rec.log(
        "world/agents",
        rr.Points3D.from_fields(colors=colors, labels=names, radii=0.04, show_labels=True),
        static=True,
    )
    rec.log("world/headings", rr.Arrows3D.from_fields(colors=colors, radii=0.012), static=True)
    rec.log("world/trails", rr.LineStrips3D.from_fields(colors=colors, radii=0.006), static=True)
    # Rings are flat wireframe cylinders, one instance per agent: per frame only the
    # centres change, and all agents' rings go in one send.
    rings = [("world/collision", d / 2, 0.008, 255) for d in [d_min] if d is not None]
    rings += [("world/connectivity", d, 0.004, 120) for d in [d_max] if d is not None]
    for entity, r, width, alpha in rings:
        rec.log(
            entity,
            rr.Cylinders3D.from_fields(
                radii=[r] * n,
                lengths=[0.002] * n,
                colors=np.column_stack([colors, np.full(n, alpha)]),
                fill_mode="majorwireframe",
                line_radii=width,
            ),
            static=True,
        )
    if d_max is not None and n > 1:
        rec.log("world/links", rr.LineStrips3D.from_fields(radii=0.01), static=True)
    if n > 1:
        labels = [f"{names[i]}-{names[j]}" for i, j in zip(pi, pj)]
        sep_colors = [tuple((colors[i].astype(int) + colors[j]) // 2) for i, j in zip(pi, pj)]
        widths = [2.0] * len(labels)
        if d_min is not None:
            labels.append("d_min")
            sep_colors.append((220, 30, 30))
            widths.append(1.0)
        if d_max is not None:
            labels.append("d_max")
            sep_colors.append((240, 150, 0))
            widths.append(1.0)
        rec.log(
            "series/separation",
            rr.SeriesLines(names=labels, colors=sep_colors, widths=widths),
            static=True,
        )
    if barrier.n_rows:
        rec.log("series/barrier", rr.SeriesLines(names=list(barrier.labels)), static=True)
    for q in ("v", "omega"):
        names, cols, widths = [], [], []
        for k, a in enumerate(names):
            names += [f"{a} proposed", f"{a} executed"]
            cols += [tuple(colors[k] // 2 + 110), tuple(colors[k])]
            widths += [1.0, 2.5]
        rec.log(
            f"series/action/{q}",
            rr.SeriesLines(names=names, colors=cols, widths=widths),
            static=True,
        )
    rec.log(
        "series/timing",
        rr.SeriesLines(
            names=["tick compute", "state age (oldest)", "budget"],
            colors=[(31, 119, 180), (255, 127, 14), (220, 30, 30)],
        ),
        static=True,
    )
    lines = [f"# {m.name}", "", m.description, ""]
    lines += [f"* **{k}**: {v}" for k, v in info.items()]
    lines += [
        f"* **agents**: {', '.join(names)}",
        f"* **chain**: {', '.join(layer_names) or '(none)'}",
        f"* **rate**: {m.rate_hz:g} Hz; world shown every {world_every} tick(s)",
        f"* **series/barrier**: {barrier_note}",
    ]
    rec.log("run", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)
    return [entity for entity, _, _, _ in rings]
