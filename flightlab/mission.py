"""Missions: YAML files turned into one frozen, validated :class:`Mission`.

A mission says who flies (agents with start poses and goals), where (the workspace boundary B and
static circular obstacles), under which constraints (the geometric safe zone Z: collision,
connectivity, obstacle clearance, boundary), how fast (action bounds, control rate, episodes), for
what reward (the paper's constants), under which watchdog limits, with which policy and safety
chain, and with which simulator fidelity. Units are SI: metres, seconds, radians.

Example::

    from flightlab.mission import load_mission
    mission = load_mission("missions/connectivity.yaml")
    mission.dt_s, mission.n_agents          # 0.05, 2

Every mistake raises :class:`~flightlab.errors.ConfigError` naming the file, the field path and
what to change; nothing is flown. A mission file may be hostile: it is read only if it is a regular
file of at most :data:`MAX_MISSION_BYTES`, by a YAML loader that rejects aliases, duplicate keys and
nesting deeper than :data:`MAX_YAML_DEPTH`, so a bad file fails in milliseconds and small memory.

Command-line overrides (``flightlab fly --episodes 5``) are :class:`Override` s applied to the
file's data before it is validated, so they pass the same checks as the field they replace::

    load_mission("missions/connectivity.yaml", [Override("--episodes", "episodes.count", 5)])
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from yaml.composer import ComposerError
from yaml.constructor import ConstructorError
from yaml.parser import ParserError
from yaml.scanner import ScannerError

from flightlab.config import join, parse, short_repr, short_text, spec, to_data
from flightlab.errors import ConfigError

#: The largest mission file read, bytes: the shipped ones are about 2 KB, 1000 obstacles 40 KB;
#: PyYAML (pure Python) takes about 0.4 s for 256 KiB of the slowest text (one plain scalar).
MAX_MISSION_BYTES = 256 * 1024
#: The deepest nesting of lists and mappings in a mission file (the schema needs 5).
MAX_YAML_DEPTH = 64
#: The most values (scalars, lists, mappings, keys included) in a mission file: a shipped one
#: has about 200, 64 agents and 1000 obstacles about 8000. PyYAML composes about 30,000 a
#: second, and stops at the limit (its scanner and parser are lazy): a file of ``[0, 0, 0, ...``
#: fails in about 0.6 s, not the 3 s that parsing all of it would take.
MAX_YAML_NODES = 20_000
#: The most agents a mission may have (every pair is checked at load time and every tick).
MAX_AGENTS = 64

Vec2 = tuple[float, float]
Pose = tuple[float, float, float]


@dataclass(frozen=True)
class Agent:
    """One vehicle: a name, its start pose ``(x_m, y_m, theta_rad)`` and its goal ``(x_m, y_m)``."""

    name: str = spec(max_len=64)
    start: Pose
    goal: Vec2
    #: Backend address of the vehicle (for example a Crazyflie radio URI); sim ignores it.
    uri: str | None = None


@dataclass(frozen=True)
class Workspace:
    """The workspace boundary B: an axis-aligned rectangle, metres."""

    x: Vec2 = spec((-2.0, 2.0), doc="x range [min, max], m")
    y: Vec2 = spec((-2.0, 2.0), doc="y range [min, max], m")

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("x", self.x), ("y", self.y)):
            if not lo < hi:
                raise ConfigError(name, f"min must be below max, got [{lo}, {hi}]")

    def contains(self, p: Vec2, margin_m: float = 0.0) -> bool:
        """True if ``p`` lies inside B shrunk by ``margin_m`` (negative margin: grown)."""
        return (
            self.x[0] + margin_m <= p[0] <= self.x[1] - margin_m
            and self.y[0] + margin_m <= p[1] <= self.y[1] - margin_m
        )


@dataclass(frozen=True)
class Obstacle:
    """A static circular obstacle."""

    centre: Vec2
    radius_m: float = spec(lo=0.0, lo_open=True, doc="radius, m")


@dataclass(frozen=True)
class Collision:
    """Pairwise collision avoidance: every pair at least ``min_separation_m`` apart."""

    min_separation_m: float = spec(0.3, lo=0.0, lo_open=True)


@dataclass(frozen=True)
class Connectivity:
    """Pairwise connectivity: every pair at most ``max_separation_m`` apart (the paper: 1.5 m)."""

    max_separation_m: float = spec(1.5, lo=0.0, lo_open=True)


@dataclass(frozen=True)
class ObstacleClearance:
    """Every agent's centre at least ``clearance_m`` outside every obstacle's radius."""

    clearance_m: float = spec(0.1, lo=0.0)


@dataclass(frozen=True)
class Boundary:
    """Every agent's centre at least ``margin_m`` inside the workspace boundary B."""

    margin_m: float = spec(0.0, lo=0.0)


@dataclass(frozen=True)
class Constraints:
    """The geometric safe zone Z. A constraint left out (or set to null) is not enforced."""

    collision: Collision | None = None
    connectivity: Connectivity | None = None
    obstacle: ObstacleClearance | None = None
    boundary: Boundary | None = None

    def __post_init__(self) -> None:
        if self.collision and self.connectivity:
            if self.collision.min_separation_m >= self.connectivity.max_separation_m:
                raise ConfigError(
                    "collision.min_separation_m",
                    f"{self.collision.min_separation_m} must be below "
                    f"connectivity.max_separation_m ({self.connectivity.max_separation_m})",
                )


@dataclass(frozen=True)
class Actions:
    """Bounds of each agent's action: forward speed ``v`` (m/s) and turn rate ``omega`` (rad/s).

    Both ranges must contain 0, since stopping is the safe command of the watchdog and the shield.
    """

    v: Vec2 = spec((0.0, 0.5), doc="[min, max] forward speed, m/s")
    omega: Vec2 = spec((-1.5, 1.5), doc="[min, max] turn rate, rad/s")

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("v", self.v), ("omega", self.omega)):
            if not lo <= 0.0 <= hi or lo == hi:
                raise ConfigError(
                    name, f"range [{lo}, {hi}] must contain 0 (stopping is the safe command)"
                )

    @property
    def low(self) -> np.ndarray:
        """Per-agent lower bound ``[v_min, omega_min]``."""
        return np.array([self.v[0], self.omega[0]])

    @property
    def high(self) -> np.ndarray:
        """Per-agent upper bound ``[v_max, omega_max]``."""
        return np.array([self.v[1], self.omega[1]])


