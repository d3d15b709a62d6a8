"""The pre-flight checks of Crazyflies, through cflib: what ``flightlab checklist --backend
crazyflie`` measures on each vehicle before anything spins.

Example::

    checks = vehicle_checks(mission, uris, ChecklistConfig(), MonotonicClock(), mocap=None)
    [c.id for c in checks]   # ["cf1.connect", "cf1.firmware", "cf1.battery", ...]

Per vehicle, in order (a vehicle whose link fails gets its remaining checks as not run):

==================  ===============================================================================
``connect``         the URI answers and cflib finishes its set-up (TOCs, parameters)
``firmware``        the CRTP protocol version, and the log variables the plant reads: a missing
                    required one fails, a missing optional one warns naming what goes unmonitored
``supervisor``      the supervisor is not locked, crashed or tumbled
``battery``         ``pm.vbat`` against ``watchdog.battery_warn_v`` (the take-off floor) and the
                    checklist's margin above it
``link.latency``    cflib's echo round trip, p95 over the window
``link.telemetry``  the share of the expected telemetry packets that arrived over the window
``estimate``        the Kalman position variances settled after an estimator reset
``still``           the estimate does not move while the vehicle stands
``start``           the vehicle stands at its mission start (x, y)
``arm``             the supervisor arms and disarms on request
``estop``           (optional) an emergency stop locks the vehicle
``mocap.*``         (``--mocap``) the body is tracked, at its rate, with little jitter, where the
                    vehicle thinks it is
==================  ===============================================================================
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from cflib.crazyflie.log import LogConfig

from drivers.cf_link import Fleet, Link
from drivers.crazyflie import BIT_ARMED, BIT_CRASHED, BIT_LOCKED, BIT_TUMBLED, describe_supervisor
from flightlab.checklist.report import FAIL, PASS, SKIP, WARN, Check, graded
from flightlab.clock import Clock
from flightlab.mission import Mission
from flightlab.settings.checklist import ChecklistConfig

#: Log variables the plant cannot fly without.
REQUIRED = ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "stateEstimate.yaw")
#: Log variables whose absence disables a check or a watchdog limit: what goes unmonitored.
OPTIONAL = {
    "supervisor.info": "the supervisor's state (arming, locks, flying) is not read",
    "pm.vbat": "the battery is not monitored (watchdog.battery_* and the battery check are off)",
    "kalman.varPX": "the estimate's settling is not checked",
    "kalman.varPY": "the estimate's settling is not checked",
    "kalman.varPZ": "the estimate's settling is not checked",
}
VARIANCES = ("kalman.varPX", "kalman.varPY", "kalman.varPZ")


@dataclass
class _Watch:
    """What one vehicle sent during the checklist's window (cflib's threads write it)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    rx_s: list[float] = field(default_factory=list)
    pose: list[tuple[float, float, float, float]] = field(default_factory=list)
    vbat: list[float] = field(default_factory=list)
    info: int | None = None
    variances: list[tuple[float, float, float]] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)


