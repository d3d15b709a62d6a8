"""The ``flightlab`` command line.

``flightlab fly MISSION --backend sim`` flies a mission and writes a run directory (with a Rerun
recording unless ``--rerun off``); ``flightlab replay RUN_DIR`` rebuilds a flight's recording from
its records; ``flightlab check MISSION`` validates a mission and prints it fully resolved;
``flightlab vcf --count N --port 0`` serves virtual Crazyflies for ``--backend crazyflie``;
``flightlab mocap publish --from sim MISSION`` streams mocap poses over zenoh (``docs/mocap.md``);
``flightlab sweep SWEEP.yaml`` trains a sweep file's runs as Ray tasks (``docs/sweeps.md``).

Exit codes (see :mod:`flightlab.errors`): 0 completed, 1 internal error, 2 bad input,
3 completed with safety violations, 4 aborted (vehicles brought to a safe state),
5 completed with an episode ended in a deadlock, 130 interrupted by Ctrl-C, 143 by SIGTERM,
129 by SIGHUP (vehicles landed, summary written; a second signal during the landing stops the
motors), 141 stdout closed early (piped into ``head``).

A command-line value that overrides a mission field (``--episodes``, ``--seed``, ``--chain``,
``--realtime``) is applied to the file's data before it is validated, so it passes the same rules
as the field (see :class:`flightlab.mission.Override`).

This module only parses, checks the input, dispatches to the domain modules and maps errors to
exit codes; it is over 600 lines because every command's flags (:func:`build_parser`) and its
handler (``cmd_*``) are kept in one place, the one reference of the command line.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from flightlab import errors
from flightlab.config import parse, short_repr
from flightlab.errors import ConfigError, FlightlabError
from flightlab.mission import MAX_AGENTS, Episodes, Mission, Override, load_mission
from flightlab.records import claim_run_dir
from flightlab.signals import interrupt_reason, signals_as_interrupts

if TYPE_CHECKING:
    from flightlab.telemetry import RerunTarget

EPILOG = (
    "exit codes: 0 completed, 1 internal error, 2 bad input, 3 completed with safety "
    "violations, 4 aborted (vehicles brought to a safe state), 5 completed with a deadlock "
    "(an episode ended with the agents stuck short of their goals), 6 not cleared by the "
    "pre-flight checklist, 7 a sweep's run failed, 130 interrupted (Ctrl-C), "
    "143 SIGTERM, 129 SIGHUP (landed; a second signal stops the motors), 141 output pipe "
    "closed early"
)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be a whole number, got {short_repr(text)}"
        ) from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be a whole number, got {short_repr(text)}"
        ) from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def _nonneg_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {short_repr(text)}") from None
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number, 0 or more, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = _nonneg_float(text)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"must be above 0, got {short_repr(text)}")
    return value


def _offset(text: str) -> tuple[float, float]:
    try:
        dx, dy = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not DX,DY in metres, like 0.5,0") from None
    if not all(abs(v) < 100.0 for v in (dx, dy)):
        raise argparse.ArgumentTypeError(f"{text!r}: each offset must be under 100 m")
    return dx, dy


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a port number, got {short_repr(text)}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be 0 (a free port) to 65535, got {value}")
    return value


def _add_rerun_args(parser: argparse.ArgumentParser, default: str, what: str) -> None:
    """``--rerun MODE [URL]``, ``--rerun-bind``, ``--rerun-port`` (see flightlab.telemetry)."""
    from flightlab.telemetry import DEFAULT_RERUN_PORT

    parser.add_argument(
        "--rerun",
        nargs="+",
        metavar=("MODE", "URL"),
        help=f"Rerun telemetry: save ({what}), serve (also stream live on --rerun-bind:"
        "--rerun-port), spawn (also open the native viewer, if there is a display), "
        "connect URL (also stream to a running viewer), off; default " + default,
    )
    parser.add_argument(
        "--rerun-bind",
        default="127.0.0.1",
        metavar="IP",
        help="address a serve stream or a spawned viewer listens on (127.0.0.1)",
    )
    parser.add_argument(
        "--rerun-port",
        type=_port,
        default=DEFAULT_RERUN_PORT,
        metavar="PORT",
        help=f"port of a serve stream; 0 picks a free one ({DEFAULT_RERUN_PORT})",
    )


def _rerun_target(args: argparse.Namespace, default: str = "save") -> RerunTarget:
    from flightlab.telemetry import RerunTarget, check_target

    target = RerunTarget.from_args(args.rerun or [default], args.rerun_bind, args.rerun_port)
    check_target(target)
    return target


def make_run_dir(root: Path, mission_name: str) -> Path:
    """Create ``root/<YYYYmmdd-HHMMSS>-<mission>`` (suffixed ``-2``, ``-3`` ... if taken).

    ``mkdir`` is the claim: of two runs started in the same second, each gets its own directory.
    """
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in mission_name)
    try:
        root.mkdir(parents=True, exist_ok=True)
        for k in range(1, 1000):
            path = root / (f"{stamp}-{safe}" if k == 1 else f"{stamp}-{safe}-{k}")
            try:
                path.mkdir()
                return path
            except FileExistsError:
                continue
    except FileExistsError:
        raise ConfigError("--runs-dir", f"{root} is a file; give a directory") from None
    except OSError as err:
        raise ConfigError(
            "--runs-dir", f"cannot create a run directory in {root} ({err.strerror})"
        ) from None
    raise ConfigError("--runs-dir", f"cannot find a free run directory name in {root}")


def _load_mission(path: str, overrides: Sequence[Override] = ()) -> Mission:
    """The mission file at ``path``, validated with ``overrides``, its starts checked against
    its safety chain (what every command that flies, trains or checks a mission loads)."""
    from safety.chain import check_starts

    return load_mission(path, overrides, check=check_starts)


def _overrides(args: argparse.Namespace) -> list[Override]:
    """The mission fields the command line overrides (``fly``, ``demos``), as overrides."""
    from safety.chain import chain_override

    out = []
    if getattr(args, "chain", None):
        out.append(chain_override(args.chain))
    if args.seed is not None:
        out.append(Override("--seed", "seed", args.seed))
    if args.episodes is not None:
        out.append(Override("--episodes", "episodes.count", args.episodes))
    if getattr(args, "realtime", False):
        out.append(Override("--realtime", "sim.mode", "realtime"))
    if getattr(args, "mocap", None) and getattr(args, "backend", None) == "sim":
        out.append(Override("--mocap", "sim.mode", "realtime"))  # a rehearsal runs in real time
    return out


def _print_summary(summary: dict, run_dir: Path) -> None:
    v = summary["violations"]
    vtxt = ", ".join(f"{k} {n}" for k, n in v.items() if n) or "none"
    tc = summary["tick_compute_s"]
    trips = ", ".join(f"{k} {n}" for k, n in summary["watchdog_trips"].items()) or "none"
    inter = ", ".join(f"{k} {n}" for k, n in summary["interventions"].items()) or "none"
    sep = summary["min_separation_m"]
    lines = [
        f"{summary['mission']} on {summary['backend']} with {summary['policy']}: "
        f"{summary['outcome']}, {summary['episodes']} episode(s), "
        f"success {summary['success_rate'] * 100:.0f}%, {summary['steps']} steps",
        f"  violation ticks: {vtxt}",
    ]
    if summary.get("untrusted_ticks"):
        u = ", ".join(f"{k} {n}" for k, n in summary["untrusted_violations"].items() if n)
        lines.append(
            f"  untrusted ticks: {summary['untrusted_ticks']} (some state not trusted; their "
            f"violations, not counted above: {u or 'none'})"
        )
    if sep is not None:
        lines.append(f"  separation: min {sep:.3f} m, max {summary['max_separation_m']:.3f} m")
    if summary["min_obstacle_clearance_m"] is not None:
        lines.append(f"  obstacle clearance: min {summary['min_obstacle_clearance_m']:.3f} m")
    lines += [
        f"  interventions: {inter}; watchdog trips: {trips}",
        f"  tick compute: p50 {tc['p50'] * 1e3:.3f} ms, p99 {tc['p99'] * 1e3:.3f} ms, "
        f"max {tc['max'] * 1e3:.3f} ms; deadline misses {summary['deadline_misses']}",
    ]
    if summary["deadlocks"]:
        lines.append(
            f"  deadlocks: {summary['deadlocks']} episode(s) ended with the agents stuck short "
            "of their goals (the events name them)"
        )
    if summary["reason"]:
        lines.append(f"  reason: {summary['reason']}")
    lines.append(f"  run directory: {run_dir}")
    print("\n".join(lines))


def cmd_fly(args: argparse.Namespace) -> int:
    """Fly a mission; returns the exit code."""
    from drivers import create_plant
    from flightlab.clock import MonotonicClock
    from flightlab.policies import make_policy
    from flightlab.runner import run_flight
    from flightlab.telemetry import barrier_for, open_flight_telemetry

    mission = _load_mission(args.mission, _overrides(args))
    target = _rerun_target(args)  # a bad URL or a busy port fails before anything is written
    clock = MonotonicClock()
    policy_name = args.policy or mission.policy.type
    policy = make_policy(mission, policy_name)
    options = _backend_options(args)
    plant = create_plant(args.backend, mission, clock=clock, mocap=args.mocap, **options)
    preflight = _preflight(args, mission, plant)  # NotCleared before anything is written
    from safety.chain import build_chain

    chain = build_chain(mission)  # loads learned checkpoints: fails before anything is written
    if args.run_dir:
        run_dir = claim_run_dir(Path(args.run_dir), mission.to_data())
    else:
        run_dir = make_run_dir(Path(args.runs_dir), mission.name)
    show = mission.telemetry.progress and not args.quiet

    def progress(done: int, total: int, acc: object) -> None:
        if show and total > 1:
            eps = acc.episodes  # type: ignore[attr-defined]
            ok = sum(e["success"] for e in eps)
            print(f"\r  episode {done}/{total}, success {ok}/{len(eps)}", end="", file=sys.stderr)
            if done == total:
                print(file=sys.stderr)

    realtime = args.backend != "sim" or mission.sim.mode == "realtime"
    telemetry = open_flight_telemetry(
        target,
        run_dir / "recording.rrd",
        mission,
        chain.names,
        barrier_for(mission, chain),
        info={"run_dir": str(run_dir), "backend": args.backend, "policy": policy_name},
    )
    with telemetry:
        result = run_flight(
            mission,
            plant,
            policy,
            run_dir,
            clock=clock,
            chain=chain,
            backend=args.backend,
            policy_name=policy_name,
            pacing="realtime" if realtime else "lockstep",
            progress=progress,
            telemetry=telemetry,
            preflight=preflight,
            warn=lambda message: print(f"flightlab: warning: {message}", file=sys.stderr),
        )
    _print_summary(result.summary, run_dir)
    if telemetry.path is not None:
        print(f"  recording: {telemetry.path} (open it with: rerun {telemetry.path})")
    if result.outcome == "interrupted":
        return errors.EXIT_INTERRUPTED
    if result.outcome == "aborted":
        return errors.EXIT_ABORTED
    if result.summary["violation_ticks"] > 0:
        return errors.EXIT_SAFETY_VIOLATION
    if result.summary["deadlocks"] > 0:
        return errors.EXIT_DEADLOCK
    return errors.EXIT_OK


def _preflight(args: argparse.Namespace, mission: Mission, plant: object) -> dict | None:
    """For ``--backend crazyflie``: the passing checklist that clears this flight (or the
    recorded ``--skip-checklist``); :class:`~flightlab.errors.NotCleared` if there is none."""
    if args.backend != "crazyflie":
        return None
    if args.skip_checklist:
        return {
            "checklist": None,
            "skipped": True,
            "message": "--skip-checklist: flown without a pre-flight checklist",
        }
    from flightlab.checklist.run import find_passing
    from flightlab.settings.checklist import load_checklist_config

    cfg = load_checklist_config(mission.crazyflie.checklist)
    uris = [lk.uri for lk in plant.links]  # type: ignore[attr-defined]
    path, why = find_passing(Path(args.runs_dir), mission, uris, cfg.valid_for_min)
    if path is None:
        raise errors.NotCleared(
            f"take-off refused: {why}; run flightlab checklist {args.mission} --backend "
            "crazyflie with the same vehicles and options (--uri, --chain, --episodes, --seed), "
            "or pass --skip-checklist"
        )
    return {
        "checklist": str(path),
        "skipped": False,
        "message": f"cleared by the checklist {path}",
    }


def cmd_checklist(args: argparse.Namespace) -> int:
    """Run the pre-flight checklist; 0 if it passed, 6 (not cleared) if not."""
    from flightlab.checklist.run import run_checklist
    from flightlab.settings.checklist import load_checklist_config

    mission = _load_mission(args.mission, _overrides(args))
    cfg = load_checklist_config(args.checklist or mission.crazyflie.checklist)
    uris: list[str] = []
    if args.backend == "crazyflie":
        from drivers.crazyflie import CrazyfliePlant

        given = _backend_options(args).get("uris")
        uris = [lk.uri for lk in CrazyfliePlant.from_mission(mission, uris=given).links]  # type: ignore[arg-type]
    elif args.uri:
        _backend_options(args)  # the error for --uri off the crazyflie backend
    if args.mocap and args.backend != "crazyflie":
        raise ConfigError("--mocap", "the checklist checks motion capture for --backend crazyflie")
    if args.run_dir:
        run_dir = claim_run_dir(Path(args.run_dir), mission.to_data())
    else:
        run_dir = make_run_dir(Path(args.runs_dir), f"{mission.name}-checklist")

    def ask(question: str) -> bool:
        print(f"  confirm: {question}? [y/N] ", end="", flush=True)
        answer = sys.stdin.readline()
        return answer.strip().lower() in ("y", "yes")

    interactive = sys.stdin is not None and sys.stdin.isatty()
    report = run_checklist(
        mission,
        args.backend,
        run_dir,
        cfg=cfg,
        uris=uris,
        mocap=args.mocap,
        policy=args.policy,
        confirm=ask if interactive else None,
        assume_yes=args.yes,
    )
    print(report.table())
    print(f"  report: {run_dir / 'checklist.json'}")
    return errors.EXIT_OK if report.passed else errors.EXIT_NOT_CLEARED


def _backend_options(args: argparse.Namespace) -> dict[str, object]:
    """Options of ``flightlab fly`` that go to the plant backend (``--uri``)."""
    if not args.uri:
        return {}
    if args.backend != "crazyflie":
        raise ConfigError(
            "--uri",
            f"the {args.backend} backend takes no URIs; drop --uri or use --backend crazyflie",
        )
    return {"uris": [u for u in args.uri.split(",") if u.strip()]}


def cmd_vcf(args: argparse.Namespace) -> int:
    """Serve virtual Crazyflies on UDP until interrupted."""
    from drivers import vcf

    starts = names = None
    if args.mission:
        mission = _load_mission(args.mission)
        if args.count is not None and args.count != mission.n_agents:
            raise ConfigError(
                "--count", f"{args.count} vehicles for a mission of {mission.n_agents} agents"
            )
        count = mission.n_agents
        starts = [a.start for a in mission.agents]
        names = [a.name for a in mission.agents]
    else:
        count = args.count or 1
    if count > MAX_AGENTS:
        raise ConfigError("--count", f"must be at most {MAX_AGENTS} (a mission's most agents)")
    if args.fault_agent is not None and not 0 <= args.fault_agent < count:
        raise ConfigError("--fault-agent", f"must name one of the {count} vehicles (0-based)")
    if args.start_offset is not None:
        if args.fault_agent is None:
            raise ConfigError("--start-offset", "needs --fault-agent: the vehicle to move")
        starts = (
            [tuple(s) for s in starts] if starts else [(0.0, 0.5 * k, 0.0) for k in range(count)]
        )
        x, y, yaw = starts[args.fault_agent]
        starts[args.fault_agent] = (x + args.start_offset[0], y + args.start_offset[1], yaw)
    try:
        faults = vcf.VcfFaults(
            loss=args.loss,
            latency_s=args.latency_ms / 1000.0,
            die_at_s=args.die_at,
            silent_at_s=args.silent_at,
            lock_at_s=args.lock_at,
            mute=args.mute,
            locked=args.locked,
            no_positioning=args.no_positioning,
            estimate_drift_m_s=args.estimate_drift,
            battery_start_v=args.battery_start,
            battery_drain_v_per_s=args.battery_drain,
            clock_rate=args.clock_rate,
            estimator_reset_at_s=args.estimator_reset_at,
            seed=args.seed,
            missing_log=tuple(v.strip() for v in (args.no_log or "").split(",") if v.strip()),
        )
        tracking = (
            vcf.EXACT_TRACKING
            if args.exact_tracking
            else vcf.VcfTracking(args.velocity_gain, args.velocity_tau, args.height_tau)
        )
        vehicles = vcf.vehicles_for(
            count,
            starts,
            names,
            faults,
            args.fault_agent,
            protocol_version=args.protocol_version,
            auto_arm=args.auto_arm,
            tracking=tracking,
        )
    except ValueError as err:
        raise ConfigError("vcf", str(err)) from None
    try:
        server = vcf.VcfServer(vehicles, host=args.host, port=args.port)
        server.start()
    except OSError as err:
        raise ConfigError("--port", str(err)) from None
    if not args.truth:
        return vcf.serve_until_interrupted(server)
    from drivers.mocap_publish import TruthPublisher
    from drivers.zenoh_session import parse_mocap_flag

    try:
        endpoint = parse_mocap_flag(args.truth, "--truth") or "tcp/127.0.0.1:7448"
        truth = TruthPublisher(server, [v.name for v in vehicles], [endpoint]).start()
    except BaseException:
        server.stop()
        raise
    try:
        print(f"ground truth on {endpoint} (vcf/<name>/truth)", flush=True)
        return vcf.serve_until_interrupted(server)
    finally:
        truth.stop()


def cmd_mocap_publish(args: argparse.Namespace) -> int:
    """Stream mocap poses over zenoh until interrupted (or the source ends)."""
    import threading

    from drivers import mocap_publish as mp
    from drivers.zenoh_session import parse_mocap_flag
    from flightlab.records import load_records

    if args.from_run:
        if args.source or args.mission:
            raise ConfigError(
                "--from-run", "give either --from-run RUN_DIR or --from SOURCE MISSION"
            )
        run = Path(args.from_run)
        try:
            data = json.loads((run / "mission.json").read_text())
        except (OSError, ValueError) as err:
            raise ConfigError("--from-run", f"{run} has no readable mission.json ({err})") from None
        from flightlab.mission import mission_from_data

        mission = mission_from_data(data)
        rec = load_records(run)
        if len(rec.t_s) == 0:
            raise ConfigError("--from-run", f"{run} has no recorded ticks to replay")
        truth: object = mp.RunTruth(rec.state, rec.t_s)
    else:
        if not args.source or not args.mission:
            raise ConfigError(
                "--from", "give --from sim MISSION, --from vcf MISSION or --from-run RUN_DIR"
            )
        mission = _load_mission(args.mission)
        truth = None
    bodies = list(mission.mocap.body_names(tuple(a.name for a in mission.agents)))
    swap = None
    if args.swap:
        names = [n.strip() for n in args.swap.split(",")]
        if len(names) != 2 or not all(n in bodies for n in names) or names[0] == names[1]:
            raise ConfigError("--swap", f"name two different bodies of {', '.join(bodies)}: A,B")
        swap = (bodies.index(names[0]), bodies.index(names[1]))
    jump_body = 0
    if args.jump_body:
        if args.jump_body not in bodies:
            raise ConfigError("--jump-body", f"{args.jump_body!r} is none of {', '.join(bodies)}")
        jump_body = bodies.index(args.jump_body)
    faults = mp.PublishFaults(
        slow_at_s=args.slow_at,
        slow_rate_hz=args.slow_rate,
        jump_at_s=args.jump_at,
        jump_m=args.jump_m,
        jump_body=jump_body,
        swap=swap,
        bad_at_s=args.bad_payload_at,
        bad_kind=args.bad_kind,
        gap_at_s=args.gap_at,
        gap_s=args.gap_s,
    )
    listen = parse_mocap_flag(args.listen, "--listen") if args.listen else None
    listen = listen or (mission.mocap.connect[0] if mission.mocap.connect else "tcp/127.0.0.1:7447")
    rate = args.rate or mission.mocap.rate_hz
    truth_ep = parse_mocap_flag(args.truth, "--truth") if args.truth else None
    pub = mp.PosePublisher(mission.mocap, bodies, listen=[listen])
    pub.open()
    stop = threading.Event()
    try:
        if truth is None:
            if args.source == "vcf":
                truth = mp.VcfTruth(bodies, [truth_ep or "tcp/127.0.0.1:7448"])
            else:
                truth = mp.SimTruth(mission)
        keys = ", ".join(mission.mocap.key_of(b) for b in bodies)
        print(f"publishing {keys} at {rate:g} Hz on {listen}", flush=True)
        try:
            frames = mp.stream(pub, truth, rate, stop, faults, args.duration)  # type: ignore[arg-type]
        except KeyboardInterrupt:
            frames = pub.frame
        print(f"published {frames} frame(s)", flush=True)
    finally:
        if truth is not None:
            truth.close()  # type: ignore[attr-defined]
        pub.close()
    return errors.EXIT_OK


def cmd_demos(args: argparse.Namespace) -> int:
    """Record expert demonstrations, or turn recorded flights into demonstrations."""
    from flightlab.demos import demos_from_runs, record_demos, save_demos

    if bool(args.mission) == bool(args.from_run):
        raise ConfigError("demos", "give either a MISSION to fly the expert or --from-run RUN...")
    if args.from_run:
        if not args.out:
            raise ConfigError("--out", "is required with --from-run (the demonstrations file)")
        demos = demos_from_runs([Path(r) for r in args.from_run])
        path = save_demos(demos, args.out)
        print(f"{len(demos)} demonstration pairs from {len(args.from_run)} run(s) -> {path}")
        return errors.EXIT_OK
    mission = _load_mission(args.mission, _overrides(args))
    run_dir = make_run_dir(Path(args.runs_dir), f"{mission.name}-demos")
    demos, result = record_demos(
        mission, run_dir, start_noise_m=args.start_noise, start_heading_rad=args.start_heading
    )
    path = save_demos(demos, args.out) if args.out else run_dir / "demos.npz"
    s = result.summary
    print(
        f"{len(demos)} demonstration pairs from {s['episodes']} expert episode(s) of "
        f"{mission.name}: success {s['success_rate'] * 100:.0f}%, violation ticks "
        f"{s['violation_ticks']} -> {path}"
    )
    return errors.EXIT_SAFETY_VIOLATION if s["violation_ticks"] else errors.EXIT_OK


def cmd_cbf(args: argparse.Namespace) -> int:
    """Fit, refit or report the learned CBF."""
    from flightlab import cbf
    from flightlab.demos import load_demos
    from safety.learned_checkpoint import load_checkpoint

    if args.cbf_command in ("fit", "refit") and args.out and Path(args.out).exists():
        if not Path(args.out).is_dir():  # checked before a fit that may take minutes
            raise ConfigError("--out", f"{args.out} is a file; give a directory")
    if args.cbf_command == "report":
        ckpts = [load_checkpoint(p) for p in args.checkpoints]
        for path, ck in zip(args.checkpoints, ckpts):
            print(f"CBF {path} (mission {ck.mission}, {len(ck.refits)} fit(s))")
            print(cbf.report_text(ck.report, ck.refits))
        if args.png:
            print(f"plot -> {cbf.plot_checkpoints(args.checkpoints, ckpts, args.png)}")
        return errors.EXIT_OK
    before = None
    if args.cbf_command == "fit":
        mission = _load_mission(args.mission)
        demos = load_demos(args.demos)
        out_dir = _cbf_out_dir(args, mission.name)
        result = cbf.fit_from_demos(mission, demos)
    else:  # refit
        before = load_checkpoint(args.checkpoint)
        mission = _load_mission(args.mission)
        states, actions = cbf.runtime_window(mission, args.runs)
        out_dir = _cbf_out_dir(args, mission.name)
        result = cbf.refit(before, mission, states, actions)
    out_dir.mkdir(parents=True, exist_ok=True)
    path, png = cbf.write_fit(result, out_dir, before)
    print(f"CBF of {result.mission.name} -> {path} (report.json, {png.name})")
    print(cbf.report_text(result.report, result.refits))
    return errors.EXIT_OK


def _cbf_out_dir(args: argparse.Namespace, mission_name: str) -> Path:
    """``--out``, or a new run directory under ``--runs-dir``."""
    return Path(args.out) if args.out else make_run_dir(Path(args.runs_dir), f"{mission_name}-cbf")


def cmd_train(args: argparse.Namespace) -> int:
    """Train TD3 with the safety chain (or from recorded runs)."""
    if args.from_runs:
        from flightlab.offline import train_from_runs

        if not args.init:
            raise ConfigError(
                "--init", "is required with --from-runs (the checkpoint to start from)"
            )
        if not args.out:
            raise ConfigError(
                "--out", "is required with --from-runs (where the new checkpoint goes)"
            )
        summary = train_from_runs(
            [Path(r) for r in args.from_runs], Path(args.init), Path(args.out), updates=args.updates
        )
        print(
            f"trained from {summary['transitions']} recorded transitions, {summary['updates']} "
            f"updates -> {summary['checkpoint']}"
        )
        return errors.EXIT_OK
    if not args.mission:
        raise ConfigError("train", "give a MISSION (or --from-runs RUN... --init CHECKPOINT)")
    mission = _load_mission(args.mission, [Override("--seed", "seed", args.seed)])
    try:
        parse(Episodes, {"count": args.episodes})
    except ConfigError as err:
        raise ConfigError("--episodes", f"{err.problem} (the range of episodes.count)") from None
    target = _rerun_target(args)  # a bad URL or a busy port fails before anything is written
    if args.out:
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise ConfigError("--out", f"{out} is a file; give a directory")
        if not args.resume:
            if out.exists() and any(out.iterdir()):
                raise ConfigError(
                    "--out", f"{out} is not empty; use --resume to continue it or a new path"
                )
            claim_run_dir(out, mission.to_data(), "--out")
    elif args.resume:
        raise ConfigError("--resume", "needs --out, the run directory to continue")
    else:
        out = make_run_dir(
            Path(args.runs_dir), f"{mission.name}-{args.arm.replace('+', '-')}-s{args.seed}"
        )
    from flightlab.telemetry import open_training_telemetry
    from flightlab.train import Trainer  # torch: imported once the input is known to be good

    show = not args.quiet
    trainer = Trainer(
        mission,
        args.arm,
        args.seed,
        out,
        progress=(lambda line: print(line, file=sys.stderr)) if show else None,
    )
    with open_training_telemetry(target, out / "recording.rrd", mission) as telemetry:
        trainer.telemetry = telemetry
        try:
            result = trainer.run(args.episodes, resume=args.resume)
        except KeyboardInterrupt as err:
            # Batches commit whole (flightlab.signals.deferred): the checkpoint on disk holds
            # every episode up to the last finished batch; the batch in flight is lost.
            done = len(trainer.episodes)
            have = (out / "checkpoint.pt").is_file()
            state = (
                f"checkpoint.pt holds {done} episode(s); continue with --resume --out {out}"
                if have
                else f"no checkpoint yet in {out}; --resume --out {out} starts it over"
            )
            print(f"flightlab: interrupted: {interrupt_reason(err)}; {state}", file=sys.stderr)
            return errors.EXIT_INTERRUPTED
    s = result.summary
    v = ", ".join(f"{k} {n}" for k, n in s["training_violations"].items() if n) or "none"
    to90 = s["episodes_to_90"]
    reached = f"first reached after {to90} episodes" if to90 is not None else "never reached"
    e90 = s.get("eval_episodes_to_90")
    evals = (
        f"evaluated at 90% or more first after {e90} episodes"
        if e90 is not None
        else "no evaluation during training reached 90%"
    )
    print(
        f"{s['mission']} arm {s['arm']} seed {s['seed']}: {s['episodes']} episodes, {s['steps']} steps, "
        f"{s['updates']} updates, {s['wall_s']:.0f} s\n"
        f"  training violation ticks: {v}\n"
        f"  evaluation success of the last actor {s['final_success_rate']:.0%} (the best kept "
        f"{s['best_actor_success_rate']:.0%}); {evals}; 90% training success {reached}\n"
        f"  run directory: {out} (checkpoint.pt, replay-a.rows, replay-b.rows, episodes.jsonl, "
        "evals.jsonl, summary.json"
        f"{', recording.rrd' if telemetry.path else ''})"
    )
    return errors.EXIT_OK


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run a sweep file's training runs as Ray tasks (or list them: ``--dry-run``)."""
    from flightlab.sweep import load_sweep
    from flightlab.sweep_index import SweepIndex

    sweep = load_sweep(Path(args.sweep))
    out = Path(args.out) if args.out else Path("runs") / "sweeps" / sweep.name
    if args.address and (args.num_cpus or args.ray_temp_dir):
        flag = "--num-cpus" if args.num_cpus else "--ray-temp-dir"
        raise ConfigError(flag, "sizes the local Ray instance; not with --address (a cluster)")
    if args.dry_run:
        index = SweepIndex.open(out, sweep, create=False)
        counts = ", ".join(f"{n} {state}" for state, n in index.counts().items() if n)
        print(f"sweep {sweep.name}: {len(sweep.runs)} runs ({counts}) -> {out}")
        shared = set.intersection(*(set(map(repr, r.overrides)) for r in sweep.runs))
        if shared:
            every = [(k, v) for k, v in sweep.runs[0].overrides if repr((k, v)) in shared]
            print("  every run: " + ", ".join(f"{k}={short_repr(v, 40)}" for k, v in every))
        for r in index.runs.values():
            run = r.spec
            settings = ", ".join(
                f"{k}={short_repr(v, 40)}" for k, v in run.overrides if repr((k, v)) not in shared
            )
            print(
                f"  {run.name}  arm {run.arm}  seed {run.seed}  episodes {run.episodes}  "
                f"{Path(run.mission_file).name}{'  ' + settings if settings else ''}  [{r.state}]"
            )
        return errors.EXIT_OK
    from flightlab.results import finish
    from flightlab.sweep_ray import run_sweep

    say = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr))
    try:
        index = run_sweep(
            sweep,
            out,
            address=args.address,
            num_cpus=args.num_cpus,
            temp_dir=args.ray_temp_dir,
            say=say,
            status_every_s=args.status_every,
        )
    except KeyboardInterrupt:
        # Not interrupt_reason(err): Ray's wait turns the signal's exception into a plain
        # KeyboardInterrupt, and the exit code (from main's guard) says which signal it was.
        print(
            "flightlab: interrupted; each running run keeps its last checkpoint; start the same "
            f"command again to resume the sweep in {out}",
            file=sys.stderr,
        )
        return errors.EXIT_INTERRUPTED
    done = index.done_runs()
    if done:
        finish(out, done, print)
    failed = [r for r in index.runs.values() if r.state == "failed"]
    print(
        f"sweep {sweep.name}: {len(done)} of {len(index.runs)} runs done, {len(failed)} failed; "
        f"index {out / 'index.json'}" + (f", table {out / 'results.md'}" if done else "")
    )
    for r in failed:
        print(f"  failed {r.spec.name}: {r.reason}")
    return errors.EXIT_RUNS_FAILED if failed else errors.EXIT_OK


