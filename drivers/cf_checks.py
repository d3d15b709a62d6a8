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
from drivers.cf_log import (
    BATTERY,
    BIT_ARMED,
    BIT_CRASHED,
    BIT_LOCKED,
    BIT_TUMBLED,
    SIGNALS,
    TELEMETRY,
    VARIANCES,
    LogPlan,
    describe_supervisor,
    lacking,
    plan_log,
)
from drivers.mocap_checks import mocap_body_checks, open_mocap
from flightlab.checklist.report import FAIL, PASS, SKIP, WARN, Check, graded
from flightlab.clock import Clock
from flightlab.mission import Mission
from flightlab.settings.checklist import ChecklistConfig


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
                source = open_mocap(mission, clock, mocap)
            clock.sleep_until(clock.now() + cfg.link.window_s)
            now = clock.now()
            for lk in flying:
                out[lk.index] += _measured(mission, cfg, lk, watches[lk.index])
            if source is not None:
                own = {i: _last_pose(w) for i, w in watches.items()}
                mocap_checks = mocap_body_checks(mission, cfg, source, flying, own, now)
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


def _logged(lk: Link) -> Callable[[str], bool]:
    toc = lk.cf.log.toc
    return lambda name: toc.get_element_by_complete_name(name) is not None


def _firmware(lk: Link) -> tuple[Check, bool]:
    """What the vehicle logs, against what the plant reads (:data:`drivers.cf_link.SIGNALS`): a
    required signal it logs none of fails; an optional one, or a fallback that sees less, warns."""
    logged = _logged(lk)
    plan = plan_log(logged)
    lk.log_plan = plan
    version = lk.cf.platform.get_protocol_version()
    needed = "logs " + ", ".join(s.name for s in SIGNALS if s.required)
    absent = [s for s in SIGNALS if s.name not in plan.used]
    refused = [s for s in absent if s.required]
    if refused:
        return (
            Check(
                f"{lk.name}.firmware",
                f"protocol {version}; no {', '.join(s.name for s in refused)}",
                needed,
                FAIL,
                "; ".join(
                    f"it does not log {lacking(s, logged)}, which flightlab needs for {s.use}"
                    for s in refused
                )
                + "; check the vehicle's firmware build",
            ),
            False,
        )
    fallback = [
        s for s in SIGNALS if s.fallback and plan.used.get(s.name, s.choices[0]) != s.choices[0]
    ]
    if absent or fallback:
        notes = [f"no {lacking(s, logged)}: {s.use}" for s in absent]
        notes += [f"{s.name} from the legacy variables: {s.fallback}" for s in fallback]
        gone = ", ".join([s.name for s in absent] + [f"{s.name} (legacy)" for s in fallback])
        return (
            Check(
                f"{lk.name}.firmware",
                f"protocol {version}; no {gone}",
                needed,
                WARN,
                "; ".join(notes),
            ),
            True,
        )
    return Check(f"{lk.name}.firmware", f"protocol {version}; every variable", needed, PASS), True


def _reset_estimators(fleet: Fleet, links: Sequence[Link]) -> None:
    """``kalman.resetEstimation`` 1 then 0 on every vehicle that has it, as a flight starts."""
    for value in (1, 0):
        for lk in links:
            if lk.cf.param.toc.get_element_by_complete_name("kalman.resetEstimation") is not None:
                lk.cf.param.set_value("kalman.resetEstimation", value)
        fleet.clock.sleep_until(fleet.clock.now() + 0.05)


def _watch(fleet: Fleet, links: Sequence[Link], watches: dict[int, _Watch]) -> list[LogConfig]:
    """Start one telemetry block (the plant's: pose, battery, supervisor) at
    ``crazyflie.log_period_ms`` and one variance block (100 ms) per vehicle, and record the echo
    latency."""
    configs = []
    for lk in links:
        w = watches[lk.index]
        plan: LogPlan = lk.log_plan
        conf = LogConfig(name="flightlab-checklist", period_in_ms=fleet.cfg.log_period_ms)
        for name, fetch in plan.variables(TELEMETRY):
            conf.add_variable(name, fetch)
        conf.data_received_cb.add_callback(
            lambda _ts, data, _c, w=w, plan=plan: _on_pose(w, plan, fleet.now(), data)
        )
        lk.cf.log.add_config(conf)
        conf.start()
        configs.append(conf)
        if VARIANCES.name in plan.used:
            var = LogConfig(name="flightlab-checklist-var", period_in_ms=100)
            for name, fetch in plan.variables([VARIANCES]):
                var.add_variable(name, fetch)
            var.data_received_cb.add_callback(
                lambda _ts, data, _c, w=w, plan=plan: _on_variance(w, plan, data)
            )
            lk.cf.log.add_config(var)
            var.start()
            configs.append(var)
        lk.cf.link_statistics.latency_updated.add_callback(
            lambda ms, w=w: _append(w, w.latency_ms, float(ms))
        )
    return configs


def _on_pose(w: _Watch, plan: LogPlan, rx_s: float, data: dict) -> None:
    pose = plan.pose(data)
    vbat = plan.battery_v(data)
    info = plan.supervisor_info(data)
    with w.lock:
        w.rx_s.append(rx_s)
        w.pose.append(pose)
        if not math.isnan(vbat):
            w.vbat.append(vbat)
        w.info = info


def _on_variance(w: _Watch, plan: LogPlan, data: dict) -> None:
    values = tuple(float(data[n]) for n, _ in plan.used[VARIANCES.name])
    with w.lock:
        w.variances.append(values)  # type: ignore[arg-type]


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
            Check(
                f"{n}.supervisor",
                "no telemetry",
                "not locked",
                FAIL,
                "no telemetry arrived in the window: check the link",
            )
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
        out.append(Check(f"{n}.battery", "not logged", f">= {floor:.2f} V", WARN, BATTERY.use))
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


def _last_pose(w: _Watch) -> tuple[float, ...] | None:
    with w.lock:
        return w.pose[-1] if w.pose else None


def _quietly(f: Callable[[], object]) -> None:
    """Tidying up a link that may be dead: cflib raises bare Exceptions there."""
    try:
        f()
    except Exception:  # noqa: BLE001
        pass
