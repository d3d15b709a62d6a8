"""Missions: YAML files turned into one frozen, validated :class:`Mission`.

A mission says who flies (agents with start poses and goals), where (the workspace boundary B and
static circular obstacles), under which constraints (the geometric safe zone Z: collision,
connectivity, obstacle clearance, boundary), how fast (action bounds, control rate, episodes) and
for what reward (the paper's constants). This module holds that scenario, the :class:`Mission`
that joins it to the subsystems' sections (the safety chain and the watchdog, the policy and
telemetry, the simulator and the Crazyflie, the learners: ``flightlab/settings/``), and the
loader. Units are SI: metres, seconds, radians.

Example::

    from flightlab.mission import load_mission
    mission = load_mission("missions/connectivity.yaml")
    mission.dt_s, mission.n_agents          # 0.05, 2
    mission.zone.min_separation_m           # the safe zone's parameters, for the safety layers

Every mistake raises :class:`~flightlab.errors.ConfigError` naming the file, the field path and
what to change; nothing is flown. A mission file may be hostile: ``flightlab/mission_file.py``
reads it within bounds of size, nesting and values.

The checks that need the safety layers (a CBF's barriers at the starts) are not made here, where
the layers are not known: the caller passes them as ``check`` (``safety.chain.check_starts``),
and they fail like the schema's own checks::

    load_mission("missions/obstacles.yaml", check=check_starts)

Command-line overrides (``flightlab fly --episodes 5``) are :class:`Override` s applied to the
file's data before it is validated, so they pass the same checks as the field they replace::

    load_mission("missions/connectivity.yaml", [Override("--episodes", "episodes.count", 5)])
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flightlab.config import join, parse, short_repr, spec, to_data
from flightlab.errors import ConfigError
from flightlab.mission_file import read_mission_file
from flightlab.settings.flight import Policy, Telemetry
from flightlab.settings.learning import LearnedCbf, TD3Config, Training
from flightlab.settings.mocap import Mocap
from flightlab.settings.plant import CrazyflieConfig, Sim
from flightlab.settings.safety import CbfLayer, Safety, WatchdogLimits, parse_safety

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
class ZoneSpec:
    """What the safety layers and barriers take of a mission: the geometric safe zone Z of
    ``n_agents`` agents in the workspace B with its obstacles (:attr:`Mission.zone`).

    Parameters only, read in one place: each property is ``None`` where the mission does not
    enforce that constraint.
    """

    n_agents: int
    workspace: Workspace
    obstacles: tuple[Obstacle, ...]
    constraints: Constraints

    @property
    def min_separation_m(self) -> float | None:
        """Collision: every pair at least this far apart, m."""
        c = self.constraints.collision
        return c.min_separation_m if c else None

    @property
    def max_separation_m(self) -> float | None:
        """Connectivity: every pair at most this far apart, m."""
        c = self.constraints.connectivity
        return c.max_separation_m if c else None

    @property
    def clearance_m(self) -> float | None:
        """Obstacle clearance: every agent's centre this far outside every obstacle's radius, m."""
        c = self.constraints.obstacle
        return c.clearance_m if c else None

    @property
    def boundary_margin_m(self) -> float | None:
        """Boundary: every agent's centre this far inside B, m."""
        c = self.constraints.boundary
        return c.margin_m if c else None

    def without_pairs(self) -> ZoneSpec:
        """The same zone without its pairwise constraints (collision and connectivity)."""
        pairless = dataclasses.replace(self.constraints, collision=None, connectivity=None)
        return dataclasses.replace(self, constraints=pairless)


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

    Arrival must be the best course from every state: holding an agent just outside ``delta_m``
    earns up to ``c_p / (delta_m (1 - gamma))`` (``gamma``: ``td3.gamma``), arriving at most
    ``r_goal - c_t * max_steps``; a mission is refused unless
    ``r_goal >= c_p / (delta_m (1 - gamma)) + c_t * max_steps`` (``docs/training.md``).

    ``shaping_k`` (1/m; 0: off, the paper's reward) adds potential-based shaping
    ``F = gamma Phi(s') - Phi(s)`` with ``Phi = -shaping_k * sum(d_i)`` (Ng, Harada & Russell,
    1999): it keeps the optimal policies of the unshaped reward and rewards every step closer to
    the goals. A departure from the paper.
    """

    c_n: float = spec(10.0, lo=0.0, lo_open=True, doc="penalty for leaving B")
    c_p: float = spec(0.1, lo=0.0, lo_open=True, doc="progress reward numerator, m")
    delta_m: float = spec(0.1, lo=0.0, lo_open=True, doc="goal proximity, m")
    r_goal: float = spec(200.0, lo=0.0, lo_open=True, doc="reward for all agents at goal")
    c_t: float = spec(0.1, lo=0.0, doc="cost per step taken to reach the goals")
    shaping_k: float = spec(0.0, lo=0.0, doc="potential-based shaping, 1/m (0: off)")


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
    mocap: Mocap = Mocap()
    telemetry: Telemetry = Telemetry()
    learned_cbf: LearnedCbf = LearnedCbf()
    td3: TD3Config = TD3Config()
    training: Training = Training()

    def __post_init__(self) -> None:
        _check_geometry(self)
        _check_lookahead(self)
        _check_reward(self)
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
        if self.mocap.bodies and len(self.mocap.bodies) != len(self.agents):
            raise ConfigError(
                "mocap.bodies",
                f"{len(self.mocap.bodies)} rigid bod(ies) for {len(self.agents)} agent(s); name "
                "one per agent, in agent order, or leave it empty to use the agents' names",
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

    @property
    def zone(self) -> ZoneSpec:
        """The safe zone's parameters, what the safety layers take (not the whole mission)."""
        return ZoneSpec(self.n_agents, self.workspace, self.obstacles, self.constraints)

    def replace(self, **changes: Any) -> Mission:
        """A copy with some fields changed, validated again by every rule of the schema.

        The copy is rebuilt from its plain data, so a changed sub-config's ranges are checked
        too (``dataclasses.replace`` of a frozen sub-config checks none). The check that needs the
        safety layers is the caller's: ``safety.chain.select_chain`` runs ``check_starts``.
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


def arrival_bound(m: Mission) -> float:
    """The smallest ``r_goal`` at which arriving beats loitering from every state:
    ``c_p / (delta_m (1 - gamma)) + c_t * max_steps`` (infinite for ``gamma`` 1)."""
    r, gamma = m.reward, m.td3.gamma
    loiter = math.inf if gamma >= 1.0 else r.c_p / (r.delta_m * (1.0 - gamma))
    return loiter + r.c_t * m.episodes.max_steps


def _check_reward(m: Mission) -> None:
    """Arrival must pay more than loitering just outside delta (see :class:`Reward`)."""
    r, bound = m.reward, arrival_bound(m)
    if r.r_goal < bound:
        need = (
            "no r_goal suffices with td3.gamma 1; lower it"
            if math.isinf(bound)
            else (f"raise it to at least {math.ceil(bound * 100) / 100:g}")
        )
        raise ConfigError(
            "reward.r_goal",
            f"{r.r_goal:g} pays less for arriving than loitering just outside delta_m: it must be "
            f">= c_p / (delta_m (1 - td3.gamma)) + c_t * episodes.max_steps = "
            f"{r.c_p:g} / ({r.delta_m:g} * (1 - {m.td3.gamma:g})) + {r.c_t:g} * "
            f"{m.episodes.max_steps}; {need}",
        )


def _check_lookahead(m: Mission) -> None:
    """A CBF layer's look-ahead tightening must leave a safe set (that the starts lie in it is
    ``safety.chain.check_starts``, which needs the barriers)."""
    z = m.zone
    for k, layer in enumerate(m.safety.chain):
        if not isinstance(layer, CbfLayer) or layer.barrier != "analytic":
            continue
        path = f"safety.chain[{k}].lookahead_m"
        l2 = 2.0 * layer.lookahead_m
        d_min, d_max = z.min_separation_m, z.max_separation_m
        if d_min is not None and d_max is not None and m.n_agents > 1:
            if d_max - l2 <= d_min + l2:
                raise ConfigError(
                    path,
                    f"{layer.lookahead_m} m leaves no separation between d_min + 2l and d_max - 2l; "
                    "use a shorter look-ahead",
                )
        ws = m.workspace
        margin = z.boundary_margin_m
        shrink = 2.0 * ((margin or 0.0) + layer.lookahead_m)
        if margin is not None and (ws.x[1] - ws.x[0] <= shrink or ws.y[1] - ws.y[0] <= shrink):
            raise ConfigError(path, "the workspace shrunk by margin + look-ahead is empty")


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


#: A further check of a built mission, raising :class:`ConfigError` (``safety.chain.check_starts``).
MissionCheck = Callable[["Mission"], None]


def _validate(data: dict[str, Any], check: MissionCheck | None) -> Mission:
    rest = {k: v for k, v in data.items() if k != "safety"}
    mission = parse(Mission, rest, "")
    if "safety" in data:
        mission = dataclasses.replace(mission, safety=parse_safety(data["safety"]))
    if check is not None:
        check(mission)
    return mission


def mission_from_data(
    data: Any,
    source: str | None = None,
    overrides: Sequence[Override] = (),
    check: MissionCheck | None = None,
) -> Mission:
    """Validate plain data (as loaded from YAML) into a :class:`Mission`.

    ``overrides`` are applied first, and the result is validated once, so a command-line value
    passes the rules of the field it replaces and the cross-checks see what will be flown. An
    error in an overridden field names the flag; one that only the overrides cause (a start
    outside the CBF of ``--chain cbf``) names the file and the flags. ``check`` runs on the
    built mission, its errors reported the same way (``safety.chain.check_starts`` for what
    will fly: this module does not know the safety layers).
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
        return _validate(data, check)
    except ConfigError as err:
        if not overrides:
            raise err.with_source(source) if source else err from None
        for o in overrides:
            if o.covers(err.path) and not callable(o.value):
                raise ConfigError(o.flag, f"{err.path}: {err.problem}") from None
        try:
            _validate(given, check)
        except ConfigError as own:
            if (own.path, own.problem) == (err.path, err.problem):
                raise err.with_source(source) if source else err from None
        flags = ", ".join(o.shown for o in overrides)
        raise ConfigError(err.path, f"{err.problem} (with {flags})", source) from None


def load_mission(
    path: str | Path, overrides: Sequence[Override] = (), check: MissionCheck | None = None
) -> Mission:
    """Read and validate a mission YAML file, with command-line ``overrides`` applied and
    ``check`` run on the result (see :func:`mission_from_data`)."""
    p = Path(path)
    return mission_from_data(read_mission_file(p), str(p), overrides, check)
