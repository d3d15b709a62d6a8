"""The pre-flight checklist's thresholds: ``checklists/default.yaml``, or the file a mission names
in ``crazyflie.checklist`` or ``flightlab checklist --checklist`` gives.

Example::

    cfg = load_checklist_config("checklists/default.yaml")
    cfg.link.latency_warn_ms     # 10.0

Every check of ``flightlab checklist`` (``flightlab/checklist/``) reads its threshold here; the
report prints each threshold beside what was measured.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

from flightlab.config import parse, spec
from flightlab.errors import ConfigError


@dataclass(frozen=True)
class LinkChecks:
    """The radio link, measured over ``window_s`` while the vehicles stand."""

    #: How long the link and the standing estimate are watched, s.
    window_s: float = spec(3.0, lo=0.5, hi=60.0)
    #: Echo round trip (cflib's link statistics, about one ping per 100 ms): p95 above this warns,
    #: above ``latency_fail_ms`` fails, ms.
    latency_warn_ms: float = spec(10.0, lo=0.0, lo_open=True)
    latency_fail_ms: float = spec(50.0, lo=0.0, lo_open=True)
    #: Share of the expected telemetry packets (one per ``crazyflie.log_period_ms``) received:
    #: below this warns, below ``telemetry_fail`` fails.
    telemetry_warn: float = spec(0.9, lo=0.0, hi=1.0)
    telemetry_fail: float = spec(0.5, lo=0.0, hi=1.0)

    def __post_init__(self) -> None:
        if self.latency_fail_ms < self.latency_warn_ms:
            raise ConfigError("latency_fail_ms", "must not be below latency_warn_ms")
        if self.telemetry_fail > self.telemetry_warn:
            raise ConfigError("telemetry_fail", "must not exceed telemetry_warn")


@dataclass(frozen=True)
class EstimateChecks:
    """The vehicle's own position estimate while it stands."""

    #: Settled: every Kalman position variance (``kalman.varPX/Y/Z``) at most this, m^2.
    variance_max_m2: float = spec(1e-3, lo=0.0, lo_open=True)
    #: Still: the estimate moves at most this (max - min of x, y, z over the window), m.
    still_max_m: float = spec(0.02, lo=0.0, lo_open=True)


@dataclass(frozen=True)
class MocapChecks:
    """Motion capture (``--mocap``), watched over ``link.window_s``."""

    #: Each body's pose rate must lie in this range, Hz.
    rate_hz: tuple[float, float] = (80.0, 120.0)
    #: p95 of the gap between poses minus the nominal gap, above this warns, ms.
    jitter_warn_ms: float = spec(5.0, lo=0.0, lo_open=True)
    #: Each body's mocap position within this of its vehicle's own estimate, m.
    agree_max_m: float = spec(0.1, lo=0.0, lo_open=True)

    def __post_init__(self) -> None:
        lo, hi = self.rate_hz
        if not 0.0 < lo < hi:
            raise ConfigError("rate_hz", f"[{lo}, {hi}] must be a range 0 < low < high")


@dataclass(frozen=True)
class ChecklistConfig:
    """The thresholds of every check, and what the checklist asks of the operator."""

    link: LinkChecks = LinkChecks()
    estimate: EstimateChecks = EstimateChecks()
    mocap: MocapChecks = MocapChecks()
    #: Battery: below ``watchdog.battery_warn_v`` (where the plant refuses to take off) fails;
    #: below it plus this margin warns, V.
    battery_margin_v: float = spec(0.1, lo=0.0, hi=2.0)
    #: Each vehicle stands within this of its mission start (x, y), m.
    start_tolerance_m: float = spec(0.2, lo=0.0, lo_open=True, hi=10.0)
    #: Arm each vehicle through its supervisor and disarm it again.
    arm: bool = True
    #: Send each vehicle an emergency stop and see it lock (it must be rebooted afterwards).
    emergency_stop: bool = False
    #: Episodes of the simulated dry run of the mission, its policy and its chain.
    dry_run_episodes: int = spec(1, lo=1, hi=100)
    #: The questions the operator answers yes to (``--yes`` answers them for a scripted run).
    confirmations: tuple[str, ...] = spec(
        (
            "propellers are on, undamaged and the right way round",
            "the flight area is clear of people and objects",
            "someone stands at the kill switch",
        ),
        max_len=32,
    )
    #: ``flightlab fly --backend crazyflie`` needs a passing checklist of the same mission and
    #: vehicles at most this old, min.
    valid_for_min: float = spec(30.0, lo=0.0, lo_open=True, hi=24 * 60.0)

    def __post_init__(self) -> None:
        for k, q in enumerate(self.confirmations):
            if not q.strip():
                raise ConfigError(f"confirmations[{k}]", "is empty; write the question or drop it")


def load_checklist_config(path: str | Path | None) -> ChecklistConfig:
    """The checklist file at ``path`` (None: the defaults, which ``checklists/default.yaml``
    spells out). Raises :class:`ConfigError` naming the file and the field."""
    if path is None:
        return ChecklistConfig()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("--checklist", f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError("--checklist", f"{p}: cannot read it ({err})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError("", f"not valid YAML{where}; fix the syntax", str(p)) from None
    try:
        return parse(ChecklistConfig, data, "")
    except ConfigError as err:
        raise err.with_source(str(p)) from None
