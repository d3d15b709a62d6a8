"""A mocap publisher: poses of N rigid bodies streamed over zenoh at a fixed rate, from a
simulated flight, a recorded run, or the virtual Crazyflies' ground truth, with fault knobs (a
rate drop, a jump, two bodies swapped, payloads of the wrong version or length) for rehearsing
what the flight does about them. ``flightlab mocap publish`` runs it.

The virtual Crazyflies' ground truth (``flightlab vcf --truth ENDPOINT``) is the world a mocap
system would observe: :class:`TruthPublisher` streams it on ``vcf/{body}/truth`` and
:class:`VcfTruth` reads it back in another process.

Example::

    pub = PosePublisher(mission.mocap, ["cf1", "cf2"], listen=["tcp/127.0.0.1:7447"])
    pub.open()
    try:
        stream(pub, SimTruth(mission), rate_hz=100.0, stop=threading.Event())
    finally:
        pub.close()
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from drivers.mocap_payload import SIZE, VERSION, Pose, decode, encode, quat_of_yaw
from drivers.zenoh_session import close_all, open_session
from flightlab.settings.mocap import Mocap

#: Key of a virtual Crazyflie's ground truth.
TRUTH_KEY = "vcf/{body}/truth"
#: Height above which a body counts as airborne (fault times count from the first), m.
AIRBORNE_Z_M = 0.1


@dataclass(frozen=True)
class PublishFaults:
    """Fault knobs of a publisher. Times are s after the first body was airborne (z above
    10 cm), or after the start where the source has no height."""

    #: From this time on, publish at ``slow_rate_hz`` instead.
    slow_at_s: float | None = None
    slow_rate_hz: float = 30.0
    #: At this time every later pose of ``jump_body`` is offset by ``jump_m`` along x.
    jump_at_s: float | None = None
    jump_m: float = 1.0
    jump_body: int = 0
    #: Publish body ``swap[0]``'s poses under ``swap[1]``'s key and the other way round.
    swap: tuple[int, int] | None = None
    #: At this time, publish one payload of the wrong ``bad_kind`` (``version`` or ``length``)
    #: for every body, and every ``bad_every`` poses after that (0: once).
    bad_at_s: float | None = None
    bad_kind: str = "version"
    bad_every: int = 0
    #: From this time on, publish nothing for ``gap_s`` (the bodies out of the cameras' view).
    gap_at_s: float | None = None
    gap_s: float = 0.5

    def __post_init__(self) -> None:
        if self.bad_kind not in ("version", "length"):
            raise ValueError(f"bad_kind must be 'version' or 'length', got {self.bad_kind!r}")
        if self.slow_rate_hz <= 0.0:
            raise ValueError(f"slow_rate_hz must be > 0, got {self.slow_rate_hz}")
        if self.gap_s < 0.0:
            raise ValueError(f"gap_s must be >= 0, got {self.gap_s}")


class Truth(Protocol):
    """Where a publisher's poses come from: ``poses()`` gives ``(N, 4)`` of ``(x, y, z, yaw)``
    and their measurement time (Unix s), or None when there is nothing (more) to publish."""

    def poses(self) -> tuple[np.ndarray, float] | None: ...

    def close(self) -> None: ...


class PosePublisher:
    """One zenoh publisher per body on ``config.key``; the session listens on ``listen`` (and
    connects to ``connect``). :meth:`open` declares them, :meth:`close` undeclares and closes."""

    def __init__(
        self,
        config: Mocap,
        bodies: Sequence[str],
        *,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        key: str | None = None,
    ) -> None:
        self.cfg = config
        self.bodies = list(bodies)
        self.listen = list(listen)
        self.connect = list(connect)
        self.key = key or config.key
        self._session = None
        self._pubs: list = []
        self.frame = 0
        #: Payloads put, per body (the wrong ones of a fault included).
        self.sent = [0] * len(self.bodies)
        #: Payloads of the wrong version or length put (a fault), per body.
        self.bad_sent = [0] * len(self.bodies)

    def open(self) -> None:
        """Open the session and declare the publishers."""
        self._session = open_session(self.cfg.mode, self.connect, self.listen)
        try:
            for b in self.bodies:
                self._pubs.append(self._session.declare_publisher(self.key.replace("{body}", b)))
        except BaseException:
            self.close()
            raise

    def matched(self) -> bool:
        """Whether every body's publisher has a subscriber."""
        return bool(self._pubs) and all(p.matching_status for p in self._pubs)

    def put(self, body: int, payload: bytes, *, bad: bool = False) -> None:
        """Put one payload on body ``body``'s key (``bad``: a fault's wrong payload, counted)."""
        self._pubs[body].put(payload)
        self.sent[body] += 1
        self.bad_sent[body] += bad

    def publish(self, poses: np.ndarray, t_s: float, swap: tuple[int, int] | None = None) -> None:
        """One frame: pose ``poses[i] = (x, y, z, yaw)`` of every body, measured at ``t_s``."""
        self.frame += 1
        order = list(range(len(self.bodies)))
        if swap is not None:
            a, b = swap
            order[a], order[b] = b, a
        for k, i in enumerate(order):
            x, y, z, yaw = (float(v) for v in poses[i])
            self.put(k, encode(Pose(self.frame, t_s, (x, y, z), quat_of_yaw(yaw))))

    def close(self) -> None:
        """Undeclare every publisher and close the session (idempotent)."""
        pubs, self._pubs = self._pubs, []
        session, self._session = self._session, None
        close_all(pubs, session)


