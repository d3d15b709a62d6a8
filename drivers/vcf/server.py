"""The virtual Crazyflies' server: N vehicles on UDP sockets of one host, one CRTP packet per
datagram, served by one thread, with the fault knobs that act on the link (loss, latency, a
vehicle that powers off and closes its port).

Example::

    with VcfServer(vehicles_for(2)) as vcf:
        uris = vcf.uris        # ["udp://127.0.0.1:40123", "udp://127.0.0.1:40124"]
        vcf.snapshot(0)        # pose, supervisor state, battery, ... of vehicle 0 now

or from a shell: ``flightlab vcf --count 2 --port 0`` (:func:`serve_until_interrupted`).
"""

from __future__ import annotations

import heapq
import math
import random
import selectors
import socket
import threading
import time
from collections.abc import Callable, Sequence

from drivers.vcf.crtp import is_stream
from drivers.vcf.vehicle import VirtualCrazyflie


class VcfServer:
    """N virtual Crazyflies on UDP sockets of ``host``, served by one thread.

    ``port`` 0 lets the OS pick a free port for each vehicle; otherwise vehicle k binds
    ``port + k``. :meth:`start` binds and starts the thread (or use the server as a context
    manager); :meth:`stop` ends it and closes the sockets. Reads of a vehicle's state from another
    thread go through :meth:`snapshot` or hold :attr:`lock`.
    """

    def __init__(
        self,
        vehicles: Sequence[VirtualCrazyflie],
        host: str = "127.0.0.1",
        port: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not vehicles:
            raise ValueError("a VcfServer needs at least one vehicle")
        self.vehicles = list(vehicles)
        self.host = host
        self.port = int(port)
        self.clock = clock
        self.lock = threading.RLock()
        self._socks: list[socket.socket | None] = []
        self._peers: list[tuple[str, int] | None] = [None] * len(self.vehicles)
        self._rngs = [random.Random(v.faults.seed * 1000 + k) for k, v in enumerate(vehicles)]
        self._queue: list[tuple[float, int, str, int, bytes]] = []
        self._seq = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.ports: list[int] = []
        #: Stream packets the loss knob weighed and those it dropped, per vehicle (both ways).
        self.streamed = [0] * len(self.vehicles)
        self.dropped = [0] * len(self.vehicles)

    @property
    def uris(self) -> list[str]:
        """The cflib URI of every vehicle, in order."""
        return [f"udp://{self.host}:{p}" for p in self.ports]

    def start(self) -> VcfServer:
        """Bind every vehicle's socket and start serving (returns at once)."""
        if self._thread is not None:
            raise RuntimeError("VcfServer already started")
        now = self.clock()
        for k, v in enumerate(self.vehicles):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind((self.host, 0 if self.port == 0 else self.port + k))
            except OSError as err:
                s.close()
                self._close_sockets()
                raise OSError(
                    f"vcf: cannot bind {self.host}:{self.port + k} ({err}); use --port 0 "
                    "to let the system pick free ports"
                ) from None
            s.setblocking(False)
            self._socks.append(s)
            self.ports.append(s.getsockname()[1])
            v.reboot(now)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="vcf-server", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the sockets (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_sockets()

    def __enter__(self) -> VcfServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def reboot(self, index: int) -> None:
        """Power-cycle vehicle ``index`` (clears a lock; back on the floor at its start)."""
        with self.lock:
            self.vehicles[index].reboot(self.clock())

    def snapshot(self, index: int) -> dict:
        """A consistent view of vehicle ``index`` now: pose, state, battery, motors (and when,
        where and why they last stopped), params, the one-shot commands received."""
        with self.lock:
            v = self.vehicles[index]
            v.advance(self.clock())
            return {
                "pose": v.pose,
                "estimate": v.estimate,
                "ext_poses_used": v.ext_poses_used,
                "ext_pose": v.ext_pose,
                "state": v.state,
                "armed": v.armed,
                "battery_v": v.battery_v,
                "motors_running": v.motors_running,
                "dead": v.dead,
                "params": v.param_values,
                "packets_in": v.packets_in,
                "packets_out": v.packets_out,
                "received": list(v.received),
                "motor_stop": v.motor_stop,
                "streamed": self.streamed[index],
                "dropped": self.dropped[index],
            }

    def _close_sockets(self) -> None:
        for s in self._socks:
            if s is not None:
                s.close()
        self._socks = [None] * len(self._socks)

    # -- the serving thread -------------------------------------------------------------------
    def _push(self, due: float, kind: str, index: int, data: bytes) -> None:
        self._seq += 1
        heapq.heappush(self._queue, (due, self._seq, kind, index, data))

    def _send(self, index: int, data: bytes) -> None:
        sock, peer = self._socks[index], self._peers[index]
        if sock is None or peer is None:
            return
        try:
            sock.sendto(data, peer)
        except OSError:
            pass  # the client went away; it may come back

    def _emit(self, now: float, index: int, packets: list[bytes]) -> None:
        v = self.vehicles[index]
        rng = self._rngs[index]
        for pk in packets:
            if v.faults.loss > 0.0 and is_stream(pk[0], True):
                self.streamed[index] += 1
                if rng.random() < v.faults.loss:
                    self.dropped[index] += 1
                    continue
            if v.faults.latency_s > 0.0:
                self._push(now + v.faults.latency_s, "out", index, pk)
            else:
                self._send(index, pk)

    def _deliver(self, now: float, index: int, data: bytes) -> None:
        self._emit(now, index, self.vehicles[index].receive(now, data))

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        for k, s in enumerate(self._socks):
            if s is not None:
                sel.register(s, selectors.EVENT_READ, k)
        try:
            while not self._stop.is_set():
                with self.lock:
                    now = self.clock()
                    due = min([v.next_due() for v in self.vehicles] + [now + 0.05])
                    if self._queue:
                        due = min(due, self._queue[0][0])
                timeout = min(max(due - now, 0.0), 0.05)
                events = sel.select(timeout)
                with self.lock:
                    now = self.clock()
                    for key, _ in events:
                        self._read(key.data, now, sel)
                    while self._queue and self._queue[0][0] <= now:
                        _, _, kind, k, data = heapq.heappop(self._queue)
                        if kind == "in":
                            self._deliver(now, k, data)
                        else:
                            self._send(k, data)
                    for k, v in enumerate(self.vehicles):
                        self._emit(now, k, v.poll(now))
                        if v.dead and self._socks[k] is not None:
                            sel.unregister(self._socks[k])
                            self._socks[k].close()  # power off: the port stops existing
                            self._socks[k] = None
        finally:
            sel.close()

    def _read(self, index: int, now: float, sel: selectors.BaseSelector) -> None:
        sock = self._socks[index]
        if sock is None:
            return
        v = self.vehicles[index]
        rng = self._rngs[index]
        for _ in range(64):
            try:
                data, peer = sock.recvfrom(64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # for example ICMP from a client that closed its socket
            self._peers[index] = peer
            if v.faults.loss > 0.0 and data and is_stream(data[0], False):
                self.streamed[index] += 1
                if rng.random() < v.faults.loss:
                    self.dropped[index] += 1
                    continue
            if v.faults.latency_s > 0.0:
                self._push(now + v.faults.latency_s, "in", index, data)
            else:
                self._deliver(now, index, data)


def serve_until_interrupted(server: VcfServer, out: object = None) -> int:
    """Print the vehicles' URIs, serve until Ctrl-C, SIGTERM or SIGHUP, stop, then print each
    vehicle's external poses fused and its estimate's error; returns exit code 0."""
    import signal
    import sys

    stream = out or sys.stdout
    stop = threading.Event()
    stops = (signal.SIGTERM, signal.SIGHUP)
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in stops}
    try:
        for v, uri in zip(server.vehicles, server.uris):
            x, y, yaw = v.start_pose
            print(f"{uri} {v.name} at ({x:g}, {y:g}, {yaw:g})", file=stream)
        print(f"fly with: --uri {','.join(server.uris)}", file=stream, flush=True)
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        server.stop()
        for k, v in enumerate(server.vehicles):
            snap = server.snapshot(k)
            err = math.dist(snap["estimate"], snap["pose"][:2])
            print(
                f"{v.name}: {snap['ext_poses_used']} external poses fused; estimate "
                f"{err:.3f} m from the truth",
                file=stream,
                flush=True,
            )
    return 0