@dataclass(frozen=True)
class Episodes:
    """How many episodes to fly, how long each may last, and whether leaving B ends one.

    These are the task's termination rules (``flightlab/task.py``): the control loop, training,
    the gymnasium environment and training from recorded flights all apply them.
    """

    count: int = spec(1, lo=1, hi=1_000_000)
    max_steps: int = spec(300, lo=1, hi=10_000_000)
    #: End an episode when an agent leaves the workspace B (after the -c_n reward).
    terminate_outside: bool = True


@dataclass(frozen=True)
class Reward:
    """The paper's reward constants (section IV-A).

    ``-c_n`` when any agent is outside B; ``c_p / sum(d_i)`` while not every agent is within
    ``delta_m`` of its goal; ``r_goal - c_t * t_step`` once all are.
    """

    c_n: float = spec(10.0, lo=0.0, lo_open=True, doc="penalty for leaving B")
    c_p: float = spec(0.1, lo=0.0, lo_open=True, doc="progress reward numerator, m")
    delta_m: float = spec(0.1, lo=0.0, lo_open=True, doc="goal proximity, m")
    r_goal: float = spec(100.0, lo=0.0, lo_open=True, doc="reward for all agents at goal")
    c_t: float = spec(0.1, lo=0.0, doc="cost per step taken to reach the goals")


@dataclass(frozen=True)
class WatchdogLimits:
    """Limits the watchdog enforces every tick (see ``safety/watchdog.py`` for the responses)."""

    #: A tick whose compute time exceeds the period by this factor is an overrun.
    overrun_factor: float = spec(1.0, lo=0.0, lo_open=True)
    #: This many consecutive overruns end the flight (land); fewer only warn.
    max_consecutive_overruns: int = spec(5, lo=1)
    #: State older than this (s) holds a safe command for the tick.
    stale_hold_s: float = spec(0.2, lo=0.0, lo_open=True)
    #: State older than this (s) ends the flight (land).
    stale_land_s: float = spec(1.0, lo=0.0, lo_open=True)
    #: An agent this far (m) outside B trips the geofence: stop and land.
    geofence_margin_m: float = spec(0.3, lo=0.0)
    #: Battery below this (V) lands the vehicles gracefully.
    battery_warn_v: float = spec(3.8, lo=0.0)
    #: Battery below this (V) stops immediately.
    battery_critical_v: float = spec(3.7, lo=0.0)
    #: Deadlock detection (``flightlab/deadlock.py``), s: the episode ends with outcome
    #: ``deadlock`` when over this window no agent away from its goal got
    #: ``deadlock_progress_m`` closer to it while the safety chain kept rewriting (on at least
    #: half of the window's ticks) the proposals of agents that steadily asked for that much
    #: progress. The vehicles hover as at any episode's end; the flight goes on to the next
    #: episode. 0: off.
    deadlock_window_s: float = spec(5.0, lo=0.0)
    #: The least progress toward a goal over the window that counts, m (also the least progress
    #: an agent's proposals must ask for over the window to count as blocked).
    deadlock_progress_m: float = spec(0.05, lo=0.0, lo_open=True)

    def __post_init__(self) -> None:
        if self.stale_land_s < self.stale_hold_s:
            raise ConfigError("stale_land_s", "must be at least stale_hold_s")
        if self.battery_critical_v > self.battery_warn_v:
            raise ConfigError("battery_critical_v", "must not exceed battery_warn_v")


@dataclass(frozen=True)
class Policy:
    """The policy to fly (see ``flightlab/policies.py``).

    ``goto``: go-to-goal. ``expert``: go-to-goal that circles around nearby agents and obstacles
    (the nominal control of the expert demonstrations). ``random``: uniform in the bounds.
    ``hazard``: full speed at the nearest other agent or obstacle (to attack the safety chain).
    """

    type: Literal["goto", "expert", "random", "hazard"] = "goto"
    #: goto/expert: forward speed per metre of distance to the goal, 1/s.
    k_v: float = spec(1.0, lo=0.0, lo_open=True)
    #: goto/expert/hazard: turn rate per radian of heading error, 1/s.
    k_omega: float = spec(2.0, lo=0.0, lo_open=True)
    #: expert: weight of the circulation around hazards, as a fraction of the top speed.
    avoid_gain: float = spec(1.0, lo=0.0)
    #: expert: distance beyond a hazard's keep-out radius where circulation starts, m.
    avoid_range_m: float = spec(0.5, lo=0.0, lo_open=True)


@dataclass(frozen=True)
class PassthroughLayer:
    """A layer that never changes the action (a placeholder slot in the chain)."""

    layer: Literal["passthrough"] = "passthrough"


@dataclass(frozen=True)
class BoundsLayer:
    """Clip the proposed action into the mission's action bounds, recording when it had to."""

    layer: Literal["bounds"] = "bounds"


