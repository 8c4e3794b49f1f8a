"""CLI: ``ldt run [SCENARIO] [--out DIR]`` and ``ldt node ROLE --plan PLAN --id ID`` (what ``ldt run`` starts)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable

from testbed.errors import UserError

ROLES = ("world", "links", "cloud", "rsu", "cav", "tap")
#: ``ldt run --view``'s port without a value (Foxglove's own default)
VIEW_PORT = 8765


def register(groups: argparse._SubParsersAction, conformance: Callable[[str], str] | None = None) -> None:
    """``conformance(run_dir)``: the KPI table ``ldt run`` prints after the summary (the CLI hands in
    ``ldt kpi check``'s, so that nodes need not import kpi, a layer above them)."""
    run = groups.add_parser(
        "run", help="run a scenario: links, world, RSUs, cloud and CAVs as processes; results in a run folder",
        description="Start the links and every node of a scenario (profiles/scenarios/, default: 'default'), "
        "drive it in real time, stop them all (also on Ctrl-C or a crashed node) and summarise what was measured. "
        "Exit code 0 when the run completed, 1 when it failed, 2 for bad input, 130 when interrupted.")
    run.add_argument("scenario", nargs="?", default=None, help="scenario name or YAML path (default: default)")
    run.add_argument("--out", help="run folder (default runs/<scenario>-<time>; must be new or empty)")
    run.add_argument("--duration", type=float, help="override the scenario's duration_s")
    run.add_argument("--no-progress", action="store_true", help="no live progress display")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.add_argument("--pcap", action="store_true",
                     help="each link also writes the packets it carried to RUN/links/LINK.pcap (Wireshark; "
                     "tools/ldt_cp.lua dissects the CP messages)")
    run.add_argument("--live-world", type=int, metavar="PORT",
                     help="the SUMO world takes a TraCI client of your own on 127.0.0.1:PORT (the k-th RSU's "
                     "world on PORT+k; docs/twin.md): traci instead of libsumo")
    run.add_argument("--mcap", metavar="FILE",
                     help="record every topic of the run as ROS 2 messages in an MCAP file (Foxglove, rosbags, "
                     "ros2 bag read it; a read-only bus tap node writes it): docs/nodes.md, "
                     "'ROS 2 topics, the bus tap and MCAP recordings'")
    run.add_argument("--view", nargs="?", const=str(VIEW_PORT), metavar="PORT",
                     help=f"serve the run live on a Foxglove WebSocket, ws://127.0.0.1:PORT (default {VIEW_PORT}): "
                     "the twin, each RSU's CP, each CAV's mode and fused view, the links, CP per second (a read-only "
                     "bus tap node serves it): docs/nodes.md, 'Live view'")
    run.add_argument("--isolation", choices=("relays", "netns"),
                     help="how the nodes are kept apart: relays (socket relays on loopback; the default) or netns "
                     "(root: a network namespace per node, each radio a TUN interface behind its emulated link, "
                     "so zenoh's own UDP and TCP meet the link; docs/nodes.md); overrides the scenario's isolation")
    run.set_defaults(handler=cmd_run, conformance=conformance, extra="run")  # testbed/extras.py

    node = groups.add_parser("node", help="one node process (started by ldt run), or the V2I bench",
                             description="Run one node of a planned run: world (SUMO twin), links (every relay), "
                             "cloud, rsu or cav; ldt run starts these (by hand, give the plan.json of a run folder). "
                             "'ldt node bench' measures CP latency, PDR and download time against the configured "
                             "links for 1-20 CAVs and 1-50 objects per frame, with issue 17's security on and off side "
                             "by side, and prints a table. 'ldt node download-bench' downloads a bundle over TUF "
                             "and over the signed index on loopback (no link), interleaved.")
    node.add_argument("role", choices=ROLES + ("bench", "download-bench"))
    node.add_argument("--plan", help="the run's plan.json (roles)")
    node.add_argument("--id", help="node id (world-<rsu>, links, cloud, <rsu>, <cav or cav group>)")
    node.add_argument("--sink", action="append", default=[], metavar="KIND=ARG",
                      help="tap role: a sink for the bus tap's records (mcap=FILE, view=PORT); repeatable")
    node.add_argument("--cavs", help="cav role: comma-separated CAV ids this process hosts (default: --id); "
                      "bench: CAV counts (default 1,5,10,20)")
    node.add_argument("--objects", default="1,10,25,50", help="bench: objects per CP message (default 1,10,25,50)")
    node.add_argument("--seconds", type=float, default=5.0, help="bench: seconds of CP per row (default 5)")
    node.add_argument("--downloads", help="bench: concurrent download counts (default: the CAV counts)")
    node.add_argument("--transports", default="tcp,quic,direct,raw",
                      help="bench: download transports: tcp, quic, direct (no link), raw (plain TCP through a "
                           "mmWave relay, no middleware; once, 1 CAV) (default all four)")
    node.add_argument("--chunk-kib", type=int, default=256, help="bench: download chunk size (default 256)")
    node.add_argument("--depth", type=int, default=6, help="bench: chunk queries in flight beyond the one asked "
                      "for (default 6)")
    node.add_argument("--warm-probe-hz", type=float, default=200.0,
                      help="bench: rate of the extra 1-CAV CP row that keeps the host awake (0: none; default 200)")
    node.add_argument("--security", default="both", choices=("on", "off", "both"),
                      help="bench: issue 17's security (closed bus, signed CP, TUF download) on, off, or both "
                           "side by side, interleaved row by row (default both)")
    node.add_argument("--json", action="store_true", help="bench, download-bench: print the result as JSON")
    node.add_argument("--bundle", default="agents/intersection-1-right",
                      help="download-bench: bundle folder (default: %(default)s)")
    node.add_argument("--repeat", type=int, default=20, help="download-bench: downloads per path (default 20)")
    node.add_argument("--isolation", choices=("relays", "netns"), default="relays",
                      help="bench: netns (root) measures CP and the download over TUN links between network "
                      "namespaces, kernel UDP/TCP meeting the link, beside the socket relays' figures (default relays)")
    node.add_argument("--mmwave", metavar="PROFILE",
                      help="bench --isolation netns: the download link's profile, name or path (default mmwave-60ghz)")
    node.add_argument("--tcp-cc", metavar="NAME",
                      help="bench --isolation netns: the namespaces' TCP congestion control (cubic, reno, bbr; "
                           "default: what they inherit from the host)")
    node.set_defaults(handler=cmd_node, extra="run")


def cmd_run(args: argparse.Namespace) -> int:
    import dataclasses

    from testbed.interrupts import PARENT_PID_ENV
    from testbed.nodes.orchestrator import run_scenario
    from testbed.nodes.runtime import die_with_parent
    from testbed.nodes.summary import format_summary
    from testbed.runs.scenario import load_scenario

    if os.environ.get(PARENT_PID_ENV):  # started by a program that may be killed (a Ray worker): end with it
        die_with_parent(PARENT_PID_ENV)
    scn = load_scenario(args.scenario)
    if args.duration is not None:
        if not 1.0 <= args.duration <= 3600.0:
            raise UserError(f"--duration {args.duration:g}: allowed 1-3600 s")
        scn = dataclasses.replace(scn, duration_s=float(args.duration))
    if getattr(args, "isolation", None):
        scn = dataclasses.replace(scn, isolation=args.isolation)
    live = getattr(args, "live_world", None)
    if live is not None and not 1024 <= live <= 65535 - len(scn.rsus) + 1:
        raise UserError(f"--live-world {live}: allowed 1024-{65535 - len(scn.rsus) + 1} "
                        f"(one port per RSU's world, from PORT on)")
    tap: list[tuple[str, str]] = []
    if getattr(args, "mcap", None):
        from testbed.messages.recording import check_output

        tap.append(("mcap", str(check_output(args.mcap))))
    if getattr(args, "view", None) is not None:
        tap.append(("view", str(view_port(args.view))))
        print(f"live view: ws://127.0.0.1:{tap[-1][1]} (in Foxglove: Open connection, Foxglove WebSocket)",
              file=sys.stderr)
    result = run_scenario(scn, args.out, progress=not args.no_progress and not args.json,
                          echo=lambda s: print(s, file=sys.stderr), pcap=args.pcap, live_world=live, tap=tap)
    if args.json:
        print(json.dumps({"run_dir": str(result.run_dir), "status": result.status, "error": result.error,
                          "summary": result.summary}, indent=1, default=str))
    else:
        print(format_summary(result.summary))
        conformance = getattr(args, "conformance", None)
        if conformance is not None and (result.run_dir / "plan.json").is_file():
            try:  # the conformance table (ldt kpi check RUN gives it again, with its exit code)
                print("\nKPI conformance\n" + conformance(str(result.run_dir)))
            except UserError as exc:
                print(f"KPI conformance: {exc}")
        print(f"run folder: {result.run_dir} ({result.status})")
        mcap = next((arg for kind, arg in tap if kind == "mcap"), None)
        if mcap is not None and os.path.isfile(mcap):
            from testbed.messages.recording import read_counts

            counts = read_counts(mcap)
            print(f"MCAP: {mcap} ({sum(counts.values())} messages on {len(counts)} topics)")
    if result.status == "failed":
        print(f"ldt: error: {result.error}", file=sys.stderr)
        return 1
    return 130 if result.status == "interrupted" else 0


def view_port(text: str) -> int:
    """``--view PORT``: 1024-65535 on loopback (the tap's view checks the same: ``testbed.view.foxglove_view``;
    this check only comes first, before any run folder is made)."""
    try:
        port = int(text)
    except ValueError:
        raise UserError(f"--view {text!r}: a port number, 1024-65535") from None
    if not 1024 <= port <= 65535:
        raise UserError(f"--view {port}: allowed 1024-65535")
    import socket

    with socket.socket() as probe:  # a taken port, said in one line now rather than by the tap node later
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as exc:
            raise UserError(f"--view {port}: 127.0.0.1:{port} is taken ({exc.strerror}); pick another port") \
                from None
    return port


def _counts(text: str, what: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UserError(f"{what}: {text!r} is not a comma-separated list of integers") from None
    if not out or min(out) < 1 or max(out) > 100:
        raise UserError(f"{what}: {text!r}: allowed 1-100 each")
    return out


def security_modes(text: str) -> tuple[str, ...]:
    """``--security``'s modes, in the order the bench's first case takes them: on, off (``both``)."""
    from testbed.nodes.bench import SECURITY_MODES

    if text == "both":
        return SECURITY_MODES
    if text not in SECURITY_MODES:
        raise UserError(f"--security {text!r}: allowed on, off, both")
    return (text,)


def _cmd_bench_netns(args: argparse.Namespace) -> int:
    """``ldt node bench --isolation netns``: the netns figures, the socket relays' beside them (``--objects``,
    ``--seconds``, ``--mmwave``: the download's link profile; ``--security on|off|both``: each mode's half,
    in namespaces of its own; the download 3 times each way)."""
    from testbed.nodes import bench_netns, isolation

    if not 0.5 <= args.seconds <= 120:
        raise UserError(f"--seconds {args.seconds:g}: allowed 0.5-120")
    objects = _counts(args.objects, "--objects")
    modes = security_modes(getattr(args, "security", "off") or "off")
    why = isolation.missing_privileges()
    if why:
        raise UserError(why)
    say = (lambda s: None) if args.json else (lambda s: print(s, file=sys.stderr, flush=True))
    say(f"socket relays first (ldt node bench, security {', '.join(modes)}, in a process of its own) ...")
    mmwave = getattr(args, "mmwave", None) or "mmwave-60ghz"
    relays = bench_netns.run_relay_side(objects, args.seconds, repeat=bench_netns.REPEAT, mmwave=mmwave,
                                        security=modes)
    netns_r = {}
    for mode in modes:
        say(f"then the same in network namespaces, security {mode} ...")
        netns_r[mode] = bench_netns.run_netns_bench(objects, args.seconds, repeat=bench_netns.REPEAT,
                                                    mmwave=mmwave, chunk_kib=args.chunk_kib, depth=args.depth,
                                                    echo=say, security=mode, tcp_cc=getattr(args, "tcp_cc", None))
    if args.json:
        print(json.dumps({"netns": netns_r, "relays": relays}, indent=1, default=str))
    else:
        print("\n\n".join(bench_netns.format_netns_table(r, relays) for r in netns_r.values()))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from testbed.nodes.bench import format_table, run_bench

    if getattr(args, "isolation", "relays") == "netns":
        return _cmd_bench_netns(args)

    cavs = _counts(args.cavs or "1,5,10,20", "--cavs")
    transports = tuple(t for t in args.transports.split(",") if t)
    if set(transports) - {"tcp", "quic", "direct", "raw"}:
        raise UserError(f"--transports {args.transports!r}: allowed tcp, quic, direct, raw")
    if not 4 <= args.chunk_kib <= 16384:
        raise UserError(f"--chunk-kib {args.chunk_kib}: allowed 4-16384")
    if not 0.5 <= args.seconds <= 120:
        raise UserError(f"--seconds {args.seconds:g}: allowed 0.5-120")
    if args.warm_probe_hz and not 10 < args.warm_probe_hz <= 2000:
        raise UserError(f"--warm-probe-hz {args.warm_probe_hz:g}: allowed 0 (none) or above 10 up to 2000")
    security = security_modes(getattr(args, "security", "both"))
    result = run_bench(cavs, _counts(args.objects, "--objects"), args.seconds,
                       _counts(args.downloads, "--downloads") if args.downloads else cavs, transports,
                       chunk_kib=args.chunk_kib, depth=args.depth, warm_probe_hz=args.warm_probe_hz or None,
                       security=security, progress=not args.json)
    print(json.dumps(result, indent=1) if args.json else format_table(result))
    return 0


def cmd_download_bench(args: argparse.Namespace) -> int:
    """TUF against the signed index on loopback (``transport.bench_distribution``): the paths' own cost."""
    from testbed.nodes.transport import bench_distribution

    if args.repeat < 1:
        raise UserError(f"--repeat {args.repeat}: at least 1")
    if not 4 <= args.chunk_kib <= 16384:
        raise UserError(f"--chunk-kib {args.chunk_kib}: allowed 4-16384")
    from testbed.progress import JobProgress

    with JobProgress("node download-bench", total=2 * (args.repeat + 1), unit="downloads", enabled=not args.json,
                     step=f"round 1 of {args.repeat + 1} (warm-up)") as bar:
        res = bench_distribution(args.bundle, repeat=args.repeat, chunk_kib=args.chunk_kib, advance=bar.advance)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"{res['bundle']}: {args.repeat} downloads per path, {res['chunk_kib']} KiB chunks, zenoh on loopback")
    print(f"{'path':8} {'requests':>8} {'bytes':>8} {'last byte p50':>14} {'max':>8} {'loaded p50':>11} {'max':>8}")
    for mode, r in res["paths"].items():
        print(f"{mode:8} {r['requests']:8d} {r['bytes']:8d} {r['last_byte_p50_ms']:11.2f} ms "
              f"{r['last_byte_max_ms']:8.2f} {r['loaded_p50_ms']:8.2f} ms {r['loaded_max_ms']:8.2f}")
    return 0


def cmd_node(args: argparse.Namespace) -> int:
    from testbed.nodes.runtime import NodeContext

    if args.role == "bench":
        return cmd_bench(args)
    if args.role == "download-bench":
        return cmd_download_bench(args)
    if not args.plan or not args.id:
        raise UserError(f"ldt node {args.role} needs --plan and --id (ldt run gives them)")
    # the role's code before the plan: under ``ldt run`` the node loads it while the others load
    # theirs, then waits for its turn (NodeContext.wait_start)
    if args.role == "world":
        from testbed.nodes.world_node import main
    elif args.role == "links":
        from testbed.nodes.links_node import main
    elif args.role == "cloud":
        from testbed.nodes.cloud_node import main
    elif args.role == "rsu":
        from testbed.nodes.rsu_node import main
    elif args.role == "tap":
        from testbed.nodes.tap_node import main
    else:
        from testbed.nodes.cav_node import main
    ctx = NodeContext(args.plan, args.id, args.role)
    try:
        if args.role == "links":  # its relays process loads while this node waits for its turn
            from testbed.nodes.links_node import preload

            preload(ctx)
        if args.role == "tap":
            return main(ctx, args.sink) if ctx.wait_start() else 0
        if args.role != "cav":
            return main(ctx) if ctx.wait_start() else 0
        ids = (args.cavs or args.id).split(",")
        unknown = [c for c in ids if c not in ctx.plan.cavs]
        if unknown:
            raise UserError(f"--cavs: {unknown} not in the plan's CAVs {sorted(ctx.plan.cavs)}")
        return main(ctx, ids) if ctx.wait_start() else 0
    except BaseException:
        ctx.log.exception("node %s failed", args.id)
        raise
    finally:  # a node that ends by end_process (CAV, RSU, tap) has logged it there
        ctx.log.info(ctx.gc.summary())
