"""Plant backends, found by name through one registry.

The loop never imports a backend; the CLI asks :func:`create_plant` for one by name, and only then
is its module imported, so heavy optional dependencies (cflib, zenoh) load only when chosen.

Example::

    from drivers import create_plant
    plant = create_plant("sim", mission)
    sims = create_vec_sim("sim", mission, n_envs=64)     # training's vectorised simulator
"""

from __future__ import annotations

import importlib
from typing import Any

from flightlab.clock import Clock
from flightlab.errors import ConfigError
from flightlab.mission import Mission
from flightlab.plant import Plant

#: Backend name -> "module:factory". The factory is called as factory(mission, clock, **options).
BACKENDS: dict[str, str] = {
    "sim": "drivers.sim:SimPlant",
    "crazyflie": "drivers.crazyflie:CrazyfliePlant",
}


#: Vectorised simulators for training, by name: "module:class", called as cls(mission, n_envs,
#: seed=seed).
VEC_BACKENDS: dict[str, str] = {"sim": "drivers.sim:VecSim"}


def backend_names() -> list[str]:
    """Names of the registered backends."""
    return sorted(BACKENDS)


def create_plant(
    name: str,
    mission: Mission,
    clock: Clock | None = None,
    mocap: str | None = None,
    **options: Any,
) -> Plant:
    """Create the plant backend ``name`` for ``mission`` (no I/O happens until ``connect()``).

    ``mocap`` (``"zenoh"`` or ``"zenoh:ENDPOINT"``, as ``--mocap``) takes the poses from motion
    capture over zenoh (:mod:`drivers.mocap`): the Crazyflie backend's state source, or, for the
    sim, a rehearsal whose truth goes out over zenoh and comes back (:mod:`drivers.mocap_sim`).
    """
    if name not in BACKENDS:
        raise ConfigError("--backend", f"unknown backend {name!r}; known: {', '.join(BACKENDS)}")
    if mocap is not None:
        from drivers.zenoh_session import parse_mocap_flag

        endpoint = parse_mocap_flag(mocap)
        if name == "sim":
            from drivers.mocap_sim import MocapSimPlant

            return MocapSimPlant.from_mission(mission, clock=clock, endpoint=endpoint)
        from drivers.mocap import MocapSource

        options["state_source"] = MocapSource.from_mission(mission, clock, endpoint)
    module_name, _, attr = BACKENDS[name].partition(":")
    factory = getattr(importlib.import_module(module_name), attr)
    return factory.from_mission(mission, clock=clock, **options)


def create_vec_sim(name: str, mission: Mission, n_envs: int, seed: int = 0) -> Any:
    """A vectorised simulator ``name`` of ``n_envs`` environments of ``mission`` (for training;
    :class:`flightlab.rollout.VecPhysics`)."""
    if name not in VEC_BACKENDS:
        known = ", ".join(VEC_BACKENDS)
        raise ConfigError("--backend", f"no vectorised simulator {name!r}; known: {known}")
    module_name, _, attr = VEC_BACKENDS[name].partition(":")
    return getattr(importlib.import_module(module_name), attr)(mission, n_envs, seed=seed)