@dataclass(frozen=True)
class LearnedCbf:
    """Hyperparameters of the learned CBF (``safety/learned.py``), with the paper's names.

    Sets live in the feature space of a pair of agents: the relative position of their look-ahead
    points, z = p~_j - p~_i (m). Distances there are measured in the ``p_norm``.
    """

    #: Margin demanded on the safe expert states: h >= gamma_safe.
    gamma_safe: float = spec(0.05, lo=0.0, lo_open=True)
    #: Margin demanded on the layer samples: h <= -gamma_unsafe.
    gamma_unsafe: float = spec(0.05, lo=0.0, lo_open=True)
    #: Margin demanded of the derivative condition on expert pairs, 1/s.
    gamma_exp: float = spec(0.01, lo=0.0, lo_open=True)
    #: Weight of the regulariser |theta|^2.
    lambda_theta: float = spec(1e-5, lo=0.0)
    #: Weights of the hinge terms T_s, T_u, T_e (means over their sets).
    lambda_s: float = spec(1.0, lo=0.0)
    lambda_u: float = spec(1.0, lo=0.0)
    lambda_e: float = spec(1.0, lo=0.0)
    #: Radius of the balls around expert states whose union is D, m.
    eps: float = spec(0.1, lo=0.0, lo_open=True)
    #: Width of the layer L outside D, m.
    sigma: float = spec(0.5, lo=0.0, lo_open=True)
    #: Spacing of the net X_L sampled from L (eps_bar), m.
    eps_bar: float = spec(0.04, lo=0.0, lo_open=True)
    #: The p of the p-norm balls (1, 2 or a large number for the max norm).
    p_norm: float = spec(2.0, lo=1.0)
    #: Prior Lipschitz bound L_h used to pick X_bar_safe before the fit, 1/m (checked after).
    lipschitz_h: float = spec(2.0, lo=0.0, lo_open=True)
    #: Look-ahead distance of the features, m (the same as the filter's).
    lookahead_m: float = spec(0.05, lo=0.0, hi=1.0)
    #: Hidden layer widths of the MLP (tanh).
    hidden: tuple[int, ...] = (32, 32)

    def __post_init__(self) -> None:
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise ConfigError("hidden", f"widths must be at least 1, got {list(self.hidden)}")

    #: Input scale of the network, 1/m (features are multiplied by it): sharper h for larger.
    feature_scale: float = spec(3.0, lo=0.0, lo_open=True)
    #: Adam learning rate.
    lr: float = spec(1e-2, lo=0.0, lo_open=True)
    #: Full-batch epochs of the first fit, and of each refit from the previous parameters.
    epochs: int = spec(600, lo=1)
    refit_epochs: int = spec(300, lo=1)
    #: Seed of the sampling and of the initial weights.
    seed: int = spec(0, lo=0)
    #: Held-out share of the expert episodes, for the report.
    holdout: float = spec(0.2, lo=0.0, hi=0.9)
    #: Aggregation: most recent runtime (state, action) pairs kept in X_RL.
    window: int = spec(20000, lo=1)
    #: Aggregation: a pair is near a constraint when its margin is in (0, near_m], m.
    near_m: float = spec(0.3, lo=0.0, lo_open=True)
    #: Aggregation: least cosine between the pair's feature velocity and the inward normal.
    align_min: float = spec(0.5, lo=-1.0, hi=1.0)
    #: Aggregation: the inward normal is grad h of the current learned h (``learned``, the
    #: paper's rule) or of the violated-first true constraint (``constraint``).
    align_with: Literal["learned", "constraint"] = "learned"
    #: Aggregation: pairs with an agent closer than this to B are left out, m.
    boundary_skip_m: float = spec(0.2, lo=0.0)
    #: Aggregation: at most this many selected pairs per refit.
    max_selected: int = spec(5000, lo=1)


@dataclass(frozen=True)
class CbfLayer:
    """The CBF-QP filter (``safety/cbf.py``) over the mission's analytic barriers."""

    layer: Literal["cbf"] = "cbf"
    #: Which barrier: ``analytic`` (the geometric safe zone on look-ahead points) or ``learned``
    #: (the learned pairwise h of ``checkpoint`` for collision and connectivity, analytic rows
    #: for obstacles and the boundary).
    barrier: Literal["analytic", "learned"] = "analytic"
    #: The learned CBF checkpoint (``flightlab cbf fit``), relative to the working directory.
    checkpoint: str | None = None
    #: Distance of the look-ahead point ahead of each agent, m (see ``safety/barriers.py``).
    lookahead_m: float = spec(0.05, lo=0.0, lo_open=True, hi=1.0)
    #: The extended class-K function alpha: ``linear`` (gain h) or ``cubic`` (gain h^3).
    alpha: Literal["linear", "cubic"] = "linear"
    #: Gain of alpha, 1/s (linear) or 1/(s m^2) (cubic).
    alpha_gain: float = spec(2.0, lo=0.0, lo_open=True)
    #: Weight of the squared slack of the relaxed QP (solved only when the hard one is
    #: infeasible), in units of the scaled inputs (see ``safety/cbf.py``).
    slack_weight: float = spec(100.0, lo=0.0, lo_open=True, hi=1e4)
    #: Deadlock resolution by circulation (see ``safety/cbf.py``): where the proposal runs into
    #: a row that couples agents, the QP's reference gets that blocked look-ahead speed times
    #: this gain, turned clockwise about the neighbour, so that agents pushing into each other
    #: pass on one side instead of stopping for good. Dimensionless; 0 turns it off (the plain
    #: minimal-change QP). Only the objective changes, never the constraints.
    circulation_gain: float = spec(1.0, lo=0.0, hi=10.0)
    #: Add the sampled-data margin (``safety.barriers.sampled_data_margin``) to every analytic
    #: row, so that h stays >= 0 at every tick of the loop, not only in continuous time.
    sampled_margin: bool = True
    #: Observation latency plus actuation lag of the plant that the margin covers, s (the sim's
    #: ``latency_s + lag_tau_s``; a Crazyflie's log period plus its tracking lag).
    delay_s: float = spec(0.0, lo=0.0, hi=1.0)
    #: Which rows enter the QP: ``sparse``, only those that can bind (pairs of agents close
    #: enough to collide, or far enough to lose each other, and agents near an obstacle or the
    #: boundary; found with a k-d tree, see ``docs/safety-chain.md``), or ``dense``, every row
    #: (every pair of agents). Both give the same action (tested); sparse grows with the agents,
    #: dense with the pairs. The learned barrier always flies dense.
    pairs: Literal["sparse", "dense"] = "sparse"


@dataclass(frozen=True)
class ShieldLayer:
    """The predictive shield (``safety/shield.py``): H-step look-ahead with resampling."""

    layer: Literal["shield"] = "shield"
    #: Look-ahead horizon H, steps.
    horizon: int = spec(10, lo=1, hi=1000)
    #: Standard deviation of the resampling noise, as a fraction of each input's range.
    noise_std: float = spec(0.3, lo=0.0)
    #: Candidates tried before falling back to stopping every agent.
    max_tries: int = spec(64, lo=1, hi=100_000)
    #: Seed of the resampling noise (default: the mission's seed).
    seed: int | None = None
    #: Which pairs the look-ahead checks: ``sparse``, only pairs that can collide (or lose each
    #: other) within the horizon, or ``dense``, every pair. Both accept the same candidates.
    pairs: Literal["sparse", "dense"] = "sparse"


