"""Benchmark: what Rerun telemetry costs the control loop at 100 Hz, with 2 and 8 agents.

Run: ``python bench/bench_telemetry.py [--repeats 3]``. Every figure is measured in this run: the
baseline is the same flight with ``--rerun off`` (``NullTelemetry``), flown alternately with the
telemetry variants. Flights are lockstep (as fast as the machine goes), so the wall time per tick
is the loop's cost; the telemetry's own share is timed around each ``tick()`` call.

Variants: ``save`` as shipped (per-tick data sent every ``telemetry.rerun_batch_s`` = 0.2 s with
one ``send_columns`` per entity, world at ``rerun_world_hz`` = 30 Hz) and ``save, unbatched`` (the
same logger sending every tick and drawing the world every tick), which is close to logging each
tick with ``rec.log``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench_chain import ring8  # noqa: E402

from drivers.sim import SimPlant  # noqa: E402
from flightlab.clock import MonotonicClock  # noqa: E402
from flightlab.mission import Episodes, load_mission  # noqa: E402
from flightlab.policies import make_policy  # noqa: E402
from flightlab.runner import run_flight  # noqa: E402
from flightlab.telemetry import RerunTarget, barrier_for, open_flight_telemetry  # noqa: E402
from safety.chain import build_chain, select_chain  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
BUDGET_S = 0.010  # 100 Hz


class Timed:
    """Wraps a telemetry object and times every ``tick`` call: wall time, and CPU time of this
    thread (which leaves out the time the OS gave to other processes on this shared machine)."""

    def __init__(self, inner):
        self.inner = inner
        self.tick_s: list[float] = []
        self.tick_cpu_s: list[float] = []

    def tick(self, frame):
        c0, t0 = time.thread_time(), time.perf_counter()
        self.inner.tick(frame)
        self.tick_s.append(time.perf_counter() - t0)
        self.tick_cpu_s.append(time.thread_time() - c0)

    def event(self, event):
        self.inner.event(event)


def at_100hz(mission, steps):
    m = select_chain(mission, "cbf+shield")
    return m.replace(rate_hz=100.0, episodes=Episodes(1, steps))


def fly(mission, variant, out_dir):
    """One flight; returns wall s per tick, the telemetry's tick() times, close time, file size."""
    m = mission
    if variant == "save, unbatched":
        t = dataclasses.replace(m.telemetry, rerun_batch_s=0.005, rerun_world_hz=1000.0)
        m = m.replace(telemetry=t)
    chain = build_chain(m)
    clock = MonotonicClock()
    plant = SimPlant.from_mission(m, clock=clock)
    policy = make_policy(m, "expert")
    target = RerunTarget("off" if variant == "off" else "save")
    path = out_dir / "recording.rrd"
    tel = open_flight_telemetry(
        target, path, m, chain.names, barrier_for(m, chain), announce=lambda line: None
    )
    timed = Timed(tel)
    t0 = time.perf_counter()
    result = run_flight(m, plant, policy, out_dir, clock=clock, chain=chain, telemetry=timed)
    wall = time.perf_counter() - t0
    t1 = time.perf_counter()
    tel.close()
    close_s = time.perf_counter() - t1
    ticks = result.summary["ticks"]
    size = path.stat().st_size if path.exists() else 0
    return {
        "wall_per_tick_s": wall / ticks,
        "tick_s": np.array(timed.tick_s),
        "tick_cpu_s": np.array(timed.tick_cpu_s),
        "close_s": close_s,
        "bytes": size,
        "ticks": ticks,
        "compute_p99_s": result.summary["tick_compute_s"]["p99"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="flights per variant (median)")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, no accelerator, Python "
        f"{platform.python_version()}; loop at 100 Hz, lockstep sim, expert through cbf+shield"
    )
    cases = [
        (
            "2 agents (connectivity)",
            at_100hz(load_mission(ROOT / "missions/connectivity.yaml"), 1500),
        ),
        ("8 agents (ring8)", at_100hz(ring8(), 1500)),
    ]
    variants = ["off", "save", "save, unbatched"]
    rows = []
    for label, mission in cases:
        runs = {v: [] for v in variants}
        with tempfile.TemporaryDirectory() as tmp:
            for r in range(args.repeats):
                for v in variants:  # interleaved, so drifting load hits every variant alike
                    out = Path(tmp) / f"{v.replace(', ', '-')}-{r}"
                    runs[v].append(fly(mission, v, out))
        base = float(np.median([x["wall_per_tick_s"] for x in runs["off"]]))
        for v in variants:
            wall = float(np.median([x["wall_per_tick_s"] for x in runs[v]]))
            ticks = runs[v][0]["ticks"]
            all_ticks = np.concatenate([x["tick_s"] for x in runs[v]])
            cpu = np.concatenate([x["tick_cpu_s"] for x in runs[v]])
            flight_s = ticks / 100.0
            rows.append(
                (
                    label,
                    v,
                    wall,
                    wall / base,
                    wall - base,
                    float(np.median(all_ticks)),
                    float(np.percentile(all_ticks, 99)),
                    float(all_ticks.max()),
                    float(np.median(cpu)),
                    float(np.percentile(cpu, 99)),
                    float(np.median([x["compute_p99_s"] for x in runs[v]])),
                    float(np.median([x["close_s"] for x in runs[v]])),
                    float(np.median([x["bytes"] for x in runs[v]])) / flight_s,
                    ticks,
                )
            )
    print(
        "\n| agents | telemetry | loop wall per tick | vs off | added per tick | tick() wall p50 "
        "/ p99 / max | tick() CPU p50 / p99 | CPU p99 / 10 ms budget | tick compute p99 | "
        "close (compaction) | file per flight-s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for label, v, wall, ratio, added, p50, p99, mx, c50, c99, cp99, close_s, bps, _ in rows:
        tel = "–" if v == "off" else f"{p50 * 1e6:.0f} / {p99 * 1e6:.0f} / {mx * 1e6:.0f} µs"
        cpu = "–" if v == "off" else f"{c50 * 1e6:.0f} / {c99 * 1e6:.0f} µs"
        share = "–" if v == "off" else f"{c99 / BUDGET_S:.1%}"
        size = "–" if v == "off" else f"{bps / 1024:.0f} KiB"
        close = "–" if v == "off" else f"{close_s:.2f} s"
        print(
            f"| {label} | {v} | {wall * 1e6:.0f} µs | {ratio:.2f}× | {added * 1e6:+.0f} µs | "
            f"{tel} | {cpu} | {share} | {cp99 * 1e3:.2f} ms | {close} | {size} |"
        )
    print(
        f"\n({rows[0][-1]} and {rows[-1][-1]} ticks per flight; medians of {args.repeats} flights)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
