"""`roadtwin ...`: offline batch commands, `service NAME`, `up` and `status`.

Argument parsing lives here only; every command body is a function taking plain values, so the
same code runs from tests without argv. Bad input is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from roadtwin import __version__
from roadtwin.errors import RoadtwinError

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130

_log = logging.getLogger("roadtwin.cli")


def _cmd_simulate(args: argparse.Namespace) -> int:
    from roadtwin.sim.files import simulate_to_dir

    written = simulate_to_dir(
        Path(args.out),
        args.scenario.replace("-", "_"),
        duration_s=args.duration,
        seed=args.seed,
        mode=args.mode,
        los=args.los,
        motion=args.motion.replace("-", "_"),
        n_tags=args.tags,
        sigma_toa_m=args.sigma_toa,
        channel=args.channel,
        nlos_share=args.nlos_share,
    )
    for p in written.values():
        print(p)
    return EXIT_OK


def _cmd_locate(args: argparse.Namespace) -> int:
    from roadtwin.locator.batch import LocateOptions, locate_files, rejected_input

    opts = LocateOptions(
        solver=args.solver,
        filter=args.filter,
        sigma_toa_m=args.sigma_toa,
        mckf_sigma=args.mckf_sigma,
        accel_psd_m2ps3=args.accel_psd_m2ps3,
        speed_sigma_mps=args.speed_sigma,
        mode=args.mode,
        coupling=args.coupling,
        max_gdop=args.max_gdop,
    )
    n, fixes = locate_files(Path(args.anchors), Path(args.input), Path(args.output), opts)
    rejected = rejected_input(fixes)
    if rejected:
        _log.warning("locate: rejected input: %s", ", ".join(f"{k}={v}" for k, v in rejected.items()))
    if fixes.sigma_estimated:
        _log.info("locate: TOA noise estimated from the data: %.4f m (--sigma-toa sets it)",
                  fixes.sigma_toa_m)  # fmt: skip
    print(f"{n} fixes -> {args.output}", file=sys.stderr)
    return EXIT_OK


def _cmd_pose(args: argparse.Namespace) -> int:
    from roadtwin.errors import InputError
    from roadtwin.pose_fusion.batch import pose_files

    if (args.tdoa is None) == (args.input is None):
        raise InputError("pose", "give either --input FIXES.csv or --anchors + --tdoa TDOA.csv")
    method = args.method or ("filter" if args.tdoa is not None else "rigid")
    if args.tdoa is not None:
        if method != "filter" or args.anchors is None:
            raise InputError("--tdoa", "the TDOA rows need --anchors and --method filter")
        from roadtwin.pose_fusion.filter_batch import filter_pose_files

        out, n = filter_pose_files(Path(args.body), Path(args.anchors), Path(args.tdoa),
                                   Path(args.output),
                                   Path(args.plc) if args.plc is not None else None,
                                   args.sigma_toa)  # fmt: skip
        c = out.counters
        _log.info("pose: %d UWB epochs, %d contradicted the filter, %d restarts; PLC samples "
                  "accepted %d", c.get("uwb_epochs", 0), c.get("uwb_contradicts", 0),
                  c.get("reinit", 0), c.get("plc_accepted", 0))  # fmt: skip
        print(f"{n} poses -> {args.output}", file=sys.stderr)
        return EXIT_OK
    if method == "filter":
        raise InputError("--method", "filter needs the TDOA rows: --anchors and --tdoa")
    if args.plc is not None:
        raise InputError("--plc", "the PLC fuses in the filter only: --anchors and --tdoa")
    args.method = method
    table, n = pose_files(
        Path(args.body),
        Path(args.input),
        Path(args.output),
        method=args.method,
        max_gap_s=args.max_gap,
    )
    if table.skipped:
        _log.warning("pose: %d epochs without enough tags were skipped", table.skipped)
    print(f"{n} poses -> {args.output}", file=sys.stderr)
    return EXIT_OK


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from roadtwin.evaluate import run_report
    from roadtwin.sim.channel import ChannelConfig  # imported here: locate does not need sim

    sigma = args.sigma_toa if args.sigma_toa is not None else ChannelConfig.sigma_toa_m
    print(
        run_report(
            scenario=args.scenario,
            duration_s=args.duration,
            seed=args.seed,
            sigma_toa_m=sigma,
        )
    )
    return EXIT_OK


def _cmd_service(args: argparse.Namespace) -> int:
    from roadtwin.services import run_service

    return run_service(args.name, Path(args.config) if args.config else None)


def _cmd_replay(args: argparse.Namespace) -> int:
    from roadtwin.archive.service import replay_main
    from roadtwin.config import load_site

    site = load_site(Path(args.config) if args.config else None)
    speed = None if args.speed == "max" else _positive_float(args.speed, "--speed")
    stats = replay_main(site, [Path(f) for f in args.files], speed, identity=args.identity)
    print(stats.summary(), file=sys.stderr)
    return EXIT_OK


def _seconds(text: str) -> float:
    """An argparse type: a positive, finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0 and finite, got {text!r}")
    return value