LAYER_TYPES: dict[str, type] = {
    "passthrough": PassthroughLayer,
    "bounds": BoundsLayer,
    "cbf": CbfLayer,
    "shield": ShieldLayer,
}
LayerSpec = PassthroughLayer | BoundsLayer | CbfLayer | ShieldLayer


@dataclass(frozen=True)
class Safety:
    """The safety chain: layers applied in order to the policy's proposal, before the watchdog."""

    chain: tuple[LayerSpec, ...] = (BoundsLayer(),)


@dataclass(frozen=True)
class SimFaults:
    """Fault knobs of the simulated plant, for exercising the watchdog. Times are sim seconds."""

    #: Agent the link and state faults apply to (the battery knobs apply to every agent).
    agent: int = spec(0, lo=0)
    #: From this time on the agent's link is reported lost and its observations stop.
    link_lost_at_s: float | None = None
    #: From this time on the agent's state stops updating (stale estimate), the link stays up.
    state_frozen_at_s: float | None = None
    #: Battery voltage at take-off, V.
    battery_start_v: float = spec(4.1, lo=0.0)
    #: Battery drain while flying, V/s.
    battery_drain_v_per_s: float = spec(0.0, lo=0.0)


@dataclass(frozen=True)
class Sim:
    """The simulated plant. Every fidelity knob is off by default."""

    #: ``lockstep``: step once per command, as fast as possible; ``realtime``: paced by the clock.
    mode: Literal["lockstep", "realtime"] = "lockstep"
    #: Time constant of a first-order lag on the tracking of (v, omega), s; 0 = none.
    lag_tau_s: float = spec(0.0, lo=0.0)
    #: Standard deviation of position noise on observations, m.
    pos_noise_m: float = spec(0.0, lo=0.0)
    #: Standard deviation of heading noise on observations, rad.
    heading_noise_rad: float = spec(0.0, lo=0.0)
    #: Observation latency, s (rounded to whole steps).
    latency_s: float = spec(0.0, lo=0.0, hi=10.0)
    #: Probability that an agent's observation is not refreshed in a step.
    dropout_prob: float = spec(0.0, lo=0.0, hi=0.99)
    faults: SimFaults = SimFaults()


@dataclass(frozen=True)
class CrazyflieConfig:
    """How the Crazyflie backend flies (``drivers/crazyflie.py``); the sim ignores it.

    The unicycle command ``(v, omega)`` becomes, per ``setpoint_mode``: ``hover``, a hover
    setpoint (body-frame forward speed ``vx = v`` m/s, ``vy = 0``, yaw rate ``degrees(omega)``
    deg/s counter-clockwise, height ``flight_height_m``); or ``velocity_world``, a world-frame
    velocity ``v`` along the heading at mid-step (see the backend), the same yaw rate, ``vz = 0``.
    """

    #: Height of flight above the floor, m (take-off target and every setpoint's height).
    flight_height_m: float = spec(0.5, lo=0.05, hi=3.0)
    #: Duration of the high-level commander's take-off and landing, s.
    takeoff_duration_s: float = spec(2.0, lo=0.1, hi=20.0)
    land_duration_s: float = spec(2.0, lo=0.1, hi=20.0)
    #: Speed of the high-level moves that bring the vehicles to their starts, m/s and rad/s.
    transit_speed_m_s: float = spec(0.3, lo=0.0, lo_open=True, hi=2.0)
    transit_yaw_rate_rad_s: float = spec(1.0, lo=0.0, lo_open=True, hi=6.0)
    #: A vehicle this close to its start (m, rad) counts as there.
    start_tolerance_m: float = spec(0.05, lo=0.0, lo_open=True)
    start_tolerance_rad: float = spec(0.1, lo=0.0, lo_open=True)
    #: ``hover`` (body-frame velocity at a fixed height) or ``velocity_world``.
    setpoint_mode: Literal["hover", "velocity_world"] = "hover"
    #: Period of the telemetry log block (state estimate, battery, supervisor), ms; the firmware
    #: counts in units of 10 ms.
    log_period_ms: int = spec(10, lo=10, hi=2550)
    #: Connecting every vehicle (link, TOCs, parameter values) must finish within this, s.
    connect_timeout_s: float = spec(10.0, lo=0.1, hi=120.0)
    #: After the estimator reset, the position estimate must settle within this, s.
    estimate_timeout_s: float = spec(10.0, lo=0.1, hi=120.0)
    #: No telemetry for this long (s) and the link counts as lost.
    link_timeout_s: float = spec(0.5, lo=0.02, hi=10.0)
    #: Directory of cflib's TOC cache (``~`` expands; relative paths from the working directory;
    #: null: no cache).
    cache_dir: str | None = "~/.cache/flightlab/cflib-toc"
    #: Arm through the supervisor before take-off (firmware with CRTP protocol 12 or later;
    #: older firmware gets cflib's legacy arming request).
    arm: bool = True
    #: Send the supervisor's emergency-stop keepalive (the firmware then stops the motors 1 s
    #: after the keepalives stop, also after a clean landing: reboot before the next flight).
    estop_watchdog: bool = False
    #: Extra parameters set after connecting: a list of ``[group.name, value]``.
    params: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if self.log_period_ms % 10:
            raise ConfigError(
                "log_period_ms",
                f"must be a multiple of 10 ms (the firmware's unit), got {self.log_period_ms}",
            )
        if self.link_timeout_s < 2e-3 * self.log_period_ms:
            raise ConfigError(
                "link_timeout_s",
                f"{self.link_timeout_s} s is less than two log periods "
                f"({2e-3 * self.log_period_ms} s); raise it or shorten log_period_ms",
            )
        for k, (name, _) in enumerate(self.params):
            if name.count(".") != 1 or not all(name.split(".")):
                raise ConfigError(
                    f"params[{k}]",
                    f"{short_repr(name)} must be a parameter name like 'group.name'",
                )


