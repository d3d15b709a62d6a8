"""The subsystems' sections of a mission file, each a frozen, validated dataclass.

:class:`flightlab.mission.Mission` holds the scenario (agents, workspace, obstacles, constraints,
actions, episodes, reward) and one field per section here:

* ``flightlab/settings/safety.py``: ``safety`` (the chain's layer specs) and ``watchdog``;
* ``flightlab/settings/flight.py``: ``policy`` and ``telemetry``;
* ``flightlab/settings/plant.py``: ``sim`` (with its fault knobs) and ``crazyflie``;
* ``flightlab/settings/learning.py``: ``learned_cbf``, ``td3`` and ``training``.

A section knows nothing of the scenario (cross-checks live in ``Mission``), so a subsystem can
import its own section without importing the mission::

    from flightlab.settings.learning import TD3Config
"""
