"""The pre-flight checklist's motion-capture checks (``flightlab checklist --mocap``): every body
tracked, at its rate, with little jitter, where its vehicle thinks it is.

Example::

    source = open_mocap(mission, clock, "zenoh:tcp/127.0.0.1:7447")
    ...                                   # the checklist's window
    checks = mocap_body_checks(mission, cfg, source, links, own_poses, clock.now())
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from drivers.cf_link import Link
from drivers.mocap import MocapSource
from drivers.zenoh_session import parse_mocap_flag
from flightlab.checklist.report import FAIL, PASS, Check, graded
from flightlab.clock import Clock
from flightlab.mission import Mission
from flightlab.settings.checklist import ChecklistConfig


def open_mocap(mission: Mission, clock: Clock, mocap: str) -> MocapSource:
    """The mission's mocap source on the ``--mocap`` endpoint, open (poses start arriving)."""
    source = MocapSource.from_mission(mission, clock, parse_mocap_flag(mocap))
    source.open()
    return source


def mocap_body_checks(
    mission: Mission,
    cfg: ChecklistConfig,
    source: MocapSource,
    links: Sequence[Link],
    own: dict[int, tuple[float, ...] | None],
    now: float,
) -> list[Check]:
    """Per body: tracked, its rate, its jitter, and (for the vehicles in ``links``) its agreement
    with the vehicle's own latest estimate ``own[agent]`` (x, y first)."""
    mc = cfg.mocap
    lo, hi = mc.rate_hz
    state, stamp = source.latest()
    out = []
    for i, body in enumerate(source.bodies):
        b = f"mocap.{body}"
        with source.lock:
            received = source.health[i].received
            hz, jitter = source.health[i].rate(now)
        if received == 0:
            out.append(
                Check(
                    f"{b}.tracked",
                    "no pose",
                    "tracked",
                    FAIL,
                    f"no pose of body {body} on {mission.mocap.key_of(body)}: check the "
                    "publisher, the endpoint (--mocap zenoh:ENDPOINT) and mocap.bodies",
                )
            )
            continue
        out.append(Check(f"{b}.tracked", f"{received} poses", "tracked", PASS))
        out.append(
            graded(
                f"{b}.rate",
                hz,
                f"{hz:.0f} Hz",
                fail_if=not lo <= hz <= hi,
                warn_if=False,
                threshold=f"{lo:g}-{hi:g} Hz",
                fix=f"body {body} streams at {hz:.0f} Hz: check the mocap system's rate and "
                "that the body is visible to enough cameras",
            )
        )
        jit = math.nan if math.isnan(jitter) else jitter * 1e3
        out.append(
            graded(
                f"{b}.jitter",
                jit,
                "n/a" if math.isnan(jit) else f"{jit:.1f} ms",
                fail_if=False,
                warn_if=not jit <= mc.jitter_warn_ms,
                threshold=f"<= {mc.jitter_warn_ms:g} ms",
                fix="the poses arrive unevenly: check the network between the mocap host and "
                "this machine",
            )
        )
        lk = next((x for x in links if x.index == i), None)
        if lk is None:
            continue
        mine = own.get(i)
        if mine is None:
            continue
        d = float(math.hypot(state[i, 0] - mine[0], state[i, 1] - mine[1]))
        out.append(
            graded(
                f"{b}.agree",
                d,
                f"{d * 100:.1f} cm from {lk.name}'s estimate",
                fail_if=not d <= mc.agree_max_m,
                warn_if=False,
                threshold=f"<= {mc.agree_max_m * 100:g} cm",
                fix=f"body {body} is not where {lk.name} thinks it is: a swapped or mislabelled "
                "body (mocap.bodies), or an estimate that is not fusing the mocap",
            )
        )
    return out