@dataclass(frozen=True)
class Telemetry:
    """What the flight shows and records."""

    #: Print a progress line on long runs.
    progress: bool = True
    #: Seconds of wall time between commits of the flight records (at most this much is lost).
    commit_every_s: float = spec(1.0, lo=0.0, lo_open=True, hi=60.0)
    #: Rerun: rate of the world view (positions, headings, radii, links), Hz; at most the
    #: control rate is used (the time series are logged every tick regardless).
    rerun_world_hz: float = spec(30.0, lo=0.0, lo_open=True, hi=1000.0)
    #: Rerun: flight time gathered before the per-tick data is sent in one batch
    #: (``send_columns``), s; a live viewer lags the flight by at most this.
    rerun_batch_s: float = spec(0.2, lo=0.0, lo_open=True, hi=10.0)
    #: Rerun: length of the trail drawn behind each agent, s of flight time.
    rerun_trail_s: float = spec(5.0, lo=0.0, hi=600.0)


@dataclass(frozen=True)
class TD3Config:
    """TD3 hyperparameters (the mission's ``td3`` section)."""

    #: Discount factor gamma.
    gamma: float = spec(0.99, lo=0.0, hi=1.0)
    #: Soft target update rate tau.
    tau: float = spec(0.005, lo=0.0, lo_open=True, hi=1.0)
    #: Adam learning rates of the actor and of the critics.
    actor_lr: float = spec(1e-4, lo=0.0, lo_open=True)
    critic_lr: float = spec(1e-3, lo=0.0, lo_open=True)
    #: Mini-batch size of each gradient update.
    batch_size: int = spec(256, lo=1)
    #: Hidden layer widths of the actor and of each critic.
    hidden: tuple[int, ...] = (64, 64)

    #: Std of the target policy smoothing noise sigma~ (in the [-1, 1] action space).
    policy_noise: float = spec(0.1, lo=0.0)
    #: Clip c of the smoothing noise.
    noise_clip: float = spec(0.5, lo=0.0)
    #: Critic updates per actor (and target) update.
    policy_delay: int = spec(2, lo=1)
    #: Std of the Gaussian exploration noise added to the actor's action while training.
    exploration_noise: float = spec(0.1, lo=0.0)
    #: Correlation rho of that noise from one step to the next: n_t = rho n_(t-1) + sqrt(1 -
    #: rho^2) sigma eps_t, an AR(1) (Ornstein-Uhlenbeck) process of std sigma. 0: independent
    #: per step (the paper's TD3); near 1: sustained deviations over 1/(1 - rho) steps, such as
    #: one agent giving way to the other for a while.
    exploration_correlation: float = spec(0.0, lo=0.0, hi=0.999)
    #: Replay buffer capacity, transitions.
    buffer_size: int = spec(200_000, lo=1)
    #: Environment steps of uniformly random actions before learning starts.
    learning_starts: int = spec(5_000, lo=0)
    #: Gradient updates per environment step (update-to-data ratio).
    utd: float = spec(1.0, lo=0.0, hi=64.0)
    #: Which action of a stored transition the critic learns Q of: ``executed`` (after the
    #: safety chain) or ``proposed`` (the policy's own output; the chain is then part of the
    #: environment). See flightlab/td3/buffer.py.
    learn_from: str = "executed"
    #: Weight beta of the actor's intervention term: on transitions where the safety chain
    #: changed the proposal, beta * mean|Q| * ||pi(s) - executed||^2 is added to the actor's loss
    #: (TD3+BC's form, Fujimoto & Gu 2021), so the actor learns to propose what the chain lets
    #: through and its proposals stay where the critic has data. 0: plain TD3.
    intervention_bc: float = spec(0.0, lo=0.0)
    #: Weight lambda of lambda * mean(u^2) over the actor's pre-tanh outputs u, added to its
    #: loss: keeps the tanh out of saturation, where its gradient vanishes (an actor whose v sits
    #: at its bound 0, tanh at -1, gets no gradient to move again). 0: plain TD3.
    actor_preact_penalty: float = spec(0.0, lo=0.0)
    #: Weight of the same behaviour-cloning term on the expert's demonstration transitions
    #: (TD3+BC on P_dem; not the paper's method): they are kept in the replay buffer for good,
    #: and the actor is pulled toward the expert's action there, so TD3 improves on the expert
    #: where its critic says so instead of unlearning it while the critic is still wrong.
    #: Needs ``training.replay_demos``; see also ``training.pretrain_updates``. 0: plain TD3.
    demo_bc: float = spec(0.0, lo=0.0)
    #: Compile the update with torch.compile (inductor; needs a C++ compiler): the same
    #: arithmetic, fused into a few kernels, after a one-off compile of tens of seconds per
    #: process (cached on disk). See bench/bench_td3.py for what it buys.
    compile: bool = False

    def __post_init__(self) -> None:
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise ConfigError("hidden", f"widths must be at least 1, got {list(self.hidden)}")
        if self.learn_from not in ("executed", "proposed"):
            raise ConfigError(
                "learn_from", f"must be executed or proposed, got {short_repr(self.learn_from)}"
            )