def _positive_float(text: str, name: str) -> float:
    from roadtwin.errors import InputError

    try:
        value = float(text)
    except ValueError:
        raise InputError(name, f"expected a number or 'max', got {text!r}") from None
    if not value > 0:
        raise InputError(name, f"must be > 0, got {text!r}")
    return value


def _client_site(config: str | None) -> Any:
    """The site file a bus client uses: ``config``, or, when its bus is plain and `roadtwin
    up` runs it secured (up's resolved ``<var_dir>/up/site.toml`` of the same site, with TLS),
    that resolved file: its certificates are the ones the running router trusts."""
    from roadtwin.config import load_site
    from roadtwin.up import RESOLVED_SITE

    site = load_site(Path(config) if config else None)
    if site.bus.tls is not None or site.bus.auth is not None:
        return site
    resolved = site.var_dir / RESOLVED_SITE
    if not resolved.exists():
        return site
    up_site = load_site(resolved)
    if up_site.name == site.name and up_site.bus.tls is not None and up_site.acl.enabled:
        print(f"roadtwin: the bus of {site.source} is secured by `roadtwin up`: using {resolved}",
              file=sys.stderr)  # fmt: skip
        return up_site
    return site


def _cmd_status(args: argparse.Namespace) -> int:
    from roadtwin.bus import status

    site = _client_site(args.config)
    got = status.collect(site, window_s=args.window, timeout_s=args.timeout,
                         identity=args.identity)  # fmt: skip
    as_json = args.json or not sys.stdout.isatty()
    print(status.to_json(got) if as_json else status.to_table(got))
    return EXIT_OK


def _cmd_acl(args: argparse.Namespace) -> int:
    from roadtwin.bus import acl
    from roadtwin.config import load_site

    site = load_site(Path(args.config) if args.config else None)
    if args.identities:
        print("\n".join(acl.identities(site)))
    else:
        print(acl.policy_json5(site), end="")
    return EXIT_OK


def _cmd_units(args: argparse.Namespace) -> int:
    """`roadtwin units --out DIR`: the systemd units of the registry (roadtwin.systemd_units);
    with --check, exit 1 naming each file of DIR that drifts from them."""
    from roadtwin import systemd_units

    out = Path(args.out)
    if args.check:
        stale = systemd_units.drift(out)
        for name in stale:
            print(f"stale: {out / name}", file=sys.stderr)
        return 1 if stale else EXIT_OK
    for path in systemd_units.write_units(out):
        print(path)
    return EXIT_OK


def _add_user(args: argparse.Namespace) -> int:
    """`certs user` and `dashboard user`: one scrypt users-file line (roadtwin.plc.security),
    the password from --password-file or asked for, never echoed."""
    import getpass

    from roadtwin.plc import security

    if args.password_file:
        password = security.read_password_file(args.password_file)
    else:
        password = getpass.getpass(f"password for {args.name}: ")
    security.add_user(Path(args.users), args.name, password, args.role)
    print(f"{args.name} ({args.role}) -> {args.users}")
    return EXIT_OK


def _cmd_check(args: argparse.Namespace) -> int:
    """`roadtwin check`: the site file parses and validates, and its store path is usable."""
    from roadtwin.config import check_site_paths, load_site

    site = load_site(Path(args.config) if args.config else None)
    check_site_paths(site)
    print(f"{site.source}: site {site.name!r} OK")
    return EXIT_OK


