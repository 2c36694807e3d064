"""The `pbvic` command."""

from __future__ import annotations

import argparse
import os
import sys

from pbvic.calibration import CalibrationError
from pbvic.config import ConfigError
from pbvic.wire.bus import BusError


class UsageError(Exception):
    """A bad command-line value or input file: the message says which; exit status 2."""


def _cmd_bench(args) -> int:
    from pbvic import bench

    return bench.main(quick=args.quick, only=args.only)


def _cmd_sim(args) -> int:
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering on a machine without a screen
    from pbvic.sim import main as sim_main

    return sim_main(args)


DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def _credentials(args) -> dict:
    """``--user`` and the password in ``--password-file`` (both or neither)."""
    from pbvic.config.deployment import read_password

    user, path = getattr(args, "user", None), getattr(args, "password_file", None)
    if (user is None) != (path is None):
        raise UsageError("--user and --password-file go together (the identity this tool presents)")
    if user is None:
        return {}
    try:
        return {"user": user, "password": read_password(path)}
    except ValueError as exc:
        raise UsageError(f"--password-file: {exc}") from None


def _tls(args) -> dict:
    """``--tls-ca`` (the cell CA a tls/ endpoint's server must be signed by) and, for mutual TLS,
    ``--tls-certificate``/``--tls-key`` (this client's; the key private, chmod 600)."""
    from pbvic.config.secret_files import check_private_file
    from pbvic.wire.zenoh_config import tls_entries

    ca, cert, key = (getattr(args, k, None) for k in ("tls_ca", "tls_certificate", "tls_key"))
    if (cert is None) != (key is None):
        raise UsageError("--tls-certificate and --tls-key go together (this client's certificate for mutual TLS)")
    if any(e.startswith("tls/") for e in getattr(args, "connect", []) or []) and ca is None:
        raise UsageError("--tls-ca: a tls/ endpoint needs the cell CA that signed the robot's certificate")
    try:
        if key is not None:
            check_private_file(key)
        return tls_entries(ca, cert, key, client_auth=cert is not None)
    except ValueError as exc:
        raise UsageError(f"--tls-key: {exc}") from None


def _open_bus(args):
    """A Zenoh client of the given endpoints (the read-only tools declare no token and publish nothing)."""
    from pbvic.wire.bus import ZenohBus

    try:
        return ZenohBus(args.robot, connect=args.connect or [DEFAULT_ENDPOINT], mode="client",
                        connect_timeout_s=3.0, allow_remote=args.allow_remote, extra=_tls(args), **_credentials(args))
    except ValueError as exc:  # a malformed or non-loopback endpoint, a bad robot name, bad credentials
        raise UsageError(f"{exc}" + (" (--allow-remote)" if "not loopback" in str(exc) else "")) from None


def _stop_on_signals():
    """An event set by SIGINT and SIGTERM, and a function restoring the previous handlers."""
    import signal
    import threading

    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    return stop, lambda: [signal.signal(s, h) for s, h in old.items()]


def _cmd_record(args) -> int:
    from pbvic.telemetry.record import record

    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration: expected a positive number of seconds, got {args.duration}")
    if os.path.exists(args.out) and not args.force:
        raise UsageError(f"{args.out} exists: a recording is not overwritten without --force")
    stop, restore = _stop_on_signals()
    try:
        with _open_bus(args) as bus:
            print(f"pbvic record: recording pbvic/{bus.robot}/** from {', '.join(bus.connect)} into {args.out}"
                  + (f" for {args.duration:g} s" if args.duration else " until SIGINT/SIGTERM"), file=sys.stderr)
            report = record(bus, args.out, duration_s=args.duration, images=args.images, stop=stop,
                            metadata={"endpoints": ",".join(bus.connect)})
    finally:
        restore()
    print(report.text(), file=sys.stderr)
    return 0