@dataclass(frozen=True)
class Training:
    """How ``flightlab train`` flies and learns (see ``flightlab/train.py``)."""

    #: Simulated environments stepped together (vectorised, lockstep).
    n_envs: int = spec(4, lo=1, hi=256)
    #: Episodes per flight batch; the policy and the CBF change only between batches.
    batch_episodes: int = spec(20, lo=1)
    #: Deterministic evaluation episodes at the end of training.
    eval_episodes: int = spec(20, lo=1)
    #: Expert episodes recorded as P_dem for the initial learned CBF (arms cbf, cbf+shield).
    demo_episodes: int = spec(10, lo=1)
    #: Start-pose noise of those demonstrations, m and rad.
    demo_start_noise_m: float = spec(0.3, lo=0.0)
    demo_start_heading_rad: float = spec(0.6, lo=0.0)
    #: Each demonstration agent's top speed is scaled by a factor in [1 - spread, 1] per episode,
    #: so P_dem covers relative positions beyond agents moving in lockstep (the learned CBF's
    #: safe set is where the data is).
    demo_speed_spread: float = spec(0.6, lo=0.0, hi=0.9)
    #: Seed every arm's replay buffer with the transitions of those demonstrations (the reward
    #: of the paper is nearly flat far from the goals; the expert's episodes show TD3 the goal
    #: reward from the first batch). The same for every arm, so arms differ by their chain only.
    replay_demos: bool = True
    #: Batches between refits of the learned CBF with P_RL (0: never refit).
    refit_every: int = spec(5, lo=0)
    #: Window of training episodes over which the success rate is judged (90 % threshold).
    success_window: int = spec(20, lo=1)
    #: Start-pose noise of the training episodes, m and rad (0: always the mission's starts).
    #: Evaluation flies the mission's own starts. A perturbed start is used only where every
    #: barrier of the arm's chain is non-negative, so no episode starts outside the safe set.
    start_noise_m: float = spec(0.0, lo=0.0)
    start_heading_rad: float = spec(0.0, lo=0.0)
    #: The same for the evaluation episodes (the same seeded draw for every actor evaluated).
    eval_start_noise_m: float = spec(0.1, lo=0.0)
    eval_start_heading_rad: float = spec(0.2, lo=0.0)
    #: Start TD3 from the expert (not the paper's method, which starts from scratch): before the
    #: first flight batch, this many behaviour-cloning steps fit the actor to the demonstrations'
    #: actions (mini-batches of ``td3.batch_size``, squared error summed over the action's
    #: components in the [-1, 1] action space and averaged over the batch, Adam at
    #: ``pretrain_lr``), then as many critic-only TD3 updates on the replay buffer
    #: (the demonstrations) evaluate that actor, so the first actor updates follow a critic that
    #: has seen what the expert's actions are worth. 0: off. Needs ``replay_demos``; set
    #: ``td3.learning_starts: 0`` with it, or the first batches fly random actions instead.
    pretrain_updates: int = spec(0, lo=0)
    #: Adam learning rate of the behaviour-cloning steps.
    pretrain_lr: float = spec(1e-3, lo=0.0, lo_open=True)

    def __post_init__(self) -> None:
        if self.pretrain_updates and not self.replay_demos:
            raise ConfigError(
                "pretrain_updates",
                "needs replay_demos: true (it learns from the demonstrations in the replay "
                "buffer); set replay_demos: true or pretrain_updates: 0",
            )


@dataclass(frozen=True)
class Mission:
    """A whole mission, validated. Build it with :func:`load_mission` or :func:`mission_from_data`."""

    #: Also the stem of the run directories' names.
    name: str = spec(max_len=64)
    agents: tuple[Agent, ...] = spec(max_len=MAX_AGENTS)
    #: Saved with every run (in ``mission.json``, the records and the recording).
    description: str = spec("(no description)", max_len=1000)
    #: Seed of every random draw of a flight; below 2^32 (torch.manual_seed fails from 2^64).
    seed: int = spec(0, lo=0, hi=2**32 - 1)
    rate_hz: float = spec(20.0, lo=0.0, lo_open=True, hi=1000.0)
    episodes: Episodes = Episodes()
    workspace: Workspace = Workspace()
    obstacles: tuple[Obstacle, ...] = spec((), max_len=1000)
    constraints: Constraints = Constraints()
    actions: Actions = Actions()
    reward: Reward = Reward()
    watchdog: WatchdogLimits = WatchdogLimits()
    policy: Policy = Policy()
    safety: Safety = Safety()
    sim: Sim = Sim()
    crazyflie: CrazyflieConfig = CrazyflieConfig()
    telemetry: Telemetry = Telemetry()
    learned_cbf: LearnedCbf = LearnedCbf()
    td3: TD3Config = TD3Config()
    training: Training = Training()

    def __post_init__(self) -> None:
        _check_geometry(self)
        _check_chain(self)
        if self.td3.demo_bc > 0 and not self.training.replay_demos:
            raise ConfigError(
                "td3.demo_bc",
                "needs training.replay_demos: true (the term acts on the demonstrations in the "
                "replay buffer); set it, or demo_bc: 0",
            )
        if 0.0 < self.watchdog.deadlock_window_s < self.dt_s:
            raise ConfigError(
                "watchdog.deadlock_window_s",
                f"{self.watchdog.deadlock_window_s} s is shorter than one control period "
                f"({self.dt_s} s); give at least one period, or 0 to turn detection off",
            )
        if self.sim.latency_s >= self.watchdog.stale_hold_s:
            raise ConfigError(
                "sim.latency_s",
                f"{self.sim.latency_s} s is at least watchdog.stale_hold_s "
                f"({self.watchdog.stale_hold_s} s): every tick would hold; lower the latency "
                "or raise the limit",
            )
        if 1e-3 * self.crazyflie.log_period_ms >= self.watchdog.stale_hold_s:
            raise ConfigError(
                "crazyflie.log_period_ms",
                f"{self.crazyflie.log_period_ms} ms is at least watchdog.stale_hold_s "
                f"({self.watchdog.stale_hold_s} s): states would go stale between log packets; "
                "shorten the period or raise the limit",
            )
        for k, layer in enumerate(self.safety.chain):
            if isinstance(layer, CbfLayer) and layer.barrier == "learned" and not layer.checkpoint:
                raise ConfigError(
                    f"safety.chain[{k}].checkpoint",
                    "a learned barrier needs a checkpoint (make one with 'flightlab cbf fit')",
                )

    @property
    def n_agents(self) -> int:
        """Number of agents N."""
        return len(self.agents)

    @property
    def dt_s(self) -> float:
        """Control period, s."""
        return 1.0 / self.rate_hz

    @property
    def starts(self) -> np.ndarray:
        """Start poses, shape ``(N, 3)``."""
        return np.array([a.start for a in self.agents], dtype=float)

    @property
    def goals(self) -> np.ndarray:
        """Goal positions, shape ``(N, 2)``."""
        return np.array([a.goal for a in self.agents], dtype=float)

    def replace(self, **changes: Any) -> Mission:
        """A copy with some fields changed, validated again by every rule of the schema.

        The copy is rebuilt from its plain data, so a changed sub-config's ranges are checked
        too (``dataclasses.replace`` of a frozen sub-config checks none).
        """
        data = self.to_data()
        data.update({k: to_data(v) for k, v in changes.items()})
        return mission_from_data(data)

    def to_data(self) -> dict[str, Any]:
        """The fully resolved mission as plain data (saved with every run)."""
        return to_data(self)


