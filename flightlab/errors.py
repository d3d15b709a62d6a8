"""The error hierarchy and the CLI's exit codes.

Every error a user can cause carries a message that names the field or file and the fix; the CLI
prints it as one line and exits with the code below, never with a traceback.
"""

from __future__ import annotations

#: The flight completed and no constraint of the safe zone was violated.
EXIT_OK = 0
#: An unexpected internal error (a bug): please report it with the run directory.
EXIT_INTERNAL = 1
#: Bad input: a mission file, a command-line argument or a data file is wrong. Nothing was flown.
EXIT_BAD_INPUT = 2
#: The flight completed, but at least one constraint of the safe zone was violated.
EXIT_SAFETY_VIOLATION = 3
#: The flight was aborted (an unrecoverable watchdog trip or a plant failure); every vehicle was
#: commanded to a safe state.
EXIT_ABORTED = 4
#: The flight completed without violating the safe zone, but at least one episode ended in a
#: deadlock: the agents stopped short of their goals while the safety chain kept rewriting their
#: proposals (``watchdog.deadlock_window_s``; the events name the agents).
EXIT_DEADLOCK = 5
#: Not cleared to fly: ``flightlab checklist`` found a failing check, or ``flightlab fly
#: --backend crazyflie`` found no passing checklist of the mission and vehicles (nothing spun).
EXIT_NOT_CLEARED = 6
#: ``flightlab sweep`` ended with at least one run failed (the others done); the sweep's index
#: and its progress lines give each failed run's reason, and starting it again retries them.
EXIT_RUNS_FAILED = 7
#: The operator interrupted the flight (Ctrl-C); every vehicle was landed or stopped.
EXIT_INTERRUPTED = 130
#: SIGTERM (a service manager, ``docker stop``, a CI timeout) ended the command as Ctrl-C would:
#: every vehicle was landed (or stopped, on a second signal) and the summary written.
EXIT_SIGTERM = 143
#: SIGHUP (the terminal closed) ended the command as Ctrl-C would.
EXIT_SIGHUP = 129
#: stdout was closed before the command finished writing (piped into ``head``): it stopped
#: quietly. 128 + SIGPIPE, the code a shell shows for a process that SIGPIPE ended.
EXIT_BROKEN_PIPE = 141


class FlightlabError(Exception):
    """Base of every error flightlab raises on purpose."""

    exit_code = EXIT_INTERNAL


class ConfigError(FlightlabError):
    """A mission, a configuration or a command-line value is invalid.

    ``path`` is the dotted field path (``agents[1].start``) and the message says what to change.
    """

    exit_code = EXIT_BAD_INPUT

    def __init__(self, path: str, problem: str, source: str | None = None) -> None:
        self.path = path
        self.problem = problem
        self.source = source
        where = f"{source}: " if source else ""
        field = f"{path}: " if path else ""
        super().__init__(f"{where}{field}{problem}")

    def with_source(self, source: str) -> ConfigError:
        """The same error, attributed to a file."""
        return ConfigError(self.path, self.problem, source)


class DataError(FlightlabError):
    """A data file (flight records, demonstrations, checkpoints) is missing or unreadable."""

    exit_code = EXIT_BAD_INPUT


class PlantError(FlightlabError):
    """A plant backend failed, or was used out of its lifecycle order."""

    exit_code = EXIT_ABORTED


class LandingUnconfirmed(PlantError):
    """A landing ran to its end (the motors are idle), but the backend cannot confirm that every
    vehicle came down safely (its state estimate is not trusted); the plant counts as landed."""


class WatchdogTrip(FlightlabError):
    """An unrecoverable watchdog trip ended the flight."""

    exit_code = EXIT_ABORTED


class NotCleared(FlightlabError):
    """The pre-flight checklist has not cleared this flight (the message says which check or
    which checklist run is missing, and how to clear it)."""

    exit_code = EXIT_NOT_CLEARED
