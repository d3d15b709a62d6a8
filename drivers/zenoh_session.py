"""zenoh sessions configured for safety: peer mode, multicast scouting off, and only the endpoints
named (by default loopback), so that nothing reaches a lab network unless a mission or the
command line asks for it. The only module that opens a zenoh session.

Example::

    session = open_session(connect=["tcp/127.0.0.1:7447"])
    try:
        sub = session.declare_subscriber("mocap/cf1/pose", on_sample)
        ...
    finally:
        sub.undeclare()              # a callback subscriber outlives its Python object
        session.close()
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from typing import Any

import zenoh

from flightlab.errors import ConfigError, PlantError
from flightlab.settings.mocap import DEFAULT_ENDPOINT, check_endpoint


def parse_mocap_flag(text: str, flag: str = "--mocap") -> str | None:
    """The endpoint of ``--mocap zenoh[:ENDPOINT]`` (None for plain ``zenoh``); errors name
    ``flag`` (the same form is taken by ``--listen`` and ``--truth``)."""
    kind, sep, endpoint = text.partition(":")
    if kind != "zenoh":
        raise ConfigError(
            flag, f"{text!r}: the mocap transport is zenoh; write zenoh or zenoh:ENDPOINT"
        )
    if not sep:
        return None
    check_endpoint(flag, endpoint)
    return endpoint


def session_config(
    mode: str = "peer", connect: Sequence[str] = (), listen: Sequence[str] = ()
) -> zenoh.Config:
    """A zenoh config: ``mode``, multicast scouting off, these endpoints only."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    # A peer that is not up yet is retried soon and often (zenoh's default starts at 1 s and
    # backs off to 4 s): a publisher started after the flight's session is found within 0.5 s.
    c.insert_json5(
        "connect/retry",
        '{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}',
    )
    return c


def open_session(
    mode: str = "peer", connect: Sequence[str] = (), listen: Sequence[str] = ()
) -> zenoh.Session:
    """Open a session (blocks briefly); :class:`PlantError` naming the endpoints if it cannot,
    for example when another process listens on the port already."""
    if not connect and not listen:
        connect = [DEFAULT_ENDPOINT]
    try:
        return zenoh.open(session_config(mode, connect, listen))
    except zenoh.ZError as err:
        where = ", ".join([*(f"listen {e}" for e in listen), *(f"connect {e}" for e in connect)])
        text = str(err).strip() or type(err).__name__
        first = text.splitlines()[0].split(" at /")[0].split(" at src/")[0]
        raise PlantError(
            f"cannot open a zenoh session ({where}): {first}; is the port taken by another "
            "process? pick another endpoint (--mocap zenoh:tcp/127.0.0.1:PORT)"
        ) from None


def close_all(entities: Iterable[Any], session: zenoh.Session | None) -> None:
    """Undeclare ``entities`` (subscribers, publishers), then close ``session``: a zenoh entity
    outlives its Python object otherwise. Closing on the way out goes on past an entity that
    fails to undeclare (the session's close takes it down with it)."""
    for entity in entities:
        try:
            entity.undeclare()
        except Exception:  # noqa: BLE001 - closing on the way out: the session goes next
            pass
    if session is not None:
        session.close()