def _check_geometry(m: Mission) -> None:
    if not m.agents:
        raise ConfigError("agents", "at least one agent is required")
    names = [a.name for a in m.agents]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise ConfigError(
                join(join("agents", i), "name"), f"duplicate agent name {short_repr(name)}"
            )
    c = m.constraints
    margin = c.boundary.margin_m if c.boundary else 0.0
    clearance = c.obstacle.clearance_m if c.obstacle else 0.0
    for i, a in enumerate(m.agents):
        for key, p in (("start", a.start[:2]), ("goal", a.goal)):
            path = join(join("agents", i), key)
            if not m.workspace.contains(p, margin):
                raise ConfigError(
                    path,
                    f"{list(p)} lies outside the workspace x {list(m.workspace.x)}, "
                    f"y {list(m.workspace.y)} (margin {margin} m); move it inside",
                )
            for k, ob in enumerate(m.obstacles):
                d = math.dist(p, ob.centre)
                if d < ob.radius_m + clearance:
                    raise ConfigError(
                        path,
                        f"{list(p)} is {d:.3f} m from obstacles[{k}] (centre {list(ob.centre)}), "
                        f"inside its radius {ob.radius_m} m + clearance {clearance} m; move it out",
                    )
    for (_, a), (j, b) in itertools.combinations(enumerate(m.agents), 2):
        for key, pa, pb in (("start", a.start[:2], b.start[:2]), ("goal", a.goal, b.goal)):
            d = math.dist(pa, pb)
            if c.collision and d < c.collision.min_separation_m:
                raise ConfigError(
                    join(join("agents", j), key),
                    f"{a.name} and {b.name} {key}s are {d:.3f} m apart, below "
                    f"constraints.collision.min_separation_m ({c.collision.min_separation_m}); "
                    "move them apart",
                )
            if c.connectivity and d > c.connectivity.max_separation_m:
                raise ConfigError(
                    join(join("agents", j), key),
                    f"{a.name} and {b.name} {key}s are {d:.3f} m apart, beyond "
                    f"constraints.connectivity.max_separation_m "
                    f"({c.connectivity.max_separation_m}); move them closer",
                )
    if m.sim.faults.agent >= len(m.agents):
        raise ConfigError(
            "sim.faults.agent", f"must name one of the {len(m.agents)} agents (0-based)"
        )


def _check_chain(m: Mission) -> None:
    """A CBF layer's look-ahead tightening must leave a safe set, and the starts must lie in it."""
    c = m.constraints
    for k, layer in enumerate(m.safety.chain):
        if not isinstance(layer, CbfLayer) or layer.barrier != "analytic":
            continue
        path = f"safety.chain[{k}].lookahead_m"
        l2 = 2.0 * layer.lookahead_m
        if c.collision and c.connectivity and m.n_agents > 1:
            if c.connectivity.max_separation_m - l2 <= c.collision.min_separation_m + l2:
                raise ConfigError(
                    path,
                    f"{layer.lookahead_m} m leaves no separation between d_min + 2l and d_max - 2l; "
                    "use a shorter look-ahead",
                )
        ws = m.workspace
        shrink = 2.0 * ((c.boundary.margin_m if c.boundary else 0.0) + layer.lookahead_m)
        if c.boundary and (ws.x[1] - ws.x[0] <= shrink or ws.y[1] - ws.y[0] <= shrink):
            raise ConfigError(path, "the workspace shrunk by margin + look-ahead is empty")
        from safety.barriers import LookaheadBarriers

        h, _ = LookaheadBarriers(m, layer.lookahead_m).evaluate(m.starts)
        if len(h) and h.min() < 0.0:
            bad = LookaheadBarriers(m, layer.lookahead_m).labels[int(np.argmin(h))]
            raise ConfigError(
                "agents",
                f"a start violates the CBF's barrier {bad} (by {-h.min():.3f} m with look-ahead "
                f"{layer.lookahead_m} m, safety.chain[{k}]): the filter would start outside its "
                "safe set; move the start or turn it away",
            )


def parse_safety(data: Any) -> Safety:
    """The ``safety`` section alone, validated (each chain entry by its ``layer`` key's class).

    The cross-checks against the rest of the mission (starts inside a CBF's safe set) run when the
    whole :class:`Mission` is built.
    """
    if not isinstance(data, dict) or "chain" not in data:
        return parse(Safety, data, "safety")
    chain = data["chain"]
    if not isinstance(chain, list):
        raise ConfigError("safety.chain", f"must be a list of layers, got {short_repr(chain)}")
    layers = []
    for i, entry in enumerate(chain):
        path = join("safety.chain", i)
        if not isinstance(entry, dict) or "layer" not in entry:
            raise ConfigError(
                path, f"must be a mapping with a 'layer' key, got {short_repr(entry)}"
            )
        kind = entry["layer"]
        if not isinstance(kind, str) or kind not in LAYER_TYPES:
            raise ConfigError(
                join(path, "layer"),
                f"unknown layer {short_repr(kind)}; known: {', '.join(LAYER_TYPES)}",
            )
        layers.append(parse(LAYER_TYPES[kind], entry, path))
    rest = {k: v for k, v in data.items() if k != "chain"}
    return dataclasses.replace(parse(Safety, rest, "safety"), chain=tuple(layers))


@dataclass(frozen=True)
class Override:
    """A command-line value that replaces one field of a mission file before it is validated.

    ``path`` is the field's dotted path (``episodes.count``); ``value`` is its new plain value,
    or a function from the file's plain value there (``None`` where the file leaves it out) to
    the new one. ``text`` is the value as typed, for messages.
    """

    flag: str
    path: str
    value: Any
    text: str = ""

    @property
    def shown(self) -> str:
        """The flag as typed, for example ``--chain cbf+shield``."""
        return f"{self.flag} {self.text}" if self.text else self.flag

    def apply(self, data: dict[str, Any]) -> dict[str, Any]:
        """``data`` with this override applied (the mappings on the path copied, not changed)."""
        *parents, last = self.path.split(".")
        out = dict(data)
        node = out
        for key in parents:
            child = node.get(key)
            if child is None:
                child = {}
            if not isinstance(child, dict):
                return out  # the file's own value is wrong here: validation reports it
            node[key] = child = dict(child)
            node = child
        node[last] = self.value(node.get(last)) if callable(self.value) else self.value
        return out

    def covers(self, path: str) -> bool:
        """Whether the field at ``path`` is this override's or lies inside it."""
        return path == self.path or path.startswith((self.path + ".", self.path + "["))