def vehicle_checks(
    mission: Mission,
    uris: Sequence[str],
    cfg: ChecklistConfig,
    clock: Clock,
    mocap: str | None = None,
) -> list[Check]:
    """Connect to every vehicle, measure, arm and disarm it; the checks in vehicle order (the
    mocap checks last). The links are closed before this returns."""
    names = [a.name for a in mission.agents]
    fleet = Fleet(uris, names, mission.crazyflie, clock)
    fleet.create()
    out: dict[int, list[Check]] = {lk.index: [] for lk in fleet.links}
    mocap_checks: list[Check] = []
    try:
        problems = fleet.open_links()
        up = []
        for lk in fleet.links:
            if problems[lk.index]:
                out[lk.index].append(
                    Check(f"{lk.name}.connect", "no link", "connects", FAIL, problems[lk.index])
                )
                out[lk.index] += _not_run(lk.name, "connect", cfg, mocap)
            else:
                version = lk.cf.platform.get_protocol_version()
                out[lk.index].append(
                    Check(f"{lk.name}.connect", f"protocol {version}", "connects", PASS)
                )
                up.append(lk)
        watches = {lk.index: _Watch() for lk in up}
        firmware_ok = {}
        for lk in up:
            check, ok = _firmware(lk)
            out[lk.index].append(check)
            firmware_ok[lk.index] = ok
            if not ok:
                out[lk.index] += _not_run(lk.name, "firmware", cfg, mocap)
        flying = [lk for lk in up if firmware_ok[lk.index]]
        _reset_estimators(fleet, flying)
        configs = _watch(fleet, flying, watches)
        source = None
        try:
            if mocap is not None:
                source = _open_mocap(mission, clock, mocap)
            clock.sleep_until(clock.now() + cfg.link.window_s)
            now = clock.now()
            for lk in flying:
                out[lk.index] += _measured(mission, cfg, lk, watches[lk.index])
            if source is not None:
                mocap_checks = _mocap_checks(mission, cfg, source, flying, watches, now)
            for lk in flying:  # the supervisor's answers arrive in the telemetry block
                out[lk.index] += _arm_checks(fleet, lk, cfg, watches[lk.index])
        finally:
            if source is not None:
                source.stop()
            for conf in configs:
                _quietly(conf.delete)
    finally:
        fleet.close()
    return [c for lk in fleet.links for c in out[lk.index]] + mocap_checks


# -- steps --------------------------------------------------------------------------------------
DEPENDENT = (
    "supervisor",
    "battery",
    "link.latency",
    "link.telemetry",
    "estimate",
    "still",
    "start",
)


def _not_run(name: str, failed: str, cfg: ChecklistConfig, mocap: str | None) -> list[Check]:
    ids = list(DEPENDENT)
    if cfg.arm:
        ids.append("arm")
    if cfg.emergency_stop:
        ids.append("estop")
    if failed == "connect":
        ids.insert(0, "firmware")
    return [
        Check(f"{name}.{i}", "not run", "-", SKIP, f"not run: fix {name}.{failed} first")
        for i in ids
    ]


def _firmware(lk: Link) -> tuple[Check, bool]:
    toc = lk.cf.log.toc
    version = lk.cf.platform.get_protocol_version()
    missing = [v for v in REQUIRED if toc.get_element_by_complete_name(v) is None]
    gone = [v for v in OPTIONAL if toc.get_element_by_complete_name(v) is None]
    needed = "stateEstimate x, y, z, yaw logged"
    if missing:
        return (
            Check(
                f"{lk.name}.firmware",
                f"protocol {version}; no {', '.join(missing)}",
                needed,
                FAIL,
                f"the firmware does not log {', '.join(missing)}, which the plant reads; flash "
                "a firmware with the Kalman or complementary estimator's stateEstimate group",
            ),
            False,
        )
    if gone:
        what = sorted({OPTIONAL[v] for v in gone})
        return (
            Check(
                f"{lk.name}.firmware",
                f"protocol {version}; no {', '.join(gone)}",
                needed + "; optional: " + ", ".join(OPTIONAL),
                WARN,
                "; ".join(what),
            ),
            True,
        )
    return Check(f"{lk.name}.firmware", f"protocol {version}; all variables", needed, PASS), True


def _reset_estimators(fleet: Fleet, links: Sequence[Link]) -> None:
    """``kalman.resetEstimation`` 1 then 0 on every vehicle that has it, as a flight starts."""
    for value in (1, 0):
        for lk in links:
            if lk.cf.param.toc.get_element_by_complete_name("kalman.resetEstimation") is not None:
                lk.cf.param.set_value("kalman.resetEstimation", value)
        fleet.clock.sleep_until(fleet.clock.now() + 0.05)


def _watch(fleet: Fleet, links: Sequence[Link], watches: dict[int, _Watch]) -> list[LogConfig]:
    """Start one telemetry block (pose, battery, supervisor) at ``crazyflie.log_period_ms`` and
    one variance block (100 ms) per vehicle, and record the echo latency."""
    configs = []
    for lk in links:
        w = watches[lk.index]
        toc = lk.cf.log.toc
        has = [v for v in (*REQUIRED, "pm.vbat") if toc.get_element_by_complete_name(v)]
        conf = LogConfig(name="flightlab-checklist", period_in_ms=fleet.cfg.log_period_ms)
        for v in has:
            conf.add_variable(v, "float")
        if toc.get_element_by_complete_name("supervisor.info") is not None:
            conf.add_variable("supervisor.info", "uint16_t")
        conf.data_received_cb.add_callback(
            lambda _ts, data, _c, w=w: _on_pose(w, fleet.now(), data)
        )
        lk.cf.log.add_config(conf)
        conf.start()
        configs.append(conf)
        if all(toc.get_element_by_complete_name(v) is not None for v in VARIANCES):
            var = LogConfig(name="flightlab-checklist-var", period_in_ms=100)
            for v in VARIANCES:
                var.add_variable(v, "float")
            var.data_received_cb.add_callback(lambda _ts, data, _c, w=w: _on_variance(w, data))
            lk.cf.log.add_config(var)
            var.start()
            configs.append(var)
        lk.cf.link_statistics.latency_updated.add_callback(
            lambda ms, w=w: _append(w, w.latency_ms, float(ms))
        )
    return configs


def _on_pose(w: _Watch, rx_s: float, data: dict) -> None:
    with w.lock:
        w.rx_s.append(rx_s)
        w.pose.append(tuple(float(data[v]) for v in REQUIRED))  # type: ignore[arg-type]
        if "pm.vbat" in data:
            w.vbat.append(float(data["pm.vbat"]))
        if "supervisor.info" in data:
            w.info = int(data["supervisor.info"])


def _on_variance(w: _Watch, data: dict) -> None:
    with w.lock:
        w.variances.append(tuple(float(data[v]) for v in VARIANCES))  # type: ignore[arg-type]


def _append(w: _Watch, values: list, value: float) -> None:
    with w.lock:
        values.append(value)


