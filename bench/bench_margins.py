"""Benchmark: the safe zone's distances (``safety/constraints.py``) against ``np.linalg.norm``,
the baseline measured in the same run, at the shapes the chain asks for on the obstacles
mission: one tick of 20 environments, the shield's 10-step rollout of them, and its resampling
(64 candidates for 3 environments). The two give the same numbers bit for bit (checked here and
in tests/test_constraints.py); this measures what writing the arithmetic out saves.

Run: ``python bench/bench_margins.py`` (one thread; alternated rounds, medians reported).
"""

from __future__ import annotations

import platform
import timeit
from pathlib import Path

import numpy as np

from flightlab.mission import load_mission
from safety.constraints import SafeZone, obstacle_distances, pair_indices, separations

ROOT = Path(__file__).resolve().parent.parent
ROUNDS = 7
SHAPES = {
    "a tick, 20 environments": (20, 2, 3),
    "the shield's rollout, 10 steps": (10, 20, 2, 3),
    "the shield's resampling, 3 x 64": (10, 3, 64, 2, 3),
}


def alternated_us(fns, number: int) -> list[float]:
    """Per function, the median over ``ROUNDS`` alternated rounds of its mean time per call, µs."""
    times = [[timeit.timeit(fn, number=number) for fn in fns] for _ in range(ROUNDS)]
    return [float(np.median([t[k] for t in times]) / number * 1e6) for k in range(len(fns))]


def shape_line(zone: SafeZone, label: str, shape: tuple[int, ...], s: np.ndarray) -> str:
    """The line for one shape: each distance against np.linalg.norm's, and all the margins."""
    pos = s[..., :2]
    i, j = pair_indices(shape[-2])

    def norm_obstacles() -> np.ndarray:
        return np.linalg.norm(pos[..., :, None, :] - zone.centres, axis=-1)

    def norm_pairs() -> np.ndarray:
        return np.linalg.norm(pos[..., i, :] - pos[..., j, :], axis=-1)

    assert np.array_equal(obstacle_distances(s, zone.centres), norm_obstacles())
    assert np.array_equal(separations(s), norm_pairs())
    number = max(20, int(2e5 / np.prod(shape)))
    rows = []
    for name, ours, base in (
        ("obstacle distances", lambda: obstacle_distances(s, zone.centres), norm_obstacles),
        ("pair distances", lambda: separations(s), norm_pairs),
    ):
        t_base, t_ours = alternated_us([base, ours], number)
        rows.append(f"{name} {t_ours:.1f} µs against {t_base:.1f} µs ({t_ours / t_base:.2f}x)")
    (flat,) = alternated_us([lambda: zone.flat_margins(s)], number)
    return f"[margins] {label} {shape}: " + "; ".join(rows) + f"; all margins {flat:.1f} µs"


def main() -> None:
    print(
        f"machine: {platform.machine()}, python {platform.python_version()}, numpy {np.__version__}"
    )
    zone = SafeZone(load_mission(ROOT / "missions/obstacles.yaml").zone)
    rng = np.random.default_rng(0)
    for label, shape in SHAPES.items():
        print(shape_line(zone, label, shape, rng.normal(0.0, 1.5, shape)))


if __name__ == "__main__":
    main()