def _cmd_certs(args: argparse.Namespace) -> int:
    """`roadtwin certs create|user|bus`: a site's OPC UA certificates and users
    (deploy/opcua/), and its bus identities (roadtwin.security.bus_pki)."""

    from roadtwin.security import opcua_pki as certs

    if args.certs_command == "bus":
        from roadtwin.bus import acl
        from roadtwin.config import load_site
        from roadtwin.security import bus_pki

        site = load_site(Path(args.config) if args.config else None)
        hosts = args.router_host or ["localhost", "127.0.0.1"]
        pki = bus_pki.create_bus_pki(Path(args.dir), site.name, acl.identities(site),
                                     router_hosts=hosts, passwords=args.passwords,
                                     force=args.force, ca_key_dir=args.ca_key_dir)  # fmt: skip
        print(pki.ca)
        print(pki.router)
        for ident in pki.identities:
            print(pki.certificate(ident))
        if pki.users_file is not None:
            print(pki.users_file)
        return EXIT_OK
    if args.certs_command == "create":
        pki = certs.create_site_pki(Path(args.dir), args.site, server_hosts=args.server_host,
                                    client_hosts=args.client_host, force=args.force)  # fmt: skip
        for path in (pki.ca, pki.server, pki.server_key, pki.client, pki.client_key,
                     pki.trusted_dir):  # fmt: skip
            print(path)
        return EXIT_OK
    return _add_user(args)


#: `roadtwin command send` exit codes by CommandResult status (no answer: EXIT_NO_ANSWER).
EXIT_COMMAND = {"executed": 0, "rejected": 3, "failed": 4}
EXIT_NO_ANSWER = 5


def _cmd_command(args: argparse.Namespace) -> int:
    """`roadtwin command keygen|send`: operator keys and signed commands (docs/commands.md)."""
    from roadtwin.plc import commands

    if args.command_action == "keygen":
        out = Path(args.out or f"{args.operator}.ed25519.pem")
        key = commands.generate_key(args.operator, out)
        line = key.line()
        if args.operators_file:
            with open(args.operators_file, "a", encoding="utf-8") as f:
                f.write(line + "\n")
        print(f"private key: {out} (0600: keep it with the operator)")
        print(f"public key line for [plc.commands] operators_file:\n{line}")
        return EXIT_OK
    from roadtwin.commands import client as command_client

    site = _client_site(args.config)
    cmd = command_client.signed_command(
        site.name, args.machine, args.operator, commands.load_private_key(Path(args.key)),
        args.target, command_client.parse_value(args.value), args.reason,
    )  # fmt: skip
    result = command_client.send(site.bus.for_identity(args.identity), cmd, args.timeout)
    if result is None:
        print(f"command {cmd.command_id}: no answer within {args.timeout:g} s", file=sys.stderr)
        return EXIT_NO_ANSWER
    print(result.to_json().decode("utf-8"))
    return EXIT_COMMAND[result.status]


def _cmd_dashboard(args: argparse.Namespace) -> int:
    """`roadtwin dashboard user|gateway-key`: operator logins and the gateway key
    (docs/dashboard.md)."""

    from roadtwin.dashboard import provision

    if args.dashboard_action == "gateway-key":
        key = provision.gateway_key(Path(args.key))
        print(f"gateway key: {args.key} (0600: keep it on the dashboard host)")
        for op in args.operator or []:
            line = provision.operator_line(op, key)
            if args.operators_file:
                provision.add_operator_line(Path(args.operators_file), line)
            print(line)
        return EXIT_OK
    return _add_user(args)


def _cmd_up(args: argparse.Namespace) -> int:
    from roadtwin.up import run_up

    return run_up(
        config=Path(args.config) if args.config else None,
        mysql_url=args.mysql,
        duration_s=args.duration,
        secure_bus=not args.insecure_bus,
        plc_alarms=tuple(args.plc_alarm or ()),
        **({} if args.stop_budget is None else {"stop_budget_s": args.stop_budget}),
    )


# -- roadtwin stats (issue 15) ---------------------------------------------------------------


def _utc_ns(text: str | None) -> int | None:
    """ISO-8601 UTC time ('2025-12-13T08:00:00', 'Z' allowed) -> ns since the epoch."""
    import datetime as dt

    from roadtwin.errors import InputError

    if text is None:
        return None
    try:
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise InputError("--from/--to", f"expected an ISO-8601 time, got {text!r}") from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.UTC)
    return int(t.timestamp() * 1e6) * 1000


def _cmd_stats(args: argparse.Namespace) -> int:
    from roadtwin.stats import jobs

    out = Path(args.out)
    if args.stats_command == "table2":
        written = jobs.table2_job(
            args.source, Path(args.reference), out, machine=args.machine,
            reference_epoch_ns=args.reference_epoch_ns, group=args.group, skip_s=args.skip,
            good_only=args.good_only, max_ref_gap_s=args.max_ref_gap,
            t0_ns=_utc_ns(args.t_from), t1_ns=_utc_ns(args.t_to),
            config=Path(args.config) if args.config else None,
        )  # fmt: skip
    elif args.stats_command == "shift":
        written = jobs.shift_job(
            args.source, Path(args.config), out, machine=args.machine, shift=args.shift,
            cutting_var=args.cutting_var, cutting_above=args.cutting_above,
        )  # fmt: skip
    else:
        written = jobs.health_job(
            args.source, out, t0_ns=_utc_ns(args.t_from), t1_ns=_utc_ns(args.t_to)
        )
    for p in written.values():
        print(p)
    return EXIT_OK