def _measured(mission: Mission, cfg: ChecklistConfig, lk: Link, w: _Watch) -> list[Check]:
    """The checks measured from the window's telemetry, in :data:`DEPENDENT` order."""
    n = lk.name
    with w.lock:
        pose = np.array(w.pose, float).reshape(-1, 4)
        vbat = list(w.vbat)
        info = w.info
        variances = np.array(w.variances, float).reshape(-1, 3)
        latency = list(w.latency_ms)
        samples = len(w.rx_s)
    out = []
    # supervisor
    if info is None:
        out.append(
            Check(f"{n}.supervisor", "not logged", "not locked", WARN, OPTIONAL["supervisor.info"])
        )
    elif info & (BIT_LOCKED | BIT_CRASHED | BIT_TUMBLED):
        out.append(
            Check(
                f"{n}.supervisor",
                describe_supervisor(info),
                "not locked, crashed or tumbled",
                FAIL,
                "reboot the vehicle (a lock lasts until a reboot) and check it stands level",
            )
        )
    else:
        out.append(Check(f"{n}.supervisor", describe_supervisor(info), "not locked", PASS))
    # battery
    floor = mission.watchdog.battery_warn_v
    margin = cfg.battery_margin_v
    if not vbat:
        out.append(
            Check(f"{n}.battery", "not logged", f">= {floor:.2f} V", WARN, OPTIONAL["pm.vbat"])
        )
    else:
        v = float(np.median(vbat))
        out.append(
            graded(
                f"{n}.battery",
                v,
                f"{v:.2f} V",
                fail_if=v < floor,
                warn_if=v < floor + margin,
                threshold=f">= {floor:.2f} V (warn below {floor + margin:.2f} V)",
                fix=f"charge or swap the battery (take-off is refused below {floor:.2f} V, "
                "watchdog.battery_warn_v)",
            )
        )
    # link latency (cflib's p95 over its rolling window of echoes)
    lc = cfg.link
    if not latency:
        out.append(
            Check(
                f"{n}.link.latency",
                "no echo answered",
                f"p95 <= {lc.latency_warn_ms:g} ms",
                FAIL,
                "the vehicle answers no link echo; check the radio (channel, interference) and "
                "that only one program talks to it",
            )
        )
    else:
        p95 = latency[-1]
        out.append(
            graded(
                f"{n}.link.latency",
                p95,
                f"p95 {p95:.1f} ms",
                fail_if=p95 > lc.latency_fail_ms,
                warn_if=p95 > lc.latency_warn_ms,
                threshold=f"p95 <= {lc.latency_warn_ms:g} ms (fail above {lc.latency_fail_ms:g})",
                fix="the link is slow: move the radio closer, change channel, or fly fewer "
                "vehicles per radio",
            )
        )
    # telemetry share
    expected = lc.window_s * 1000.0 / mission.crazyflie.log_period_ms
    share = samples / expected
    out.append(
        graded(
            f"{n}.link.telemetry",
            share,
            f"{share:.0%} of {expected:.0f} packets",
            fail_if=share < lc.telemetry_fail,
            warn_if=share < lc.telemetry_warn,
            threshold=f">= {lc.telemetry_warn:.0%} (fail below {lc.telemetry_fail:.0%})",
            fix="telemetry is being lost: check the radio (channel, distance, interference) or "
            "raise crazyflie.log_period_ms",
        )
    )
    # estimate settled
    ec = cfg.estimate
    if not len(variances):
        out.append(
            Check(
                f"{n}.estimate", "not logged", "-", WARN, "the estimate's settling is not checked"
            )
        )
    else:
        worst = float(np.max(variances[-1]))
        out.append(
            graded(
                f"{n}.estimate",
                worst,
                f"variance {worst:.2g} m^2",
                fail_if=not worst <= ec.variance_max_m2,
                warn_if=False,
                threshold=f"<= {ec.variance_max_m2:g} m^2",
                fix="the position estimate did not settle: check the positioning system (deck, "
                "base stations, motion capture) and that the vehicle sees it",
            )
        )
    # still, and at the start
    if not len(pose):
        out.append(
            Check(f"{n}.still", "no telemetry", "-", FAIL, "no pose arrived; check the link")
        )
        out.append(Check(f"{n}.start", "no telemetry", "-", SKIP, f"not run: fix {n}.still first"))
        return out
    spread = float(np.max(np.ptp(pose[:, :3], axis=0)))
    out.append(
        graded(
            f"{n}.still",
            spread,
            f"moved {spread * 100:.1f} cm",
            fail_if=not spread <= ec.still_max_m,
            warn_if=False,
            threshold=f"<= {ec.still_max_m * 100:g} cm over {lc.window_s:g} s",
            fix="the estimate moves while the vehicle stands: check the positioning system and "
            "that nothing touches the vehicle",
        )
    )
    start = mission.agents[lk.index].start
    xy = pose[-1, :2]
    off = float(math.hypot(xy[0] - start[0], xy[1] - start[1]))
    out.append(
        graded(
            f"{n}.start",
            off,
            f"{off:.2f} m from ({start[0]:g}, {start[1]:g})",
            fail_if=off > cfg.start_tolerance_m,
            warn_if=False,
            threshold=f"<= {cfg.start_tolerance_m:g} m",
            fix=f"place {n} at its mission start ({start[0]:g}, {start[1]:g}) m, or fix its "
            "position estimate",
        )
    )
    return out


