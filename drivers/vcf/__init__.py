"""The virtual Crazyflie: vehicles that speak CRTP over UDP, for flying the real cflib in tests.

Each :class:`VirtualCrazyflie` is one vehicle: our own implementation of the parts of the
Crazyflie firmware's radio protocol (CRTP) that cflib uses, and of the firmware behaviour that
matters to a flight backend. :class:`VcfServer` puts N of them on UDP sockets of 127.0.0.1, one
CRTP packet per datagram (the wire format of cflib's ``udp://`` driver: a header byte
``port << 4 | channel`` and up to 30 bytes of payload), and runs them in one thread.

What a vehicle answers:

=====================  ========================================================================
CRTP port (channel)    behaviour
=====================  ========================================================================
link 15 (0, 1, 3)      echo (cflib's 100 ms pings), source (the "Bitcraze Crazyflie" banner that
                       makes cflib ask for the protocol version), null packets (scan probes)
platform 13 (0, 1)     protocol version (12 by default: supervisor port, v2 TOCs), the legacy
                       arming and crash-recovery requests (answered ``[command, success]``)
log 5 (0, 1, 2)        TOC v2 (info, items), reset, block create/append (v2), start/stop/delete;
                       blocks stream on channel 2 at their requested periods (10 ms units);
                       the Kalman variances converge within ~0.1 s of an estimator reset; a build
                       may lack groups or variables (``VcfFaults.missing_log``)
param 2 (0, 1, 2)      TOC v2, reads, writes (echoed back, as the firmware does)
mem 4 (0)              zero memories
commander 3            legacy roll/pitch/yawrate/thrust: thrust 0 stops the motors (cflib's
                       ``close_link`` sends it); anything else is ignored
generic 7 (0, 1)       stop, hover (body vx/vy, yaw rate deg/s, z), world velocity, position
                       (and the legacy hover/velocity types with their negated yaw rate);
                       notify-setpoint-stop on the meta channel
high-level 8 (0)       take-off, land (``*_2`` layouts), go-to (both layouts), stop, group mask
supervisor 9 (0, 1)    state bitfield, arming, crash recovery, emergency stop and its keepalive
                       (protocol version 12 on; older firmware has no supervisor port)
localization 6 (0, 1)  external position and pose (kept, logged as ``locSrv.*``), the legacy
                       emergency stop and keepalive of protocol versions below 12
=====================  ========================================================================

Firmware behaviour modelled (after the firmware's supervisor and commander): the supervisor's
states (pre-flight, ready to fly = armed, flying, warning level-out, landed, locked); the setpoint
watchdog (a flying vehicle whose setpoint is older than 0.5 s levels out, older than 2 s locks its
motors until a reboot); setpoint priorities (a streamed setpoint overrides the high-level
commander and disables it until it is 0.5 s old, when the commander drops its priority;
``notify_setpoint_stop`` relaxes the priority at once and ages the last setpoint so that it
expires after ``remain_valid_ms``, so a high-level land must follow at once);
disarming while the supervisor still counts the vehicle as flying (2 s after the motors went to
idle) locks it; a landed vehicle's supervisor resets and disarms it, and an auto-arming one takes a
disarm request and arms itself again at its next pass (it stays armed); the high-level commander
stops the motors when its landing ends or on its stop; an emergency stop, or a keepalive that
stops after it was started (1 s), locks until a reboot; the battery drains while the motors run.
Each vehicle records when, at what height and vertical speed and by what its motors last stopped
(``motor_stop``: a stop in the air is a fall) and the one-shot commands it received
(``received``), both in :meth:`VcfServer.snapshot`.

Motion tracks setpoints as the firmware does (:class:`VcfTracking`, fitted to the firmware's
SITL): a hover setpoint ``(vx, vy, yaw rate, z)`` asks for a body-frame velocity, which the vehicle
reaches to 0.9 with a first-order lag (0.2 s), turning at the yaw rate exactly; the height follows
``z`` with its own lag. :data:`EXACT_TRACKING` flies the simulated plant's unicycle instead
(:func:`flightlab.dynamics.step_reference`, the exact arc: ``(v, omega) = (vx, radians(yaw
rate))``). Either is held from a setpoint's arrival until the next one and evaluated exactly at
any instant, so logged states are the state at their timestamps. High-level trajectories are
smooth straight-line moves tracked exactly; the controllers fly the estimate, so a vehicle whose
estimate is off flies off by as much.

Fault knobs (:class:`VcfFaults`, times in seconds after the vehicle first took off): packet loss on
the high-rate streams, one-way latency, dying (power off: silence, motors off, socket closed),
stopping answering (the downlink goes silent, the vehicle still obeys), a lock (as after a crash),
a silent peer (never answers), a supervisor locked from power-on, no positioning system, a drifting
estimate, the estimator resetting itself (the estimate jumps to ``kalman.initialX/Y/Z``, no tumble
reported), the rate of the clock that stamps the log packets, the battery, and log variables the
build lacks.

Use in a test (ports are always picked by the OS)::

    with VcfServer([VirtualCrazyflie("cf1"), VirtualCrazyflie("cf2")]) as vcf:
        uris = vcf.uris        # ["udp://127.0.0.1:40123", "udp://127.0.0.1:40124"]
        ...                    # fly cflib against them

or from a shell: ``flightlab vcf --count 2 --port 0``.

The package, one job a module: :mod:`drivers.vcf.crtp` (the protocol's numbers and packet
helpers), :mod:`drivers.vcf.firmware` (the firmware model), :mod:`drivers.vcf.vehicle` (the CRTP
services of one vehicle), :mod:`drivers.vcf.server` (UDP, the serving thread, the link faults).
"""

from drivers.vcf.firmware import EXACT_TRACKING, SupervisorState, VcfFaults, VcfTracking
from drivers.vcf.server import VcfServer, serve_until_interrupted
from drivers.vcf.vehicle import VirtualCrazyflie, vehicles_for

__all__ = [
    "EXACT_TRACKING",
    "SupervisorState",
    "VcfFaults",
    "VcfServer",
    "VcfTracking",
    "VirtualCrazyflie",
    "serve_until_interrupted",
    "vehicles_for",
]
