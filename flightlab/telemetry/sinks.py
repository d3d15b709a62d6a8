"""Where a recording goes: its sinks (file, live gRPC stream, spawned viewer), the checks that a
target can work, and the end of a recording (flush, footer, compaction).

The viewer process (``spawn``) and the network (a ``connect`` URL that must answer, a ``serve``
port that must be free) are handled here; the loggers (:mod:`flightlab.telemetry.flight_log`,
:mod:`flightlab.telemetry.training_log`) only log to the stream this module opens.

Example::

    check_target(RerunTarget("serve", port=9876))       # ConfigError now, if the port is taken
    rec, mode = open_stream(RerunTarget("spawn"), Path("run/recording.rrd"), "run", print)
    rec.log("events", rr.TextLog("hello"))
    finish(rec, Path("run/recording.rrd"), print)      # flush, footer, compaction
"""

from __future__ import annotations

import importlib.util
import ipaddress
import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path
from types import TracebackType
from typing import Any, Self
from urllib.parse import urlparse

import rerun as rr

from flightlab.errors import ConfigError
from flightlab.telemetry.protocol import Announce, RerunTarget

APP_ID = "flightlab"
#: How long ``spawn`` waits for the native viewer to listen, and then watches that it stays up, s.
SPAWN_TIMEOUT_S = 5.0
SPAWN_SETTLE_S = 1.0
#: How long ``connect`` waits for the viewer to answer, s.
CONNECT_TIMEOUT_S = 1.0
#: Longest the end of a recording waits for its sinks to take what is queued, s.
FLUSH_TIMEOUT_S = 10.0
#: Recordings smaller than this are left uncompacted (compaction costs about 0.1 s).
COMPACT_MIN_BYTES = 1 << 20
#: Longest a recording's compaction may take at the end of a flight, s.
COMPACT_TIMEOUT_S = 120.0
#: Memory a ``serve`` stream keeps for viewers that connect late.
SERVE_MEMORY_LIMIT = "512MiB"


def free_port(host: str) -> int:
    """A TCP port on ``host`` that nothing listens on right now (the OS picks it)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _check_port_free(host: str, port: int) -> None:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as err:
            raise ConfigError(
                "--rerun-port",
                f"cannot listen on {host}:{port} ({err.strerror or err}); pass --rerun-port 0 "
                "for a free port",
            ) from None


def _answers(host: str, port: int, timeout_s: float) -> OSError | None:
    """None if something accepts TCP connections on ``host:port``, else the error."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as err:
        return err


def _host_for_url(bind: str) -> str:
    return "127.0.0.1" if bind in ("0.0.0.0", "::") else bind  # noqa: S104 - naming, not binding


def check_target(target: RerunTarget) -> None:
    """Fail before anything is flown or written if ``target`` cannot work: a malformed or
    silent ``connect`` URL, a bad bind address, a ``serve`` port in use."""
    if target.mode in ("serve", "spawn"):
        try:
            ipaddress.ip_address(target.bind)
        except ValueError:
            raise ConfigError(
                "--rerun-bind",
                f"{target.bind!r} is not an IP address; use 127.0.0.1 (this machine only) or "
                "0.0.0.0 (every interface)",
            ) from None
    if target.mode == "serve" and target.port != 0:
        _check_port_free(target.bind, target.port)
    if target.mode == "connect":
        url = str(target.url)
        try:
            rr.GrpcSink(url)
        except (RuntimeError, ValueError) as err:
            raise ConfigError(
                "--rerun",
                f"{url!r} is not a viewer URL ({err}); it looks like rerun+http://HOST:PORT/proxy",
            ) from None
        parsed = urlparse(url)
        port = parsed.port or (80 if parsed.scheme == "rerun+http" else 443)
        err = _answers(parsed.hostname or "127.0.0.1", port, CONNECT_TIMEOUT_S)
        if err is not None:
            raise ConfigError(
                "--rerun",
                f"no viewer answers at {url} ({err.strerror or err}); start one with 'rerun' "
                "(it listens on rerun+http://127.0.0.1:9876/proxy), or use --rerun serve",
            )