def _add_stats_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from roadtwin.stats.defaults import CUTTING_ABOVE, CUTTING_VAR, MAX_REF_GAP_S  # no polars

    s = sub.add_parser(
        "stats",
        help="statistics (polars): Table 2 against a reference, shift report, positioning health",
        description="Read the twin store (mysql://..., sqlite:PATH or *.sqlite3) or .mcap archives "
        "(files or folders, comma-separated) lazily and write Markdown, CSV, JSON and PNG "
        "into --out. docs/stats.md describes every figure.",
    )
    ss = s.add_subparsers(dest="stats_command", required=True, metavar="JOB")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--source", required=True, help="mysql://u:p@h:port/db | sqlite:PATH | .mcap"
    )
    common.add_argument("--out", required=True, help="output folder (created)")
    t = ss.add_parser("table2", parents=[common], help="pose error against a reference CSV")
    t.add_argument("--reference", required=True,
                   help="CSV: t (s), x,y,z (m), heading_deg,pitch_deg,roll_deg (any of them), "
                   "optional group; e.g. truth_pose.csv of roadtwin simulate")  # fmt: skip
    t.add_argument("--reference-epoch-ns", type=int, default=0,
                   help="Unix ns of the reference's t = 0 (default 0: t is Unix seconds)")  # fmt: skip
    t.add_argument("--machine", default=None, help="machine id (needed if several)")
    t.add_argument("--group", choices=("all", "station", "reference"), default="all",
                   help="all; station: each stop of the reference; reference: its group column")  # fmt: skip
    t.add_argument("--skip", type=float, default=0.0,
                   help="seconds after the first pose left out (roadtwin evaluate: 2)")  # fmt: skip
    t.add_argument("--good-only", action="store_true", help="only poses of quality ok")
    t.add_argument("--max-ref-gap", type=float, default=MAX_REF_GAP_S,
                   help="widest reference interval interpolated across (s)")  # fmt: skip
    t.add_argument("--from", dest="t_from", default=None, help="UTC start (ISO-8601)")
    t.add_argument("--to", dest="t_to", default=None, help="UTC end (ISO-8601)")
    t.add_argument("--config", default=None, help="site file: the planned axis of the path plot")
    h = ss.add_parser("shift", parents=[common], help="shift report of one machine")
    h.add_argument("--config", required=True, help="site file: [shifts] calendar, planned axis")
    h.add_argument("--machine", required=True)
    h.add_argument("--shift", default="latest", help="latest (default) or YYYY-MM-DD:name")
    h.add_argument(
        "--cutting-var", default=CUTTING_VAR, help=f"PLC variable (default {CUTTING_VAR})"
    )
    h.add_argument("--cutting-above", type=float, default=CUTTING_ABOVE,
                   help=f"cutting when the variable is above this (default {CUTTING_ABOVE})")  # fmt: skip
    g = ss.add_parser("health", parents=[common], help="positioning health per tag")
    g.add_argument("--from", dest="t_from", default=None, help="UTC start (ISO-8601)")
    g.add_argument("--to", dest="t_to", default=None, help="UTC end (ISO-8601)")
    s.set_defaults(func=_cmd_stats)


