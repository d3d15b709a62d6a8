"""Mocap over zenoh: pose-to-observation latency across processes, and the cost of a tick's
observation with mocap against without, at 100 Hz and 8 bodies.

* latency: a publisher process streams 8 bodies at 100 Hz over loopback TCP; this process's
  :class:`MocapSource` records, for every pose, its arrival (Unix time) minus its measurement
  time (stamped by the publisher just before ``put``): p50 and p99.
* tick cost: ``observe()`` of the real-time simulated plant (baseline) against the mocap
  rehearsal (:class:`MocapSimPlant`: the same sim, its truth published at 100 Hz and read back
  from zenoh, health checks included), 8 agents, one call every 10 ms; ratios against the
  baseline measured in the same run.

    PYTHONPATH=. .venv/bin/python bench/bench_mocap.py
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.mocap import MocapSource  # noqa: E402
from drivers.mocap_sim import MocapSimPlant  # noqa: E402
from drivers.sim import SimPlant  # noqa: E402
from flightlab.mission import mission_from_data  # noqa: E402
from flightlab.settings.mocap import Mocap  # noqa: E402
from tests.conftest import ring_data  # noqa: E402

BODIES = [f"cf{k}" for k in range(8)]
PUBLISHER = """
import sys, time, numpy as np
from drivers.mocap_publish import PosePublisher
from flightlab.settings.mocap import Mocap
pub = PosePublisher(Mocap(), {bodies!r}, connect=[{ep!r}])
pub.open()
while not pub.matched():
    time.sleep(0.01)
poses = np.zeros(({n}, 4))
t_next = time.monotonic()
for k in range({frames}):
    poses[:, 0] = 0.001 * k
    pub.publish(poses, time.time())
    t_next += 0.01
    time.sleep(max(0.0, t_next - time.monotonic()))
pub.close()
"""


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def latency(frames: int = 500) -> np.ndarray:
    ep = free_endpoint()
    src = MocapSource(Mocap(), BODIES, listen=[ep], connect=[])
    src.open()
    src.keep_latency()
    code = PUBLISHER.format(bodies=BODIES, ep=ep, n=len(BODIES), frames=frames)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    try:
        subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=120)
        time.sleep(0.1)
    finally:
        src.stop()
    return np.array(src.latency_s)


def tick_cost(plant: object, ticks: int = 300) -> np.ndarray:
    plant.connect()  # type: ignore[attr-defined]
    plant.arm()  # type: ignore[attr-defined]
    plant.takeoff()  # type: ignore[attr-defined]
    mission_starts = plant._starts  # type: ignore[attr-defined]
    plant.begin_episode(mission_starts)  # type: ignore[attr-defined]
    out = []
    t_next = time.monotonic()
    try:
        for _ in range(ticks):
            t0 = time.perf_counter()
            plant.observe()  # type: ignore[attr-defined]
            out.append(time.perf_counter() - t0)
            plant.command(np.zeros((8, 2)))  # type: ignore[attr-defined]
            t_next += 0.01
            time.sleep(max(0.0, t_next - time.monotonic()))
        plant.land()  # type: ignore[attr-defined]
        plant.disarm()  # type: ignore[attr-defined]
    finally:
        plant.close()  # type: ignore[attr-defined]
    return np.array(out)


def main() -> None:
    lat = latency()
    print(
        f"pose to observation across processes, 8 bodies at 100 Hz ({len(lat)} poses): "
        f"p50 {np.percentile(lat, 50) * 1e3:.3f} ms, p99 {np.percentile(lat, 99) * 1e3:.3f} ms"
    )
    data = ring_data(8, rate_hz=100.0, sim={"mode": "realtime"})
    mission = mission_from_data(data)
    base = SimPlant.from_mission(mission)
    base._starts = mission.starts  # type: ignore[attr-defined]
    b = tick_cost(base)
    mocap = MocapSimPlant.from_mission(mission, endpoint=free_endpoint())
    mocap._starts = mission.starts  # type: ignore[attr-defined]
    m = tick_cost(mocap)
    for name, q in (("p50", 50), ("p99", 99)):
        bq, mq = np.percentile(b, q), np.percentile(m, q)
        print(
            f"observe() {name}: without mocap {bq * 1e6:.1f} us, with mocap {mq * 1e6:.1f} us "
            f"(x{mq / bq:.2f})"
        )


if __name__ == "__main__":
    main()
