"""The pre-flight checklist: run every check, write the report, and find a passing one for a
flight.

Example::

    report = run_checklist(mission, "crazyflie", run_dir, uris=uris, policy="runs/t/checkpoint.pt",
                           confirm=ask)          # checklist.json in run_dir
    find_passing(Path("runs"), mission, uris, max_age_min=30)   # for flightlab fly

What runs, in order: the mission's own checks (the policy and the CBF checkpoints load and fit the
mission), the vehicles' checks (:mod:`drivers.cf_checks`; on the sim backend they pass as
simulated), a simulated dry run of the same mission, policy and chain (zero violations and every
goal reached), and the operator's confirmations.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from flightlab.checklist.report import FAIL, PASS, SKIP, Check, Report
from flightlab.clock import Clock, MonotonicClock
from flightlab.errors import FlightlabError
from flightlab.mission import Mission
from flightlab.records import write_json_atomic
from flightlab.settings.checklist import ChecklistConfig

#: The file a checklist leaves in its run directory.
REPORT_FILE = "checklist.json"
#: Asks the operator one question; True is yes.
Confirm = Callable[[str], bool]


def fingerprint(mission: Mission) -> str:
    """A short hash of the resolved mission (every field, overrides applied): a checklist clears
    a flight of the same mission only."""
    text = json.dumps(mission.to_data(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_checklist(
    mission: Mission,
    backend: str,
    run_dir: Path,
    *,
    cfg: ChecklistConfig | None = None,
    uris: Sequence[str] = (),
    mocap: str | None = None,
    policy: str | None = None,
    confirm: Confirm | None = None,
    assume_yes: bool = False,
    clock: Clock | None = None,
) -> Report:
    """Run the checklist and write ``run_dir/checklist.json``; the report.

    ``confirm`` asks the operator (None with ``assume_yes`` false: every confirmation fails, as
    nobody answered). ``uris``: the vehicles, in agent order (crazyflie backend).
    """
    cfg = cfg or ChecklistConfig()
    clock = clock or MonotonicClock()
    run_dir = Path(run_dir)
    started = _dt.datetime.now(_dt.UTC)
    checks: list[Check] = []

    policy_check, policy_obj = _policy(mission, policy)
    chain_check, chain = _chain(mission)
    checks += [policy_check, chain_check]

    if backend == "crazyflie":
        from drivers.cf_checks import vehicle_checks

        checks += vehicle_checks(mission, uris, cfg, clock, mocap)
    else:
        checks += [
            Check(f"{a.name}.vehicle", "simulated", f"{backend} backend", PASS)
            for a in mission.agents
        ]

    if policy_obj is None or chain is None:
        failed = "mission.policy" if policy_obj is None else "mission.cbf"
        checks.append(
            Check("mission.dry_run", "not run", "-", SKIP, f"not run: fix {failed} first")
        )
    else:
        checks.append(
            _dry_run(mission, policy_obj, chain, policy or mission.policy.type, cfg, run_dir)
        )

    for k, question in enumerate(cfg.confirmations):
        cid = f"operator.{k + 1}"
        if assume_yes:
            checks.append(Check(cid, "yes (--yes)", question, PASS))
        elif confirm is not None and confirm(question):
            checks.append(Check(cid, "yes", question, PASS))
        else:
            checks.append(
                Check(
                    cid,
                    "no answer" if confirm is None else "no",
                    question,
                    FAIL,
                    f"confirm that {question}, or stop here",
                )
            )

    report = Report(checks)
    write_json_atomic(
        run_dir / REPORT_FILE,
        {
            "format_version": 1,
            "mission": mission.name,
            "fingerprint": fingerprint(mission),
            "backend": backend,
            "uris": list(uris),
            "mocap": mocap,
            "policy": policy,
            "created": started.isoformat(timespec="seconds"),
            "created_unix_s": started.timestamp(),
            **report.to_data(),
        },
    )
    return report


def _policy(mission: Mission, policy: str | None) -> tuple[Check, Any]:
    """The policy loads and fits the mission (a checkpoint's shapes)."""
    from flightlab.policies import make_policy

    name = policy or mission.policy.type
    try:
        obj = make_policy(mission, name)
    except FlightlabError as err:
        return (
            Check("mission.policy", "does not load", f"{name} fits the mission", FAIL, str(err)),
            None,
        )
    what = "checkpoint loads" if name.endswith(".pt") else "built in"
    return Check("mission.policy", f"{name}: {what}", "fits the mission", PASS), obj


def _chain(mission: Mission) -> tuple[Check, Any]:
    """The safety chain builds: every learned CBF checkpoint loads and fits the mission."""
    from safety.chain import build_chain

    paths = [
        layer.checkpoint
        for layer in mission.safety.chain
        if getattr(layer, "barrier", None) == "learned" and layer.checkpoint
    ]
    try:
        chain = build_chain(mission)
    except FlightlabError as err:
        return Check("mission.cbf", "does not load", "the chain builds", FAIL, str(err)), None
    measured = f"chain {' -> '.join(chain.names) or 'empty'}"
    if paths:
        measured += f"; learned CBF {', '.join(paths)}"
    return Check("mission.cbf", measured, "the chain builds", PASS), chain


def _dry_run(
    mission: Mission, policy: Any, chain: Any, policy_name: str, cfg: ChecklistConfig, run_dir: Path
) -> Check:
    """The same mission, policy and chain on the simulated plant, its records in
    ``run_dir/dry-run``."""
    import dataclasses

    from drivers import create_plant
    from flightlab.runner import run_flight

    m = mission.replace(episodes=dataclasses.replace(mission.episodes, count=cfg.dry_run_episodes))
    t0 = time.perf_counter()
    result = run_flight(
        m,
        create_plant("sim", m),
        policy,
        run_dir / "dry-run",
        chain=chain,
        backend="sim",
        policy_name=policy_name,
    )
    s = result.summary
    n = int(s["episodes"])
    ok = round(float(s["success_rate"]) * n)
    ticks = int(s["violation_ticks"])
    measured = (
        f"{ok}/{n} episodes reached every goal, {ticks} violation ticks "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    threshold = "every goal, 0 violations"
    if result.outcome != "completed":
        return Check(
            "mission.dry_run",
            f"{result.outcome}: {result.reason}",
            threshold,
            FAIL,
            f"the simulated flight did not complete; see {run_dir / 'dry-run'}",
        )
    if ticks or ok < n:
        return Check(
            "mission.dry_run",
            measured,
            threshold,
            FAIL,
            "the mission, policy and chain fail in simulation: fix them before flying (records "
            f"in {run_dir / 'dry-run'})",
        )
    return Check("mission.dry_run", measured, threshold, PASS)


def find_passing(
    root: Path,
    mission: Mission,
    uris: Sequence[str],
    max_age_min: float,
    now_unix_s: float | None = None,
) -> tuple[Path | None, str]:
    """The newest passing crazyflie checklist under ``root`` of this mission and these vehicles
    at most ``max_age_min`` old: its path, or None and why none clears the flight."""
    now = time.time() if now_unix_s is None else now_unix_s
    want = fingerprint(mission)
    best: tuple[float, Path] | None = None
    near: list[str] = []
    for path in sorted(Path(root).glob(f"*/{REPORT_FILE}")):
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
            same = (
                d.get("backend") == "crazyflie"
                and d.get("fingerprint") == want
                and list(d.get("uris", [])) == list(uris)
            )
            created = float(d["created_unix_s"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if not same:
            continue
        age_min = (now - created) / 60.0
        if not d.get("passed"):
            failed = [c["id"] for c in d.get("checks", []) if c.get("verdict") == FAIL]
            near.append(f"{path.parent} failed ({', '.join(failed[:3]) or 'see it'})")
        elif age_min > max_age_min:
            near.append(f"{path.parent} passed {age_min:.0f} min ago")
        elif best is None or created > best[0]:
            best = (created, path)
    if best is not None:
        return best[1], ""
    why = f"; latest: {near[-1]}" if near else ""
    return None, (
        f"no passing checklist of this mission and these vehicles from the last "
        f"{max_age_min:g} min in {root}{why}"
    )
