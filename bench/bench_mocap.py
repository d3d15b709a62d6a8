"""Mocap over zenoh: pose-to-observation latency across processes, and the control loop's tick
cost with mocap against without, at 100 Hz and 8 bodies.

* latency: a publisher process streams 8 bodies at 100 Hz over loopback TCP; this process's
  :class:`MocapSource` records, for every pose, its arrival (Unix time, in the subscriber's
  callback, where the observation's state is written) minus its measurement time (stamped by the
  publisher just before ``put``): p50 and p99.
* tick cost: the whole control loop (``run_flight``: observe, policy, chain, watchdog, command,
  records) flying an 8-agent ring mission at 100 Hz in real time, on the real-time simulated
  plant (the baseline) and on the mocap rehearsal (:class:`MocapSimPlant`: the same sim, its
  truth published at 100 Hz in this process and every observation read back from zenoh, health
  checks included). Reported: the loop's tick compute (observe to watchdog, the summary's
  ``tick_compute_s``) and the whole tick's work (compute + command + records, the wall time
  less the sleeps), p50 and p99, as ratios against the baseline measured in the same run.

    PYTHONPATH=. .venv/bin/python bench/bench_mocap.py
"""

from __future__ import annotations

import datetime
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.mocap import MocapSource  # noqa: E402
from drivers.mocap_sim import MocapSimPlant  # noqa: E402
from drivers.sim import SimPlant  # noqa: E402
from flightlab.clock import MonotonicClock  # noqa: E402
from flightlab.mission import Mission, mission_from_data  # noqa: E402
from flightlab.policies import GoToGoal  # noqa: E402
from flightlab.records import load_records  # noqa: E402
from flightlab.runner import run_flight  # noqa: E402
from flightlab.settings.mocap import Mocap  # noqa: E402
from safety.chain import select_chain  # noqa: E402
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


class TimedClock(MonotonicClock):
    """The monotonic clock, keeping the time each tick spent awake (between the loop's sleeps)."""

    def __init__(self) -> None:
        self.awake_s: list[float] = []
        self._woke = time.perf_counter()

    def sleep_until(self, t_s: float) -> None:
        self.awake_s.append(time.perf_counter() - self._woke)
        super().sleep_until(t_s)
        self._woke = time.perf_counter()


def loop_cost(mission: Mission, mocap: bool, tmp: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """Fly ``mission`` through the whole loop in real time; per tick: the compute (observe to
    watchdog) from the records, the awake time (compute + command + records) from the clock."""
    clock = TimedClock()
    if mocap:
        plant = MocapSimPlant.from_mission(mission, clock, endpoint=free_endpoint())
    else:
        plant = SimPlant.from_mission(mission, clock=clock)
    run = tmp / ("mocap" if mocap else "sim")
    result = run_flight(mission, plant, GoToGoal(mission), run, clock=clock, pacing="realtime")
    rec = load_records(run)
    compute = rec.compute_s[rec.terminal == 0]
    return compute, np.array(clock.awake_s[5:]), result.summary


def main() -> None:
    print(
        f"{datetime.date.today()}, {platform.node()}: {os.cpu_count()} cores "
        f"({platform.processor() or platform.machine()}), load average "
        f"{', '.join(f'{x:.2f}' for x in os.getloadavg())}, python {platform.python_version()}"
    )
    lat = latency()
    print(
        f"pose to observation across processes, 8 bodies at 100 Hz ({len(lat)} poses): "
        f"p50 {np.percentile(lat, 50) * 1e3:.3f} ms, p99 {np.percentile(lat, 99) * 1e3:.3f} ms"
    )
    data = ring_data(8, rate_hz=100.0, sim={"mode": "realtime"})
    data["episodes"] = {"count": 2, "max_steps": 300}
    mission = select_chain(mission_from_data(data), "none")  # the loop itself, not the chain
    with tempfile.TemporaryDirectory() as tmp:
        base_c, base_a, base_s = loop_cost(mission, False, Path(tmp))
        moc_c, moc_a, moc_s = loop_cost(mission, True, Path(tmp))
    for what, b, m in (("tick compute", base_c, moc_c), ("tick work", base_a, moc_a)):
        for name, q in (("p50", 50), ("p99", 99)):
            bq, mq = np.percentile(b, q), np.percentile(m, q)
            print(
                f"loop {what} {name}, 8 agents at 100 Hz: without mocap {bq * 1e6:.0f} us, "
                f"with mocap {mq * 1e6:.0f} us (x{mq / bq:.2f})"
            )
    for name, s in (("without", base_s), ("with", moc_s)):
        print(
            f"{name} mocap: {s['outcome']}, {s['steps']} steps, deadline misses "
            f"{s['deadline_misses']}, watchdog trips {s['watchdog_trips'] or 'none'}"
        )
    poses = moc_s["plant"]["mocap"]
    print(
        "poses used per body: "
        + ", ".join(f"{b} {c['used']}" for b, c in poses.items())
        + f" in {moc_s['wall_s']:.1f} s"
    )


if __name__ == "__main__":
    main()