def bad_payload(kind: str, good: bytes) -> bytes:
    """A payload that is not a version-1 pose: another version, or one byte short."""
    if kind == "version":
        return bytes([VERSION + 1]) + good[1:]
    return good[: SIZE - 1]


def stream(
    pub: PosePublisher,
    truth: Truth,
    rate_hz: float,
    stop: threading.Event,
    faults: PublishFaults | None = None,
    duration_s: float | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> int:
    """Publish ``truth`` at ``rate_hz`` until ``stop`` is set, the truth ends or ``duration_s``
    has passed; returns the frames published. Blocks."""
    f = faults or PublishFaults()
    t0 = clock()
    fault_t0: float | None = None
    next_t = t0
    bad_count = 0
    frames = 0
    while not stop.is_set():
        now = clock()
        if duration_s is not None and now - t0 >= duration_s:
            break
        got = truth.poses()
        if got is None:
            if getattr(truth, "finished", False):
                break
            stop.wait(0.005)
            continue
        poses, t_meas = got
        poses = np.array(poses, float)
        if fault_t0 is None and (
            np.all(np.isnan(poses[:, 2])) or np.any(poses[:, 2] > AIRBORNE_Z_M)
        ):
            fault_t0 = now
        since = -math.inf if fault_t0 is None else now - fault_t0
        if f.jump_at_s is not None and since >= f.jump_at_s:
            poses[f.jump_body, 0] += f.jump_m
        poses[:, 2] = np.nan_to_num(poses[:, 2], nan=0.0)
        if f.bad_at_s is not None and since >= f.bad_at_s:
            if bad_count == 0 or (f.bad_every and frames % f.bad_every == 0):
                good = encode(Pose(pub.frame, t_meas, (0.0, 0.0, 0.0)))
                for k in range(len(pub.bodies)):
                    pub.put(k, bad_payload(f.bad_kind, good), bad=True)
                bad_count += 1
        in_gap = f.gap_at_s is not None and f.gap_at_s <= since < f.gap_at_s + f.gap_s
        if not in_gap:
            pub.publish(poses, t_meas, f.swap)
            frames += 1
        rate = f.slow_rate_hz if f.slow_at_s is not None and since >= f.slow_at_s else rate_hz
        next_t += 1.0 / rate
        if now > next_t + 1.0 / rate:
            next_t = now  # fell behind: re-anchor
        stop.wait(max(0.0, next_t - clock()))
    return frames


# -- sources of poses ---------------------------------------------------------------------------
class SimTruth:
    """A simulated flight of ``mission``'s policy (no safety chain: a stream for testing a
    network, not a flight), advanced with the wall clock; heights NaN."""

    def __init__(self, mission: object, policy_name: str | None = None) -> None:
        from drivers.sim import SimPlant
        from flightlab.policies import make_policy

        sim_cfg = dataclasses.replace(mission.sim, mode="lockstep")  # type: ignore[attr-defined]
        self.mission = mission
        self.plant = SimPlant(
            mission.n_agents,  # type: ignore[attr-defined]
            mission.actions.low,  # type: ignore[attr-defined]
            mission.actions.high,  # type: ignore[attr-defined]
            mission.dt_s,  # type: ignore[attr-defined]
            sim_cfg,
            mission.seed,  # type: ignore[attr-defined]
        )
        self.policy = make_policy(mission, policy_name or mission.policy.type)  # type: ignore[attr-defined]
        self.plant.connect()
        self.plant.arm()
        self.plant.takeoff()
        self.obs = self.plant.begin_episode(mission.starts)  # type: ignore[attr-defined]
        self.policy.reset(0)
        self.t_wall0 = time.time()
        self.finished = False

    def poses(self) -> tuple[np.ndarray, float] | None:
        target = time.time() - self.t_wall0
        while self.plant.sim_time_s + self.plant.dt_s <= target:
            action = np.clip(self.policy.act(self.obs), self.plant.low, self.plant.high)
            self.plant.command(action)
            self.obs = self.plant.observe()
        x = self.plant.true_state
        out = np.column_stack([x[:, :2], np.full(len(x), np.nan), x[:, 2]])
        return out, self.t_wall0 + self.plant.sim_time_s

    def close(self) -> None:
        self.plant.close()


class RunTruth:
    """The recorded states of a run (``flightlab fly``'s records), replayed at their pace."""

    def __init__(self, states: np.ndarray, times_s: np.ndarray) -> None:
        self.states = np.asarray(states, float)
        self.times = np.asarray(times_s, float) - float(times_s[0])
        self.t_wall0 = time.time()
        self.finished = False

    def poses(self) -> tuple[np.ndarray, float] | None:
        t = time.time() - self.t_wall0
        if t > self.times[-1]:
            self.finished = True
            return None
        k = int(np.searchsorted(self.times, t, side="right")) - 1
        x = self.states[max(k, 0)]
        out = np.column_stack([x[:, :2], np.full(len(x), np.nan), x[:, 2]])
        return out, self.t_wall0 + float(self.times[max(k, 0)])

    def close(self) -> None:
        pass


class VcfTruth:
    """The virtual Crazyflies' ground truth, read from ``vcf/{body}/truth`` (another process's
    :class:`TruthPublisher`) on ``connect``."""

    def __init__(self, bodies: Sequence[str], connect: Sequence[str]) -> None:
        self.bodies = list(bodies)
        self.lock = threading.Lock()
        self._poses: list[Pose | None] = [None] * len(self.bodies)
        self._session = open_session("peer", connect, ())
        self._subs: list = []
        try:
            for i, b in enumerate(self.bodies):
                self._subs.append(
                    self._session.declare_subscriber(
                        TRUTH_KEY.replace("{body}", b), lambda s, i=i: self._on(i, s)
                    )
                )
        except BaseException:
            self.close()
            raise

    def _on(self, i: int, sample: object) -> None:
        pose = decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        with self.lock:
            self._poses[i] = pose

    def poses(self) -> tuple[np.ndarray, float] | None:
        with self.lock:
            got = list(self._poses)
        if any(p is None for p in got):
            return None
        out = np.array([(*p.position, p.yaw_rad) for p in got])  # type: ignore[union-attr]
        return out, max(p.t_s for p in got)  # type: ignore[union-attr]

    def close(self) -> None:
        """Undeclare the subscribers and close the session (idempotent)."""
        subs, self._subs = self._subs, []
        session, self._session = self._session, None
        close_all(subs, session)


class TruthPublisher:
    """Streams every virtual Crazyflie's true pose (``server.snapshot``) on ``vcf/{name}/truth``
    at ``rate_hz`` from a thread; the session listens on ``listen``."""

    def __init__(
        self, server: object, names: Sequence[str], listen: Sequence[str], rate_hz: float = 200.0
    ) -> None:
        self.server = server
        self.names = list(names)
        self.rate_hz = rate_hz
        self.pub = PosePublisher(Mocap(key=TRUTH_KEY), self.names, listen=listen)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> TruthPublisher:
        """Open the session and start the thread."""
        self.pub.open()
        self._thread = threading.Thread(target=self._run, name="vcf-truth", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        while not self._stop.wait(period):
            t = time.time()
            poses = np.array(
                [self.server.snapshot(k)["pose"] for k in range(len(self.names))]  # type: ignore[attr-defined]
            )
            self.pub.publish(poses, t)

    def stop(self) -> None:
        """Stop the thread, undeclare and close (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.pub.close()