def _arm_checks(fleet: Fleet, lk: Link, cfg: ChecklistConfig, w: _Watch) -> list[Check]:
    n = lk.name
    out = []
    with w.lock:
        info = w.info
    locked = info is not None and bool(info & (BIT_LOCKED | BIT_CRASHED | BIT_TUMBLED))
    if cfg.arm:
        if locked:
            out.append(
                Check(f"{n}.arm", "not run", "-", SKIP, f"not run: fix {n}.supervisor first")
            )
        elif info is None:
            out.append(
                Check(f"{n}.arm", "not run", "-", WARN, "no supervisor.info: arming is not checked")
            )
        else:
            out.append(_arm_disarm(fleet, lk, w))
    if cfg.emergency_stop:
        if locked:
            out.append(
                Check(f"{n}.estop", "not run", "-", SKIP, f"not run: fix {n}.supervisor first")
            )
        else:
            out.append(_estop(fleet, lk, w))
    return out


def _arm_disarm(fleet: Fleet, lk: Link, w: _Watch) -> Check:
    def bit() -> bool:
        with w.lock:
            return bool((w.info or 0) & BIT_ARMED)

    t0 = fleet.now()
    lk.cf.supervisor.send_arming_request(True)
    armed = fleet.wait(bit, 2.0)
    t_arm = fleet.now() - t0
    t1 = fleet.now()
    lk.cf.supervisor.send_arming_request(False)
    disarmed = fleet.wait(lambda: not bit(), 2.0)
    t_dis = fleet.now() - t1
    if not armed:
        return Check(
            f"{lk.name}.arm",
            "did not arm in 2 s",
            "arms and disarms within 2 s",
            FAIL,
            "the supervisor refused to arm: check it stands level, is not locked and its "
            "battery is connected (see the supervisor state above)",
        )
    if not disarmed:
        return Check(
            f"{lk.name}.arm",
            f"armed in {t_arm:.2f} s; did not disarm",
            "arms and disarms within 2 s",
            WARN,
            "the vehicle stays armed (an auto-arming firmware): flightlab lands it with its "
            "motors stopped by the commander; reboot it after the flight",
        )
    return Check(
        f"{lk.name}.arm",
        f"armed in {t_arm:.2f} s, disarmed in {t_dis:.2f} s",
        "arms and disarms within 2 s",
        PASS,
    )


def _estop(fleet: Fleet, lk: Link, w: _Watch) -> Check:
    def locked() -> bool:
        with w.lock:
            return bool((w.info or 0) & BIT_LOCKED)

    t0 = fleet.now()
    lk.cf.supervisor.send_emergency_stop()
    ok = fleet.wait(locked, 1.0)
    if not ok:
        return Check(
            f"{lk.name}.estop",
            "not locked within 1 s",
            "locks within 1 s",
            FAIL,
            "the emergency stop did not lock the vehicle: do not fly it; check its firmware "
            "has the supervisor (protocol 12 or later)",
        )
    return Check(
        f"{lk.name}.estop",
        f"locked in {fleet.now() - t0:.2f} s (reboot it before flying)",
        "locks within 1 s",
        PASS,
    )


# -- mocap --------------------------------------------------------------------------------------
def _open_mocap(mission: Mission, clock: Clock, mocap: str):  # noqa: ANN202
    from drivers.mocap import MocapSource
    from drivers.zenoh_session import parse_mocap_flag

    source = MocapSource.from_mission(mission, clock, parse_mocap_flag(mocap))
    source.open()
    return source


def _mocap_checks(
    mission: Mission,
    cfg: ChecklistConfig,
    source,  # noqa: ANN001
    links: Sequence[Link],
    watches: dict[int, _Watch],
    now: float,
) -> list[Check]:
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
        with watches[i].lock:
            own = watches[i].pose[-1] if watches[i].pose else None
        if own is None:
            continue
        d = float(math.hypot(state[i, 0] - own[0], state[i, 1] - own[1]))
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


def _quietly(f: Callable[[], object]) -> None:
    """Tidying up a link that may be dead: cflib raises bare Exceptions there."""
    try:
        f()
    except Exception:  # noqa: BLE001
        pass