def _cmd_monitor(args) -> int:
    from pbvic.telemetry.monitor import run_monitor

    if not args.window > 0:
        raise UsageError(f"--window: expected a positive number of seconds, got {args.window}")
    if args.foxglove is not None and not 0 <= args.foxglove <= 65535:
        raise UsageError(f"--foxglove: expected a TCP port 0..65535 (0: any free one), got {args.foxglove}")
    from pbvic.netaddr import is_loopback_host

    if args.foxglove is not None and not (is_loopback_host(args.foxglove_host) or args.allow_remote):
        raise UsageError(f"--foxglove-host {args.foxglove_host} is not loopback (--allow-remote)")
    stop, restore = _stop_on_signals()
    bridge = None
    try:
        with _open_bus(args) as bus:
            if args.foxglove is not None:
                from pbvic.telemetry.foxglove_bridge import FoxgloveBridge

                try:
                    bridge = FoxgloveBridge(bus.robot, host=args.foxglove_host, port=args.foxglove)
                except RuntimeError as exc:
                    raise UsageError(str(exc)) from None
                print(f"pbvic monitor: Foxglove WebSocket on ws://{args.foxglove_host}:{bridge.port}",
                      file=sys.stderr, flush=True)
            return run_monitor(bus, once=args.once, window_s=args.window, stop=stop, source=", ".join(bus.connect),
                               bridge=bridge)
    finally:
        if bridge is not None:
            bridge.close()
        restore()


def _cmd_plot(args) -> int:
    import math

    from pbvic.telemetry.plot import RecordingError, plot_recording

    if args.force_expected is not None and not (math.isfinite(args.force_expected) and args.force_expected > 0):
        raise UsageError(f"--force-expected: expected a positive force in N, got {args.force_expected}")
    try:
        written = plot_recording(args.recording, args.out, force_expected_N=args.force_expected)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    for p in written:
        print(p)
    return 0


def _bus_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"zenoh endpoint of a runtime process or router (repeatable; default {DEFAULT_ENDPOINT})")
    p.add_argument("--robot", default="robot", help="robot name: the key space pbvic/<robot>/ (default: robot)")
    p.add_argument("--allow-remote", action="store_true", help="allow endpoints that are not loopback")
    p.add_argument("--user", default=None, help="the Zenoh user to authenticate as (a router with a users file)")
    p.add_argument("--password-file", default=None, metavar="FILE", help="the file holding --user's password")
    p.add_argument("--tls-ca", default=None, metavar="FILE", help="for tls/ endpoints: the cell CA (ca.pem of "
                                                                  "pbvic certs make)")
    p.add_argument("--tls-certificate", default=None, metavar="FILE", help="this client's certificate (mutual TLS)")
    p.add_argument("--tls-key", default=None, metavar="FILE", help="its private key (mode 0600)")


def _cmd_ctl(args) -> int:
    import json

    from pbvic.wire.bus import check_key
    from pbvic.runtime.service.commands import NotAccepted, send_command

    name = args.name
    try:
        check_key(name, what="command")
        if "/" in name or "*" in name:
            raise ValueError("one key chunk without '/' or '*'")
    except ValueError as exc:
        raise UsageError(f"command {name!r}: {exc}") from None
    if args.timeout is not None and not args.timeout > 0:
        raise UsageError(f"--timeout: expected a positive number of seconds, got {args.timeout}")
    with _open_bus(args) as bus:
        try:
            reply = send_command(bus, name, timeout_s=args.timeout)
        except NotAccepted as exc:
            print(f"pbvic ctl: {exc}", file=sys.stderr)
            if args.json and exc.reply is not None:
                print(json.dumps(exc.reply))
            return 1
    if args.json:
        print(json.dumps(reply))
    elif name == "status":
        st = reply.get("status", {})
        c = st.get("control") or {}
        print(f"{st.get('robot')}: {reply['state']}" + (f" ({st['reason']})" if st.get("reason") else "")
              + (f", {st['busy']} in progress" if st.get("busy") else "")
              + (f"; phase {c.get('phase')}" + (", in contact" if c.get("in_contact") else "")
                 + (f", held ({c['hold_reason']})" if c.get("hold_reason") else "") if c else ""))
        print(json.dumps(st, indent=2))
    else:
        print(f"{name}: {reply.get('result')} (state: {reply['state']})")
    return 0


def _cmd_install_service(args) -> int:
    from pbvic.runtime.service.install import InstallError, install_service

    try:
        for line in install_service(args.prefix, force=args.force):
            print(line)
    except InstallError as exc:
        raise UsageError(str(exc)) from None
    return 0


def _cmd_certs(args) -> int:
    from pbvic.runtime.service.certs import CertError, make_certs

    try:
        for line in make_certs(args.dir, args.host, args.client):
            print(line)
    except CertError as exc:
        raise UsageError(str(exc)) from None
    return 0


def _cmd_estimate(args) -> int:
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    from pbvic.runtime.processes.estimation_process import main as estimation_main

    return estimation_main(["--config", args.config, "--standalone"] + [x for e in args.connect for x in ("--connect", e)])


