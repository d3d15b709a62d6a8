"""Sweep files: groups of training runs (missions × arms × seeds × episode counts × overrides).

A sweep file is YAML, read with the mission file's bounded reader and validated like a mission
(:func:`flightlab.config.parse`: unknown keys rejected, errors naming the field). It holds a list
of groups; each group is a grid, one run for every combination of its missions, arms, seeds,
episode counts and the values of its ``grid`` fields, with its ``overrides`` (and the file's)
applied to every run's mission. Every run's mission is loaded and checked here, before anything
runs, so a bad override fails the whole sweep at once with the field named. Ray is not needed
here: ``flightlab sweep --dry-run`` lists what :func:`load_sweep` returns.

A run's name is its directory in the sweep's directory: ``MISSION-ARM-sSEED`` as
``bench/paper_experiments.py`` names them, followed by each setting that differs between the
sweep's runs (``-e1000``, ``-td3.actor_lr=0.0003``), which is also the run's ``variant`` in the
results table.

Example::

    sweep = load_sweep(Path("sweeps/paper-1000.yaml"))
    [run.name for run in sweep.runs]   # ['collision-cbf-s0', 'collision-cbf-s1', ...]
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flightlab.config import join, parse, short_repr, spec
from flightlab.errors import ConfigError
from flightlab.mission import Mission, Override, load_mission
from flightlab.mission_file import read_mission_file
from safety.chain import ARMS, check_starts

#: The most runs one sweep file may make (each is a training run of minutes to hours).
MAX_RUNS = 10_000
#: The longest run name (a directory name), characters; a longer one is cut and hashed.
MAX_NAME_CHARS = 120


@dataclass(frozen=True)
class Group:
    """One grid of runs: every combination of its lists, with its overrides."""

    missions: tuple[str, ...] = spec(
        max_len=100, doc="mission files, relative to the sweep file's directory"
    )
    arms: tuple[str, ...] = spec(max_len=len(ARMS), doc="of rl, cbf, cbf+shield")
    seeds: tuple[int, ...] = spec(lo=0, hi=2**32 - 1, max_len=1000, doc="training seeds")
    episodes: tuple[int, ...] = spec(
        lo=1, hi=1_000_000, max_len=100, doc="training episodes per run"
    )
    overrides: dict[str, Any] | None = spec(
        None, max_len=1000, doc="mission field (dotted path) -> value, for every run here"
    )
    grid: dict[str, tuple[Any, ...]] | None = spec(
        None, max_len=100, doc="mission field (dotted path) -> values: one run per combination"
    )

    def __post_init__(self) -> None:
        for name in ("missions", "arms", "seeds", "episodes"):
            if not getattr(self, name):
                raise ConfigError(name, "must list at least one value")
            values = getattr(self, name)
            if len(set(values)) != len(values):
                raise ConfigError(name, f"lists a value twice ({short_repr(list(values))})")
        for i, arm in enumerate(self.arms):
            if arm not in ARMS:
                raise ConfigError(f"arms[{i}]", f"unknown arm {arm!r}; known: {', '.join(ARMS)}")
        for field, values in (self.grid or {}).items():
            if not values:
                raise ConfigError(join("grid", field), "must list at least one value")
            if field in (self.overrides or {}):
                raise ConfigError(join("grid", field), "is also in overrides; keep one")
        for where in ("overrides", "grid"):
            for field in getattr(self, where) or {}:
                _check_field(join(where, field), field)


def _check_field(path: str, field: str) -> None:
    """A dotted mission field path; ``seed`` is the run's own (``seeds``)."""
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", field):
        raise ConfigError(path, "must be a dotted mission field path, like td3.actor_lr")
    if field == "seed":
        raise ConfigError(path, "the seed is the run's own; list it in seeds")


@dataclass(frozen=True)
class SweepFile:
    """A sweep file: its groups, and overrides that apply to all of them."""

    groups: tuple[Group, ...] = spec(max_len=1000, doc="the grids of runs")
    name: str | None = spec(None, max_len=80, doc="the sweep's name (default: the file's stem)")
    description: str = spec("", doc="what the sweep is for")
    overrides: dict[str, Any] | None = spec(
        None, max_len=1000, doc="mission field (dotted path) -> value, for every run"
    )

    def __post_init__(self) -> None:
        if not self.groups:
            raise ConfigError("groups", "must list at least one group of runs")
        if self.name is not None and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", self.name):
            raise ConfigError(
                "name", "must be letters, digits, '.', '_' and '-' (a directory name)"
            )
        for field in self.overrides or {}:
            _check_field(join("overrides", field), field)


@dataclass(frozen=True)
class RunSpec:
    """One training run of a sweep: ``flightlab train MISSION --arm ARM --seed SEED --episodes
    EPISODES --out SWEEP_DIR/NAME`` with the overrides applied to the mission."""

    name: str
    mission_file: str  # absolute path
    mission: str  # the mission's name (its ``name`` field)
    arm: str
    seed: int
    episodes: int
    overrides: tuple[tuple[str, Any], ...]  # (dotted path, value), in the order applied
    variant: str  # the settings that tell this run from the sweep's others, for the table
    group: int

    def to_data(self) -> dict[str, Any]:
        """The plain form of the run, as the index records it."""
        return {
            "name": self.name,
            "mission": self.mission,
            "mission_file": self.mission_file,
            "arm": self.arm,
            "seed": self.seed,
            "episodes": self.episodes,
            "overrides": dict(self.overrides),
            "variant": self.variant,
            "group": self.group,
        }

    def load_mission(
        self, check: Callable[[Mission], None] | None = None, flags: dict[str, str] | None = None
    ) -> Mission:
        """The run's mission, its overrides applied and validated (``flags``: the sweep file's
        field of each override, which an error names)."""
        flags = flags or {}
        overrides = [
            Override(flags.get(key, f"groups[{self.group}].overrides.{key}"), key, value)
            for key, value in self.overrides
        ]
        return load_mission(self.mission_file, overrides, check)


@dataclass(frozen=True)
class Sweep:
    """A validated sweep: its file, its name and its runs in the file's order."""

    path: Path
    name: str
    description: str
    runs: tuple[RunSpec, ...]


def _value_text(value: Any) -> str:
    """A setting's value as it appears in a run name: compact JSON (``0.0003``, ``[16,16]``)."""
    return json.dumps(value, separators=(",", ":"), sort_keys=True)


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+,-]", "_", text)


def load_sweep(path: Path) -> Sweep:
    """Read and validate the sweep file at ``path`` and every run's mission.

    Raises :class:`ConfigError` naming the file and the field: of the sweep file, or the
    override (``groups[1].grid.td3.actor_lr``) whose value the mission rejects.
    """
    path = Path(path)
    source = str(path)
    try:
        data = read_mission_file(path, "sweep file")
        if not isinstance(data, dict):
            raise ConfigError("", "the file must hold a mapping (key: value lines) at the top")
        sweep = parse(SweepFile, data)
    except ConfigError as err:
        raise (err if err.source else err.with_source(source)) from None
    base = path.resolve().parent
    missions: dict[tuple[str, tuple], Mission] = {}
    raw: list[tuple[RunSpec, dict[str, Any]]] = []
    for g, group in enumerate(sweep.groups):
        fixed = {**(sweep.overrides or {}), **(group.overrides or {})}
        grid = group.grid or {}
        flags = {k: join("overrides", k) for k in sweep.overrides or {}}
        flags |= {k: join(f"groups[{g}].overrides", k) for k in group.overrides or {}}
        flags |= {k: join(f"groups[{g}].grid", k) for k in grid}
        for m, rel in enumerate(group.missions):
            mission_file = (base / rel).resolve()
            if not mission_file.is_file():
                raise ConfigError(
                    f"groups[{g}].missions[{m}]",
                    f"mission file {mission_file} not found (paths are relative to the sweep "
                    "file's directory)",
                    source,
                )
            for values in itertools.product(*grid.values()):
                settings = {**fixed, **dict(zip(grid, values))}
                overrides = tuple(settings.items())
                key = (str(mission_file), tuple((k, _value_text(v)) for k, v in overrides))
                if key not in missions:
                    run0 = RunSpec("", str(mission_file), "", "rl", 0, 1, overrides, "", g)
                    try:
                        missions[key] = run0.load_mission(check_starts, flags)
                    except ConfigError as err:
                        raise (err if err.source else err.with_source(source)) from None
                name = missions[key].name
                for arm, episodes, seed in itertools.product(
                    group.arms, group.episodes, group.seeds
                ):
                    run = RunSpec(
                        "", str(mission_file), name, arm, seed, episodes, overrides, "", g
                    )
                    raw.append((run, {"episodes": episodes, **settings}))
                    if len(raw) > MAX_RUNS:
                        raise ConfigError(
                            "groups", f"makes more than {MAX_RUNS} runs; split the sweep", source
                        )
    runs = _named(raw, source)
    return Sweep(path, sweep.name or _safe(path.stem), sweep.description, runs)


def _named(raw: list[tuple[RunSpec, dict[str, Any]]], source: str) -> tuple[RunSpec, ...]:
    """The runs with their names and variants: the settings whose values differ between runs."""
    keys: list[str] = []
    for _, settings in raw:
        keys += [k for k in settings if k not in keys]
    varying = [k for k in keys if len({_value_text(s[k]) if k in s else None for _, s in raw}) > 1]
    out: list[RunSpec] = []
    seen: dict[str, RunSpec] = {}
    for run, settings in raw:
        parts = []
        for k in varying:
            if k == "episodes":
                parts.append(f"e{settings[k]}")
            elif k in settings:
                parts.append(f"{k}={_value_text(settings[k])}")
        base = f"{run.mission}-{run.arm.replace('+', '-')}-s{run.seed}"
        name = _safe("-".join([base, *parts]))
        if len(name) > MAX_NAME_CHARS:
            digest = hashlib.sha1(name.encode()).hexdigest()[:10]
            name = f"{name[: MAX_NAME_CHARS - 11]}-{digest}"
        named = RunSpec(
            name,
            run.mission_file,
            run.mission,
            run.arm,
            run.seed,
            run.episodes,
            run.overrides,
            ", ".join(parts),
            run.group,
        )
        if name in seen:
            first = seen[name]
            what = (
                "the same run twice"
                if first.mission_file == named.mission_file
                else f"two missions named {run.mission!r} ({first.mission_file}, "
                f"{named.mission_file}); give them different names"
            )
            raise ConfigError(
                f"groups[{named.group}]",
                f"makes run {name} again (first made by groups[{first.group}]): {what}",
                source,
            )
        seen[name] = named
        out.append(named)
    return tuple(out)