def _rerun_executable() -> str | None:
    """The rerun CLI/viewer binary that rerun-sdk ships (package ``rerun_cli``), called directly
    rather than through its Python wrapper script (one interpreter start less)."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        binary = Path(spec.origin).with_name("rerun.exe" if os.name == "nt" else "rerun")
        if binary.is_file():
            return str(binary)
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() else shutil.which("rerun")


def spawn_viewer(bind: str) -> tuple[str | None, str]:
    """Start the native viewer, detached, listening on ``bind`` at a free port.

    Returns ``(url, "")`` once it listens and stays up for ``SPAWN_SETTLE_S``, or
    ``(None, why)`` at once when there is no display, and within ``SPAWN_TIMEOUT_S`` +
    ``SPAWN_SETTLE_S`` when it exits or never listens. Never raises.
    """
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return None, "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    exe = _rerun_executable()
    if exe is None:
        return None, "the rerun viewer executable is not installed beside this Python"
    port = free_port(bind)
    host = _host_for_url(bind)
    try:
        proc = subprocess.Popen(
            [exe, "--port", str(port), "--bind", bind, "--expect-data-soon"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # the viewer outlives the flight
            env=dict(os.environ, RERUN_APP_ONLY="true"),
        )
    except OSError as err:
        return None, f"the viewer did not start ({err})"
    deadline = time.monotonic() + SPAWN_TIMEOUT_S
    listening_since = None
    while time.monotonic() < deadline + SPAWN_SETTLE_S:
        code = proc.poll()
        if code is not None:
            return None, f"the viewer exited at once (code {code}); is the display usable?"
        if listening_since is None and _answers(host, port, 0.2) is None:
            listening_since = time.monotonic()
        if listening_since is not None and time.monotonic() - listening_since >= SPAWN_SETTLE_S:
            return f"rerun+http://{host}:{port}/proxy", ""
        if listening_since is None and time.monotonic() >= deadline:
            break
        time.sleep(0.05)
    proc.kill()
    return None, f"the viewer did not listen within {SPAWN_TIMEOUT_S:.0f} s"


def open_stream(
    target: RerunTarget, path: Path, name: str, announce: Announce
) -> tuple[rr.RecordingStream, str]:
    """A recording stream that saves to ``path`` and, per ``target``, streams live.

    Returns the stream and the mode actually used (``spawn`` falls back to ``save``).
    """
    check_target(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    sinks: list[Any] = [rr.FileSink(str(path))]
    mode = target.mode
    if mode == "spawn":
        t0 = time.monotonic()
        url, why = spawn_viewer(target.bind)
        if url is None:
            announce(
                f"rerun: cannot spawn a viewer: {why}; saving to {path} instead "
                f"(after {time.monotonic() - t0:.1f} s)"
            )
            mode = "save"
        else:
            sinks.append(rr.GrpcSink(url))
            announce(f"rerun: streaming to a new viewer at {url}; saving to {path}")
    elif mode == "connect":
        sinks.append(rr.GrpcSink(str(target.url)))
        announce(f"rerun: streaming to {target.url}; saving to {path}")
    elif mode == "serve":
        port = target.port or free_port(target.bind)
        sinks.append(rr.GrpcServerSink(target.bind, port, server_memory_limit=SERVE_MEMORY_LIMIT))
        url = f"rerun+http://{_host_for_url(target.bind)}:{port}/proxy"
        announce(
            f"rerun: serving live on {url} (bound to {target.bind}; ends with the process); "
            f"open it with: rerun {url}   or in a browser: "
            f"rerun --serve-web --bind 127.0.0.1 {url}; saving to {path}"
        )
    rec = rr.RecordingStream(APP_ID, recording_id=uuid.uuid4())
    rec.set_sinks(*sinks)
    rec.send_recording_name(name)
    return rec, mode


def compact(path: Path, announce: Announce) -> None:
    """Rewrite the finished recording at ``path`` with ``rerun rrd optimize`` (blocks, about
    0.2 s per MB): a flight sends small batches to keep a live viewer current, and each is a
    chunk with its own schema, which inflates the file about eight times. On any failure the
    file stays as it is (complete, just larger) and one line says why."""
    if path.stat().st_size < COMPACT_MIN_BYTES:
        return
    exe = _rerun_executable()
    tmp = path.with_name(f".{path.name}.optimized")
    try:
        if exe is None:
            raise OSError("the rerun executable (package rerun_cli) is not installed")
        proc = subprocess.run(
            [exe, "rrd", "optimize", str(path), "-o", str(tmp)],
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=COMPACT_TIMEOUT_S,
            env=dict(os.environ, RERUN_APP_ONLY="true"),
        )
        if proc.returncode != 0 or not tmp.is_file():
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise OSError(f"rerun rrd optimize failed ({last})")
        os.replace(tmp, path)
    except (OSError, subprocess.SubprocessError) as err:
        tmp.unlink(missing_ok=True)
        announce(f"rerun: kept {path} uncompacted ({err})")


def finish(rec: rr.RecordingStream, path: Path, announce: Announce) -> None:
    """Flush every sink, write the file's footer and compact it (blocks; a few seconds at most
    when a live viewer went away: rerun then waits for it before giving up)."""
    try:
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
    except Exception as err:  # noqa: BLE001 - a live sink failed; the file is still written
        announce(f"rerun: the live stream did not take everything ({err}); {path} is complete")
    finally:
        rec.disconnect()
    compact(path, announce)


class ClosingLog:
    """Context-manager plumbing shared by the loggers."""

    rec: rr.RecordingStream | None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError
