"""The ``mocap`` section of a mission: positions from a motion-capture system over eclipse-zenoh
(``drivers/mocap.py``; the payload is ``drivers/mocap_payload.py``, the guide ``docs/mocap.md``).

Example::

    parse(Mocap, {"key": "vicon/{body}/pose", "connect": ["tcp/10.0.0.5:7447"]}, "mocap")
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from flightlab.config import short_repr, spec
from flightlab.errors import ConfigError

#: The zenoh endpoint a mocap session uses when neither the mission nor the command line names
#: one: loopback only, so nothing reaches a lab network unless asked to.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def check_endpoint(path: str, endpoint: str) -> None:
    """A zenoh endpoint ``proto/host:port``; ConfigError naming ``path`` otherwise."""
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    if proto not in ("tcp", "udp", "tls", "quic") or not host or not port.isdigit():
        raise ConfigError(
            path,
            f"{short_repr(endpoint)} is not a zenoh endpoint; write it like tcp/127.0.0.1:7447",
        )
    if not 0 < int(port) < 65536:
        raise ConfigError(path, f"port {port} of {short_repr(endpoint)} is out of 1..65535")


@dataclass(frozen=True)
class Mocap:
    """Where the poses come from, how they are checked and what a fault does.

    The loop subscribes to ``key`` with ``{body}`` replaced by each agent's rigid-body name. The
    session is a zenoh peer with multicast scouting off; it connects to ``connect`` (default
    :data:`DEFAULT_ENDPOINT`) and listens on ``listen``.
    """

    #: Key expression of one body's poses; ``{body}`` is replaced by the body's name.
    key: str = spec("mocap/{body}/pose", max_len=200)
    #: The rigid-body name of each agent, in agent order (empty: the agents' names).
    bodies: tuple[str, ...] = spec((), max_len=64)
    #: zenoh session mode: ``peer`` (default) or ``client`` (through a zenoh router).
    mode: Literal["peer", "client"] = "peer"
    #: Endpoints to connect to (empty: ``tcp/127.0.0.1:7447``); ``--mocap zenoh:ENDPOINT``
    #: overrides them.
    connect: tuple[str, ...] = spec((), max_len=16)
    #: Endpoints to listen on (empty: none).
    listen: tuple[str, ...] = spec((), max_len=16)
    #: The mocap system's nominal rate, Hz; a body's rate outside ``rate_warn_hz`` warns.
    rate_hz: float = spec(100.0, lo=1.0, hi=1000.0)
    rate_warn_hz: tuple[float, float] = (80.0, 120.0)
    #: Window over which each body's rate and jitter are measured, s.
    rate_window_s: float = spec(1.0, lo=0.1, hi=10.0)
    #: A rate below ``rate_warn_hz`` for longer than this (s) gets ``low_rate_response``.
    low_rate_grace_s: float = spec(1.0, lo=0.0, hi=60.0)
    #: What a persistently low rate does: ``warn`` (fly on), ``hold`` or ``land``.
    low_rate_response: Literal["warn", "hold", "land"] = "land"
    #: The fastest a vehicle moves, m/s: two poses further apart than this allows (plus
    #: ``jump_slack_m``) are a jump no vehicle could make, and the estimate is untrusted.
    max_speed_m_s: float = spec(2.0, lo=0.0, lo_open=True, hi=50.0)
    jump_slack_m: float = spec(0.05, lo=0.0, hi=1.0)
    #: After a jump the body is untrusted (HOLD; its poses are not forwarded) until a pose is
    #: back within ``jump_slack_m`` of the last trusted one; untrusted this long (s) lands.
    jump_land_s: float = spec(2.0, lo=0.0, hi=60.0)
    #: Before take-off, each body's mocap position must be within this of its vehicle's own
    #: estimate, m; otherwise the flight is refused (a swapped or mislabelled body).
    agree_tolerance_m: float = spec(0.15, lo=0.0, lo_open=True, hi=5.0)
    #: Every body must have sent a pose within this after connecting, s.
    first_pose_timeout_s: float = spec(3.0, lo=0.1, hi=60.0)
    #: Poses below this tracking quality are not used (they count as missing).
    min_quality: float = spec(0.0, lo=0.0, hi=1.0)
    #: Forward every pose to its Crazyflie as an external pose (cflib ``send_extpose``).
    forward: bool = True

    def __post_init__(self) -> None:
        if self.key.count("{body}") != 1 or any(c in self.key for c in "*$#?"):
            raise ConfigError(
                "key",
                f"{short_repr(self.key)} must contain '{{body}}' once and no wildcards, like "
                "mocap/{body}/pose",
            )
        if len(set(self.bodies)) != len(self.bodies):
            raise ConfigError("bodies", "two agents share a rigid body; name one per agent")
        for k, b in enumerate(self.bodies):
            if not b or any(c in b for c in "/*$#?{} "):
                raise ConfigError(
                    f"bodies[{k}]", f"{short_repr(b)} is not a rigid-body name (no / * $ # ? {{ }})"
                )
        lo, hi = self.rate_warn_hz
        if not 0.0 < lo < hi:
            raise ConfigError("rate_warn_hz", f"[{lo}, {hi}] must be a range 0 < low < high")
        for name in ("connect", "listen"):
            for k, e in enumerate(getattr(self, name)):
                check_endpoint(f"{name}[{k}]", e)

    def body_names(self, agent_names: tuple[str, ...]) -> tuple[str, ...]:
        """Each agent's rigid-body name: ``bodies``, or the agents' names."""
        return self.bodies or agent_names

    def key_of(self, body: str) -> str:
        """The key expression of ``body``'s poses."""
        return self.key.replace("{body}", body)