def cmd_replay(args: argparse.Namespace) -> int:
    """Rebuild a flight's Rerun recording from its records."""
    from flightlab.telemetry.replay import replay_run

    target = _rerun_target(args)
    if target.mode == "off":
        raise ConfigError("--rerun", "replay needs somewhere to send the recording; not 'off'")
    done = replay_run(Path(args.run_dir), target, Path(args.out) if args.out else None)
    print(f"replayed {done['ticks']} ticks and {done['events']} events -> {done['path']}")
    return errors.EXIT_OK


def cmd_check(args: argparse.Namespace) -> int:
    """Validate a mission and print it fully resolved."""
    mission = _load_mission(args.mission)
    print(json.dumps(mission.to_data(), indent=2))
    return errors.EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    from drivers import backend_names
    from flightlab.policies import POLICY_TYPES
    from safety.chain import CHAIN_VARIANTS

    parser = argparse.ArgumentParser(
        prog="flightlab",
        description="Fly multi-agent missions through a safety chain; learn between batches.",
        epilog=EPILOG,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    fly = sub.add_parser("fly", help="fly a mission's episodes", epilog=EPILOG)
    fly.add_argument("mission", help="mission YAML file, for example missions/connectivity.yaml")
    fly.add_argument("--backend", default="sim", choices=backend_names(), help="plant backend")
    fly.add_argument(
        "--policy",
        help=f"override the mission's policy: {', '.join(POLICY_TYPES)} or a training checkpoint.pt",
    )
    fly.add_argument("--chain", choices=CHAIN_VARIANTS, help="override the mission's safety chain")
    fly.add_argument("--episodes", type=_positive_int, help="override the episode count")
    fly.add_argument("--seed", type=_seed, help="override the mission's seed")
    fly.add_argument("--runs-dir", default="runs", help="parent of new run directories")
    fly.add_argument("--run-dir", help="exact run directory (must be new or empty)")
    fly.add_argument("--realtime", action="store_true", help="sim: pace by the wall clock")
    fly.add_argument("--quiet", action="store_true", help="no progress line")
    _add_rerun_args(fly, "save", "recording.rrd in the run directory")
    fly.add_argument(
        "--uri",
        help="crazyflie: vehicle URIs, comma-separated, one per agent in order (overrides the "
        "mission's agents[i].uri), e.g. radio://0/80/2M/E7E7E7E701,udp://127.0.0.1:19850",
    )

    fly.add_argument(
        "--mocap",
        metavar="zenoh[:ENDPOINT]",
        help="positions from motion capture over zenoh (crazyflie: forwarded to the vehicles; "
        "sim: the sim's truth published and read back), e.g. zenoh:tcp/127.0.0.1:7447",
    )
    fly.add_argument(
        "--skip-checklist",
        action="store_true",
        help="crazyflie: take off without a passing pre-flight checklist (recorded in the run)",
    )
    fly.set_defaults(func=cmd_fly)

    cl = sub.add_parser(
        "checklist",
        help="the pre-flight checklist: every check measured, one report, exit 0 if it passed",
        epilog=EPILOG,
    )
    cl.add_argument("mission", help="mission YAML file")
    cl.add_argument("--backend", default="sim", choices=backend_names(), help="plant backend")
    cl.add_argument("--uri", help="crazyflie: vehicle URIs, comma-separated, in agent order")
    cl.add_argument("--mocap", metavar="zenoh[:ENDPOINT]", help="crazyflie: check the mocap too")
    cl.add_argument("--policy", help="the policy the flight will fly (a checkpoint.pt or a name)")
    cl.add_argument("--chain", choices=CHAIN_VARIANTS, help="as flightlab fly --chain")
    cl.add_argument("--episodes", type=_positive_int, help="as flightlab fly --episodes")
    cl.add_argument("--seed", type=_seed, help="as flightlab fly --seed")
    cl.add_argument(
        "--checklist", help="thresholds file (default: the mission's crazyflie.checklist)"
    )
    cl.add_argument("--yes", action="store_true", help="answer the operator's confirmations yes")
    cl.add_argument("--runs-dir", default="runs", help="parent of new run directories")
    cl.add_argument("--run-dir", help="exact run directory (must be new or empty)")
    cl.set_defaults(func=cmd_checklist)

    replay = sub.add_parser(
        "replay", help="rebuild a flight's Rerun recording from its records", epilog=EPILOG
    )
    replay.add_argument("run_dir", metavar="RUN_DIR", help="run directory of 'flightlab fly'")
    replay.add_argument("--out", help="recording to write (default: RUN_DIR/replay.rrd)")
    _add_rerun_args(replay, "save", "to --out")
    replay.set_defaults(func=cmd_replay)

    vcf_p = sub.add_parser(
        "vcf",
        help="serve virtual Crazyflies over CRTP/UDP (for --backend crazyflie without hardware)",
        epilog=EPILOG,
    )
    vcf_p.add_argument(
        "--count", type=_positive_int, help=f"number of vehicles (1; at most {MAX_AGENTS})"
    )
    vcf_p.add_argument(
        "--port", type=_port, default=0, help="first UDP port, one per vehicle (0: free ports)"
    )
    vcf_p.add_argument("--host", default="127.0.0.1", help="address to bind (127.0.0.1)")
    vcf_p.add_argument("--mission", help="place the vehicles at this mission's starts")
    vcf_p.add_argument("--protocol-version", type=int, default=12, help="CRTP protocol (12)")
    vcf_p.add_argument("--auto-arm", action="store_true", help="arm without a request")
    vcf_p.add_argument("--fault-agent", type=int, help="apply the fault knobs to this vehicle only")
    vcf_p.add_argument("--loss", type=_nonneg_float, default=0.0, help="stream packet loss, 0..1")
    vcf_p.add_argument("--latency-ms", type=_nonneg_float, default=0.0, help="one-way latency, ms")
    vcf_p.add_argument("--die-at", type=_nonneg_float, help="power off S s after take-off")
    vcf_p.add_argument("--silent-at", type=_nonneg_float, help="stop answering S s after take-off")
    vcf_p.add_argument("--lock-at", type=_nonneg_float, help="lock (crash) S s after take-off")
    vcf_p.add_argument("--mute", action="store_true", help="never answer (a silent peer)")
    vcf_p.add_argument("--locked", action="store_true", help="supervisor locked from power-on")
    vcf_p.add_argument(
        "--start-offset",
        type=_offset,
        metavar="DX,DY",
        help="place the --fault-agent vehicle this far from its start, m",
    )
    vcf_p.add_argument(
        "--no-positioning", action="store_true", help="the position estimate never settles"
    )
    vcf_p.add_argument(
        "--estimate-drift",
        type=_nonneg_float,
        default=0.0,
        metavar="M_S",
        help="in flight the position estimate drifts along +x at M_S m/s, but for external poses",
    )
    vcf_p.add_argument(
        "--battery-start", type=_nonneg_float, default=4.15, help="battery at power-on, V (4.15)"
    )
    vcf_p.add_argument(
        "--battery-drain", type=_nonneg_float, default=0.001, help="drain in flight, V/s (0.001)"
    )
    vcf_p.add_argument(
        "--clock-rate",
        type=_nonneg_float,
        default=1.0,
        metavar="RATE",
        help="the log timestamps' clock runs at RATE x the host's (1; 0.983: 1.7 %% slow)",
    )
    vcf_p.add_argument(
        "--estimator-reset-at",
        type=_nonneg_float,
        metavar="S",
        help="S s after take-off the estimator resets itself: the estimate jumps to "
        "kalman.initialX/Y/Z (no tumble reported)",
    )
    vcf_p.add_argument(
        "--velocity-gain",
        type=_nonneg_float,
        default=0.9,
        help="share of a commanded velocity the vehicle reaches (0.9, fitted to the firmware)",
    )
    vcf_p.add_argument(
        "--velocity-tau",
        type=_nonneg_float,
        default=0.2,
        metavar="S",
        help="time constant of the velocity's first-order lag, s (0.2)",
    )
    vcf_p.add_argument(
        "--height-tau",
        type=_nonneg_float,
        default=0.15,
        metavar="S",
        help="time constant of the height's lag, s (0.15)",
    )
    vcf_p.add_argument(
        "--exact-tracking",
        action="store_true",
        help="track velocity setpoints exactly (the sim's unicycle) instead",
    )
    vcf_p.add_argument("--seed", type=_seed, default=0, help="seed of the loss draws (0)")
    vcf_p.add_argument(
        "--no-log",
        metavar="VARS",
        help="a firmware build without these log groups or variables, comma-separated "
        "(pm.vbat,kalman)",
    )
    vcf_p.add_argument(
        "--truth",
        metavar="zenoh[:ENDPOINT]",
        help="publish the vehicles' true poses on vcf/<name>/truth (for 'mocap publish --from "
        "vcf'), listening on ENDPOINT (tcp/127.0.0.1:7448)",
    )
    vcf_p.set_defaults(func=cmd_vcf)

    mocap = sub.add_parser("mocap", help="motion capture over zenoh", epilog=EPILOG)
    mocap_sub = mocap.add_subparsers(dest="mocap_command", required=True, metavar="COMMAND")
    pub = mocap_sub.add_parser(
        "publish", help="stream mocap poses over zenoh (docs/mocap.md)", epilog=EPILOG
    )
    pub.add_argument("mission", nargs="?", help="mission YAML file (its bodies and key)")
    pub.add_argument(
        "--from",
        dest="source",
        choices=["sim", "vcf"],
        help="sim: a simulated flight of the mission; vcf: the virtual Crazyflies' truth",
    )
    pub.add_argument("--from-run", metavar="RUN_DIR", help="replay a recorded flight's states")
    pub.add_argument("--rate", type=_positive_float, help="poses per second (mocap.rate_hz)")
    pub.add_argument("--listen", metavar="zenoh:ENDPOINT", help="listen here (tcp/127.0.0.1:7447)")
    pub.add_argument("--truth", metavar="zenoh:ENDPOINT", help="--from vcf: where the truth is")
    pub.add_argument("--duration", type=_positive_float, help="stop after S seconds")
    pub.add_argument("--slow-at", type=_nonneg_float, help="fault: slow down S s after take-off")
    pub.add_argument("--slow-rate", type=_positive_float, default=30.0, help="slowed rate (30)")
    pub.add_argument("--jump-at", type=_nonneg_float, help="fault: jump S s after take-off")
    pub.add_argument("--jump-m", type=float, default=1.0, help="the jump along x, m (1)")
    pub.add_argument("--jump-body", help="the body that jumps (the first)")
    pub.add_argument("--swap", metavar="A,B", help="fault: publish bodies A and B swapped")
    pub.add_argument(
        "--bad-payload-at", type=_nonneg_float, help="fault: a wrong payload S s after take-off"
    )
    pub.add_argument("--bad-kind", choices=["version", "length"], default="version")
    pub.add_argument("--gap-at", type=_nonneg_float, help="fault: no poses from S s after take-off")
    pub.add_argument("--gap-s", type=_nonneg_float, default=0.5, help="the gap's length, s (0.5)")
    pub.set_defaults(func=cmd_mocap_publish)

    demos = sub.add_parser(
        "demos",
        help="record expert demonstrations P_dem (or convert recorded flights)",
        epilog=EPILOG,
    )
    demos.add_argument("mission", nargs="?", help="mission YAML file to fly the expert on")
    demos.add_argument("--episodes", type=_positive_int, help="expert episodes to fly")
    demos.add_argument("--seed", type=_seed, help="override the mission's seed")
    demos.add_argument(
        "--start-noise", type=_nonneg_float, default=0.1, help="start position noise, m (0.1)"
    )
    demos.add_argument(
        "--start-heading", type=_nonneg_float, default=0.3, help="start heading noise, rad (0.3)"
    )
    demos.add_argument("--from-run", nargs="+", metavar="RUN", help="recorded run directories")
    demos.add_argument("--out", help="demonstrations file to write (.npz)")
    demos.add_argument("--runs-dir", default="runs", help="parent of new run directories")
    demos.set_defaults(func=cmd_demos)

    cbf = sub.add_parser("cbf", help="fit, refit or report the learned CBF", epilog=EPILOG)
    cbf_sub = cbf.add_subparsers(dest="cbf_command", required=True, metavar="CBF_COMMAND")
    fit = cbf_sub.add_parser("fit", help="fit h from demonstrations P_dem", epilog=EPILOG)
    fit.add_argument(
        "mission", help="mission YAML file (its learned_cbf section configures the fit)"
    )
    fit.add_argument("--demos", required=True, help="demonstrations file (flightlab demos)")
    fit.add_argument("--out", help="output directory (default: a new run directory)")
    fit.add_argument("--runs-dir", default="runs", help="parent of new run directories")
    refit_p = cbf_sub.add_parser(
        "refit", help="aggregate runtime data P_RL from flights and refit", epilog=EPILOG
    )
    refit_p.add_argument("checkpoint", help="the CBF checkpoint to refit (cbf.pt)")
    refit_p.add_argument("mission", help="mission YAML file")
    refit_p.add_argument("--runs", nargs="+", required=True, help="run directories (X_RL)")
    refit_p.add_argument("--out", help="output directory (default: a new run directory)")
    refit_p.add_argument("--runs-dir", default="runs", help="parent of new run directories")
    rep = cbf_sub.add_parser(
        "report", help="print (and plot) a CBF's validity report", epilog=EPILOG
    )
    rep.add_argument("checkpoints", nargs="+", help="CBF checkpoints (cbf.pt)")
    rep.add_argument("--png", help="write h over the relative position, one panel per checkpoint")
    cbf.set_defaults(func=cmd_cbf)

    from safety.chain import ARMS

    train = sub.add_parser("train", help="train TD3 through the safety chain", epilog=EPILOG)
    train.add_argument("mission", nargs="?", help="mission YAML file")
    train.add_argument("--arm", choices=ARMS, default="cbf+shield", help="safety arm (cbf+shield)")
    train.add_argument(
        "--episodes", type=_positive_int, default=400, help="training episodes (400)"
    )
    train.add_argument("--seed", type=_seed, default=0, help="seed (0)")
    train.add_argument("--out", help="run directory (default: a new one under --runs-dir)")
    train.add_argument("--runs-dir", default="runs", help="parent of new run directories")
    train.add_argument("--resume", action="store_true", help="continue the run in --out")
    train.add_argument("--from-runs", nargs="+", metavar="RUN", help="train from recorded flights")
    train.add_argument("--init", help="with --from-runs: the training checkpoint to start from")
    train.add_argument("--updates", type=_positive_int, help="with --from-runs: gradient updates")
    train.add_argument("--quiet", action="store_true", help="no progress lines")
    _add_rerun_args(train, "save", "recording.rrd in the run directory")
    train.set_defaults(func=cmd_train)

    sw = sub.add_parser(
        "sweep",
        help="train a sweep file's runs (missions x arms x seeds x overrides) as Ray tasks",
        epilog=EPILOG,
    )
    sw.add_argument(
        "sweep", metavar="SWEEP", help="sweep YAML file, for example sweeps/paper-1000.yaml"
    )
    sw.add_argument("--out", help="the sweep's directory (default: runs/sweeps/<its name>)")
    sw.add_argument(
        "--address",
        metavar="auto|HOST:PORT",
        help="join this Ray cluster (default: a Ray instance of its own on this machine)",
    )
    sw.add_argument(
        "--num-cpus", type=_positive_int, help="runs side by side on this machine (its cores)"
    )
    sw.add_argument("--ray-temp-dir", help="the local Ray instance's session files (Ray's default)")
    sw.add_argument(
        "--dry-run", action="store_true", help="list the runs and their states; run none"
    )
    sw.add_argument(
        "--status-every",
        type=_positive_float,
        default=60.0,
        metavar="S",
        help="print the counts and the ETA at least every S seconds (60)",
    )
    sw.add_argument("--quiet", action="store_true", help="no progress lines")
    sw.set_defaults(func=cmd_sweep)

    check = sub.add_parser("check", help="validate a mission and print it resolved", epilog=EPILOG)
    check.add_argument("mission", help="mission YAML file")
    check.set_defaults(func=cmd_check)
    return parser


def _stdout_closed() -> int:
    """stdout's reader went away (``flightlab check M | head -1``): stop quietly.

    As the Python docs advise (signal, "Note on SIGPIPE"): point stdout at devnull, so that the
    flush at exit does not fail again, and exit with a code of our own.
    """
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return errors.EXIT_BROKEN_PIPE


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: run a command and turn every error into one line and an exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    with signals_as_interrupts() as guard:
        code = _run(args)
    # SIGTERM and SIGHUP take Ctrl-C's path (land, then summary); the code says which came.
    return guard.exit_code() if code == errors.EXIT_INTERRUPTED else code


def _run(args: argparse.Namespace) -> int:
    """Run the chosen command; every error becomes one line and an exit code."""
    try:
        code = int(args.func(args))
        sys.stdout.flush()  # a reader that went away (| head) fails here, inside the try
        return code
    except BrokenPipeError:
        return _stdout_closed()
    except FlightlabError as err:
        print(f"flightlab: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt as err:
        print(f"flightlab: interrupted: {interrupt_reason(err)}", file=sys.stderr)
        return errors.EXIT_INTERRUPTED
    except Exception as err:  # noqa: BLE001 - the last line of defence: one line, not a traceback
        if os.environ.get("FLIGHTLAB_DEBUG"):
            traceback.print_exc()
        print(
            f"flightlab: internal error ({type(err).__name__}: {err}); this is a bug - "
            "rerun with FLIGHTLAB_DEBUG=1 for the traceback and report it",
            file=sys.stderr,
        )
        return errors.EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