def build_parser() -> argparse.ArgumentParser:
    from roadtwin import config  # the defaults below are the site file's (roadtwin.config)

    loc = config.LocatorConfig()
    p = argparse.ArgumentParser(
        prog="roadtwin",
        description="Roadheader pose from UWB TDOA: offline tools, services and the simulated site.",
    )
    p.add_argument("--version", action="version", version=f"roadtwin {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser(
        "simulate",
        help="write a simulated site: anchors.json, body.json, tdoa.csv and ground truth",
        description="Seeded, deterministic site simulation. Writes anchors.json, body.json, "
        "tdoa.csv (t,tag,anchor_a,anchor_b,tdoa_m), truth_fixes.csv and truth_pose.csv.",
    )
    s.add_argument(
        "--scenario",
        choices=("paper-lab", "roadway", "many-tags", "indoor", "roof-only", "walls-roof",
                 "roadway-100", "roadway-tags", "indoor-walk", "roadway-vehicle", "roadway8"),
        default="paper-lab",
        help="paper-lab: the paper's 5x3x3 m lab, 4 anchors; roadway: 80 m roadway, 21 anchors; "
        "many-tags: --tags machines for load tests; indoor: cluttered 7x8 m hall, 8 anchors, "
        "4 obstacles, one tag flying at ~1 m/s, 100 Hz; roof-only: 40 m roadway, 10 anchors "
        "all on the roof at one height; walls-roof: 40 m roadway, 8 anchors on walls and roof "
        "every 5.7 m; roadway-100: 100 m roadway, 21 anchors staggered on walls and roof every "
        "5 m, 3 roadheaders; roadway-tags: that roadway with --tags single tags at 0.3-2.5 m "
        "(the roadways write their roadway model into anchors.json); indoor-walk: the hall, a "
        "person walking 0-1.9 m/s and stopping, 50 Hz; roadway-vehicle: a shuttle car 0-4 m/s, "
        "stop and go; roadway8: 40 m, 8 anchors, a roadheader cutting, standing and tramming",
    )
    s.add_argument(
        "--motion",
        choices=("stop-and-go", "continuous"),
        default="stop-and-go",
        help="paper-lab trajectory (default stop-and-go, like the paper's experiment)",
    )
    s.add_argument("--out", required=True, help="output folder (created)")
    s.add_argument(
        "--duration", type=float, default=None, help="seconds of data (default: the scenario's)"
    )
    s.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    s.add_argument(
        "--mode",
        choices=("sync", "async"),
        default="sync",
        help="sync: one frame per blink with a reference anchor; async: one pair at a time",
    )
    g = s.add_mutually_exclusive_group()
    g.add_argument("--los", dest="los", action="store_true", help="line of sight only")
    g.add_argument("--nlos", dest="los", action="store_false", help="with NLOS channel (default)")
    s.set_defaults(los=False)
    s.add_argument("--channel", choices=("nlos", "los", "realistic"), default=None,
                   help="radio channel (default nlos, or los with --los); realistic: heavy-tailed "
                   "noise, antenna-pattern biases, anchor clock residuals, burst losses on top "
                   "of nlos")  # fmt: skip
    s.add_argument("--tags", type=int, default=100, help="machines of many-tags (default 100)")
    s.add_argument("--sigma-toa", type=float, default=None, help="TOA noise std, metres")
    s.add_argument("--nlos-share", type=float, default=None,
                   help="share of the time a link is obstructed (default 0.2)")
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser(
        "locate",
        help="TDOA.csv -> FIXES.csv (Chan / Taylor / C-T, then KF or MCKF)",
        description="Solve tag positions from TDOA rows. Synchronous frames (rows of one blink share "
        "t and reference anchor_a) are solved per blink; asynchronous pairs (any pairs, rows at "
        "different t) are tracked by a tightly coupled filter.",
    )
    s.add_argument("--anchors", required=True, help='ANCHORS.json {"frame":..,"anchors":[..]}')
    s.add_argument("--input", required=True, help="TDOA.csv: t,tag,anchor_a,anchor_b,tdoa_m")
    s.add_argument("--output", required=True, help="FIXES.csv: t,tag,x,y,z,...")
    s.add_argument("--solver", choices=config.SOLVERS, default=loc.solver,
                   help=f"default {loc.solver}")  # fmt: skip
    s.add_argument("--filter", choices=config.FILTERS, default=loc.filter,
                   help=f"default {loc.filter}")  # fmt: skip
    s.add_argument(
        "--mode",
        choices=("auto", "sync", "async"),
        default="auto",
        help="input kind; auto detects it (default)",
    )
    s.add_argument(
        "--sigma-toa",
        type=float,
        default=None,
        help="TOA noise std in metres used for weighting (default: estimated from the data, "
        "from the fixes' jitter and per-link residuals; "
        f"{config.OFFLINE_SIGMA_TOA_M} where the data are too few)",
    )
    s.add_argument(
        "--mckf-sigma",
        type=float,
        default=loc.mckf_sigma,
        help=f"MCKF kernel bandwidth on whitened residuals (default {loc.mckf_sigma})",
    )
    s.add_argument(
        "--accel-psd-m2ps3",
        "--accel-psd",  # its name before issue 11
        dest="accel_psd_m2ps3",
        type=float,
        default=config.OFFLINE_TAG.accel_psd_m2ps3,
        help="process noise: white-acceleration PSD, m^2/s^3 (default "
        f"{config.OFFLINE_TAG.accel_psd_m2ps3}; a roadheader: {config.ROADHEADER.accel_psd_m2ps3})",
    )
    s.add_argument(
        "--speed-sigma",
        type=float,
        default=config.OFFLINE_TAG.speed_sigma_mps,
        help="velocity std of a new or restarted track, m/s: what the machine can do "
        f"(default {config.OFFLINE_TAG.speed_sigma_mps}; a roadheader: "
        f"{config.ROADHEADER.speed_sigma_mps})",
    )
    s.add_argument(
        "--coupling",
        choices=("auto", "loose", "tight", "modes"),
        default="auto",
        help="synchronous frames: loose = snapshot fix -> filter (the paper's chain); tight = "
        "the filter updates from the TDOAs of frames of >= 6 anchors; modes = the NLOS mode "
        "bank (per-link clear/obstructed hypotheses with link bias states). auto (default): "
        "modes for mckf, loose for kf. The choice is roadtwin.locator.chain.decide_chain's, as "
        "the locator service's; a combination no chain runs is an error",
    )
    s.add_argument("--max-gdop", type=float, default=loc.max_gdop,
                   help=f"refuse snapshot fixes of a higher GDOP, as [locator] max_gdop "
                   f"(default {loc.max_gdop})")  # fmt: skip
    s.set_defaults(func=_cmd_locate)

    s = sub.add_parser(
        "pose",
        help="TDOA.csv (+ PLC.csv) or FIXES.csv of the body tags -> POSE.csv",
        description="Machine pose. With --anchors and --tdoa: the machine pose filter straight "
        "from the body tags' TDOA rows, with the roadway of ANCHORS.json and the PLC (--plc) "
        "where given. With --input FIXES.csv: a rigid-body fit of the body-frame tag layout "
        "(default) or the paper's small-angle eq. 22-23.",
    )
    s.add_argument("--body", required=True, help='BODY.json {"tags": {"E": [bx,by,bz], ...}}')
    s.add_argument("--input", default=None, help="FIXES.csv (rigid / small-angle)")
    s.add_argument("--anchors", default=None, help="ANCHORS.json (with --tdoa)")
    s.add_argument("--tdoa", default=None, help="TDOA.csv t,tag,anchor_a,anchor_b,tdoa_m")
    s.add_argument("--plc", default=None, help="PLC.csv t,name,value (with --tdoa)")
    s.add_argument("--sigma-toa", type=float, default=None,
                   help="TOA noise std in metres the filter weights with (default 0.05)")
    s.add_argument("--output", required=True, help="POSE.csv")
    s.add_argument("--method", choices=("filter", "rigid", "small-angle"), default=None,
                   help="filter (default with --tdoa), rigid (default with --input), small-angle")
    s.add_argument(
        "--max-gap",
        type=float,
        default=0.5,
        help="longest gap (s) over which a tag's fix is interpolated (default 0.5)",
    )
    s.set_defaults(func=_cmd_pose)

    s = sub.add_parser(
        "evaluate",
        help="accuracy report: solvers x filters, LOS and NLOS, against the CRLB",
    )
    s.add_argument("--scenario", choices=("paper-lab", "roadway"), default="paper-lab")
    s.add_argument("--duration", type=float, default=None, help="seconds (default: scenario's)")
    s.add_argument("--seed", type=int, default=7)
    s.add_argument("--sigma-toa", type=float, default=None,
                   help="TOA noise std, m (default: the simulated receivers', "
                   "roadtwin.sim.channel.ChannelConfig.sigma_toa_m)")  # fmt: skip
    s.set_defaults(func=_cmd_evaluate)

    s = sub.add_parser("check", help="validate a site file and the paths it names (the "
                       "store's SQLite file): exit 0 OK, 2 with the key at fault")  # fmt: skip
    s.add_argument("--config", default=None, help="site file (TOML); default: embedded site")
    s.set_defaults(func=_cmd_check)

    s = sub.add_parser("service", help="run one service: router, uwb-ingest, locator, ...")
    s.add_argument("name")
    s.add_argument("--config", default=None, help="site file (TOML); default: embedded site")
    s.set_defaults(func=_cmd_service)

    s = sub.add_parser(
        "replay",
        help="re-publish .mcap archives on the bus (recorded pace, N times faster, or max)",
        description="Re-publish the typed roadtwin channels of archives (files or folders of "
        "rotated files) on the site's bus, in recorded order. A running twin-store stores them "
        "again without duplicates.",
    )
    s.add_argument("files", nargs="+", help=".mcap files or folders")
    s.add_argument("--config", default=None, help="site file (TOML); default: embedded site")
    s.add_argument("--speed", default="1", help="1 = recorded pace, N = N times faster, max")
    s.add_argument("--identity", default="replay.main",
                   help="bus identity ({identity} of the site's [bus.tls] / [bus.auth]); the "
                   "generated access control grants replay.<name> only for the names of "
                   "[bus.router] replayers, and never commands")
    s.set_defaults(func=_cmd_replay)

    s = sub.add_parser("certs", help="OPC UA and bus certificates of a site; users",
                       description="See deploy/opcua/README.md.")
    certs_sub = s.add_subparsers(dest="certs_command", required=True, metavar="ACTION")
    c = certs_sub.add_parser("create", help="site CA + server + client certificates (keys 0600)")
    c.add_argument("--dir", required=True, help="output folder")
    c.add_argument("--site", required=True, help="site name (in the application URIs)")
    c.add_argument("--server-host", action="append", default=None,
                   help="DNS name or IP of the OPC UA server (repeatable; default this host)")
    c.add_argument("--client-host", action="append", default=None,
                   help="DNS name or IP of the collector host (repeatable; default this host)")
    c.add_argument("--force", action="store_true", help="replace existing certificates")
    c = certs_sub.add_parser("bus", help="bus: site CA, router certificate and one per identity "
                             "of the site (common name = identity; keys 0600)")  # fmt: skip
    c.add_argument("--dir", required=True, help="output folder")
    c.add_argument("--config", default=None, help="site file (TOML); default: embedded site")
    c.add_argument("--router-host", action="append", default=None,
                   help="DNS name or IP the clients connect to (repeatable; default localhost "
                   "and 127.0.0.1)")
    c.add_argument("--passwords", action="store_true",
                   help="also a random password per identity and the router's users.txt")
    c.add_argument("--ca-key-dir", default=None,
                   help="the CA private key's own folder (0700; default DIR-ca, never DIR)")
    c.add_argument("--force", action="store_true", help="replace existing certificates")
    c = certs_sub.add_parser("user", help="add or replace a user in a users file (scrypt hash)")
    c.add_argument("--users", required=True, help="users file ([plc.sim] users_file)")
    c.add_argument("--name", required=True)
    c.add_argument("--role", choices=("operator", "reader"), default="operator")
    c.add_argument("--password-file", default=None,
                   help="read the password from this file (default: prompt)")
    s.set_defaults(func=_cmd_certs)

    s = sub.add_parser("command", help="operator keys and signed commands to a machine's PLC",
                       description="See docs/commands.md.")
    cmd_sub = s.add_subparsers(dest="command_action", required=True, metavar="ACTION")
    c = cmd_sub.add_parser("keygen", help="a new Ed25519 operator key (private key file 0600)")
    c.add_argument("--operator", required=True)
    c.add_argument("--out", default=None,
                   help="private key file (default ./OPERATOR.ed25519.pem; never overwritten)")
    c.add_argument("--operators-file", default=None,
                   help="also append the public key line to this operators file")
    c = cmd_sub.add_parser("send", help="sign and send a command, print its CommandResult "
                           "(exit 0 executed, 3 rejected, 4 failed, 5 no answer)")  # fmt: skip
    c.add_argument("--config", default=None, help="site file (TOML); default: embedded site")
    c.add_argument("--operator", required=True)
    c.add_argument("--key", required=True, help="the operator's private key file")
    c.add_argument("--machine", required=True)
    c.add_argument("--target", required=True, help="a [plc.commands.targets] name")
    c.add_argument("--value", required=True, help="true, false or a number")
    c.add_argument("--reason", required=True, help="why (kept in the audit)")
    c.add_argument("--timeout", type=float, default=15.0, help="s to wait for the result")
    c.add_argument("--identity", default="dashboard.main",
                   help="bus identity ({identity} of the site's [bus.tls] / [bus.auth]); only "
                   "the command gateway may publish commands (default dashboard.main)")
    s.set_defaults(func=_cmd_command)

    s = sub.add_parser("dashboard", help="the twin view's operator logins and gateway key",
                       description="See docs/dashboard.md.")
    d_sub = s.add_subparsers(dest="dashboard_action", required=True, metavar="ACTION")
    c = d_sub.add_parser("user", help="add or replace a login in [dashboard] users_file (scrypt)")
    c.add_argument("--users", required=True, help="users file ([dashboard] users_file; 0600)")
    c.add_argument("--name", required=True)
    c.add_argument("--role", choices=("operator", "reader"), default="operator")
    c.add_argument("--password-file", default=None,
                   help="read the password from this file (default: prompt)")
    c = d_sub.add_parser("gateway-key", help="the gateway key (made if missing) and the "
                         "operators-file line of each --operator")  # fmt: skip
    c.add_argument("--key", required=True, help="[dashboard] gateway_key file (0600)")
    c.add_argument("--operator", action="append", default=None,
                   help="print (and with --operators-file add) this operator's line; repeatable")
    c.add_argument("--operators-file", default=None, help="[plc.commands] operators_file")
    s.set_defaults(func=_cmd_dashboard)

    s = sub.add_parser("up", help="run the whole simulated site: router, services, anchors")
    s.add_argument("--config", default=None, help="site file (TOML); default: embedded site")
    s.add_argument("--mysql", default=None, help="mysql://user:pass@host:port/db (default SQLite)")
    s.add_argument("--duration", type=float, default=None, help="stop after N seconds")
    s.add_argument("--insecure-bus", action="store_true",
                   help="keep a site's plain-TCP bus as it is (default: mutual TLS, one "
                   "certificate per identity, the generated access control)")
    s.add_argument("--plc-alarm", action="append", default=None, metavar="[MACHINE:]ALARM",
                   help="the simulated PLC raises this alarm from its start (methane, estop, "
                   "fault, hydraulic, oil; every machine without MACHINE:); repeatable")
    s.add_argument("--stop-budget", type=_seconds,
                   default=None, metavar="S",
                   help="seconds a stop waits for the services to exit by themselves before "
                   "it kills the rest and exits 1 (default 4.5)")
    s.set_defaults(func=_cmd_up)

    s = sub.add_parser("status", help="the site's services: liveliness, Health, data rates")
    s.add_argument("--config", default=None, help="site file (TOML); default: embedded site")
    s.add_argument("--json", action="store_true", help="JSON (the default when not a terminal)")
    s.add_argument("--window", type=float, default=1.0, help="s over which rates are measured")
    s.add_argument("--timeout", type=float, default=3.0,
                   help="s to reach the router and for each query")  # fmt: skip
    s.add_argument("--identity", default="viewer.main",
                   help="bus identity ({identity} of the site's [bus.tls] / [bus.auth])")
    s.set_defaults(func=_cmd_status)

    s = sub.add_parser("acl", help="the router's access-control policy of a site (zenoh JSON5)",
                       description="Prints the policy [bus.router] access_control = true loads "
                       "(roadtwin.bus.acl; schemas/README.md).")
    s.add_argument("--config", default=None, help="site file (TOML); default: embedded site")
    s.add_argument("--identities", action="store_true",
                   help="print only the identities (one a line)")
    s.set_defaults(func=_cmd_acl)

    s = sub.add_parser("units", help="the systemd units of every service (deploy/systemd)",
                       description="Writes one unit per service of roadtwin.registry "
                       "(roadtwin.systemd_units; deploy/MULTI-HOST.md).")  # fmt: skip
    s.add_argument("--out", required=True, help="output folder (the repository's deploy/systemd)")
    s.add_argument("--check", action="store_true",
                   help="write nothing; exit 1 if a unit in --out differs, is missing or extra")
    s.set_defaults(func=_cmd_units)

    _add_stats_parser(sub)
    return p


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to the sys.stderr of the moment (tests swap it), not the one at set-up."""

    @property  # type: ignore[override]
    def stream(self) -> object:
        return sys.stderr

    @stream.setter
    def stream(self, value: object) -> None:
        pass


def _configure_logging() -> None:
    """The package's one log format (logfmt, roadtwin.logfmt.LogfmtFormatter) on stderr."""
    from roadtwin.logfmt import LogfmtFormatter

    root = logging.getLogger()
    if not any(isinstance(h, _StderrHandler) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(LogfmtFormatter())
        root.addHandler(handler)
    root.setLevel(logging.INFO)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _configure_logging()
    try:
        return int(args.func(args) or 0)
    except RoadtwinError as exc:
        print(f"roadtwin {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        print(f"roadtwin {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    _code = main()
    if sys.argv[1:2] == ["service"]:  # one service's process: skip the teardown (issue 22)
        from roadtwin.services import exit_now

        exit_now(_code)
    sys.exit(_code)