def _validate(data: dict[str, Any]) -> Mission:
    rest = {k: v for k, v in data.items() if k != "safety"}
    mission = parse(Mission, rest, "")
    if "safety" in data:
        mission = dataclasses.replace(mission, safety=parse_safety(data["safety"]))
    return mission


def mission_from_data(
    data: Any, source: str | None = None, overrides: Sequence[Override] = ()
) -> Mission:
    """Validate plain data (as loaded from YAML) into a :class:`Mission`.

    ``overrides`` are applied first, and the result is validated once, so a command-line value
    passes the rules of the field it replaces and the cross-checks see what will be flown. An
    error in an overridden field names the flag; one that only the overrides cause (a start
    outside the CBF of ``--chain cbf``) names the file and the flags.
    """
    try:
        if not isinstance(data, dict):
            raise ConfigError("", "the file must hold a mapping (key: value lines) at the top")
        given = data
        for o in overrides:
            data = o.apply(data)
    except ConfigError as err:
        raise err.with_source(source) if source else err from None
    try:
        return _validate(data)
    except ConfigError as err:
        if not overrides:
            raise err.with_source(source) if source else err from None
        for o in overrides:
            if o.covers(err.path) and not callable(o.value):
                raise ConfigError(o.flag, f"{err.path}: {err.problem}") from None
        try:
            _validate(given)
        except ConfigError as own:
            if (own.path, own.problem) == (err.path, err.problem):
                raise err.with_source(source) if source else err from None
        flags = ", ".join(o.shown for o in overrides)
        raise ConfigError(err.path, f"{err.problem} (with {flags})", source) from None


class _MissionLoader(yaml.SafeLoader):
    """YAML's safe loader, bounded: no aliases (an alias bomb expands to gigabytes from a
    kilobyte), no duplicate keys (the last one would silently win), nesting at most
    :data:`MAX_YAML_DEPTH` deep (PyYAML composes recursively), at most :data:`MAX_YAML_NODES`
    values (parsing stops there: the scanner and parser are lazy), values it cannot construct (a
    5000-digit integer, the 13th month) reported at their line."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0
        self._nodes = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise ComposerError(
                None,
                None,
                f"alias *{short_text(event.anchor, 40)}: aliases are not allowed in a "
                "mission file; write the value out",
                event.start_mark,
            )
        if self._depth >= MAX_YAML_DEPTH:
            raise ComposerError(
                None,
                None,
                f"nested more than {MAX_YAML_DEPTH} lists or mappings deep; flatten it",
                self.peek_event().start_mark,
            )
        self._nodes += 1
        if self._nodes > MAX_YAML_NODES:
            raise ComposerError(
                None,
                None,
                f"more than {MAX_YAML_NODES} values (a mission has a few hundred); shorten it",
                self.peek_event().start_mark,
            )
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_object(self, node: Any, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep)
        except (ValueError, OverflowError) as err:
            raise ConstructorError(
                None, None, f"cannot read this value ({short_text(str(err))})", node.start_mark
            ) from None

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.setdefault(key, key_node.start_mark)
                except TypeError:
                    continue  # an unhashable key: the base class reports it
                if first is not key_node.start_mark:
                    raise ConstructorError(
                        None,
                        None,
                        f"duplicate key {short_repr(key, 40)} (first at line {first.line + 1}); "
                        "keep one",
                        key_node.start_mark,
                    )
        return super().construct_mapping(node, deep)


def _file_kind(mode: int) -> str | None:
    """What a non-regular file is, in words (``None`` for a regular file)."""
    for test, kind in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a named pipe (FIFO)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return kind
    return None if stat.S_ISREG(mode) else "not a regular file"


def _read_mission_text(p: Path) -> str:
    """The text of a mission file: a regular file of at most MAX_MISSION_BYTES, UTF-8.

    Never blocks: what ``p`` is (a FIFO, a device, a directory) is checked before it is opened,
    and again on the open file (O_NONBLOCK), in case it was swapped in between.
    """
    src = str(p)

    def fail(problem: str) -> ConfigError:
        return ConfigError("", problem, src)

    def check(st: os.stat_result) -> None:
        kind = _file_kind(st.st_mode)
        if kind:
            raise fail(f"is {kind}, not a mission file; give the path of a YAML file")
        if st.st_size > MAX_MISSION_BYTES:
            raise fail(
                f"is {st.st_size} bytes, above the limit of {MAX_MISSION_BYTES} bytes "
                f"({MAX_MISSION_BYTES // 1024} KiB) for a mission file; a mission is a few "
                "kilobytes of YAML"
            )

    try:
        check(os.stat(p))
        flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
        with os.fdopen(os.open(p, flags), "rb") as fh:
            check(os.fstat(fh.fileno()))
            raw = fh.read(MAX_MISSION_BYTES + 1)
    except FileNotFoundError:
        raise fail(f"mission file not found; check the path ({p})") from None
    except (OSError, ValueError) as err:
        reason = getattr(err, "strerror", None) or str(err)
        raise fail(f"cannot read the file ({reason}); check the path and its permissions") from None
    if len(raw) > MAX_MISSION_BYTES:
        raise fail(
            f"is more than {MAX_MISSION_BYTES} bytes ({MAX_MISSION_BYTES // 1024} KiB), the limit "
            "for a mission file"
        )
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise fail(f"is not UTF-8 text (byte {err.start}); save it as UTF-8") from None


def load_mission(path: str | Path, overrides: Sequence[Override] = ()) -> Mission:
    """Read and validate a mission YAML file, with command-line ``overrides`` applied."""
    p = Path(path)
    text = _read_mission_text(p)
    try:
        data = yaml.load(text, Loader=_MissionLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        context, problem = getattr(err, "context", None), getattr(err, "problem", None)
        problem = short_text(", ".join(filter(None, (context, problem))) or str(err), 200)
        kind = "YAML syntax error" if isinstance(err, (ScannerError, ParserError)) else "YAML error"
        raise ConfigError("", f"{kind}{where}: {problem}", str(p)) from None
    return mission_from_data(data, str(p), overrides)