def _cmd_run(args) -> int:
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # a simulation deployment renders offscreen
    from pbvic.runtime.processes.supervisor import run_deployment

    if getattr(args, "check", False):  # preflight: nothing moves, nothing is written
        from pbvic.runtime.processes.preflight import run_check

        return run_check(args.config, simulate=args.simulate, render_camera=args.render_camera)
    if args.duration is not None and not (args.duration > 0):
        raise ConfigError(f"--duration: expected a positive number of seconds, got {args.duration}")
    return run_deployment(args.config, args.duration, args.out, simulate=args.simulate,
                          render_camera=args.render_camera)


def _cmd_replay(args) -> int:
    import json
    from pathlib import Path

    from pbvic.runtime.replay import replay_recording, replay_run

    path = Path(args.path)
    results = replay_run(path) if path.is_dir() else replay_recording(path)
    results = results if isinstance(results, list) else [results]
    for r in results:
        print(json.dumps(r.as_dict()))
        print(f"{r.prefix}: {r.ticks} ticks, commands max |Δ| {r.max_command_diff_rad:.3g} rad over "
              f"{r.commands_compared}" + (f"; estimates max |Δp| {r.max_estimate_diff_m:.3g} m, |Δq| "
                                          f"{r.max_estimate_diff_quat:.3g} over {r.estimates_compared}"
                                          if r.estimator_replayed else "") + ("; bit-exact" if r.exact else ""),
              file=sys.stderr)
    return 0 if all(r.exact for r in results) else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pbvic", description="Position-based visual impedance control.")
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("bench", help="measure the hot paths; prints one JSON document")
    b.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run, noisier figures)")
    b.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks (JSON key or module)")
    b.set_defaults(func=_cmd_bench)

    s = sub.add_parser("sim", help="run scenarios in the MuJoCo simulation (default: the paper's experiments)")
    s.add_argument("scenarios", nargs="*", metavar="SCENARIO.toml")
    s.add_argument("--out", default="out", help="output folder (default: out/)")
    s.add_argument("--no-render", action="store_true", help="feature-level camera instead of rendered images")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--duration", type=float, default=None, help="override the simulated time of every run [s]")
    s.set_defaults(func=_cmd_sim)

    r = sub.add_parser("record", help="record a robot's key space into MCAP (typed JSON schemas, for Foxglove)")
    r.add_argument("out", metavar="OUT.mcap")
    _bus_arguments(r)
    r.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: at SIGINT/SIGTERM)")
    r.add_argument("--images", action="store_true", help="record camera/frame images too (large)")
    r.add_argument("--force", action="store_true", help="overwrite OUT.mcap if it exists")
    r.set_defaults(func=_cmd_record)

    mo = sub.add_parser("monitor", help="live read-only terminal view of a running robot")
    _bus_arguments(mo)
    mo.add_argument("--once", action="store_true", help="print one snapshot after the collection window and exit")
    mo.add_argument("--window", type=float, default=1.5, help="collection window of --once [s] (default 1.5)")
    mo.add_argument("--foxglove", type=int, default=None, metavar="PORT",
                    help="also serve the live data to Foxglove over WebSocket on PORT (needs foxglove-sdk)")
    mo.add_argument("--foxglove-host", default="127.0.0.1", help="address of the Foxglove server (default 127.0.0.1)")
    mo.set_defaults(func=_cmd_monitor)

    pl = sub.add_parser("plot", help="force/moment and estimate-error figures from a recording (sim or live)")
    pl.add_argument("recording", metavar="REC.mcap")
    pl.add_argument("--out", default=None, help="output folder (default: beside the recording)")
    pl.add_argument("--force-expected", type=float, default=None, metavar="N",
                    help="expected press force [N] to draw, for a live recording that does not carry it")
    pl.set_defaults(func=_cmd_plot)


    ru = sub.add_parser("run", help="run a deployment: the control and estimation processes (and a simulation's "
                                   "hardware) in real time")
    ru.add_argument("--config", required=True, metavar="FILE.toml", help="deployment config (deploy/config/)")
    ru.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: the task's end)")
    ru.add_argument("--out", default="out-run", help="output folder (default: out-run/)")
    ru.add_argument("--simulate", default=None, metavar="SCENARIO.toml",
                    help="dry run: this robot's deployment as it is against the scenario's simulated cell, which "
                         "serves the device kinds the config names on loopback in place of its addresses")
    ru.add_argument("--render-camera", action="store_true",
                    help="with --simulate: serve an OpenCV camera as the cell's rendered frames over MJPEG (the "
                         "configured grabber opens them; needs cores to spare), not as a smart camera's points")
    ru.add_argument("--check", action="store_true",
                    help="preflight, nothing moves: validate the config, open the Zenoh endpoints, reach every "
                         "device (handshake, first sample, first frame), probe the real-time set-up; print a "
                         "table; exit 0 all good, 1 a device or endpoint did not answer, 2 a configuration error")
    ru.set_defaults(func=_cmd_run)

    ct = sub.add_parser("ctl", help="send a lifecycle command to a running deployment (pbvic/<robot>/cmd/)",
                        description="Commands: configure, activate, deactivate, tare, start_task, stop, recover, "
                                    "status. Exit status 0 when the command was accepted, 1 when it was refused, "
                                    "denied or not answered (the reason is printed).")
    ct.add_argument("name", metavar="COMMAND", help="configure | activate | deactivate | tare | start_task | stop | "
                                                   "recover | status")
    _bus_arguments(ct)
    ct.add_argument("--timeout", type=float, default=None, help="seconds to wait for the answer (default: per "
                                                               "command, 240 for configure)")
    ct.add_argument("--json", action="store_true", help="print the answer as JSON")
    ct.set_defaults(func=_cmd_ctl)

    ins = sub.add_parser("install-service", help="install the systemd unit, the robot config and the Zenoh "
                                                 "access files (root; or into --prefix DIR)")
    ins.add_argument("--prefix", default=None, metavar="DIR",
                     help="install under DIR instead of / (paths inside point into DIR; no user, no systemctl)")
    ins.add_argument("--force", action="store_true",
                     help="replace an existing unit and config (else kept; the users file is always kept)")
    ins.set_defaults(func=_cmd_install_service)

    ce = sub.add_parser("certs", help="make a cell's TLS CA and certificates for Zenoh's tls/ endpoints")
    ce_sub = ce.add_subparsers(dest="certs_command", required=True)
    cm = ce_sub.add_parser("make", help="make (or reuse) DIR/ca.pem and a certificate per --host/--client")
    cm.add_argument("dir", metavar="DIR", help="where the CA and the certificates go (created mode 0700)")
    cm.add_argument("--host", action="append", default=[], metavar="NAME", required=True,
                    help="a server's host name or address (the robot PC), once per host")
    cm.add_argument("--client", action="append", default=[], metavar="NAME",
                    help="a client certificate for mutual TLS (tls_client_auth), once per client")
    cm.set_defaults(func=_cmd_certs)

    es = sub.add_parser("estimate", help="run a deployment's estimation process here, joining its pbvic run on "
                                         "another host ([processes] estimation = \"remote\")")
    es.add_argument("--config", required=True, metavar="FILE.toml", help="the deployment config")
    es.add_argument("--connect", action="append", required=True, metavar="ENDPOINT",
                    help="the robot PC's Zenoh endpoint, e.g. tcp/robot-pc:7447 (repeatable)")
    es.set_defaults(func=_cmd_estimate)

    rp = sub.add_parser("replay", help="feed a recording's inputs through the controller and estimator again; "
                                       "report the largest difference from the recorded outputs")
    rp.add_argument("path", metavar="REC.mcap|RUN_DIR", help="a pbvic sim recording or a pbvic run output folder")
    rp.set_defaults(func=_cmd_replay)

    from pbvic.calibration.cli import add_parser as add_calibrate

    add_calibrate(sub)
    from pbvic.sweep.cli import add_parser as add_sweep

    add_sweep(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "calibrate" and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # the simulated cell renders offscreen
    try:
        return int(args.func(args) or 0)
    except CalibrationError as exc:
        print(f"pbvic: calibration refused\n{exc}", file=sys.stderr)
        return 2
    except ConfigError as exc:
        print(f"pbvic: configuration error\n{exc}", file=sys.stderr)
        return 2
    except UsageError as exc:
        print(f"pbvic {args.command}: {exc}", file=sys.stderr)
        return 2
    except BusError as exc:  # an endpoint that did not answer (named), a refused declaration
        print(f"pbvic {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # the reader of our output went away (`pbvic bench | head`): no traceback
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not fail again
        return 1


if __name__ == "__main__":
    sys.exit(main())
